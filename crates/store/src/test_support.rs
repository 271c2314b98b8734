//! Fixtures shared by the unit tests: a fresh database per test, datasets, jobs and models.
//!
//! The database is a SQLite file, or, when `BRIDGE_OPE_TEST_POSTGRES` holds the URL of a Postgres
//! server (whose user may create databases), a new database on that server: `.ci/run` runs this
//! crate's tests once on each backend.

use std::collections::BTreeMap;
use std::time::Duration;

use ope_core::{Dataset, DatasetStats};
use tempfile::TempDir;

use crate::{DatasetId, JobId, ModelRecord, NewDataset, NewJob, NewModel, Store, StoreOptions};

/// A fresh database for one test: a file in a temporary directory (removed when dropped), or a
/// new database on the Postgres server of [`ope_testing::POSTGRES_VARIABLE`].
pub(crate) struct TestDatabase {
    location: String,
    _dir: Option<TempDir>,
}

impl TestDatabase {
    pub(crate) async fn new() -> TestDatabase {
        if let Some(url) = ope_testing::fresh_postgres_database().await {
            return TestDatabase { location: url, _dir: None };
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ope.db").to_str().unwrap().to_owned();
        TestDatabase { location: path, _dir: Some(dir) }
    }

    /// What [`Store::open`] takes: the file's path or the database's URL.
    pub(crate) fn location(&self) -> &str {
        &self.location
    }
}

/// A store on a fresh database (kept alive by the returned guard).
pub(crate) async fn temp_store(options: StoreOptions) -> (TestDatabase, Store) {
    let database = TestDatabase::new().await;
    let store = Store::open(database.location(), options).await.unwrap();
    (database, store)
}

/// `rows` steps in episodes of up to 7 steps, with values from a fixed pseudo-random sequence.
pub(crate) fn sample_dataset(rows: usize, observation_dim: usize, action_dim: usize, log_probs: bool) -> Dataset {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32 * 20.0 - 10.0
    };
    let mut offsets: Vec<usize> = (0..rows).step_by(7).collect();
    offsets.push(rows);
    let episodes = offsets.len() - 1;
    let last = |i: usize| offsets.contains(&(i + 1));
    Dataset {
        observation_dim,
        action_dim,
        observations: (0..rows * observation_dim).map(|_| next()).collect(),
        actions: (0..rows * action_dim).map(|_| next()).collect(),
        rewards: (0..rows).map(|_| next()).collect(),
        next_observations: (0..rows * observation_dim).map(|_| next()).collect(),
        terminals: (0..rows).map(|i| last(i) && i % 2 == 0).collect(),
        truncations: (0..rows).map(|i| last(i) && i % 2 == 1).collect(),
        behavior_log_probs: log_probs.then(|| (0..rows).map(|_| f64::from(next()) / 3.0).collect()),
        episode_ids: (0..episodes).map(|e| format!("episode-{e}")).collect(),
        episode_offsets: offsets,
    }
}

/// Stores `dataset` under `name` with its computed statistics.
pub(crate) async fn insert(store: &Store, name: &str, dataset: &Dataset) -> DatasetId {
    let stats = DatasetStats::compute(dataset);
    let new = NewDataset {
        name: name.into(),
        description: String::new(),
        metadata: BTreeMap::new(),
        dataset,
        stats: &stats,
        created_by: None,
        request: None,
    };
    store.insert_dataset(new).await.unwrap().id
}

/// A small stored dataset.
pub(crate) async fn small_dataset(store: &Store) -> DatasetId {
    insert(store, "small", &sample_dataset(10, 2, 1, false)).await
}

pub(crate) fn new_job(dataset_id: DatasetId) -> NewJob {
    NewJob {
        dataset_id,
        kind: "gaussian".into(),
        config_json: r#"{"steps":100}"#.into(),
        seed: u64::MAX - 1,
        validation_fraction: 0.1,
        name: "job".into(),
        created_by: None,
        request: None,
    }
}

pub(crate) fn new_model(weights: &[u8]) -> NewModel {
    NewModel {
        name: "model".into(),
        kind: "gaussian".into(),
        observation_dim: 2,
        action_dim: 1,
        config_json: "{}".into(),
        weights: weights.to_vec(),
        metrics_json: r#"{"loss":0.5}"#.into(),
    }
}

pub(crate) const LONG_LEASE: Duration = Duration::from_secs(600);
/// The service's default `--max-job-attempts`.
pub(crate) const MAX_ATTEMPTS: u32 = 3;

/// Runs one job on `dataset` to success and returns its job id and model.
pub(crate) async fn trained_model(store: &Store, dataset: DatasetId) -> (JobId, ModelRecord) {
    let job = store.create_job(new_job(dataset)).await.unwrap();
    let claimed = store.claim_job("trainer", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
    assert_eq!(claimed.id, job.id);
    let model = store.complete_job(job.id, "trainer", new_model(b"weights")).await.unwrap();
    (job.id, model)
}

/// Number of rows in `table`.
pub(crate) async fn count(store: &Store, table: &str) -> i64 {
    let sql = format!("SELECT COUNT(*) FROM {table}");
    sqlx::query_scalar(sqlx::AssertSqlSafe(sql)).fetch_one(&store.pool).await.unwrap()
}

/// A succeeded evaluation of `subject` with `result_json`, by `created_by`.
pub(crate) async fn finished_evaluation(
    store: &Store,
    subject: crate::EvaluationSubject,
    request_json: &str,
    result_json: &str,
    created_by: Option<&str>,
) -> Result<crate::EvaluationRecord, crate::StoreError> {
    let crate::CreatedEvaluation::New(created) =
        store.create_evaluation(subject, request_json, created_by, None).await?
    else {
        unreachable!("without a request key every evaluation is new")
    };
    let outcome = crate::EvaluationOutcome::Succeeded { result_json: result_json.into() };
    store.finish_evaluation(created.id, &outcome, None).await
}
