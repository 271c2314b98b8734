-- bridge-ope schema, version 6: a job has at most one model.
--
-- `complete_job` stores the model and marks the job succeeded in one transaction, and only a
-- running job completes, so no earlier version stored two models of one job; the unique index
-- makes it a rule of the schema instead of the code. It replaces the plain index on `job_id`.
-- A database that holds two models of one job anyway (edited by hand) fails this migration with
-- "UNIQUE constraint failed: models.job_id": it is rolled back, the store does not open, and
-- nothing is deleted, since either model may have evaluations. Those rows are listed by
--   SELECT * FROM models WHERE job_id IN (SELECT job_id FROM models GROUP BY job_id HAVING COUNT(*) > 1);
-- and the job's own model is `jobs.model_id`.

DROP INDEX models_job_id;
CREATE UNIQUE INDEX models_job_id ON models (job_id);
