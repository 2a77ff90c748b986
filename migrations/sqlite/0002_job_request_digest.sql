-- The SHA-256 of the request a job was queued for, so a reused Idempotency-Key with a different
-- request is refused instead of silently answered with the earlier job.
ALTER TABLE jobs ADD COLUMN request_sha256 TEXT;
