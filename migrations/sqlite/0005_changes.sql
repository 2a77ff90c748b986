-- The changes other processes on this database must hear of, in order: job rows that changed
-- state or progress, policies deleted, aliases set or removed. Each process's feed reads what
-- came after the last `rev` it saw (and prunes what every process has long since read), so an
-- event stream on one replica follows a job that runs on another machine.
CREATE TABLE changes (
    rev    INTEGER PRIMARY KEY AUTOINCREMENT,
    kind   TEXT NOT NULL CHECK (kind IN ('job', 'policy_deleted', 'alias')),
    key    TEXT NOT NULL,
    at_ms  INTEGER NOT NULL
);

CREATE TRIGGER jobs_inserted AFTER INSERT ON jobs BEGIN
    INSERT INTO changes (kind, key, at_ms)
    VALUES ('job', NEW.id, CAST(unixepoch('subsec') * 1000 AS INTEGER));
END;
-- Lease renewals and heartbeats are not changes anyone follows; state and progress are.
CREATE TRIGGER jobs_changed AFTER UPDATE OF status, progress, progress_detail, cancel_requested
    ON jobs BEGIN
    INSERT INTO changes (kind, key, at_ms)
    VALUES ('job', NEW.id, CAST(unixepoch('subsec') * 1000 AS INTEGER));
END;
CREATE TRIGGER policies_deleted AFTER DELETE ON policies BEGIN
    INSERT INTO changes (kind, key, at_ms)
    VALUES ('policy_deleted', OLD.id, CAST(unixepoch('subsec') * 1000 AS INTEGER));
END;
CREATE TRIGGER aliases_inserted AFTER INSERT ON aliases BEGIN
    INSERT INTO changes (kind, key, at_ms)
    VALUES ('alias', NEW.name, CAST(unixepoch('subsec') * 1000 AS INTEGER));
END;
CREATE TRIGGER aliases_updated AFTER UPDATE ON aliases BEGIN
    INSERT INTO changes (kind, key, at_ms)
    VALUES ('alias', NEW.name, CAST(unixepoch('subsec') * 1000 AS INTEGER));
END;
CREATE TRIGGER aliases_deleted AFTER DELETE ON aliases BEGIN
    INSERT INTO changes (kind, key, at_ms)
    VALUES ('alias', OLD.name, CAST(unixepoch('subsec') * 1000 AS INTEGER));
END;
