//! The network: a ReLU trunk with three linear heads, and its losses.

use candle_core::{Module, Result, Tensor};
use candle_nn::{linear, Linear, VarBuilder};

use crate::GaussianConfig;

/// `½ ln 2π`: the constant of the Gaussian NLL, kept so that the reported loss is a true NLL.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// Trunk `x → ReLU(W_k … ReLU(W_1 x))`, then heads for the mean and the bounded log-variance of the
/// standardised target `[Δs, r]`, and the logit of termination.
///
/// Checkpoint keys: `trunk.{k}.{weight,bias}`, `mean.*`, `log_var.*`, `terminal.*`.
pub(crate) struct GaussianNet {
    trunk: Vec<Linear>,
    mean: Linear,
    log_var: Linear,
    terminal: Linear,
    min_log_var: f64,
    max_log_var: f64,
}

/// What the network predicts for a batch of `n` standardised inputs.
pub(crate) struct NetOutput {
    /// `n × target_dim` means of the standardised target.
    pub mean: Tensor,
    /// `n × target_dim` log-variances, inside `[min_log_var, max_log_var]`.
    pub log_var: Tensor,
    /// `n × 1` termination logits.
    pub terminal_logit: Tensor,
}

impl GaussianNet {
    pub(crate) fn new(cfg: &GaussianConfig, input_dim: usize, target_dim: usize, vb: VarBuilder) -> Result<Self> {
        let mut trunk = Vec::with_capacity(cfg.hidden_sizes.len());
        let mut width = input_dim;
        for (k, &h) in cfg.hidden_sizes.iter().enumerate() {
            trunk.push(linear(width, h, vb.pp(format!("trunk.{k}")))?);
            width = h;
        }
        Ok(GaussianNet {
            trunk,
            mean: linear(width, target_dim, vb.pp("mean"))?,
            log_var: linear(width, target_dim, vb.pp("log_var"))?,
            terminal: linear(width, 1, vb.pp("terminal"))?,
            min_log_var: cfg.min_log_var,
            max_log_var: cfg.max_log_var,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<NetOutput> {
        // 1. Shared trunk.
        let mut h = x.clone();
        for layer in &self.trunk {
            h = layer.forward(&h)?.relu()?;
        }
        // 2. Soft clamp of the log-variance: a sigmoid between the bounds keeps gradients alive at
        //    both ends, where a hard clamp would stop them.
        let raw = self.log_var.forward(&h)?;
        let log_var = candle_nn::ops::sigmoid(&raw)?.affine(self.max_log_var - self.min_log_var, self.min_log_var)?;
        Ok(NetOutput { mean: self.mean.forward(&h)?, log_var, terminal_logit: self.terminal.forward(&h)? })
    }
}

/// Mean Gaussian negative log-likelihood per target value.
pub(crate) fn gaussian_nll(mean: &Tensor, log_var: &Tensor, target: &Tensor) -> Result<Tensor> {
    per_value_nll(mean, log_var, target)?.mean_all()?.affine(0.5, HALF_LN_2PI)
}

/// [`gaussian_nll`] with each row weighted by `weights` (`n × 1`), whose mean should be 1.
pub(crate) fn weighted_gaussian_nll(
    mean: &Tensor,
    log_var: &Tensor,
    target: &Tensor,
    weights: &Tensor,
) -> Result<Tensor> {
    per_value_nll(mean, log_var, target)?.broadcast_mul(weights)?.mean_all()?.affine(0.5, HALF_LN_2PI)
}

/// `log σ² + (y − μ)²/σ²` per value: twice the NLL without its constant.
fn per_value_nll(mean: &Tensor, log_var: &Tensor, target: &Tensor) -> Result<Tensor> {
    let sq = (target - mean)?.sqr()?;
    log_var + (sq * log_var.neg()?.exp()?)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn nll_matches_the_closed_form() {
        let dev = Device::Cpu;
        let mean = Tensor::new(&[[0.0f32, 1.0]], &dev).unwrap();
        let log_var = Tensor::new(&[[0.0f32, 2.0f32.ln()]], &dev).unwrap();
        let target = Tensor::new(&[[1.0f32, 1.0]], &dev).unwrap();
        let nll: f32 = gaussian_nll(&mean, &log_var, &target).unwrap().to_scalar().unwrap();
        // N(1; 0, 1): ½ + ½ln2π; N(1; 1, 2): ½ ln 2 + ½ln2π; mean of the two.
        let expected = 0.5 * (0.5 + 0.5 * 2.0f64.ln()) + HALF_LN_2PI;
        assert!((nll as f64 - expected).abs() < 1e-6, "{nll} {expected}");
        // Weights (2, 0) on two copies of the row: the same mean NLL as the row alone.
        let two = |t: &Tensor| Tensor::cat(&[t, t], 0).unwrap();
        let w = Tensor::new(&[[2.0f32], [0.0]], &dev).unwrap();
        let weighted: f32 =
            weighted_gaussian_nll(&two(&mean), &two(&log_var), &two(&target), &w).unwrap().to_scalar().unwrap();
        assert!((weighted - nll).abs() < 1e-6, "{weighted} {nll}");
    }

    #[test]
    fn log_variance_stays_within_bounds() {
        let dev = Device::Cpu;
        let cfg = GaussianConfig { hidden_sizes: vec![4], min_log_var: -3.0, max_log_var: 0.5, ..Default::default() };
        let varmap = candle_nn::VarMap::new();
        let net = GaussianNet::new(&cfg, 2, 3, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
        let x = Tensor::new(&[[1e4f32, -1e4], [0.0, 0.0]], &dev).unwrap();
        let out = net.forward(&x).unwrap();
        let lv: Vec<f32> = out.log_var.flatten_all().unwrap().to_vec1().unwrap();
        assert!(lv.iter().all(|&v| (-3.0..=0.5).contains(&v)), "{lv:?}");
        assert_eq!(out.terminal_logit.dims(), &[2, 1]);
    }
}
