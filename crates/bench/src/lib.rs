//! The off-policy evaluation benchmark: it runs the whole service on task folders and scores it.
//!
//! A task folder (the format of the shared development data) holds `dataset.mcap`, `policies/*.json`
//! (linear policies; one `behavior`, the rest `target`) and `ground_truth.json` (true values by
//! simulation or in closed form). For each task the harness
//!
//! 1. uploads the MCAP over gRPC (through [`ope_client`], against a [`Service`] that is remote or
//!    started in this process by `ope-service`),
//! 2. trains every requested model kind through `CreateTrainingJob` and `WatchJob`,
//! 3. evaluates every target policy with `EvaluatePolicy` ([`run_task`]): through each model, or
//!    by importance sampling of the uploaded dataset (`pdwis`, `wis`, which train nothing),
//! 4. scores the estimates as `docs/scoring.md` says ([`score`]),
//!
//! and [`write_report`] turns the results into a Markdown report with one SVG plot per task.
//! [`generate_task`] writes new task folders from the reference environments of `ope-envs`.
//!
//! ```no_run
//! # async fn demo() -> Result<(), ope_bench::BenchError> {
//! use ope_bench::{load_tasks, run_task, Mode, Service};
//! let service = Service::start_in_process(None).await?;
//! let settings = Mode::Quick.settings(vec!["gaussian".into()]);
//! for task in load_tasks("/data".as_ref())? {
//!     let result = run_task(&service, &task, &settings, &mut |line| eprintln!("{line}")).await?;
//!     println!("{}: NAE {:.3}", result.task, result.estimators[0].primary.metrics.nae_mean);
//! }
//! service.shutdown().await?;
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

mod cost;
mod error;
mod generate;
mod machine;
mod modes;
mod pipeline;
mod plot;
mod report;
mod request;
mod results;
mod score;
mod service;
mod task;

pub use error::BenchError;
pub use generate::{generate_task, EnvKind, GenerateSettings};
pub use machine::{command_line, peak_memory_mib, rerunnable, thread_settings, today_utc, Machine};
pub use modes::{CdsbSettings, GaussianSettings, Mode, RunSettings};
pub use pipeline::{run_task, speed_check};
pub use plot::plot_task;
pub use report::{markdown, write_report};
pub use results::{
    score_policies, BenchResults, DatasetSummary, EstimatorResult, EvaluationCost, ImportanceSummary, PolicyEstimate,
    SettingResult, SkippedPolicy, SpeedResult, TaskResult, TrainingCost,
};
pub use score::{score, Metrics};
pub use service::Service;
pub use task::{
    gamma_key, load_task, load_tasks, primary_horizon, GroundTruth, PolicyTruth, Task, TaskPolicy, TruthValue,
};
