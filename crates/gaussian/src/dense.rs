//! The trained network as plain matrices, for the sampling hot path: one gemm per layer with the
//! bias folded in, ReLU in place, and the three heads fused into one matrix. It computes exactly
//! what [`super::net::GaussianNet::forward`] computes, without candle's per-op allocations.

use std::collections::HashMap;

use candle_core::Tensor;
use gemm::Parallelism;
use ope_core::ModelError;
use ope_nn::FrozenLinear;

use crate::GaussianConfig;

/// The trunk and the fused `[mean | log_var | terminal]` head.
pub(crate) struct DenseNet {
    trunk: Vec<FrozenLinear>,
    heads: FrozenLinear,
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
    pub(crate) fn new(
        cfg: &GaussianConfig,
        input_dim: usize,
        target_dim: usize,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<Self, ModelError> {
        let mut trunk = Vec::with_capacity(cfg.hidden_sizes.len());
        let mut width = input_dim;
        for (k, &h) in cfg.hidden_sizes.iter().enumerate() {
            let layer = FrozenLinear::stacked(tensors, &[&format!("trunk.{k}")])?;
            if (layer.fan_in, layer.fan_out()) != (width, h) {
                return Err(ModelError::Checkpoint(format!(
                    "trunk.{k} is {}→{}, expected {width}→{h}",
                    layer.fan_in,
                    layer.fan_out()
                )));
            }
            trunk.push(layer);
            width = h;
        }
        let heads = FrozenLinear::stacked(tensors, &["mean", "log_var", "terminal"])?;
        if (heads.fan_in, heads.fan_out()) != (width, 2 * target_dim + 1) {
            let want = 2 * target_dim + 1;
            return Err(ModelError::Checkpoint(format!(
                "the heads are {}→{}, expected {width}→{want}",
                heads.fan_in,
                heads.fan_out()
            )));
        }
        Ok(DenseNet {
            trunk,
            heads,
            target_dim,
            min_log_var: cfg.min_log_var as f32,
            max_log_var: cfg.max_log_var as f32,
        })
    }

    /// Forward pass for `n` standardised input rows.
    pub(crate) fn forward(&self, x: &[f32], n: usize) -> DenseOutput {
        let threads = candle_core::utils::get_num_threads();
        let parallelism = if threads > 1 { Parallelism::Rayon(threads) } else { Parallelism::None };
        let mut hidden: Option<Vec<f32>> = None;
        for layer in &self.trunk {
            let mut h = vec![0.0; n * layer.fan_out()];
            layer.apply_parallel(hidden.as_deref().unwrap_or(x), &mut h, n, parallelism);
            h.iter_mut().for_each(|v| *v = v.max(0.0));
            hidden = Some(h);
        }
        let width = self.heads.fan_out();
        let mut rows = vec![0.0; n * width];
        self.heads.apply_parallel(hidden.as_deref().unwrap_or(x), &mut rows, n, parallelism);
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
    use super::*;
    use crate::net::GaussianNet;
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
