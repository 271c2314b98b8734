-- bridge-ope schema on Postgres, version 6 (migrations/sqlite/0006_one_model_per_job.sql): a job
-- has at most one model, a rule of the schema. A database holding two models of one job fails
-- here, rolled back with nothing deleted.

DROP INDEX models_job_id;
CREATE UNIQUE INDEX models_job_id ON models (job_id);
