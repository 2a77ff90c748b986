-- An evaluation cut into chunks of consecutive episodes, each claimed under its own lease, so
-- every worker of the database can roll out part of one evaluation. A chunk is committed with
-- its episodes in one transaction, fenced by its owner; `done` chunks are never run again.
CREATE TABLE evaluation_chunks (
    evaluation_id   INTEGER NOT NULL REFERENCES evaluations (id) ON DELETE CASCADE,
    first_idx       INTEGER NOT NULL,
    episodes        INTEGER NOT NULL,
    lease_owner     TEXT,
    lease_until_ms  INTEGER,
    done            INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (evaluation_id, first_idx)
);
CREATE INDEX evaluation_chunks_open ON evaluation_chunks (done, evaluation_id, first_idx);
