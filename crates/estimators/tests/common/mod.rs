//! Shared by the coverage tests: how many covering repetitions a correct interval may show.

use std::ops::RangeInclusive;

/// The accepted numbers of repetitions, out of `repetitions`, whose interval covers the truth at
/// nominal `level`: the mean of Binomial(`repetitions`, `level`) ± 3 standard deviations, so a
/// correct interval fails such a test about 3 times in 1000.
pub fn accepted_coverage(repetitions: usize, level: f64) -> RangeInclusive<usize> {
    let r = repetitions as f64;
    let (mean, sd) = (r * level, (r * level * (1.0 - level)).sqrt());
    (mean - 3.0 * sd).ceil() as usize..=((mean + 3.0 * sd).floor() as usize).min(repetitions)
}
