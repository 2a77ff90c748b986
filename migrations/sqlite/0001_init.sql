-- cptrl's storage: policies (the ONNX bytes themselves), aliases, the job queue, evaluations and
-- their episodes. Times are Unix milliseconds (UTC).

CREATE TABLE policies (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT, -- insertion order: the pagination cursor
    id           TEXT NOT NULL UNIQUE,              -- SHA-256 of the ONNX bytes (hex)
    name         TEXT NOT NULL,
    onnx         BLOB NOT NULL,
    size_bytes   INTEGER NOT NULL,
    stage        TEXT NOT NULL,                     -- lineage: stage1, stage2, random, ...
    objective    TEXT,                              -- the Stage 2 objective's label, if any
    parent_id    TEXT,                              -- parent policy's id (may be absent here)
    job_id       INTEGER,                           -- the job that made it, if one did
    info         TEXT NOT NULL,                     -- JSON: observation spec, lineage, scenario
    created_ms   INTEGER NOT NULL
);
CREATE INDEX policies_parent ON policies (parent_id);
CREATE INDEX policies_objective ON policies (objective);

CREATE TABLE aliases (
    name         TEXT PRIMARY KEY,
    policy_id    TEXT NOT NULL REFERENCES policies (id),
    updated_ms   INTEGER NOT NULL
);

CREATE TABLE jobs (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    kind             TEXT NOT NULL,
    params           TEXT NOT NULL,                 -- JSON, validated before insertion
    policy_id        TEXT REFERENCES policies (id), -- the policy the job reads
    status           TEXT NOT NULL DEFAULT 'queued'
                     CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    progress         REAL NOT NULL DEFAULT 0,       -- fraction in [0, 1]
    progress_detail  TEXT,                          -- JSON: phase, done, total, eta_s
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    attempts         INTEGER NOT NULL DEFAULT 0,
    idempotency_key  TEXT UNIQUE,
    result           TEXT,                          -- JSON
    error            TEXT,
    created_ms       INTEGER NOT NULL,
    started_ms       INTEGER,
    heartbeat_ms     INTEGER,
    finished_ms      INTEGER
);
CREATE INDEX jobs_status ON jobs (status, id);

CREATE TABLE evaluations (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    policy_id       TEXT NOT NULL REFERENCES policies (id),
    job_id          INTEGER REFERENCES jobs (id),
    config          TEXT NOT NULL,                  -- JSON EvalConfig
    episodes_total  INTEGER NOT NULL,
    complete        INTEGER NOT NULL DEFAULT 0,
    created_ms      INTEGER NOT NULL
);
CREATE INDEX evaluations_policy ON evaluations (policy_id);
CREATE UNIQUE INDEX evaluations_job ON evaluations (job_id);

CREATE TABLE episodes (
    evaluation_id   INTEGER NOT NULL REFERENCES evaluations (id) ON DELETE CASCADE,
    idx             INTEGER NOT NULL,
    seed            INTEGER NOT NULL,
    peds            INTEGER NOT NULL,
    steps           INTEGER NOT NULL,
    reward          REAL NOT NULL,
    progress_m      REAL NOT NULL,
    time_s          REAL NOT NULL,
    velocity_mps    REAL NOT NULL,
    outcome         TEXT NOT NULL,
    success         INTEGER NOT NULL,
    PRIMARY KEY (evaluation_id, idx)
) WITHOUT ROWID;
