//! A dense layer's forward and backward pass on host weights in candle's `Linear` layout
//! (`fan_out × fan_in` weight, `fan_out` bias): the building block of hand-written training
//! steps, which read the optimiser's host copies ([`crate::Trainable::values`]) and hand it host
//! gradients ([`crate::Trainable::step_with_gradients`]) without building candle tensors.

use gemm::Parallelism;

use crate::kernels::{column_sums, fill_rows, matmul_parallel, matmul_transposed_lhs, matmul_transposed_rhs};

/// `y = x Wᵀ + b` on borrowed weights.
#[derive(Debug, Clone, Copy)]
pub struct Dense<'a> {
    /// `fan_out × fan_in` row-major.
    pub weight: &'a [f32],
    /// `fan_out` values.
    pub bias: &'a [f32],
}

impl Dense<'_> {
    /// Output width.
    pub fn fan_out(&self) -> usize {
        self.bias.len()
    }

    /// Input width.
    pub fn fan_in(&self) -> usize {
        self.weight.len() / self.fan_out().max(1)
    }

    /// `out (rows × fan_out) = x (rows × fan_in) · Wᵀ + b`; with `accumulate` the layer's output
    /// is added to `out` (a residual connection or a second layer feeding the same sum).
    pub fn forward(&self, x: &[f32], out: &mut [f32], rows: usize, accumulate: bool, parallelism: Parallelism) {
        let (k, n) = (self.fan_in(), self.fan_out());
        if accumulate {
            for row in out[..rows * n].chunks_exact_mut(n) {
                row.iter_mut().zip(self.bias).for_each(|(o, &b)| *o += b);
            }
        } else {
            fill_rows(out, None, self.bias, rows);
        }
        matmul_transposed_rhs(x, self.weight, out, rows, k, n, true, parallelism);
    }

    /// Back-propagates `d = ∂L/∂out` (`rows × fan_out`) of a [`Dense::forward`] on `x`: writes
    /// `∂L/∂W = dᵀ x` into `weight_grad` and `∂L/∂b = Σ_rows d` into `bias_grad`, and when
    /// `input_grad` is given, `∂L/∂x = d W` into it (added to what it holds with its flag set).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        x: &[f32],
        d: &[f32],
        rows: usize,
        weight_grad: &mut [f32],
        bias_grad: &mut [f32],
        input_grad: Option<(&mut [f32], bool)>,
        parallelism: Parallelism,
    ) {
        let (k, n) = (self.fan_in(), self.fan_out());
        assert!(weight_grad.len() == self.weight.len() && bias_grad.len() == n);
        matmul_transposed_lhs(d, x, weight_grad, rows, n, k, false, parallelism);
        column_sums(&d[..rows * n], bias_grad, false);
        if let Some((dx, accumulate)) = input_grad {
            matmul_parallel(d, self.weight, dx, rows, n, k, accumulate, parallelism);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backward_matches_finite_differences_of_a_quadratic_loss() {
        // L = Σ (x Wᵀ + b)² / 2, so ∂L/∂out = out.
        let (rows, k, n) = (4, 3, 2);
        let x: Vec<f32> = (0..rows * k).map(|i| (i as f32 * 0.9).sin()).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.4).cos()).collect();
        let b = vec![0.3f32, -0.1];
        let loss = |w: &[f32], b: &[f32], x: &[f32]| -> f64 {
            let mut out = vec![0.0; rows * n];
            Dense { weight: w, bias: b }.forward(x, &mut out, rows, false, Parallelism::None);
            out.iter().map(|&o| (o as f64).powi(2) / 2.0).sum()
        };
        let layer = Dense { weight: &w, bias: &b };
        let mut out = vec![0.0; rows * n];
        layer.forward(&x, &mut out, rows, false, Parallelism::None);
        let (mut gw, mut gb, mut gx) = (vec![0.0; n * k], vec![0.0; n], vec![0.0; rows * k]);
        layer.backward(&x, &out, rows, &mut gw, &mut gb, Some((&mut gx, false)), Parallelism::None);
        // f32 central differences with step 1e-2 on a quadratic are exact up to rounding (~1e-4).
        let h = 1e-2f32;
        let fd = |f: &dyn Fn(f32) -> f64| (f(h) - f(-h)) / (2.0 * h as f64);
        for j in 0..w.len() {
            let g = fd(&|d| {
                let mut p = w.clone();
                p[j] += d;
                loss(&p, &b, &x)
            });
            assert!((g - gw[j] as f64).abs() < 1e-3, "weight {j}: {g} vs {}", gw[j]);
        }
        for j in 0..b.len() {
            let g = fd(&|d| {
                let mut p = b.clone();
                p[j] += d;
                loss(&w, &p, &x)
            });
            assert!((g - gb[j] as f64).abs() < 1e-3, "bias {j}: {g} vs {}", gb[j]);
        }
        for j in 0..x.len() {
            let g = fd(&|d| {
                let mut p = x.clone();
                p[j] += d;
                loss(&w, &b, &p)
            });
            assert!((g - gx[j] as f64).abs() < 1e-3, "input {j}: {g} vs {}", gx[j]);
        }
        // Accumulating forward adds the layer's output.
        let mut twice = out.clone();
        layer.forward(&x, &mut twice, rows, true, Parallelism::None);
        for (t, o) in twice.iter().zip(&out) {
            assert!((t - 2.0 * o).abs() < 1e-6);
        }
    }
}
