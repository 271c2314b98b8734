//! Coverage of the model-based intervals against the linear-Gaussian system's closed-form value
//! (`LinearGaussian::exact_value`), by seeded repetition:
//!
//! - one model, the Monte Carlo t-interval: the model is the system itself, so the rollouts'
//!   noise is the only error and the interval should cover at its level;
//! - a bootstrap ensemble: every member is a least-squares linear-Gaussian fit (`s' = A s + B a`,
//!   the residuals' covariance as its noise, the reward function known) to a resample of the
//!   logged episodes, drawn with replacement; the members' spread is then the estimation error of
//!   the dynamics, which the ensemble's interval claims to count.
//!
//! - the behaviour check of such an ensemble on its members' out-of-bag episodes: its difference
//!   interval against the members' closed-form error on the behaviour policy.
//!
//! The system starts at one point, so that one start state makes the rollout engine's start
//! distribution the system's. Each test accepts a coverage within 3 binomial standard deviations
//! of the nominal 95% at its number of repetitions.

mod common;

use common::accepted_coverage;
use ope_core::{ControlFlow, Dataset, MlpPolicy, TransitionModel, ValueEstimate};
use ope_envs::{generate_dataset, LinearGaussian, LinearPolicy};
use ope_estimators::{
    behavior_value_check, evaluate, evaluate_ensemble, BehaviorCheckConfig, CheckWindows, CheckedEpisodes,
    RolloutConfig,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const START: [f32; 2] = [0.5, 0.5];
const HORIZON: u32 = 20;
const GAMMA: f64 = 0.95;

/// The demo system started at a point, so that every repetition's value is the same number.
fn system() -> LinearGaussian {
    let start = START.iter().map(|&x| x as f64).collect();
    LinearGaussian::demo().with_start(start, vec![vec![0.0; 2]; 2]).unwrap()
}

fn target() -> LinearPolicy {
    LinearPolicy { gain: vec![vec![-0.4, -0.8]], offset: vec![0.0], noise_std: vec![0.2] }
}

fn behavior() -> LinearPolicy {
    LinearPolicy { gain: vec![vec![-0.2, -0.4]], offset: vec![0.0], noise_std: vec![0.4] }
}

fn covers(e: &ValueEstimate, truth: f64) -> bool {
    e.interval.low <= truth && truth <= e.interval.high
}

fn rollouts(rollouts: u64, seed: u64) -> RolloutConfig {
    RolloutConfig { horizon: HORIZON, gamma: GAMMA, rollouts, seed, ..Default::default() }
}

/// Solves the 3 × 3 system `m x = v` by Gaussian elimination with partial pivoting.
fn solve3(mut m: [[f64; 3]; 3], mut v: [f64; 3]) -> [f64; 3] {
    for col in 0..3 {
        let pivot = (col..3).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs())).unwrap();
        m.swap(col, pivot);
        v.swap(col, pivot);
        for row in col + 1..3 {
            let (f, pivot_row) = (m[row][col] / m[col][col], m[col]);
            for (x, p) in m[row].iter_mut().zip(pivot_row).skip(col) {
                *x -= f * p;
            }
            v[row] -= f * v[col];
        }
    }
    let mut x = [0.0; 3];
    for row in (0..3).rev() {
        let tail: f64 = (row + 1..3).map(|k| m[row][k] * x[k]).sum();
        x[row] = (v[row] - tail) / m[row][row];
    }
    x
}

/// The least-squares fit of `s' = A s + B a` to the rows of `episodes` (with repeats), its
/// residual covariance as the process noise.
fn fit(data: &Dataset, episodes: &[usize]) -> LinearGaussian {
    let rows: Vec<usize> =
        episodes.iter().flat_map(|&e| data.episode_offsets[e]..data.episode_offsets[e + 1]).collect();
    let x = |i: usize| [data.observations[2 * i] as f64, data.observations[2 * i + 1] as f64, data.actions[i] as f64];
    let y = |i: usize| [data.next_observations[2 * i] as f64, data.next_observations[2 * i + 1] as f64];
    let mut gram = [[0.0; 3]; 3];
    let mut moments = [[0.0; 3]; 2];
    for &i in &rows {
        let (xi, yi) = (x(i), y(i));
        for r in 0..3 {
            for c in 0..3 {
                gram[r][c] += xi[r] * xi[c];
            }
            for (d, m) in moments.iter_mut().enumerate() {
                m[r] += xi[r] * yi[d];
            }
        }
    }
    let theta: Vec<[f64; 3]> = moments.iter().map(|m| solve3(gram, *m)).collect();
    let mut noise = vec![vec![0.0; 2]; 2];
    for &i in &rows {
        let (xi, yi) = (x(i), y(i));
        let residual: Vec<f64> = (0..2).map(|d| yi[d] - (0..3).map(|k| theta[d][k] * xi[k]).sum::<f64>()).collect();
        for r in 0..2 {
            for c in 0..2 {
                noise[r][c] += residual[r] * residual[c] / (rows.len() - 3) as f64;
            }
        }
    }
    let (a, b) = (theta.iter().map(|t| vec![t[0], t[1]]).collect(), theta.iter().map(|t| vec![t[2]]).collect());
    system().with_dynamics(a, b, noise).unwrap()
}

#[test]
fn the_monte_carlo_interval_of_an_exact_model_covers_at_its_level() {
    let (model, repetitions) = (system(), 200);
    let truth = model.exact_value(&target(), HORIZON as usize, GAMMA).unwrap();
    let mut policy: MlpPolicy = target().to_mlp().unwrap();
    let covered = (0..repetitions as u64)
        .filter(|&seed| {
            let e =
                evaluate(&model, &mut policy, &START, &rollouts(200, seed), &mut |_| ControlFlow::Continue).unwrap();
            covers(&e, truth)
        })
        .count();
    let coverage = covered as f64 / repetitions as f64;
    println!("exact model: {covered} of {repetitions} covered ({coverage:.3})");
    assert!(accepted_coverage(repetitions, 0.95).contains(&covered), "{coverage}");
}

#[test]
fn a_bootstrap_ensemble_of_fitted_models_covers_at_its_level() {
    let (truth_system, repetitions, members, episodes) = (system(), 100, 5, 10);
    let truth = truth_system.exact_value(&target(), HORIZON as usize, GAMMA).unwrap();
    let mut policy: MlpPolicy = target().to_mlp().unwrap();
    let (mut covered, mut width) = (0, 0.0);
    for repetition in 0..repetitions as u64 {
        let mut logging = behavior().to_mlp().unwrap();
        let data = generate_dataset(&truth_system, &mut logging, episodes, repetition).unwrap();
        let mut rng = StdRng::seed_from_u64(1000 + repetition);
        let fits: Vec<LinearGaussian> = (0..members)
            .map(|_| fit(&data, &(0..episodes).map(|_| rng.random_range(0..episodes)).collect::<Vec<_>>()))
            .collect();
        let refs: Vec<&dyn TransitionModel> = fits.iter().map(|m| m as &dyn TransitionModel).collect();
        let e =
            evaluate_ensemble(&refs, &mut policy, &START, &rollouts(1000, repetition), &mut |_| ControlFlow::Continue)
                .unwrap();
        covered += covers(&e, truth) as usize;
        width += (e.interval.high - e.interval.low) / repetitions as f64;
    }
    let coverage = covered as f64 / repetitions as f64;
    println!("bootstrap ensemble of {members}: {covered} of {repetitions} covered ({coverage:.3}), mean width {width:.4}, truth {truth:.4}");
    assert!(accepted_coverage(repetitions, 0.95).contains(&covered), "{coverage}");
}

/// The behaviour check of a bootstrap ensemble compared on its out-of-bag episodes
/// (`CheckedEpisodes::PerMember`): each window's logged return against the mean of the members
/// that never trained on its episode. What its difference interval estimates is known in closed
/// form: the average over the windows of those members' exact values of the behaviour policy,
/// less the system's. The interval should cover that at its level.
#[test]
fn an_out_of_bag_behaviour_check_covers_the_members_error_at_its_level() {
    let (truth_system, repetitions, members, episodes, held_out) = (system(), 100, 5, 40, 4);
    let truth = truth_system.exact_value(&behavior(), HORIZON as usize, GAMMA).unwrap();
    let (mut covered, mut compared) = (0, 0);
    for repetition in 0..repetitions as u64 {
        let mut logging = behavior().to_mlp().unwrap();
        let data = generate_dataset(&truth_system, &mut logging, episodes, repetition).unwrap();
        let mut rng = StdRng::seed_from_u64(2000 + repetition);
        let training = held_out..episodes;
        let (mut fits, mut lists) = (Vec::new(), Vec::new());
        for _ in 0..members {
            let drawn: Vec<usize> = training.clone().map(|_| rng.random_range(training.clone())).collect();
            fits.push(fit(&data, &drawn));
            lists.push((0..episodes).filter(|e| *e < held_out || !drawn.contains(e)).collect::<Vec<usize>>());
        }
        let values: Vec<f64> =
            fits.iter().map(|m| m.exact_value(&behavior(), HORIZON as usize, GAMMA).unwrap()).collect();
        let estimand = (0..episodes)
            .filter_map(|e| {
                let own: Vec<f64> = (0..members).filter(|&k| lists[k].contains(&e)).map(|k| values[k]).collect();
                (!own.is_empty()).then(|| own.iter().sum::<f64>() / own.len() as f64 - truth)
            })
            .collect::<Vec<f64>>();
        let estimand_mean = estimand.iter().sum::<f64>() / estimand.len() as f64;
        let refs: Vec<&dyn TransitionModel> = fits.iter().map(|m| m as &dyn TransitionModel).collect();
        let config = BehaviorCheckConfig {
            horizon: HORIZON,
            gamma: GAMMA,
            rollouts: 2000,
            seed: repetition,
            confidence_level: 0.95,
            windows: CheckWindows::EpisodeStarts,
        };
        let check = behavior_value_check(
            &refs,
            &data,
            CheckedEpisodes::PerMember(&lists),
            &behavior().to_mlp().unwrap(),
            &config,
            &mut |_| ControlFlow::Continue,
        )
        .unwrap()
        .expect("every episode has a window");
        assert_eq!(check.episodes, estimand.len());
        compared += check.episodes;
        let d = check.difference;
        covered += (d.low <= estimand_mean && estimand_mean <= d.high) as usize;
    }
    let coverage = covered as f64 / repetitions as f64;
    println!(
        "out-of-bag behaviour check of {members}: {covered} of {repetitions} covered ({coverage:.3}), {:.1} of {episodes} episodes compared",
        compared as f64 / repetitions as f64
    );
    assert!(accepted_coverage(repetitions, 0.95).contains(&covered), "{coverage}");
}
