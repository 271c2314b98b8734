//! Per-column statistics of training data: the standardisation constants and the clipping
//! ranges every model kind fits.

use ope_core::RunningMoments;

/// Below this spread a column is treated as constant and left unscaled: dividing by a tiny
/// standard deviation would turn float noise (or any off-data input) into huge network inputs.
pub const CONSTANT_COLUMN_STD: f64 = 1e-6;

/// Mean and standard deviation of each of `columns` columns over `rows` rows, where
/// `value(i, j)` is row `i`, column `j` (population standard deviation); a constant column gets
/// standard deviation 1.
pub fn column_moments(columns: usize, rows: usize, value: impl Fn(usize, usize) -> f32) -> (Vec<f32>, Vec<f32>) {
    let mut acc = vec![RunningMoments::default(); columns];
    for i in 0..rows {
        for (j, m) in acc.iter_mut().enumerate() {
            m.push(value(i, j) as f64);
        }
    }
    acc.iter()
        .map(|m| {
            let s = m.summary();
            let std = if s.std < CONSTANT_COLUMN_STD { 1.0 } else { s.std as f32 };
            (s.mean as f32, std)
        })
        .unzip()
}

/// Per-column minimum and maximum of row-major `values` with `columns` columns (±∞ without rows).
pub fn column_range(values: &[f32], columns: usize) -> (Vec<f32>, Vec<f32>) {
    let mut low = vec![f32::INFINITY; columns];
    let mut high = vec![f32::NEG_INFINITY; columns];
    for row in values.chunks_exact(columns.max(1)) {
        for (j, &v) in row.iter().enumerate() {
            low[j] = low[j].min(v);
            high[j] = high[j].max(v);
        }
    }
    (low, high)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_columns_stay_unscaled() {
        let data = [[1.0f32, 5.0], [3.0, 5.0]];
        let (mean, std) = column_moments(2, 2, |i, j| data[i][j]);
        assert_eq!(mean, vec![2.0, 5.0]);
        assert_eq!(std[1], 1.0);
        assert_eq!(std[0], 1.0, "population standard deviation of 1 and 3");
        assert_eq!(column_range(&[1.0, 5.0, 3.0, 4.0], 2), (vec![1.0, 4.0], vec![3.0, 5.0]));
    }
}
