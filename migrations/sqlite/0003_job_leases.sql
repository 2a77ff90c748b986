-- Leases with owners: a running job belongs to the worker named in `lease_owner` until
-- `lease_until_ms` (the database's clock). Every write of a running job is conditioned on the
-- owner, so a worker that lost its lease (partitioned away, paused, presumed dead) cannot write
-- over its successor. `run_after_ms` delays a retry (backoff); `last_error` says why it retries.
ALTER TABLE jobs ADD COLUMN lease_owner TEXT;
ALTER TABLE jobs ADD COLUMN lease_until_ms INTEGER;
ALTER TABLE jobs ADD COLUMN run_after_ms INTEGER NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN last_error TEXT;
-- Jobs found running from before leases existed have no owner: expired, so claimable.
UPDATE jobs SET lease_until_ms = 0 WHERE status = 'running';
CREATE INDEX jobs_lease ON jobs (status, lease_until_ms);
