-- bridge-ope schema, version 3: who created what.
--
-- With authentication on, the service records the principal (the name of the bearer token's
-- entry in the tokens file) that uploaded a dataset, queued a job or ran an evaluation, so that
-- deleting or cancelling someone else's work can be reserved to the admin role. NULL means the
-- row was created without authentication (an open service, or before this migration); only an
-- admin may then delete or cancel it once authentication is on. A model belongs to its job's
-- creator.

ALTER TABLE datasets ADD COLUMN created_by TEXT;
ALTER TABLE jobs ADD COLUMN created_by TEXT;
ALTER TABLE evaluations ADD COLUMN created_by TEXT;
