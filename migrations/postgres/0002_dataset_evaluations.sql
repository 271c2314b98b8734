-- bridge-ope schema on Postgres, version 2 (migrations/sqlite/0002_dataset_evaluations.sql):
-- an evaluation names the dataset it used, and a model only when it used one.

ALTER TABLE evaluations ADD COLUMN dataset_id BIGINT REFERENCES datasets (id);
UPDATE evaluations e SET dataset_id = m.dataset_id FROM models m WHERE m.id = e.model_id;
ALTER TABLE evaluations ALTER COLUMN dataset_id SET NOT NULL;
ALTER TABLE evaluations ALTER COLUMN model_id DROP NOT NULL;

CREATE INDEX evaluations_dataset_id ON evaluations (dataset_id, id);
