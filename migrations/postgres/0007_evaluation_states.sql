-- bridge-ope schema on Postgres, version 7 (migrations/sqlite/0007_evaluation_states.sql):
-- evaluations stored while they run. Every earlier row was stored finished: it becomes 'succeeded'.

ALTER TABLE evaluations ALTER COLUMN result_json DROP NOT NULL;
ALTER TABLE evaluations ADD COLUMN state TEXT NOT NULL DEFAULT 'succeeded'
    CHECK (state IN ('running', 'succeeded', 'failed', 'cancelled'));
ALTER TABLE evaluations ALTER COLUMN state DROP DEFAULT;
ALTER TABLE evaluations ADD COLUMN progress_json TEXT;
ALTER TABLE evaluations ADD COLUMN error TEXT;
ALTER TABLE evaluations ADD COLUMN error_code INTEGER;
ALTER TABLE evaluations ADD COLUMN finished_at BIGINT;
ALTER TABLE evaluations ADD COLUMN cancel_requested BOOLEAN NOT NULL DEFAULT FALSE;
UPDATE evaluations SET finished_at = created_at;
ALTER TABLE evaluations ADD CONSTRAINT evaluations_result_when_succeeded
    CHECK ((state = 'succeeded') = (result_json IS NOT NULL));

CREATE INDEX evaluations_running ON evaluations (id) WHERE state = 'running';
