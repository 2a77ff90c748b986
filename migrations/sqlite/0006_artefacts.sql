-- What a job keeps between attempts — training checkpoints — in the database, so the job
-- resumes on whichever machine claims it next. Written only under the job's lease.
CREATE TABLE artefacts (
    job_id      INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    name        TEXT NOT NULL,
    bytes       BLOB NOT NULL,
    updated_ms  INTEGER NOT NULL,
    PRIMARY KEY (job_id, name)
);
