//! Rare terminations at a known rate, for termination classifiers: episodes of up to `max_len`
//! steps, `s, a ~ U(−1, 1)` i.i.d. per step, `s' = 0.8 s + 0.5 a + 0.1 w`, reward 1, and the MDP
//! ends after a step with probability `q(s) = 0.012 u⁴`, `u = (1 + s)/2`: on average 0.24% of
//! steps (Hopper's data has 0.06%), almost all of them at large `s`. The best possible AUC of a
//! classifier of `s` is `E[u | terminal] = 5/6`.

use ope_core::Dataset;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// `q(s)`, the probability that the MDP ends after a step from `s`.
pub fn rare_termination_probability(s: f32) -> f64 {
    0.012 * ((1.0 + s as f64) / 2.0).powi(4)
}

/// `episodes` logged episodes of the task (one observation and one action dimension), drawn
/// from `seed`.
pub fn rare_termination_dataset(episodes: usize, max_len: usize, seed: u64) -> Dataset {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut d = Dataset::empty(1, 1, false);
    d.episode_offsets.clear();
    for e in 0..episodes {
        d.episode_ids.push(format!("e{e}"));
        d.episode_offsets.push(d.len());
        for t in 0..max_len {
            let (s, a) = (rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0));
            let terminal = rng.random::<f64>() < rare_termination_probability(s);
            d.observations.push(s);
            d.actions.push(a);
            d.rewards.push(1.0);
            d.next_observations.push(0.8 * s + 0.5 * a + 0.1 * rng.sample::<f32, _>(StandardNormal));
            d.terminals.push(terminal);
            d.truncations.push(!terminal && t == max_len - 1);
            if terminal {
                break;
            }
        }
    }
    d.episode_offsets.push(d.len());
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terminal_steps_are_rare_and_end_their_episodes() {
        let d = rare_termination_dataset(200, 100, 1);
        let positives = d.terminals.iter().filter(|&&t| t).count();
        // Expected share 0.24% of about 20k steps: about 48; 4 binomial sds either side.
        assert!((20..=80).contains(&positives), "{positives}");
        for e in 0..200 {
            let (start, end) = (d.episode_offsets[e], d.episode_offsets[e + 1]);
            assert!(d.terminals[end - 1] != d.truncations[end - 1]);
            assert!(d.terminals[start..end - 1].iter().all(|&t| !t));
        }
    }
}

/// A classifier's mean predicted termination probability against the truth, on fresh conditions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RareTerminationScores {
    /// Mean predicted probability over all conditions.
    pub predicted: f64,
    /// Mean true probability over the same conditions.
    pub truth: f64,
    /// Mean predicted probability where `s < −0.5`, where the true rate is below 2% of the
    /// average: a classifier that learned only the base rate puts 100% of it there.
    pub predicted_where_safe: f64,
}

/// Scores `predict` (observations and actions in, one termination probability per row out) on
/// `n` fresh conditions `s, a ~ U(−1, 1)` drawn from `seed`: probabilities, not sampled
/// outcomes, so the comparison carries no fresh binomial noise.
pub fn rare_termination_scores(
    n: usize,
    seed: u64,
    predict: impl FnOnce(&[f32], &[f32]) -> Vec<f32>,
) -> RareTerminationScores {
    let mut fresh = StdRng::seed_from_u64(seed);
    let s: Vec<f32> = (0..n).map(|_| fresh.random_range(-1.0f32..1.0)).collect();
    let a: Vec<f32> = (0..n).map(|_| fresh.random_range(-1.0f32..1.0)).collect();
    let p = predict(&s, &a);
    let mean = |keep: &dyn Fn(f32) -> bool, f: &dyn Fn(usize) -> f64| {
        let rows: Vec<usize> = (0..n).filter(|&i| keep(s[i])).collect();
        rows.iter().map(|&i| f(i)).sum::<f64>() / rows.len() as f64
    };
    RareTerminationScores {
        predicted: mean(&|_| true, &|i| p[i] as f64),
        truth: mean(&|_| true, &|i| rare_termination_probability(s[i])),
        predicted_where_safe: mean(&|s| s < -0.5, &|i| p[i] as f64),
    }
}
