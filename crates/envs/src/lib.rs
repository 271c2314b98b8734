//! Reference environments with known answers, for testing off-policy estimators end to end.
//!
//! - [`Environment`]: a stateless simulator (state in, state out), with [`generate_dataset`] to log
//!   episodes of a behaviour policy and [`monte_carlo_value`] for ground truth by simulation;
//! - [`LinearGaussian`]: linear dynamics, Gaussian noise, quadratic cost, whose linear-Gaussian
//!   policies ([`LinearPolicy`]) have a closed-form value ([`LinearGaussian::exact_value`]) and
//!   Q-function ([`LinearGaussian::exact_q`]); it is
//!   also a [`ope_core::TransitionModel`] (the exact sampler), to check rollout engines;
//! - [`Pendulum`] and [`MountainCar`]: gymnasium's `Pendulum-v1` and `MountainCarContinuous-v0`,
//!   step for step;
//! - [`BimodalWalk`]: transitions with two modes, where a Gaussian transition model is wrong;
//! - [`rare_termination_dataset`]: terminations as rare as Hopper's at a known rate
//!   ([`rare_termination_probability`]), for termination classifiers, and
//!   [`rare_termination_scores`] to compare a classifier with it.
//!
//! ```
//! use ope_envs::{generate_dataset, monte_carlo_value, LinearGaussian};
//!
//! let env = LinearGaussian::demo();
//! let policies = LinearGaussian::demo_policies();
//! let mut behavior = policies.behavior.to_mlp().unwrap();
//! let data = generate_dataset(&env, &mut behavior, 4, 7).unwrap();
//! assert_eq!(data.len(), 4 * 50);
//! assert!(data.truncations[49] && data.behavior_log_probs.is_some());
//!
//! let (name, strong) = &policies.targets[0];
//! let exact = env.exact_value(strong, 20, 0.99).unwrap();
//! let (mean, se) = monte_carlo_value(&env, &mut strong.to_mlp().unwrap(), 500, 20, 0.99, 1).unwrap();
//! assert!((mean - exact).abs() < 5.0 * se, "{name}");
//! ```
#![deny(missing_docs)]

mod bimodal;
mod environment;
mod error;
mod linalg;
mod linear_gaussian;
mod mountain_car;
mod pendulum;
mod rare_termination;

pub use bimodal::BimodalWalk;
pub use environment::{generate_dataset, monte_carlo_value, EnvStep, Environment};
pub use error::EnvError;
pub use linear_gaussian::{DemoPolicies, ExactQ, LinearGaussian, LinearPolicy};
pub use mountain_car::MountainCar;
pub use pendulum::Pendulum;
pub use rare_termination::{
    rare_termination_dataset, rare_termination_probability, rare_termination_scores, RareTerminationScores,
};
