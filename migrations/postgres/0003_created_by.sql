-- bridge-ope schema on Postgres, version 3 (migrations/sqlite/0003_created_by.sql): who created what.

ALTER TABLE datasets ADD COLUMN created_by TEXT;
ALTER TABLE jobs ADD COLUMN created_by TEXT;
ALTER TABLE evaluations ADD COLUMN created_by TEXT;
