-- The job's progress when it was last claimed: a takeover that finds more (the last worker
-- committed work before it vanished) spends no attempt.
ALTER TABLE jobs ADD COLUMN claim_progress REAL NOT NULL DEFAULT 0;
