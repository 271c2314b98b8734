//! Policy sets on the linear-Gaussian system, whose values are known in closed form
//! (`LinearGaussian::exact_value`): the ranking, the paired intervals, and what common random
//! numbers gain over independent rollouts.
//!
//! The system is the demo's with a point start distribution at its start mean, so that one start
//! state makes the rollout engine's start distribution exactly the system's and the exact values
//! are the truth the estimates aim at.

mod common;

use common::accepted_coverage;
use ope_core::{ControlFlow, MlpPolicy, Policy, TransitionModel};
use ope_envs::{LinearGaussian, LinearPolicy};
use ope_estimators::{
    evaluate_policy_set, EvaluationError, PolicySetConfig, PolicySetEstimate, RandomNumbers, RolloutConfig,
};

const START: [f32; 2] = [0.5, 0.5];

/// The demo system started at a point, so that the exact values are those of one start state.
fn system() -> LinearGaussian {
    let start = START.iter().map(|&x| x as f64).collect();
    LinearGaussian::demo().with_start(start, vec![vec![0.0; 2]; 2]).unwrap()
}

/// `a = c · (−0.4, −0.8) s + 0.2 ε`: from doing nothing (c = 0) to the demo's strong controller
/// (c = 1). Stronger feedback damps the state, so the value rises with c.
fn family(strengths: &[f64]) -> Vec<LinearPolicy> {
    strengths
        .iter()
        .map(|&c| LinearPolicy { gain: vec![vec![-0.4 * c, -0.8 * c]], offset: vec![0.0], noise_std: vec![0.2] })
        .collect()
}

fn run(policies: &[LinearPolicy], config: &PolicySetConfig) -> Result<PolicySetEstimate, EvaluationError> {
    let model = system();
    let mut mlps: Vec<MlpPolicy> = policies.iter().map(|p| p.to_mlp().unwrap()).collect();
    let mut refs: Vec<&mut dyn Policy> = mlps.iter_mut().map(|p| p as &mut dyn Policy).collect();
    let members: [&dyn TransitionModel; 1] = [&model];
    evaluate_policy_set(&members, &mut refs, &START, config, &mut |_| ControlFlow::Continue)
}

fn config(horizon: u32, rollouts: u64, seed: u64, random_numbers: RandomNumbers) -> PolicySetConfig {
    PolicySetConfig {
        rollout: RolloutConfig { horizon, gamma: 0.95, rollouts, seed, batch_size: 256, ..Default::default() },
        random_numbers,
        ..Default::default()
    }
}

fn exact(policies: &[LinearPolicy], horizon: u32) -> Vec<f64> {
    policies.iter().map(|p| system().exact_value(p, horizon as usize, 0.95).unwrap()).collect()
}

#[test]
fn policy_set_ranks_five_linear_policies_by_their_exact_values() {
    // Listed out of order, so that the ranking has something to do.
    let policies = family(&[0.5, 0.0, 1.0, 0.25, 0.75]);
    let truth = exact(&policies, 20);
    let mut true_ranking: Vec<usize> = (0..5).collect();
    true_ranking.sort_by(|&a, &b| truth[b].total_cmp(&truth[a]));
    assert_eq!(true_ranking, vec![2, 4, 0, 3, 1], "the values rise with the feedback strength: {truth:?}");

    let set = run(&policies, &config(20, 1000, 7, RandomNumbers::Common)).unwrap();
    assert_eq!(set.ranking, true_ranking, "{set:#?}\ntruth {truth:?}");
    for (j, p) in set.policies.iter().enumerate() {
        assert_eq!(p.rank, true_ranking.iter().position(|&r| r == j).unwrap() + 1);
        // 4 standard errors: a miss among 5 values has probability about 3e-4.
        assert!((p.estimate.value - truth[j]).abs() < 4.0 * p.estimate.standard_error, "{j}: {p:?} vs {}", truth[j]);
    }
    assert_eq!(set.differences.len(), 10);
    for d in &set.differences {
        let true_difference = truth[d.first] - truth[d.second];
        assert!((d.difference - true_difference).abs() < 4.0 * d.standard_error, "{d:?} vs {true_difference}");
        // Every gap is many paired standard errors wide: the ranking is not luck.
        assert!(d.interval.low > 0.0 || d.interval.high < 0.0, "{d:?}");
    }
    let total: f64 = set.policies.iter().map(|p| p.probability_best).sum();
    assert!((total - 1.0).abs() < 1e-12);
    let best = &set.policies[true_ranking[0]];
    assert!(best.probability_best > 0.99 && best.gap_to_top == 0.0, "{best:?}");
    for p in &set.policies {
        assert!(p.expected_regret >= best.expected_regret && p.gap_to_top >= 0.0, "{p:?}");
    }
    // Expected regret of a clearly worse policy is about its gap to the best.
    let worst = &set.policies[true_ranking[4]];
    assert!((worst.expected_regret - worst.gap_to_top).abs() < 0.05 * worst.gap_to_top, "{worst:?}");
}

/// Neighbouring policies (c = 0.5 and 0.75) fed the same start state, action noise and process
/// noise follow nearby trajectories: their returns are strongly correlated, so the variance of
/// the paired difference `s₁² + s₂² − 2ρ s₁ s₂` is a small share of the independent `s₁² + s₂²`;
/// with `s₁ ≈ s₂` the ratio of standard errors is `√(1 − ρ)`. The measured correlation is 0.991
/// on each seed (ratio 0.105 to 0.121 over seeds 0..3); requiring ≤ 0.25 (ρ ≥ 0.94) leaves a
/// margin of two on every seed and still fails if any of the three streams stopped lining up
/// (`policy_set_streams_line_up_rollout_by_rollout` checks them exactly).
#[test]
fn policy_set_crn_shrinks_the_standard_error_of_a_difference() {
    let policies = family(&[0.5, 0.75]);
    for seed in 0..3 {
        let common = run(&policies, &config(20, 400, seed, RandomNumbers::Common)).unwrap();
        let independent = run(&policies, &config(20, 400, seed, RandomNumbers::Independent)).unwrap();
        let (c, i) = (&common.differences[0], &independent.differences[0]);
        let ratio = c.standard_error / i.standard_error;
        println!(
            "seed {seed}: CRN se {:.5}, independent se {:.5}, ratio {ratio:.3}, ρ {:.3}",
            c.standard_error, i.standard_error, c.correlation
        );
        assert!(ratio <= 0.25, "seed {seed}: ratio {ratio}: {c:?} vs {i:?}");
        assert!(c.correlation > 0.94 && i.correlation.abs() < 0.2, "{c:?} vs {i:?}");
        // The values themselves are no more precise: CRN helps differences only.
        let (vc, vi) = (common.policies[0].estimate.standard_error, independent.policies[0].estimate.standard_error);
        assert!((vc / vi - 1.0).abs() < 0.25, "{vc} vs {vi}");
    }
}

#[test]
fn policy_set_streams_line_up_rollout_by_rollout() {
    // Two copies of one stochastic policy under CRN see identical draws: every paired difference
    // is 0. Independently they differ.
    let policies = family(&[0.5, 0.5]);
    let common = run(&policies, &config(10, 50, 3, RandomNumbers::Common)).unwrap();
    let d = &common.differences[0];
    assert_eq!((d.difference, d.standard_error), (0.0, 0.0), "{d:?}");
    assert!((d.correlation - 1.0).abs() < 1e-12);
    let independent = run(&policies, &config(10, 50, 3, RandomNumbers::Independent)).unwrap();
    assert!(independent.differences[0].standard_error > 0.0);
    // The same seed gives the same answer.
    let again = run(&policies, &config(10, 50, 3, RandomNumbers::Common)).unwrap();
    assert_eq!(again.differences, common.differences);
}

#[test]
fn policy_set_paired_intervals_cover_the_true_difference() {
    // 200 seeded repetitions of the 95% interval on V(c = 0.25) − V(c = 1): coverage ~
    // Binomial(200, 0.95), mean 190, sd 3.1; the band is ±3 sd (all 200 would mean too wide).
    let policies = family(&[0.25, 1.0]);
    let truth = exact(&policies, 10);
    let true_difference = truth[0] - truth[1];
    let covered = (0..200)
        .filter(|&seed| {
            let set = run(&policies, &config(10, 100, 1000 + seed, RandomNumbers::Common)).unwrap();
            let i = set.differences[0].interval;
            i.low <= true_difference && true_difference <= i.high
        })
        .count();
    println!("covered {covered}/200");
    assert!(accepted_coverage(200, 0.95).contains(&covered), "covered {covered}/200");
}

#[test]
fn policy_set_bad_configs_name_their_field() {
    let one = family(&[0.5]);
    assert!(matches!(
        run(&one, &config(10, 10, 0, RandomNumbers::Common)),
        Err(EvaluationError::InvalidConfig { field: "policies", .. })
    ));
    let two = family(&[0.5, 1.0]);
    let no_draws = PolicySetConfig { probability_draws: 0, ..config(10, 10, 0, RandomNumbers::Common) };
    assert!(matches!(run(&two, &no_draws), Err(EvaluationError::InvalidConfig { field: "probability_draws", .. })));
    let mut with_levels = config(10, 10, 0, RandomNumbers::Common);
    with_levels.rollout.cvar_levels = vec![0.5];
    assert!(matches!(run(&two, &with_levels), Err(EvaluationError::InvalidConfig { field: "cvar_levels", .. })));
}
