-- bridge-ope schema, version 7: evaluations stored while they run.
--
-- An evaluation is stored as 'running' when it is accepted, its progress saved every few seconds,
-- and it ends 'succeeded' (with its result), 'failed' (with the error and the gRPC status code its
-- callers got) or 'cancelled' (`cancel_requested` asks the server running it to stop). A running evaluation has no result yet, and SQLite cannot drop NOT
-- NULL from a column, so the table is rebuilt as in version 2, keeping its ids and its
-- AUTOINCREMENT counter. Every earlier row was stored finished: it becomes 'succeeded'.
-- A Postgres port adds the columns and drops NOT NULL with ALTER TABLE instead.

CREATE TABLE evaluations_v7 (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    model_id BIGINT REFERENCES models (id),
    request_json TEXT NOT NULL,
    result_json TEXT,
    created_at BIGINT NOT NULL,
    created_by TEXT,
    request_id TEXT,
    request_digest TEXT,
    state TEXT NOT NULL CHECK (state IN ('running', 'succeeded', 'failed', 'cancelled')),
    progress_json TEXT,
    error TEXT,
    error_code INTEGER,
    finished_at BIGINT,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    CHECK ((state = 'succeeded') = (result_json IS NOT NULL))
);

INSERT INTO evaluations_v7 (id, dataset_id, model_id, request_json, result_json, created_at, created_by,
                            request_id, request_digest, state, finished_at)
SELECT id, dataset_id, model_id, request_json, result_json, created_at, created_by,
       request_id, request_digest, 'succeeded', created_at
FROM evaluations;

DELETE FROM sqlite_sequence WHERE name = 'evaluations_v7';
INSERT INTO sqlite_sequence (name, seq) SELECT 'evaluations_v7', seq FROM sqlite_sequence WHERE name = 'evaluations';

DROP TABLE evaluations;
ALTER TABLE evaluations_v7 RENAME TO evaluations;

CREATE INDEX evaluations_model_id ON evaluations (model_id, id);
CREATE INDEX evaluations_dataset_id ON evaluations (dataset_id, id);
CREATE UNIQUE INDEX evaluations_request_id ON evaluations (COALESCE(created_by, ''), request_id)
    WHERE request_id IS NOT NULL;
-- The restart sweep finds the running ones.
CREATE INDEX evaluations_running ON evaluations (id) WHERE state = 'running';
