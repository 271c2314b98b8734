-- bridge-ope schema, version 5: idempotent evaluations.
--
-- As datasets and jobs in version 4: an `EvaluatePolicy` retried with the same `request_id` by
-- the same principal answers with the stored evaluation instead of running again.

ALTER TABLE evaluations ADD COLUMN request_id TEXT;
ALTER TABLE evaluations ADD COLUMN request_digest TEXT;

CREATE UNIQUE INDEX evaluations_request_id ON evaluations (COALESCE(created_by, ''), request_id)
    WHERE request_id IS NOT NULL;
