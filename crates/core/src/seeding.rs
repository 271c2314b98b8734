//! Seeded randomness: independent, reproducible streams derived from one user seed.
//!
//! Every random draw of training and evaluation comes from `stream_rng(seed, stream, index)`, so
//! that a resumed run redraws exactly what an uninterrupted one would (the index is typically the
//! step), and two uses of one seed never share a stream. This is the only derivation scheme in
//! the workspace: the model kinds, the bootstrap and the rollout engine all use it.

use rand::rngs::StdRng;
use rand::SeedableRng;

/// What a derived stream is used for; distinct values give independent streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Stream {
    /// The train/validation split of the episodes.
    Split = 1,
    /// Initial weights.
    Init = 2,
    /// Mini-batches of the main training loop; the index is the step.
    Batch = 3,
    /// Fixed noise of a validation loss (common random numbers across evaluations).
    Validation = 4,
    /// Simulated trajectories a training phase learns from; the index is the phase.
    Cache = 5,
    /// Mini-batches of a second training loop (the bridge stages); the index is the step.
    SecondaryBatch = 6,
    /// Mini-batches of the reward and termination heads; the index is the step.
    HeadBatch = 7,
    /// Fixed sampling noise of a validation metric.
    Metric = 8,
    /// The bootstrap resample of ensemble member `index`.
    Bootstrap = 9,
    /// The training seed of ensemble member `index`.
    Member = 10,
    /// The rollouts of ensemble member `index` in an evaluation.
    Rollout = 11,
    /// Rollout `index` of a policy-set evaluation: the same for every policy of the set (common
    /// random numbers), the parent of the purpose streams below.
    CommonRollout = 12,
    /// The streams of policy `index` of a policy-set evaluation rolled out independently.
    IndependentPolicy = 13,
    /// Purpose stream of one rollout: the choice of its start state.
    RolloutStart = 14,
    /// Purpose stream of one rollout: the policy's action noise.
    PolicyNoise = 15,
    /// Purpose stream of one rollout: the model's sampling noise.
    ModelNoise = 16,
    /// Purpose stream of one rollout: the termination draws.
    Termination = 17,
    /// The draws of a policy set's mean returns behind its probabilities of being best.
    PolicySetDraws = 18,
    /// The draws of a trained model's self-check on its held-out episodes.
    SelfCheck = 19,
    /// The rollouts of shard `index` of an evaluation split into shards.
    Shard = 20,
}

/// SplitMix64 finaliser: a bijective mix, so nearby `(seed, stream, index)` give unrelated seeds.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of item `index` of `stream` under `seed`.
pub fn stream_seed(seed: u64, stream: Stream, index: u64) -> u64 {
    mix(mix(seed ^ mix(stream as u64)) ^ index)
}

/// An RNG for item `index` of `stream` under `seed`.
pub fn stream_rng(seed: u64, stream: Stream, index: u64) -> StdRng {
    StdRng::seed_from_u64(stream_seed(seed, stream, index))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let draw = |s, st, i| stream_rng(s, st, i).random::<u64>();
        assert_eq!(draw(5, Stream::Split, 3), draw(5, Stream::Split, 3));
        assert_ne!(draw(0, Stream::Batch, 0), draw(0, Stream::Batch, 1));
        assert_ne!(draw(0, Stream::Batch, 0), draw(0, Stream::Init, 0));
        assert_ne!(draw(0, Stream::Batch, 0), draw(1, Stream::Batch, 0));
    }
}
