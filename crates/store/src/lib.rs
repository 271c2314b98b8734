//! Storage of bridge-ope: datasets, training jobs, models and evaluations, in an embedded SQLite
//! file (the default) or a Postgres database that workers on several machines share.
//!
//! This crate owns the connection pool, the migrations (`migrations/sqlite/` and
//! `migrations/postgres/` at the workspace root, embedded at compile time) and all SQL, written
//! once for both backends ([`Backend`]; [`Store::open`] picks it from its argument). A [`Store`]
//! is a cheap-to-clone pool handle:
//! - datasets are stored as chunked little-endian column blobs, written in one transaction
//!   ([`Store::insert_dataset`]) and read back bit for bit ([`Store::load_dataset`]);
//! - jobs move `Queued → Running → Succeeded | Failed | Cancelled` ([`JobState`]); workers claim them
//!   under a lease ([`Store::claim_job`]), keep it with [`Store::heartbeat`], save resumable
//!   [`Checkpoint`](ope_core::Checkpoint)s and finish with [`Store::complete_job`], which stores the
//!   model in the same transaction. A job whose worker died is claimed again once its lease expires;
//!   claims are atomic across processes sharing the database (Postgres: `FOR UPDATE SKIP LOCKED`);
//! - models (weights kept apart from their description) are immutable once stored;
//! - evaluations move `Running → Succeeded | Failed | Cancelled` ([`EvaluationState`]): stored
//!   when accepted ([`Store::create_evaluation`]), their progress saved while they run, ended by
//!   [`Store::finish_evaluation`]; each names the dataset it used and the model, when it used one.
//!
//! Every public operation can be timed by a [`StoreObserver`] ([`Store::with_observer`]): the
//! service's metrics use it for the store latency histogram.
//!
//! Lists are paged by id: each `list_*` returns a page and the id to pass as `after` for the next.
//! Timestamps are unix milliseconds. Errors are one [`StoreError`] enum.
//!
//! ```no_run
//! # async fn run() -> Result<(), ope_store::StoreError> {
//! use std::time::Duration;
//! use ope_store::{NewJob, Store, StoreOptions};
//! # let dataset_id = ope_store::DatasetId(1);
//!
//! let store = Store::open("data/ope.db", StoreOptions::default()).await?;
//! let job = store
//!     .create_job(NewJob {
//!         dataset_id,
//!         kind: "gaussian".into(),
//!         config_json: "{}".into(),
//!         seed: 7,
//!         validation_fraction: 0.1,
//!         name: "first".into(),
//!         created_by: None,
//!         request: None,
//!     })
//!     .await?;
//! // A worker, maybe in another process:
//! if let Some(claimed) = store.claim_job("worker-1", Duration::from_secs(30), 3).await? {
//!     let beat = store.heartbeat(claimed.id, "worker-1", Duration::from_secs(30), Some(r#"{"step":10}"#)).await?;
//!     assert!(beat.still_owner);
//! }
//! # let _ = job;
//! # Ok(())
//! # }
//! ```
#![deny(missing_docs)]

mod codec;
mod datasets;
mod db;
mod error;
mod evaluations;
mod ids;
mod jobs;
mod models;
mod shards;
#[cfg(test)]
mod test_support;

pub use datasets::{DatasetRecord, NewDataset};
pub use db::{
    Backend, Durability, Store, StoreObserver, StoreOptions, DEFAULT_PAGE_SIZE, MAX_PAGE_SIZE,
    WAL_AUTOCHECKPOINT_PAGES, WAL_SIZE_LIMIT_BYTES,
};
pub use error::StoreError;
pub use evaluations::{CreatedEvaluation, EvaluationOutcome, EvaluationRecord, EvaluationState, EvaluationSubject};
pub use ids::{DatasetId, EvaluationId, JobId, ModelId, RequestKey};
pub use jobs::{HeartbeatOutcome, JobProgress, JobRecord, JobState, NewJob};
pub use models::{ModelRecord, NewModel};
pub use shards::{ShardProgress, ShardTask, MAX_SHARD_ATTEMPTS};
