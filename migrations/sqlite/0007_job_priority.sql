-- Workers take queued jobs by priority, then age: the evaluations a fresh service queues for
-- its shipped models run below what users submit (priority -1 against 0).
ALTER TABLE jobs ADD COLUMN priority INTEGER NOT NULL DEFAULT 0;
