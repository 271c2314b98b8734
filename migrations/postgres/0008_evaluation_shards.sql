-- bridge-ope schema on Postgres, version 8 (migrations/sqlite/0008_evaluation_shards.sql):
-- evaluations split into shards that workers run; the same table.

CREATE TABLE evaluation_shards (
    evaluation_id BIGINT NOT NULL REFERENCES evaluations (id) ON DELETE CASCADE,
    shard_index BIGINT NOT NULL,
    task_json TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
    worker_id TEXT,
    lease_expires_at BIGINT,
    attempts BIGINT NOT NULL DEFAULT 0,
    rollouts_done BIGINT NOT NULL DEFAULT 0,
    result_json TEXT,
    error TEXT,
    updated_at BIGINT NOT NULL,
    PRIMARY KEY (evaluation_id, shard_index)
);

-- claim_shard scans by state in evaluation and shard order.
CREATE INDEX evaluation_shards_state ON evaluation_shards (state, evaluation_id, shard_index);
