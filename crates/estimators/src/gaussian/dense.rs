//! The trained network as plain matrices, for the sampling hot path: one gemm per layer with the
//! bias folded in, ReLU in place, and the three heads fused into one matrix. It computes exactly
//! what [`super::net::GaussianNet::forward`] computes, without candle's per-op allocations.

use std::collections::HashMap;

use candle_core::{Result, Tensor};
use gemm::Parallelism;

use super::GaussianConfig;

/// `y = x Wᵀ + b` with `Wᵀ` stored row-major (`in × out`).
struct Dense {
    weight_t: Vec<f32>,
    bias: Vec<f32>,
    in_dim: usize,
    out_dim: usize,
}

impl Dense {
    /// Reads the `(weight, bias)` pairs of `names`, stacking their outputs side by side.
    fn stacked(tensors: &HashMap<String, Tensor>, names: &[&str]) -> Result<Self> {
        let get = |key: String| tensors.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {key}")));
        let mut parts = Vec::with_capacity(names.len());
        for name in names {
            let w = get(format!("{name}.weight"))?;
            let (out_dim, in_dim) = w.dims2()?;
            let b: Vec<f32> = get(format!("{name}.bias"))?.to_vec1()?;
            if b.len() != out_dim {
                candle_core::bail!("{name}.bias has {} values, expected {out_dim}", b.len());
            }
            parts.push((w.t()?.to_vec2::<f32>()?, b, in_dim));
        }
        let in_dim = parts[0].2;
        if parts.iter().any(|p| p.2 != in_dim) {
            candle_core::bail!("heads {names:?} read inputs of different widths");
        }
        let out_dim = parts.iter().map(|p| p.1.len()).sum();
        let mut weight_t = Vec::with_capacity(in_dim * out_dim);
        for k in 0..in_dim {
            for (w_t, _, _) in &parts {
                weight_t.extend_from_slice(&w_t[k]);
            }
        }
        let bias = parts.iter().flat_map(|p| p.1.iter().copied()).collect();
        Ok(Dense { weight_t, bias, in_dim, out_dim })
    }

    /// `n × out` outputs for `n × in` inputs.
    fn forward(&self, x: &[f32], n: usize, parallelism: Parallelism) -> Vec<f32> {
        debug_assert_eq!(x.len(), n * self.in_dim);
        let mut y = Vec::with_capacity(n * self.out_dim);
        for _ in 0..n {
            y.extend_from_slice(&self.bias);
        }
        // SAFETY: `y` is n×out, `x` n×in and `weight_t` in×out, all row-major and live for the call.
        unsafe {
            gemm::gemm(
                n,
                self.out_dim,
                self.in_dim,
                y.as_mut_ptr(),
                1,
                self.out_dim as isize,
                true,
                x.as_ptr(),
                1,
                self.in_dim as isize,
                self.weight_t.as_ptr(),
                1,
                self.out_dim as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                parallelism,
            );
        }
        y
    }
}

/// The trunk and the fused `[mean | log_var | terminal]` head.
pub(crate) struct DenseNet {
    trunk: Vec<Dense>,
    heads: Dense,
    target_dim: usize,
    min_log_var: f32,
    max_log_var: f32,
}

/// Row-major outputs of [`DenseNet::forward`].
pub(crate) struct DenseOutput {
    /// `n × (2 · target_dim + 1)`: mean, log-variance (already clamped), termination logit.
    pub rows: Vec<f32>,
    /// Values per row.
    pub width: usize,
}

impl DenseNet {
    pub(crate) fn new(cfg: &GaussianConfig, input_dim: usize, target_dim: usize, tensors: &HashMap<String, Tensor>) -> Result<Self> {
        let mut trunk = Vec::with_capacity(cfg.hidden_sizes.len());
        let mut width = input_dim;
        for (k, &h) in cfg.hidden_sizes.iter().enumerate() {
            let layer = Dense::stacked(tensors, &[&format!("trunk.{k}")])?;
            if (layer.in_dim, layer.out_dim) != (width, h) {
                candle_core::bail!("trunk.{k} is {}→{}, expected {width}→{h}", layer.in_dim, layer.out_dim);
            }
            trunk.push(layer);
            width = h;
        }
        let heads = Dense::stacked(tensors, &["mean", "log_var", "terminal"])?;
        if (heads.in_dim, heads.out_dim) != (width, 2 * target_dim + 1) {
            candle_core::bail!("the heads are {}→{}, expected {width}→{}", heads.in_dim, heads.out_dim, 2 * target_dim + 1);
        }
        Ok(DenseNet { trunk, heads, target_dim, min_log_var: cfg.min_log_var as f32, max_log_var: cfg.max_log_var as f32 })
    }

    /// Forward pass for `n` standardised input rows.
    pub(crate) fn forward(&self, x: &[f32], n: usize) -> DenseOutput {
        let threads = candle_core::utils::get_num_threads();
        let parallelism = if threads > 1 { Parallelism::Rayon(threads) } else { Parallelism::None };
        let mut hidden: Option<Vec<f32>> = None;
        for layer in &self.trunk {
            let mut h = layer.forward(hidden.as_deref().unwrap_or(x), n, parallelism);
            h.iter_mut().for_each(|v| *v = v.max(0.0));
            hidden = Some(h);
        }
        let mut rows = self.heads.forward(hidden.as_deref().unwrap_or(x), n, parallelism);
        let width = self.heads.out_dim;
        let span = self.max_log_var - self.min_log_var;
        for row in rows.chunks_exact_mut(width) {
            for v in &mut row[self.target_dim..2 * self.target_dim] {
                *v = self.min_log_var + span / (1.0 + (-*v).exp());
            }
        }
        DenseOutput { rows, width }
    }
}

#[cfg(test)]
mod tests {
    use super::super::net::GaussianNet;
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};

    #[test]
    fn matches_the_candle_network() {
        let dev = Device::Cpu;
        let cfg = GaussianConfig { hidden_sizes: vec![16, 8], ..Default::default() };
        let varmap = VarMap::new();
        let net = GaussianNet::new(&cfg, 3, 2, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
        let tensors: HashMap<String, Tensor> =
            varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        let dense = DenseNet::new(&cfg, 3, 2, &tensors).unwrap();
        let x: Vec<f32> = (0..15).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
        let out = net.forward(&Tensor::from_vec(x.clone(), (5, 3), &dev).unwrap()).unwrap();
        let expected = Tensor::cat(&[out.mean, out.log_var, out.terminal_logit], 1).unwrap().flatten_all().unwrap();
        let expected: Vec<f32> = expected.to_vec1().unwrap();
        let got = dense.forward(&x, 5);
        assert_eq!(got.width, 5);
        for (a, b) in got.rows.iter().zip(&expected) {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
        assert!(DenseNet::new(&GaussianConfig { hidden_sizes: vec![16, 9], ..cfg }, 3, 2, &tensors).is_err());
    }
}
