//! The few dense-matrix operations the linear-Gaussian closed form needs (small sizes only).

/// A row-major dense matrix.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Mat {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
}

impl Mat {
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Mat { rows, cols, data: vec![0.0; rows * cols] }
    }

    pub fn diag(values: &[f64]) -> Self {
        let mut m = Mat::zeros(values.len(), values.len());
        for (i, &v) in values.iter().enumerate() {
            m.data[i * values.len() + i] = v;
        }
        m
    }

    /// Builds from rows; `None` when the rows have different lengths.
    pub fn from_rows(rows: &[Vec<f64>]) -> Option<Self> {
        let cols = rows.first().map_or(0, Vec::len);
        if rows.iter().any(|r| r.len() != cols) {
            return None;
        }
        Some(Mat { rows: rows.len(), cols, data: rows.concat() })
    }

    pub fn to_rows(&self) -> Vec<Vec<f64>> {
        self.data.chunks(self.cols).map(<[f64]>::to_vec).collect()
    }

    pub fn at(&self, i: usize, j: usize) -> f64 {
        self.data[i * self.cols + j]
    }

    pub fn mul(&self, other: &Mat) -> Mat {
        debug_assert_eq!(self.cols, other.rows);
        let mut out = Mat::zeros(self.rows, other.cols);
        for i in 0..self.rows {
            for k in 0..self.cols {
                let a = self.at(i, k);
                for j in 0..other.cols {
                    out.data[i * other.cols + j] += a * other.at(k, j);
                }
            }
        }
        out
    }

    pub fn transpose(&self) -> Mat {
        let mut out = Mat::zeros(self.cols, self.rows);
        for i in 0..self.rows {
            for j in 0..self.cols {
                out.data[j * self.rows + i] = self.at(i, j);
            }
        }
        out
    }

    pub fn add(&self, other: &Mat) -> Mat {
        Mat { rows: self.rows, cols: self.cols, data: self.data.iter().zip(&other.data).map(|(a, b)| a + b).collect() }
    }

    pub fn matvec(&self, v: &[f64]) -> Vec<f64> {
        (0..self.rows).map(|i| (0..self.cols).map(|j| self.at(i, j) * v[j]).sum()).collect()
    }

    /// `M X Mᵀ`.
    pub fn sandwich(&self, x: &Mat) -> Mat {
        self.mul(x).mul(&self.transpose())
    }

    pub fn trace_of_product(&self, other: &Mat) -> f64 {
        (0..self.rows).map(|i| (0..self.cols).map(|k| self.at(i, k) * other.at(k, i)).sum::<f64>()).sum()
    }

    /// `vᵀ M v`.
    pub fn quad_form(&self, v: &[f64]) -> f64 {
        v.iter().zip(self.matvec(v)).map(|(a, b)| a * b).sum()
    }

    pub fn is_symmetric(&self) -> bool {
        let scale = self.data.iter().fold(1.0f64, |m, x| m.max(x.abs()));
        self.rows == self.cols
            && (0..self.rows).all(|i| (0..i).all(|j| (self.at(i, j) - self.at(j, i)).abs() <= 1e-12 * scale))
    }

    /// Lower-triangular `L` with `L Lᵀ = self` for a symmetric positive semi-definite matrix
    /// (zero pivots give zero columns, so a singular covariance is allowed); `None` otherwise.
    pub fn cholesky_psd(&self) -> Option<Mat> {
        if !self.is_symmetric() {
            return None;
        }
        let n = self.rows;
        let tol = 1e-12 * self.data.iter().fold(1.0f64, |m, x| m.max(x.abs()));
        let mut l = Mat::zeros(n, n);
        for j in 0..n {
            let pivot = self.at(j, j) - (0..j).map(|k| l.at(j, k).powi(2)).sum::<f64>();
            if pivot < -tol {
                return None;
            }
            let d = pivot.max(0.0).sqrt();
            l.data[j * n + j] = d;
            for i in j + 1..n {
                let s = self.at(i, j) - (0..j).map(|k| l.at(i, k) * l.at(j, k)).sum::<f64>();
                if d > tol.sqrt() {
                    l.data[i * n + j] = s / d;
                } else if s.abs() > tol.sqrt() {
                    // A zero variance with a non-zero covariance: not positive semi-definite.
                    return None;
                }
            }
        }
        Some(l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_reconstructs_and_accepts_singular() {
        let m = Mat::from_rows(&[vec![4.0, 2.0], vec![2.0, 3.0]]).unwrap();
        let l = m.cholesky_psd().unwrap();
        let back = l.mul(&l.transpose());
        assert!(back.data.iter().zip(&m.data).all(|(a, b)| (a - b).abs() < 1e-12));
        assert!(Mat::diag(&[0.0, 1.0]).cholesky_psd().is_some());
        assert!(Mat::from_rows(&[vec![1.0, 2.0], vec![2.0, 1.0]]).unwrap().cholesky_psd().is_none());
        assert!(Mat::from_rows(&[vec![1.0, 0.5], vec![0.0, 1.0]]).unwrap().cholesky_psd().is_none());
    }

    #[test]
    fn products_and_traces() {
        let a = Mat::from_rows(&[vec![1.0, 2.0], vec![3.0, 4.0]]).unwrap();
        assert_eq!(a.transpose().data, vec![1.0, 3.0, 2.0, 4.0]);
        assert_eq!(a.mul(&a).data, vec![7.0, 10.0, 15.0, 22.0]);
        assert_eq!(a.trace_of_product(&a), 29.0);
        assert_eq!(a.quad_form(&[1.0, 1.0]), 10.0);
        assert_eq!(a.matvec(&[1.0, -1.0]), vec![-1.0, -1.0]);
    }
}
