-- bridge-ope schema on Postgres, version 4 (migrations/sqlite/0004_request_ids.sql): idempotent creation.

ALTER TABLE datasets ADD COLUMN request_id TEXT;
ALTER TABLE datasets ADD COLUMN request_digest TEXT;
ALTER TABLE jobs ADD COLUMN request_id TEXT;
ALTER TABLE jobs ADD COLUMN request_digest TEXT;

CREATE UNIQUE INDEX datasets_request_id ON datasets (COALESCE(created_by, ''), request_id)
    WHERE request_id IS NOT NULL;
CREATE UNIQUE INDEX jobs_request_id ON jobs (COALESCE(created_by, ''), request_id)
    WHERE request_id IS NOT NULL;
