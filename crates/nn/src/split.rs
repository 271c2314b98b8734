//! The episode-level train/validation split and the bootstrap resample, shared by every model
//! kind so that the same seed and fraction validate every kind on the same episodes.

use ope_core::seeding::{stream_rng, Stream};
use ope_core::{Dataset, ModelError};
use rand::seq::SliceRandom;
use rand::Rng;

/// Which episodes (indices into a dataset) train and which validate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeSplit {
    /// Training episodes; a bootstrap resample repeats some.
    pub train: Vec<usize>,
    /// Held-out episodes, never among the training ones.
    pub validation: Vec<usize>,
}

impl EpisodeSplit {
    /// A seeded shuffle of `episodes` episodes; the first `round(fraction · episodes)` of it
    /// (at most all but one) validate, the rest train. Both lists are sorted.
    pub fn new(episodes: usize, fraction: f64, seed: u64) -> Result<Self, ModelError> {
        if !(0.0..1.0).contains(&fraction) {
            return Err(ModelError::InvalidConfig(format!("validation_fraction must lie in [0, 1), got {fraction}")));
        }
        if episodes == 0 {
            return Err(ModelError::Shape("the dataset holds no episodes".into()));
        }
        let mut order: Vec<usize> = (0..episodes).collect();
        order.shuffle(&mut stream_rng(seed, Stream::Split, 0));
        let n_validation = ((fraction * episodes as f64).round() as usize).min(episodes - 1);
        let mut train = order.split_off(n_validation);
        train.sort_unstable();
        order.sort_unstable();
        Ok(EpisodeSplit { train, validation: order })
    }

    /// The split of bootstrap ensemble member `member`: as many training episodes as this split
    /// has, drawn with replacement from its training episodes; the same validation episodes.
    /// Drawing after the split keeps every copy of a validation episode out of training.
    pub fn bootstrap(&self, seed: u64, member: usize) -> EpisodeSplit {
        let mut rng = stream_rng(seed, Stream::Bootstrap, member as u64);
        let n = self.train.len();
        let train = (0..n).map(|_| self.train[rng.random_range(0..n)]).collect();
        EpisodeSplit { train, validation: self.validation.clone() }
    }

    /// The two halves of `dataset`.
    pub fn select<'a>(&self, dataset: &'a Dataset) -> TrainingData<'a> {
        TrainingData {
            train: dataset.select_episodes(&self.train),
            validation: dataset.select_episodes(&self.validation),
            full: dataset,
        }
    }
}

/// What a model kind trains on.
#[derive(Debug, Clone)]
pub struct TrainingData<'a> {
    /// The training episodes (a bootstrap resample for an ensemble member).
    pub train: Dataset,
    /// The held-out episodes, for early stopping and model selection (may be empty).
    pub validation: Dataset,
    /// Every logged episode: evidence of where the MDP can go (clipping ranges), never fitted to.
    pub full: &'a Dataset,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_seeded_disjoint_and_keep_a_training_episode() {
        let s = EpisodeSplit::new(10, 0.2, 1).unwrap();
        assert_eq!((s.train.len(), s.validation.len()), (8, 2));
        assert!(s.validation.iter().all(|v| !s.train.contains(v)));
        assert_eq!(EpisodeSplit::new(10, 0.2, 1).unwrap(), s);
        assert_ne!(EpisodeSplit::new(10, 0.2, 2).unwrap(), s);
        // round(0.25 · 10) = 3 (not ⌊2.5⌋ = 2): the nearest count to the requested share.
        assert_eq!(EpisodeSplit::new(10, 0.25, 1).unwrap().validation.len(), 3);
        assert_eq!(EpisodeSplit::new(1, 0.5, 1).unwrap().validation.len(), 0);
        assert!(EpisodeSplit::new(10, 1.0, 1).is_err());
        assert!(EpisodeSplit::new(0, 0.1, 1).is_err());
    }

    #[test]
    fn bootstrap_members_never_train_on_validation_episodes() {
        let s = EpisodeSplit::new(40, 0.25, 3).unwrap();
        for member in 0..8 {
            let b = s.bootstrap(3, member);
            assert_eq!(b.validation, s.validation);
            assert_eq!(b.train.len(), s.train.len());
            assert!(b.train.iter().all(|e| s.train.contains(e)), "member {member} trains on a validation episode");
        }
        let (a, b) = (s.bootstrap(3, 0), s.bootstrap(3, 1));
        assert_ne!(a.train, b.train);
        assert_eq!(a, s.bootstrap(3, 0));
        let distinct: std::collections::HashSet<_> = a.train.iter().collect();
        assert!(distinct.len() < a.train.len(), "a draw with replacement repeats episodes");
    }
}
