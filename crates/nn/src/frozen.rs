//! Trained linear layers as plain matrices for the sampling hot paths: `in × out` row-major
//! weights (the transpose of candle's `Linear` layout, which gemm reads about 20% faster) and a
//! bias, applied with one gemm call on caller-owned buffers.

use std::collections::HashMap;

use candle_core::{DType, Tensor};
use candle_nn::Linear;
use ope_core::ModelError;

use crate::backend;
use crate::kernels::{fill_rows, matmul_parallel};

/// A linear layer `y = x W + b` frozen for inference.
#[derive(Debug, Clone, PartialEq)]
pub struct FrozenLinear {
    /// `fan_in × fan_out` row-major weights.
    pub w: Vec<f32>,
    /// `fan_out` biases.
    pub b: Vec<f32>,
    /// Input width.
    pub fan_in: usize,
}

pub(crate) fn host(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    t.to_dtype(DType::F32).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1::<f32>()).map_err(backend)
}

impl FrozenLinear {
    /// Copies a candle layer (a missing bias is zero).
    pub fn from_linear(l: &Linear) -> Result<Self, ModelError> {
        Self::from_tensors(l.weight(), l.bias())
    }

    /// From a weight tensor in candle's `out × in` layout and an optional bias.
    pub fn from_tensors(weight: &Tensor, bias: Option<&Tensor>) -> Result<Self, ModelError> {
        let (fan_out, fan_in) = weight.dims2().map_err(backend)?;
        let b = match bias {
            Some(b) => host(b)?,
            None => vec![0.0; fan_out],
        };
        if b.len() != fan_out {
            return Err(ModelError::Checkpoint(format!("a bias has {} values, its weight {fan_out} rows", b.len())));
        }
        let wt = weight.t().and_then(|t| t.contiguous()).map_err(backend)?;
        Ok(FrozenLinear { w: host(&wt)?, b, fan_in })
    }

    /// The layers `names` (each `<name>.weight` and `<name>.bias` in `tensors`), which must read
    /// inputs of one width, fused into one layer whose outputs are theirs side by side: several
    /// heads on one trunk then cost one gemm.
    pub fn stacked(tensors: &HashMap<String, Tensor>, names: &[&str]) -> Result<Self, ModelError> {
        let get =
            |key: String| tensors.get(&key).ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {key}")));
        let parts = names
            .iter()
            .map(|name| Self::from_tensors(get(format!("{name}.weight"))?, Some(get(format!("{name}.bias"))?)))
            .collect::<Result<Vec<_>, _>>()?;
        let fan_in = parts.first().map_or(0, |p| p.fan_in);
        if parts.iter().any(|p| p.fan_in != fan_in) {
            return Err(ModelError::Checkpoint(format!("layers {names:?} read inputs of different widths")));
        }
        let mut w = Vec::with_capacity(parts.iter().map(|p| p.w.len()).sum());
        for k in 0..fan_in {
            for p in &parts {
                w.extend_from_slice(&p.w[k * p.fan_out()..(k + 1) * p.fan_out()]);
            }
        }
        let b = parts.iter().flat_map(|p| p.b.iter().copied()).collect();
        Ok(FrozenLinear { w, b, fan_in })
    }

    /// Output width.
    pub fn fan_out(&self) -> usize {
        self.b.len()
    }

    /// `out (rows × fan_out) = x (rows × fan_in) · W + b`.
    pub fn apply(&self, x: &[f32], out: &mut [f32], rows: usize) {
        self.apply_parallel(x, out, rows, gemm::Parallelism::None);
    }

    /// [`FrozenLinear::apply`] on gemm's threads.
    pub fn apply_parallel(&self, x: &[f32], out: &mut [f32], rows: usize, parallelism: gemm::Parallelism) {
        fill_rows(out, None, &self.b, rows);
        matmul_parallel(x, &self.w, out, rows, self.fan_in, self.fan_out(), true, parallelism);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn frozen_and_stacked_layers_match_candle() {
        let dev = Device::Cpu;
        let t = |v: Vec<f32>, shape: (usize, usize)| Tensor::from_vec(v, shape, &dev).unwrap();
        let wa = t((0..6).map(|i| i as f32 * 0.5 - 1.0).collect(), (2, 3));
        let wb = t((0..3).map(|i| (i as f32).sin()).collect(), (1, 3));
        let ba = Tensor::new(&[0.1f32, -0.2], &dev).unwrap();
        let bb = Tensor::new(&[0.3f32], &dev).unwrap();
        let x: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).cos()).collect();
        let xt = t(x.clone(), (4, 3));
        let want_a: Vec<f32> = candle_nn::Module::forward(&Linear::new(wa.clone(), Some(ba.clone())), &xt)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want_b: Vec<f32> = candle_nn::Module::forward(&Linear::new(wb.clone(), Some(bb.clone())), &xt)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();

        let tensors: HashMap<String, Tensor> = [("a.weight", wa), ("a.bias", ba), ("b.weight", wb), ("b.bias", bb)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        let fused = FrozenLinear::stacked(&tensors, &["a", "b"]).unwrap();
        let mut out = vec![0.0; 4 * 3];
        fused.apply(&x, &mut out, 4);
        for i in 0..4 {
            let want = [want_a[2 * i], want_a[2 * i + 1], want_b[i]];
            for j in 0..3 {
                assert!((out[3 * i + j] - want[j]).abs() < 1e-5, "row {i} column {j}");
            }
        }
        let narrow: HashMap<String, Tensor> =
            [("c.weight", t(vec![0.0; 2], (1, 2))), ("c.bias", Tensor::new(&[0.0f32], &dev).unwrap())]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect();
        let mixed: HashMap<String, Tensor> = tensors.into_iter().chain(narrow).collect();
        assert!(FrozenLinear::stacked(&mixed, &["a", "c"]).is_err());
    }
}
