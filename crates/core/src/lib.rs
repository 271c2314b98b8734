//! Domain types and traits of bridge-ope, shared by every other crate.
//!
//! This crate knows nothing of gRPC, SQL or tensors. It defines
//! - [`Dataset`]: logged transitions in columnar form, grouped into episodes, and its [`DatasetStats`];
//! - [`Policy`]: a target policy that maps a batch of observations to actions ([`MlpPolicy`] is the
//!   inline kind, linear policies are MLPs without hidden layers);
//! - [`TransitionModel`]: a learned sampler of `(s', r, done)` given `(s, a)`;
//! - [`ValueEstimate`] and [`Interval`]: what an evaluation answers;
//! - [`TrainingMonitor`]: how long-running training reports progress and learns of cancellation.
//!
//! ```
//! use ope_core::{Activation, DenseLayer, MlpPolicy, OutputTransform, Policy};
//! use rand::SeedableRng;
//! // a = clip(2 s, -1, 1), deterministic.
//! let mut policy = MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![2.0]], vec![0.0],
//!     vec![0.0], vec![-1.0], vec![1.0]).unwrap();
//! let mut rng = rand::rngs::StdRng::seed_from_u64(0);
//! let actions = policy.act(&[0.25, 3.0], &mut rng).unwrap();
//! assert_eq!(actions, vec![0.5, 1.0]);
//! # let _ = (Activation::Relu, OutputTransform::Identity, DenseLayer { weights: vec![], bias: vec![], activation: Activation::Identity });
//! ```
#![deny(missing_docs)]

mod binary_scores;
mod dataset;
mod error;
mod estimate;
mod model;
mod policy;
pub mod seeding;
mod stats;
mod training;

pub use binary_scores::BinaryScores;
pub use dataset::{Dataset, EpisodeEnd};
pub use error::{check_range, DatasetError, ModelError, PolicyError};
pub use estimate::{
    BehaviorFit, DataSupport, ImportanceDiagnostics, Interval, IntervalMethod, IntervalSource, ModelErrorBound,
    ReturnCvar, ReturnDistribution, ReturnQuantile, ValueEstimate, ValueUnit,
};
pub use model::{StepOutput, TransitionModel};
pub use policy::{log_normal_cdf, Activation, DenseLayer, MlpPolicy, OutputTransform, Policy};
pub use stats::{
    bias_aware_critical_value, binomial_cdf, normal_quantile, student_t_quantile, DatasetStats, DimStats,
    RunningMoments, SummaryStats,
};
pub use training::{Checkpoint, ControlFlow, TrainingMonitor, TrainingProgress};
