//! Layer normalisation over the last dimension, trainable and frozen.

use std::collections::HashMap;

use candle_core::{Result as CResult, Tensor};
use candle_nn::{Init, VarBuilder};
use ope_core::ModelError;

use crate::frozen::host;

/// PyTorch's `LayerNorm` default.
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// `(x − mean) / sqrt(var + ε) · weight + bias` over the last dimension, with variables
/// `weight` (initially 1) and `bias` (initially 0). It uses candle's `layer_norm_slow`: the fused
/// kernel drops gradients.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    /// A normalisation of `size` features under `vb` (`weight`, `bias`).
    pub fn new(size: usize, vb: VarBuilder) -> CResult<Self> {
        Ok(LayerNorm {
            weight: vb.get_with_hints(size, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(size, "bias", Init::Const(0.0))?,
        })
    }

    /// Normalises each row of `x`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, LAYER_NORM_EPS)
    }

    /// Its current values, frozen.
    pub fn frozen(&self) -> Result<FrozenLayerNorm, ModelError> {
        Ok(FrozenLayerNorm { weight: host(&self.weight)?, bias: host(&self.bias)? })
    }
}

/// [`LayerNorm`] as plain vectors, applied in place to row-major buffers.
#[derive(Debug, Clone, PartialEq)]
pub struct FrozenLayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl FrozenLayerNorm {
    /// `<name>.weight` and `<name>.bias` of `tensors`, which must both hold `size` values.
    pub fn from_tensors(tensors: &HashMap<String, Tensor>, name: &str, size: usize) -> Result<Self, ModelError> {
        let get = |part: &str| -> Result<Vec<f32>, ModelError> {
            let key = format!("{name}.{part}");
            let t = tensors.get(&key).ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {key}")))?;
            let v = host(t)?;
            if v.len() != size {
                return Err(ModelError::Checkpoint(format!("{key} has {} values, expected {size}", v.len())));
            }
            Ok(v)
        };
        Ok(FrozenLayerNorm { weight: get("weight")?, bias: get("bias")? })
    }

    /// Normalises each row of `rows` (`n × size`, row-major) in place.
    pub fn apply(&self, rows: &mut [f32]) {
        let size = self.weight.len();
        for row in rows.chunks_exact_mut(size) {
            let mean = row.iter().sum::<f32>() / size as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / size as f32;
            let inv = 1.0 / (var + LAYER_NORM_EPS).sqrt();
            for ((v, w), b) in row.iter_mut().zip(&self.weight).zip(&self.bias) {
                *v = (*v - mean) * inv * w + b;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn the_frozen_normalisation_matches_the_trainable_one() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let norm = LayerNorm::new(5, VarBuilder::from_varmap(&varmap, DType::F32, &dev).pp("n")).unwrap();
        // A non-trivial scale and shift.
        for (k, v) in varmap.data().lock().unwrap().iter() {
            let values: Vec<f32> =
                (0..5).map(|i| if k.ends_with("weight") { 0.5 + i as f32 } else { i as f32 - 2.0 }).collect();
            v.set(&Tensor::from_vec(values, 5, &dev).unwrap()).unwrap();
        }
        let x: Vec<f32> = (0..15).map(|i| (i as f32 * 0.73).sin() * 3.0 + i as f32).collect();
        let want: Vec<f32> = norm
            .forward(&Tensor::from_vec(x.clone(), (3, 5), &dev).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let tensors: HashMap<String, Tensor> =
            varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        let frozen = FrozenLayerNorm::from_tensors(&tensors, "n", 5).unwrap();
        assert_eq!(frozen, norm.frozen().unwrap());
        let mut got = x;
        frozen.apply(&mut got);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
        assert!(FrozenLayerNorm::from_tensors(&tensors, "n", 4).is_err());
        assert!(FrozenLayerNorm::from_tensors(&tensors, "m", 5).is_err());
    }
}
