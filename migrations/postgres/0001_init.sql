-- cptrl's storage on PostgreSQL: the schema SQLite reaches through migrations/sqlite/0001–0006,
-- in one step. Times are Unix milliseconds (UTC); lease deadlines come from the server's clock.
-- Texts that are sorted for clients (alias names, worker names) use the "C" collation: the
-- same byte order as SQLite's.

CREATE TABLE policies (
    seq          BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY, -- the pagination cursor
    id           TEXT NOT NULL UNIQUE,                            -- SHA-256 of the ONNX bytes
    name         TEXT NOT NULL,
    onnx         BYTEA NOT NULL,
    size_bytes   BIGINT NOT NULL,
    stage        TEXT NOT NULL,
    objective    TEXT,
    parent_id    TEXT,
    job_id       BIGINT,
    info         TEXT NOT NULL,                                   -- JSON
    created_ms   BIGINT NOT NULL
);
CREATE INDEX policies_parent ON policies (parent_id);
CREATE INDEX policies_objective ON policies (objective);

CREATE TABLE aliases (
    name         TEXT COLLATE "C" PRIMARY KEY,
    policy_id    TEXT NOT NULL REFERENCES policies (id),
    updated_ms   BIGINT NOT NULL
);

CREATE TABLE jobs (
    id               BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    kind             TEXT NOT NULL,
    params           TEXT NOT NULL,
    policy_id        TEXT REFERENCES policies (id),
    status           TEXT NOT NULL DEFAULT 'queued'
                     CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    progress         DOUBLE PRECISION NOT NULL DEFAULT 0,
    progress_detail  TEXT,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    attempts         BIGINT NOT NULL DEFAULT 0,
    idempotency_key  TEXT UNIQUE,
    request_sha256   TEXT,
    result           TEXT,
    error            TEXT,
    created_ms       BIGINT NOT NULL,
    started_ms       BIGINT,
    heartbeat_ms     BIGINT,
    finished_ms      BIGINT,
    lease_owner      TEXT COLLATE "C",
    lease_until_ms   BIGINT,
    run_after_ms     BIGINT NOT NULL DEFAULT 0,
    last_error       TEXT
);
CREATE INDEX jobs_status ON jobs (status, id);
CREATE INDEX jobs_lease ON jobs (status, lease_until_ms);

CREATE TABLE evaluations (
    id              BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    policy_id       TEXT NOT NULL REFERENCES policies (id),
    job_id          BIGINT REFERENCES jobs (id),
    config          TEXT NOT NULL,
    episodes_total  BIGINT NOT NULL,
    complete        BOOLEAN NOT NULL DEFAULT FALSE,
    created_ms      BIGINT NOT NULL
);
CREATE INDEX evaluations_policy ON evaluations (policy_id);
CREATE UNIQUE INDEX evaluations_job ON evaluations (job_id);

CREATE TABLE episodes (
    evaluation_id   BIGINT NOT NULL REFERENCES evaluations (id) ON DELETE CASCADE,
    idx             BIGINT NOT NULL,
    seed            BIGINT NOT NULL,
    peds            BIGINT NOT NULL,
    steps           BIGINT NOT NULL,
    reward          DOUBLE PRECISION NOT NULL,
    progress_m      DOUBLE PRECISION NOT NULL,
    time_s          DOUBLE PRECISION NOT NULL,
    velocity_mps    DOUBLE PRECISION NOT NULL,
    outcome         TEXT NOT NULL,
    success         BOOLEAN NOT NULL,
    PRIMARY KEY (evaluation_id, idx)
);

CREATE TABLE evaluation_chunks (
    evaluation_id   BIGINT NOT NULL REFERENCES evaluations (id) ON DELETE CASCADE,
    first_idx       BIGINT NOT NULL,
    episodes        BIGINT NOT NULL,
    lease_owner     TEXT COLLATE "C",
    lease_until_ms  BIGINT,
    done            BOOLEAN NOT NULL DEFAULT FALSE,
    PRIMARY KEY (evaluation_id, first_idx)
);
CREATE INDEX evaluation_chunks_open ON evaluation_chunks (done, evaluation_id, first_idx);

CREATE TABLE artefacts (
    job_id      BIGINT NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    name        TEXT NOT NULL,
    bytes       BYTEA NOT NULL,
    updated_ms  BIGINT NOT NULL,
    PRIMARY KEY (job_id, name)
);

-- The change feed (see migrations/sqlite/0005_changes.sql). Sequence values are handed out in
-- insertion order, not commit order; a follower reading `rev > last seen` would skip a change
-- committed after a later one. So every transaction that records a change first takes one
-- transaction-scoped advisory lock: changes commit in `rev` order. Each change is announced
-- on the channel cptrl_changes at commit (its rev as the payload) for followers to wake on.
CREATE TABLE changes (
    rev    BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    kind   TEXT NOT NULL CHECK (kind IN ('job', 'policy_deleted', 'alias')),
    key    TEXT NOT NULL,
    at_ms  BIGINT NOT NULL
);

CREATE FUNCTION cptrl_record_change(change_kind TEXT, change_key TEXT) RETURNS VOID
LANGUAGE plpgsql AS $$
DECLARE
    new_rev BIGINT;
BEGIN
    PERFORM pg_advisory_xact_lock(7450213);  -- 'cptrl changes': one lock, held to commit
    INSERT INTO changes (kind, key, at_ms)
    VALUES (change_kind, change_key, CAST(EXTRACT(EPOCH FROM clock_timestamp()) * 1000 AS BIGINT))
    RETURNING rev INTO new_rev;
    PERFORM pg_notify('cptrl_changes', new_rev::TEXT);
END $$;

CREATE FUNCTION cptrl_job_changed() RETURNS TRIGGER LANGUAGE plpgsql AS $$
BEGIN
    PERFORM cptrl_record_change('job', NEW.id::TEXT);
    RETURN NULL;
END $$;

CREATE FUNCTION cptrl_policy_deleted() RETURNS TRIGGER LANGUAGE plpgsql AS $$
BEGIN
    PERFORM cptrl_record_change('policy_deleted', OLD.id);
    RETURN NULL;
END $$;

CREATE FUNCTION cptrl_alias_changed() RETURNS TRIGGER LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP = 'DELETE' THEN
        PERFORM cptrl_record_change('alias', OLD.name);
    ELSE
        PERFORM cptrl_record_change('alias', NEW.name);
    END IF;
    RETURN NULL;
END $$;

CREATE TRIGGER jobs_inserted AFTER INSERT ON jobs
    FOR EACH ROW EXECUTE FUNCTION cptrl_job_changed();
-- Lease renewals and heartbeats are not changes anyone follows; state and progress are.
CREATE TRIGGER jobs_changed AFTER UPDATE OF status, progress, progress_detail, cancel_requested
    ON jobs FOR EACH ROW EXECUTE FUNCTION cptrl_job_changed();
CREATE TRIGGER policies_deleted AFTER DELETE ON policies
    FOR EACH ROW EXECUTE FUNCTION cptrl_policy_deleted();
CREATE TRIGGER aliases_changed AFTER INSERT OR UPDATE OR DELETE ON aliases
    FOR EACH ROW EXECUTE FUNCTION cptrl_alias_changed();
