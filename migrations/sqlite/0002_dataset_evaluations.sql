-- bridge-ope schema, version 2: evaluations that use a dataset without a model.
--
-- Importance sampling weights a dataset's logged episodes and needs no model, so an evaluation
-- now names the dataset it used, and a model only when it used one. SQLite cannot drop NOT NULL
-- from a column, so the table is rebuilt with its ids and its AUTOINCREMENT counter (a deleted
-- evaluation's id is still never handed out again; RENAME carries the counter's row along).
-- A Postgres port adds the column and drops NOT NULL with ALTER TABLE instead.

CREATE TABLE evaluations_v2 (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    model_id BIGINT REFERENCES models (id),
    request_json TEXT NOT NULL,
    result_json TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

INSERT INTO evaluations_v2 (id, dataset_id, model_id, request_json, result_json, created_at)
SELECT e.id, m.dataset_id, e.model_id, e.request_json, e.result_json, e.created_at
FROM evaluations e JOIN models m ON m.id = e.model_id;

DELETE FROM sqlite_sequence WHERE name = 'evaluations_v2';
INSERT INTO sqlite_sequence (name, seq) SELECT 'evaluations_v2', seq FROM sqlite_sequence WHERE name = 'evaluations';

DROP TABLE evaluations;
ALTER TABLE evaluations_v2 RENAME TO evaluations;

CREATE INDEX evaluations_model_id ON evaluations (model_id, id);
CREATE INDEX evaluations_dataset_id ON evaluations (dataset_id, id);
