-- bridge-ope schema on Postgres, version 5 (migrations/sqlite/0005_evaluation_request_ids.sql):
-- idempotent evaluations.

ALTER TABLE evaluations ADD COLUMN request_id TEXT;
ALTER TABLE evaluations ADD COLUMN request_digest TEXT;

CREATE UNIQUE INDEX evaluations_request_id ON evaluations (COALESCE(created_by, ''), request_id)
    WHERE request_id IS NOT NULL;
