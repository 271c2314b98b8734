-- bridge-ope schema, version 1.
--
-- Timestamps are unix milliseconds (BIGINT). Unsigned 64-bit values (seeds, steps) are stored as
-- their two's-complement BIGINT bit pattern. Ids use AUTOINCREMENT so that a deleted id is never
-- handed out again (clients hold ids, and list cursors are ids). A Postgres port replaces
-- `INTEGER PRIMARY KEY AUTOINCREMENT` with `BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY` and
-- BLOB with BYTEA; everything else is standard SQL.
--
-- Parts of an entity (dataset chunks, model weights, job checkpoints) go with it through
-- ON DELETE CASCADE; entities that refer to one another (jobs, models, evaluations) are deleted
-- explicitly by the store, so a delete never removes more than the caller asked for.

CREATE TABLE datasets (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    description TEXT NOT NULL,
    metadata_json TEXT NOT NULL,
    stats_json TEXT NOT NULL,
    observation_dim BIGINT NOT NULL,
    action_dim BIGINT NOT NULL,
    steps BIGINT NOT NULL,
    episodes BIGINT NOT NULL,
    has_behavior_log_probs BOOLEAN NOT NULL,
    size_bytes BIGINT NOT NULL,
    created_at BIGINT NOT NULL
);

-- Columnar data: chunk `chunk_index` of column `column_name`, little-endian values.
CREATE TABLE dataset_chunks (
    dataset_id BIGINT NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    column_name TEXT NOT NULL,
    chunk_index BIGINT NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (dataset_id, column_name, chunk_index)
);

CREATE TABLE jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    name TEXT NOT NULL,
    kind TEXT NOT NULL,
    config_json TEXT NOT NULL,
    seed BIGINT NOT NULL,
    validation_fraction DOUBLE PRECISION NOT NULL,
    state TEXT NOT NULL
        CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    progress_json TEXT,
    error TEXT,
    -- SET NULL breaks the jobs <-> models reference cycle when a dataset is force-deleted.
    model_id BIGINT REFERENCES models (id) ON DELETE SET NULL,
    attempts BIGINT NOT NULL DEFAULT 0,
    worker_id TEXT,
    lease_expires_at BIGINT,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    created_at BIGINT NOT NULL,
    updated_at BIGINT NOT NULL
);

-- claim_job scans by state in id order.
CREATE INDEX jobs_state_id ON jobs (state, id);
CREATE INDEX jobs_dataset_id ON jobs (dataset_id, id);

-- The latest resumable snapshot of a running job (one per job).
CREATE TABLE job_checkpoints (
    job_id BIGINT PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
    step BIGINT NOT NULL,
    weights BLOB NOT NULL,
    state TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE models (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id BIGINT NOT NULL REFERENCES jobs (id),
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    name TEXT NOT NULL,
    kind TEXT NOT NULL,
    observation_dim BIGINT NOT NULL,
    action_dim BIGINT NOT NULL,
    config_json TEXT NOT NULL,
    metrics_json TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE INDEX models_dataset_id ON models (dataset_id, id);
CREATE INDEX models_job_id ON models (job_id);

-- Kept apart from `models` so that listing models never reads the weights.
CREATE TABLE model_weights (
    model_id BIGINT PRIMARY KEY REFERENCES models (id) ON DELETE CASCADE,
    data BLOB NOT NULL
);

CREATE TABLE evaluations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    model_id BIGINT NOT NULL REFERENCES models (id),
    request_json TEXT NOT NULL,
    result_json TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE INDEX evaluations_model_id ON evaluations (model_id, id);
