-- bridge-ope schema, version 4: idempotent creation.
--
-- A client may send a `request_id` with an upload or a training job, so that a retry after a lost
-- answer returns what the first attempt created instead of creating it twice. The id is the
-- client's, unique per principal (NULL `created_by`, an open service, is one principal, hence the
-- COALESCE); `request_digest` is the SHA-256 of the rest of the request, which tells a retry from
-- a different request that reuses the id.

ALTER TABLE datasets ADD COLUMN request_id TEXT;
ALTER TABLE datasets ADD COLUMN request_digest TEXT;
ALTER TABLE jobs ADD COLUMN request_id TEXT;
ALTER TABLE jobs ADD COLUMN request_digest TEXT;

CREATE UNIQUE INDEX datasets_request_id ON datasets (COALESCE(created_by, ''), request_id)
    WHERE request_id IS NOT NULL;
CREATE UNIQUE INDEX jobs_request_id ON jobs (COALESCE(created_by, ''), request_id)
    WHERE request_id IS NOT NULL;
