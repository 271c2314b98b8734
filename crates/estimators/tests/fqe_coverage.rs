//! Coverage of FQE's intervals (`fitted_q_estimate`) by seeded repetition on the linear-Gaussian
//! demo system, whose Q-function is known in closed form (`LinearGaussian::exact_q`).
//!
//! What the intervals claim to count is tested, not the fitting of a Q-network (which
//! `crates/fqe/tests/linear_gaussian.rs` checks against the same closed form): with one exact Q
//! the only error is which start states were drawn, and the bootstrap percentile interval should
//! cover the start distribution's value at its level; with an ensemble, each member is the exact
//! Q shifted by a fitting error drawn around a shared one, as bootstrap refits scatter around the
//! fit to the full data, and the t-interval on the members should cover as well. Each test
//! accepts a coverage within 3 binomial standard deviations of the nominal 95%.

mod common;

use common::accepted_coverage;
use ope_envs::{Environment, LinearGaussian};
use ope_estimators::{fitted_q_estimate, FittedQConfig};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

const HORIZON: usize = 20;
const GAMMA: f64 = 0.95;
const REPETITIONS: usize = 200;

fn config(seed: u64) -> FittedQConfig {
    FittedQConfig { horizon: HORIZON as u32, gamma: GAMMA, confidence_level: 0.95, bootstrap_resamples: 1000, seed }
}

/// The exact values `V(s_i, H)` of `n` start states drawn from the system's start distribution,
/// and the distribution's value.
fn start_values(n: usize, rng: &mut StdRng) -> (Vec<f64>, f64) {
    let system = LinearGaussian::demo();
    let target = LinearGaussian::demo_policies().targets[0].1.clone();
    let q = system.exact_q(&target, HORIZON, GAMMA).unwrap();
    let values = (0..n).map(|_| q.value(&system.reset(rng), HORIZON)).collect();
    (values, system.exact_value(&target, HORIZON, GAMMA).unwrap())
}

#[test]
fn one_exact_q_covers_the_start_distributions_value() {
    let mut covered = 0;
    for repetition in 0..REPETITIONS as u64 {
        let mut rng = StdRng::seed_from_u64(repetition);
        let (values, truth) = start_values(100, &mut rng);
        let e = fitted_q_estimate(&[values], &config(repetition)).unwrap();
        covered += (e.interval.low <= truth && truth <= e.interval.high) as usize;
    }
    let coverage = covered as f64 / REPETITIONS as f64;
    println!("one exact Q, 100 start states: {covered} of {REPETITIONS} covered ({coverage:.3})");
    assert!(accepted_coverage(REPETITIONS, 0.95).contains(&covered), "{coverage}");
}

#[test]
fn an_ensemble_of_q_functions_with_fitting_error_covers_the_value() {
    // A fitting error of about the start states' own spread of the mean, so that both parts of
    // the interval matter.
    let (members, fitting_sd) = (5, 0.05);
    let error = Normal::new(0.0, fitting_sd).unwrap();
    let mut covered = 0;
    for repetition in 0..REPETITIONS as u64 {
        let mut rng = StdRng::seed_from_u64(10_000 + repetition);
        let (values, truth) = start_values(100, &mut rng);
        let shared = error.sample(&mut rng);
        let ensemble: Vec<Vec<f64>> = (0..members)
            .map(|_| {
                let own = shared + error.sample(&mut rng);
                values.iter().map(|v| v + own).collect()
            })
            .collect();
        let e = fitted_q_estimate(&ensemble, &config(repetition)).unwrap();
        covered += (e.interval.low <= truth && truth <= e.interval.high) as usize;
    }
    let coverage = covered as f64 / REPETITIONS as f64;
    println!("{members} Q-functions: {covered} of {REPETITIONS} covered ({coverage:.3})");
    assert!(accepted_coverage(REPETITIONS, 0.95).contains(&covered), "{coverage}");
}
