//! Coverage of the importance-sampling intervals by simulation against a closed-form truth.
//!
//! Each repetition logs 200 episodes of the linear-Gaussian reference system under its behaviour
//! policy (seeded), estimates a nearby stochastic target's value at H = 10 with PDWIS and WIS,
//! and checks whether the closed-form value lies in each interval.
//!
//! Tolerance: were a 95% interval exact, the number of covering repetitions out of `R` would be
//! Binomial(R, 0.95), with mean 0.95 R and standard deviation √(R · 0.95 · 0.05). We accept
//! counts within 3 standard deviations of the mean (a false alarm rate of 0.27% for an exact
//! interval): for R = 500 that is 475 ± 14.6, i.e. 461 to 489 repetitions. The t-interval must lie
//! in that band; the empirical-Bernstein interval is a bound, so it must reach the lower end only.

use ope_envs::{generate_dataset, LinearGaussian, LinearPolicy};
use ope_estimators::{importance_sampling, ImportanceConfig, Weighting};

const REPETITIONS: usize = 500;
const EPISODES: usize = 200;
const HORIZON: u32 = 10;
const LEVEL: f64 = 0.95;

/// `(low, high)` of the accepted number of covering repetitions: mean ± 3 sd of Binomial(R, level).
fn tolerance(repetitions: usize, level: f64) -> (usize, usize) {
    let r = repetitions as f64;
    let (mean, sd) = (r * level, (r * level * (1.0 - level)).sqrt());
    ((mean - 3.0 * sd).ceil() as usize, ((mean + 3.0 * sd).floor() as usize).min(repetitions))
}

#[test]
fn intervals_cover_the_closed_form_value_at_their_level() {
    let system = LinearGaussian::demo();
    let behavior = LinearGaussian::demo_policies().behavior;
    // A stronger controller with less noise than the behaviour policy (gain [-0.2, -0.4], σ 0.4).
    let target = LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] };
    let truth = system.exact_value(&target, HORIZON as usize, 1.0).unwrap();
    let target_mlp = target.to_mlp().unwrap();
    let (low, high) = tolerance(REPETITIONS, LEVEL);
    assert_eq!((low, high), (461, 489));

    let mut covered = [[0usize; 2]; 2];
    let mut min_ess = f64::INFINITY;
    for seed in 0..REPETITIONS as u64 {
        let data = generate_dataset(&system, &mut behavior.to_mlp().unwrap(), EPISODES, seed).unwrap();
        for (k, weighting) in [Weighting::PerDecision, Weighting::Trajectory].into_iter().enumerate() {
            let config = ImportanceConfig {
                weighting,
                horizon: HORIZON,
                gamma: 1.0,
                confidence_level: LEVEL,
                log_weight_clip: None,
            };
            let e = importance_sampling(&data, &target_mlp, &config).unwrap();
            let diag = e.importance.unwrap();
            min_ess = min_ess.min(diag.effective_sample_size);
            let inside = |i: ope_core::Interval| i.low <= truth && truth <= i.high;
            covered[k][0] += usize::from(inside(e.interval));
            covered[k][1] += usize::from(inside(diag.bernstein_interval));
        }
    }
    eprintln!(
        "truth {truth:.4}; covered (t, Bernstein): PDWIS {:?}, WIS {:?}; min ESS {min_ess:.1}",
        covered[0], covered[1]
    );
    for (name, [t, bernstein]) in ["PDWIS", "WIS"].into_iter().zip(covered) {
        assert!((low..=high).contains(&t), "{name} t-interval covered {t}/{REPETITIONS}, outside [{low}, {high}]");
        assert!(bernstein >= low, "{name} Bernstein interval covered {bernstein}/{REPETITIONS}, below {low}");
    }
}
