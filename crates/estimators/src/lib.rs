//! Off-policy estimators: a Monte Carlo rollout engine over any learned
//! [`ope_core::TransitionModel`], importance sampling over the logged episodes themselves, and
//! their intervals. This crate holds estimator arithmetic only (no tensors, no networks): the
//! model kinds live in their own crates (`ope-gaussian`, `ope-bridge`) and are trained through the
//! registry (`ope-registry`).
//!
//! - [`evaluate`] runs batched rollouts of a [`ope_core::Policy`] in a model (terminated rollouts
//!   are dropped from the batch) and returns a [`ope_core::ValueEstimate`] with a two-sided
//!   Monte Carlo t-interval ([`value_estimate_from_returns`], reusable by other estimators);
//! - [`evaluate_ensemble`] splits the rollouts between the members of a bootstrap ensemble and
//!   widens the interval by their spread; both count the rollouts that leave the logged states'
//!   [`StateBox`] when given one ([`ope_core::DataSupport`]);
//! - [`evaluate_policy_set`] rolls several policies out with common random numbers (rollout `i`
//!   of each uses the same start state and noise streams) and ranks them: paired t-intervals on
//!   every difference, probabilities of being best and expected regrets;
//! - [`return_distribution`] gives quantiles (order-statistic intervals) and lower-tail CVaRs
//!   (t-intervals) of per-rollout returns, which both rollout engines report on request;
//! - [`importance_sampling`] weights the logged episodes of an [`ope_core::Dataset`] by the
//!   target's and the logged behaviour log-probabilities: per-decision (PDWIS) or trajectory
//!   (WIS) weighted importance sampling, log-weights clipped at [`default_log_weight_clip`] unless
//!   configured, with effective sample sizes, a delta-method t-interval and an empirical-Bernstein
//!   interval (either one the estimate's own); when the data has no logged propensities, those of
//!   a behaviour policy fitted by maximum likelihood ([`fit_behavior_policy`]);
//! - [`doubly_robust`] is the per-decision weighted doubly robust estimate (WDR) on the same
//!   weights, with the [`ControlVariates`] of a fitted Q-function (`ope-fqe`), and
//!   [`fitted_q_estimate`] the FQE value of start states with a bootstrap interval;
//!   [`model_control_variates`] gives it the Q-function of a transition model instead, by
//!   rollouts of the target from every logged step (model-based DR);
//! - [`self_check`] scores a trained model on its held-out episodes without ground truth: the
//!   fitted behaviour policy's model value against the logged returns ([`behavior_value_check`],
//!   window by window, paired by start state), the energy score of sampled next states, and the
//!   termination probabilities' calibration;
//! - [`add_model_error`] widens a model-based interval by the model error such a behaviour check
//!   shows at the estimate's own horizon and discount.
//!
//! Random draws come from [`ope_core::seeding`] streams of the request's seed, so an evaluation
//! is reproducible.
//!
//! ```
//! use ope_core::{ControlFlow, MlpPolicy, ModelError, StepOutput, TransitionModel};
//! use ope_estimators::{evaluate, RolloutConfig};
//!
//! /// s' = s, r = 1, never terminates.
//! struct Still;
//! impl TransitionModel for Still {
//!     fn kind(&self) -> &str { "still" }
//!     fn observation_dim(&self) -> usize { 1 }
//!     fn action_dim(&self) -> usize { 1 }
//!     fn step(&self, obs: &[f32], _: &[f32], _: &mut dyn rand::RngCore) -> Result<StepOutput, ModelError> {
//!         Ok(StepOutput { next_observations: obs.to_vec(), rewards: vec![1.0; obs.len()], terminal_probs: vec![0.0; obs.len()] })
//!     }
//! }
//!
//! let mut policy = MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![0.0],
//!     vec![0.0], vec![-1.0], vec![1.0]).unwrap();
//! let rollout = RolloutConfig { horizon: 5, gamma: 1.0, rollouts: 8, ..Default::default() };
//! let estimate = evaluate(&Still, &mut policy, &[0.0, 1.0], &rollout, &mut |_| ControlFlow::Continue).unwrap();
//! assert_eq!(estimate.estimator, "model-based/still");
//! assert!((estimate.value - 5.0).abs() < 1e-9);
//! ```
#![deny(missing_docs)]

mod behavior;
mod distribution;
mod fitted_q;
mod importance;
mod model_control;
mod model_error;
mod policy_set;
mod rollout;
mod self_check;

pub use behavior::{fit_behavior_policy, FittedBehavior};
pub use distribution::{check_return_levels, order_statistic_ranks, return_distribution, MAX_RETURN_LEVELS};
pub use fitted_q::{fitted_q_estimate, FittedQConfig};
pub use importance::{
    check_importance_inputs, default_log_weight_clip, doubly_robust, importance_sampling, ControlVariates,
    ImportanceConfig, Weighting,
};
pub use model_control::{control_value_count, model_control_variates, ControlProgress, ModelControlConfig};
pub use model_error::add_model_error;
pub use policy_set::{
    evaluate_policy_set, PairwiseDifference, PolicySetConfig, PolicySetEstimate, PolicySetProgress, RandomNumbers,
    RankedPolicy, DEFAULT_PROBABILITY_DRAWS, MAX_POLICIES, MAX_PROBABILITY_DRAWS, MIN_POLICIES,
};
pub use rollout::{
    check_shards, estimate_from_shards, evaluate, evaluate_ensemble, interval_degrees_of_freedom,
    returns_from_each_start, shard_sizes, simulate_shard, value_estimate_from_returns, EstimateInfo, EvaluationError,
    RolloutConfig, RolloutProgress, Simulated, StateBox, MAX_SHARDS,
};
pub use self_check::{
    behavior_check_rollouts, behavior_value_check, self_check, BehaviorCheckConfig, BehaviorValueCheck, CheckWindows,
    CheckedEpisodes, MeanWithInterval, SelfCheck, SelfCheckConfig, TransitionCheck,
};
