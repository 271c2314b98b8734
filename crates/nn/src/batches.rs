//! Mini-batches for a classifier with a rare positive class (termination): the positive rows drawn
//! to a fixed share of each batch, and every row weighted by its class's share of the data over
//! its share of the batch, so that a weighted loss stays an unbiased estimate of the uniform one.
//!
//! With 100 terminal steps among 160k (Hopper), a uniform batch of 256 holds a terminal row once
//! in six batches: the classifier sees almost only negatives and learns the base rate, not where
//! terminations happen. Stratifying keeps the expected loss and cuts the variance of its gradient.

use rand::Rng;

/// Batches of row indices with per-row weights, stratified by a 0/1 label.
#[derive(Debug, Clone)]
pub struct StratifiedBatches {
    rows: usize,
    batch: usize,
    positive: Vec<usize>,
    negative: Vec<usize>,
    /// Positive rows per batch; 0 for uniform batches.
    positive_per_batch: usize,
    /// Weights of a positive row and of a negative row.
    weights: [f32; 2],
}

impl StratifiedBatches {
    /// Batches of `batch` rows over `labels` (positive where > 0.5) with the positives drawn to
    /// `share` of each batch. Batches stay uniform, with unit weights, where that would not add
    /// positives (`share` at or below their share of the data) or where a class is missing.
    pub fn new(labels: &[f32], batch: usize, share: f64) -> Self {
        let (positive, negative): (Vec<usize>, Vec<usize>) = (0..labels.len()).partition(|&i| labels[i] > 0.5);
        let data_share = positive.len() as f64 / labels.len().max(1) as f64;
        let per_batch = ((share * batch as f64).round() as usize).min(batch.saturating_sub(1));
        let batch_share = per_batch as f64 / batch as f64;
        let stratify = !positive.is_empty() && !negative.is_empty() && batch_share > data_share;
        StratifiedBatches {
            rows: labels.len(),
            batch,
            positive,
            negative,
            positive_per_batch: if stratify { per_batch } else { 0 },
            weights: if stratify {
                [(data_share / batch_share) as f32, ((1.0 - data_share) / (1.0 - batch_share)) as f32]
            } else {
                [1.0, 1.0]
            },
        }
    }

    /// Whether batches oversample the positives.
    pub fn is_stratified(&self) -> bool {
        self.positive_per_batch > 0
    }

    /// How much the positives' share of a batch raises a classifier's log-odds over the data's
    /// when its loss is *not* weighted (case-control sampling): `logit(batch share) − logit(data
    /// share)`, 0 for uniform batches. Subtracting it from such a classifier's logit restores
    /// the data's base rate (the prior correction of King & Zeng 2001).
    pub fn prior_shift(&self) -> f64 {
        if self.positive_per_batch == 0 {
            return 0.0;
        }
        let log_odds = |p: f64| (p / (1.0 - p)).ln();
        let data_share = self.positive.len() as f64 / self.rows as f64;
        log_odds(self.positive_per_batch as f64 / self.batch as f64) - log_odds(data_share)
    }

    /// One batch's row indices (drawn with replacement) and weights.
    pub fn draw(&self, rng: &mut impl Rng) -> (Vec<usize>, Vec<f32>) {
        if self.positive_per_batch == 0 {
            let idx: Vec<usize> = (0..self.batch).map(|_| rng.random_range(0..self.rows)).collect();
            return (idx, vec![1.0; self.batch]);
        }
        let k = self.positive_per_batch;
        let idx: Vec<usize> = (0..self.batch)
            .map(|j| {
                let pool = if j < k { &self.positive } else { &self.negative };
                pool[rng.random_range(0..pool.len())]
            })
            .collect();
        let weights = (0..self.batch).map(|j| self.weights[usize::from(j >= k)]).collect();
        (idx, weights)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    #[test]
    fn stratified_batches_keep_the_weighted_mean_of_the_labels_unbiased() {
        // 3 positives in 1000 rows: a quarter of each batch positive, and the weighted label
        // mean over many batches back at the data's 0.003.
        let labels: Vec<f32> = (0..1000).map(|i| if i % 333 == 5 { 1.0 } else { 0.0 }).collect();
        let batches = StratifiedBatches::new(&labels, 64, 0.25);
        assert!(batches.is_stratified());
        let mut rng = StdRng::seed_from_u64(1);
        let (mut weighted, mut count) = (0.0f64, 0usize);
        for _ in 0..2000 {
            let (idx, w) = batches.draw(&mut rng);
            assert_eq!(idx.iter().filter(|&&i| labels[i] > 0.5).count(), 16);
            weighted += idx.iter().zip(&w).map(|(&i, &w)| (labels[i] * w) as f64).sum::<f64>();
            count += idx.len();
        }
        assert!((weighted / count as f64 - 0.003).abs() < 1e-6, "{}", weighted / count as f64);
        // Unweighted, a batch's positive rate is 1/4: log-odds ln(1/3) against the data's ln(3/997).
        assert!((batches.prior_shift() - ((1.0f64 / 3.0).ln() - (3.0f64 / 997.0).ln())).abs() < 1e-12);
    }

    #[test]
    fn batches_stay_uniform_without_both_classes_or_below_the_data_share() {
        assert!(!StratifiedBatches::new(&[0.0; 50], 8, 0.25).is_stratified());
        assert!(!StratifiedBatches::new(&[1.0; 50], 8, 0.25).is_stratified());
        let half: Vec<f32> = (0..50).map(|i| (i % 2) as f32).collect();
        let uniform = StratifiedBatches::new(&half, 8, 0.25);
        assert!(!uniform.is_stratified());
        assert_eq!(uniform.draw(&mut StdRng::seed_from_u64(0)).1, vec![1.0; 8]);
        assert_eq!(uniform.prior_shift(), 0.0);
    }
}
