//! Coverage of the importance-sampling family's intervals by simulation against a closed-form truth.
//!
//! Each repetition logs 200 episodes of the linear-Gaussian reference system under its behaviour
//! policy (seeded), estimates a nearby stochastic target's value at H = 10 with PDWIS, WIS, DR and
//! PDWIS with fitted propensities, and checks whether the closed-form value lies in each interval.
//! DR's Q-function is the exact Q of the *behaviour* policy (`LinearGaussian::exact_q`), a wrong
//! Q as a fitted one would be, so the weighted TD errors do not vanish; its `V(s) = E_{a~π} Q(s, a)`
//! is taken under the target, as DR needs for the Q terms to cancel in expectation.
//!
//! Tolerance: were a 95% interval exact, the number of covering repetitions out of `R` would be
//! Binomial(R, 0.95), with mean 0.95 R and standard deviation √(R · 0.95 · 0.05). We accept
//! counts within 3 standard deviations of the mean (a false alarm rate of 0.27% for an exact
//! interval): for R = 500 that is 475 ± 14.6, i.e. 461 to 489 repetitions. The t-intervals of
//! PDWIS, WIS and DR must lie in that band; the empirical-Bernstein interval is a bound, so it
//! must reach the lower end only. With fitted propensities the t-interval ignores the fit, which
//! for a correctly specified behaviour model only lowers the estimator's variance (Hirano, Imbens
//! & Ridder 2003), so it too must reach the lower end only.
//!
//! Sample size: the self-normalised estimators are biased by O(1/n) and their delta-method
//! interval is only asymptotic. With 200 episodes and this target the effective sample size
//! stays in the hundreds (the test asserts it stays above 50), so the bias is a small fraction
//! of the standard error and the band is an honest test; at a few dozen episodes it would not be.

mod common;

use common::accepted_coverage;
use ope_core::{Dataset, Interval};
use ope_envs::{generate_dataset, ExactQ, LinearGaussian, LinearPolicy};
use ope_estimators::{doubly_robust, importance_sampling, ControlVariates, ImportanceConfig, Weighting};

const REPETITIONS: usize = 500;
const EPISODES: usize = 200;
const HORIZON: u32 = 10;
const LEVEL: f64 = 0.95;

/// A stronger controller with less noise than the behaviour policy (gain [-0.2, -0.4], σ 0.4).
fn target() -> LinearPolicy {
    LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] }
}

fn config(weighting: Weighting) -> ImportanceConfig {
    ImportanceConfig {
        weighting,
        horizon: HORIZON,
        gamma: 1.0,
        confidence_level: LEVEL,
        log_weight_clip: None,
        interval_method: ope_core::IntervalMethod::StudentT,
    }
}

/// `E_{a~π} Q(s, a, h)` for the 1-D action of the target: `Q` is quadratic in `a`, so three-point
/// Gauss–Hermite quadrature over `a ~ N(K s + k, σ²)` is exact.
fn target_value(q: &ExactQ, s: &[f64], h: usize) -> f64 {
    let pi = target();
    let mean = pi.gain[0].iter().zip(s).map(|(k, x)| k * x).sum::<f64>() + pi.offset[0];
    let spread = pi.noise_std[0] * 3f64.sqrt();
    (q.q(s, &[mean - spread], h) + 4.0 * q.q(s, &[mean], h) + q.q(s, &[mean + spread], h)) / 6.0
}

/// DR's control variates from a Q-function, indexed as `doubly_robust` reads them.
fn control_variates(data: &Dataset, q: &ExactQ) -> ControlVariates {
    let horizon = HORIZON as usize;
    let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let (mut qs, mut v_next) = (vec![0.0; data.len()], vec![0.0; data.len()]);
    for e in 0..data.episode_count() {
        for (t, k) in data.episode_range(e).take(horizon).enumerate() {
            let (s, a) = (f64s(data.observation(k)), f64s(data.action(k)));
            qs[k] = q.q(&s, &a, horizon - t);
            let next = f64s(&data.next_observations[k * data.observation_dim..(k + 1) * data.observation_dim]);
            v_next[k] = if t + 1 == horizon { 0.0 } else { target_value(q, &next, horizon - t - 1) };
        }
    }
    let v_start = (0..data.episode_count())
        .map(|e| target_value(q, &f64s(data.observation(data.episode_range(e).start)), horizon))
        .collect();
    ControlVariates { q: qs, v_next, v_start }
}

#[test]
fn intervals_cover_the_closed_form_value_at_their_level() {
    let system = LinearGaussian::demo();
    let behavior = LinearGaussian::demo_policies().behavior;
    let truth = system.exact_value(&target(), HORIZON as usize, 1.0).unwrap();
    let wrong_q = system.exact_q(&behavior, HORIZON as usize, 1.0).unwrap();
    let target_mlp = target().to_mlp().unwrap();
    let (low, high) = accepted_coverage(REPETITIONS, LEVEL).into_inner();
    assert_eq!((low, high), (461, 489));

    let names = ["PDWIS", "WIS", "DR", "PDWIS, fitted propensities"];
    // Per estimator: repetitions covered by (t-interval, Bernstein interval).
    let mut covered = [[0usize; 2]; 4];
    let mut min_ess = f64::INFINITY;
    for seed in 0..REPETITIONS as u64 {
        let data = generate_dataset(&system, &mut behavior.to_mlp().unwrap(), EPISODES, seed).unwrap();
        let unlogged = Dataset { behavior_log_probs: None, ..data.clone() };
        let estimates = [
            importance_sampling(&data, &target_mlp, &config(Weighting::PerDecision)).unwrap(),
            importance_sampling(&data, &target_mlp, &config(Weighting::Trajectory)).unwrap(),
            doubly_robust(&data, &target_mlp, &config(Weighting::PerDecision), &control_variates(&data, &wrong_q))
                .unwrap(),
            importance_sampling(&unlogged, &target_mlp, &config(Weighting::PerDecision)).unwrap(),
        ];
        for (k, e) in estimates.into_iter().enumerate() {
            let diag = e.importance.unwrap();
            assert_eq!(diag.propensities_logged, k != 3);
            min_ess = min_ess.min(diag.effective_sample_size);
            let inside = |i: Interval| i.low <= truth && truth <= i.high;
            assert_eq!(Some(e.interval), diag.t_interval);
            covered[k][0] += usize::from(inside(e.interval));
            covered[k][1] += usize::from(inside(diag.bernstein_interval));
        }
    }
    eprintln!("truth {truth:.4}; min ESS {min_ess:.1}; covered of {REPETITIONS} (t, Bernstein), band [{low}, {high}]:");
    for (name, [t, bernstein]) in names.iter().zip(covered) {
        eprintln!("  {name}: {t}, {bernstein}");
    }
    assert!(min_ess > 50.0, "the effective sample size fell to {min_ess:.1}: too few for the asymptotics");
    for (k, (name, [t, bernstein])) in names.iter().zip(covered).enumerate() {
        if k == 3 {
            assert!(t >= low, "{name} t-interval covered {t}/{REPETITIONS}, below {low}");
        } else {
            assert!((low..=high).contains(&t), "{name} t-interval covered {t}/{REPETITIONS}, outside [{low}, {high}]");
        }
        assert!(bernstein >= low, "{name} Bernstein interval covered {bernstein}/{REPETITIONS}, below {low}");
    }
}

/// On one dataset whose behaviour policy is known, the fitted propensities are close to the true
/// ones and so is the estimate they give.
///
/// Tolerances from first-order theory: with `N` logged steps and `k = 4` parameters (two gains,
/// an offset, σ) the per-step log-density error is `gᵢᵀ(θ̂ − θ)`, whose mean square is about
/// `χ²_k / N`, so its root stays below `3√(k/N)` except with probability below 10⁻⁴. The estimate
/// with fitted propensities differs from the one with the true ones by the projection of its
/// influence function on the behaviour model's scores, whose standard deviation is at most the
/// true-propensity estimate's standard error; we allow 3 of them.
#[test]
fn fitted_propensities_are_close_to_the_logged_ones() {
    let system = LinearGaussian::demo();
    let behavior = LinearGaussian::demo_policies().behavior;
    let data = generate_dataset(&system, &mut behavior.to_mlp().unwrap(), EPISODES, 1234).unwrap();
    let unlogged = Dataset { behavior_log_probs: None, ..data.clone() };
    let fit = ope_estimators::fit_behavior_policy(&unlogged).unwrap();
    let true_log_probs = data.behavior_log_probs.as_ref().unwrap();
    let n = data.len() as f64;
    let rms = (fit.log_probs.iter().zip(true_log_probs).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / n).sqrt();
    assert!(rms < 3.0 * (4.0 / n).sqrt(), "rms log-density error {rms:.5}");
    assert!(fit.policy.action_low[0].is_infinite(), "unclipped actions have no bound");

    for weighting in [Weighting::PerDecision, Weighting::Trajectory] {
        let logged = importance_sampling(&data, &target().to_mlp().unwrap(), &config(weighting)).unwrap();
        let fitted = importance_sampling(&unlogged, &target().to_mlp().unwrap(), &config(weighting)).unwrap();
        let gap = (fitted.value - logged.value).abs();
        assert!(
            gap < 3.0 * logged.standard_error,
            "{weighting:?}: {} vs {} (se {})",
            fitted.value,
            logged.value,
            logged.standard_error
        );
        let diag = fitted.importance.unwrap();
        assert!(!diag.propensities_logged);
        let summary = diag.behavior_fit.expect("the fit is reported");
        assert_eq!(summary.censored_actions, 0);
        assert!((summary.noise_std[0] - 0.4).abs() < 5.0 * 0.4 / (2.0 * n).sqrt(), "{summary:?}");
    }
}

/// With few episodes carrying the weight the delta-method standard error collapses (one episode's
/// term has no spread around itself), so the t-interval on `n − 1` degrees of freedom
/// undercovers badly; on the effective sample size's `n_eff − 1` it must reach the band's lower
/// end again. Regime: 20 episodes, H = 10, the target's noise half the behaviour's, where the
/// smallest effective sample size averages about 2. The band is that of a 95% interval over
/// `R = 300` repetitions (285 ± 3 · 3.77, lower end 274).
#[test]
fn few_effective_episodes_widen_the_t_interval_instead_of_collapsing_it() {
    const REPETITIONS: usize = 300;
    let system = LinearGaussian::demo();
    let behavior = LinearGaussian::demo_policies().behavior;
    let sharp = LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.2] };
    let truth = system.exact_value(&sharp, HORIZON as usize, 1.0).unwrap();
    let low = *accepted_coverage(REPETITIONS, LEVEL).start();
    assert_eq!(low, 274);
    let (mut covered, mut covered_on_n, mut ess) = (0, 0, 0.0);
    for seed in 0..REPETITIONS as u64 {
        let data = generate_dataset(&system, &mut behavior.to_mlp().unwrap(), 20, seed).unwrap();
        let e = importance_sampling(&data, &sharp.to_mlp().unwrap(), &config(Weighting::PerDecision)).unwrap();
        ess += e.importance.unwrap().min_effective_sample_size / REPETITIONS as f64;
        covered += usize::from(e.interval.low <= truth && truth <= e.interval.high);
        let half_on_n = ope_core::student_t_quantile(0.5 + LEVEL / 2.0, 19.0) * e.standard_error;
        covered_on_n += usize::from((e.value - truth).abs() <= half_on_n);
    }
    eprintln!(
        "mean smallest ESS {ess:.2}; covered of {REPETITIONS}: {covered} (ν = n_eff − 1), {covered_on_n} (ν = n − 1)"
    );
    assert!(ess < 4.0, "the regime is meant to be degenerate: mean smallest ESS {ess:.2}");
    assert!(covered_on_n < low, "on n − 1 degrees of freedom it covered {covered_on_n}, not below {low}");
    assert!(covered >= low, "on n_eff − 1 degrees of freedom it covered {covered}, below {low}");
}
