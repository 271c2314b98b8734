//! The Q-network: a ReLU MLP from `(standardised s, standardised a, h/H)` to one output, each
//! hidden layer optionally layer-normalised before its ReLU, trained with candle, and the same
//! network frozen into plain matrices for the target network and for inference.

use std::collections::HashMap;

use candle_core::{Module, Result, Tensor};
use candle_nn::{linear, Linear, VarBuilder};
use gemm::Parallelism;
use ope_core::ModelError;
use ope_nn::{FrozenLayerNorm, FrozenLinear, LayerNorm};

/// Name of the output layer (zero at initialisation, so the first Q is the reward centre).
pub(crate) const OUTPUT: &str = "out";

/// The layer normalisation of hidden layer `k`.
fn norm_name(k: usize) -> String {
    format!("trunk_norm.{k}")
}

/// Trainable network. Checkpoint keys: `trunk.{k}.{weight,bias}`, with layer normalisation
/// `trunk_norm.{k}.{weight,bias}`, and `out.*`.
pub(crate) struct QNet {
    trunk: Vec<(Linear, Option<LayerNorm>)>,
    out: Linear,
}

impl QNet {
    pub(crate) fn new(hidden_sizes: &[usize], layer_norm: bool, input_dim: usize, vb: VarBuilder) -> Result<Self> {
        let mut trunk = Vec::with_capacity(hidden_sizes.len());
        let mut width = input_dim;
        for (k, &h) in hidden_sizes.iter().enumerate() {
            let norm = layer_norm.then(|| LayerNorm::new(h, vb.pp(norm_name(k)))).transpose()?;
            trunk.push((linear(width, h, vb.pp(format!("trunk.{k}")))?, norm));
            width = h;
        }
        Ok(QNet { trunk, out: linear(width, 1, vb.pp(OUTPUT))? })
    }

    /// `n × 1` outputs for `n × input_dim` inputs.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (layer, norm) in &self.trunk {
            h = layer.forward(&h)?;
            if let Some(norm) = norm {
                h = norm.forward(&h)?;
            }
            h = h.relu()?;
        }
        self.out.forward(&h)
    }
}

/// The network as matrices: what [`QNet::forward`] computes, without autograd or allocation per op.
#[derive(Debug, Clone)]
pub(crate) struct FrozenQNet {
    trunk: Vec<(FrozenLinear, Option<FrozenLayerNorm>)>,
    out: FrozenLinear,
}

impl FrozenQNet {
    pub(crate) fn new(
        hidden_sizes: &[usize],
        layer_norm: bool,
        input_dim: usize,
        tensors: &HashMap<String, Tensor>,
    ) -> std::result::Result<Self, ModelError> {
        let mut trunk = Vec::with_capacity(hidden_sizes.len());
        let mut width = input_dim;
        let check = |name: &str, layer: &FrozenLinear, want: (usize, usize)| {
            if (layer.fan_in, layer.fan_out()) != want {
                return Err(ModelError::Checkpoint(format!(
                    "{name} is {}→{}, expected {}→{}",
                    layer.fan_in,
                    layer.fan_out(),
                    want.0,
                    want.1
                )));
            }
            Ok(())
        };
        for (k, &h) in hidden_sizes.iter().enumerate() {
            let name = format!("trunk.{k}");
            let layer = FrozenLinear::stacked(tensors, &[&name])?;
            check(&name, &layer, (width, h))?;
            let norm = layer_norm.then(|| FrozenLayerNorm::from_tensors(tensors, &norm_name(k), h)).transpose()?;
            trunk.push((layer, norm));
            width = h;
        }
        let out = FrozenLinear::stacked(tensors, &[OUTPUT])?;
        check(OUTPUT, &out, (width, 1))?;
        Ok(FrozenQNet { trunk, out })
    }

    /// Outputs for `n` input rows.
    pub(crate) fn forward(&self, x: &[f32], n: usize) -> Vec<f32> {
        let threads = candle_core::utils::get_num_threads();
        let parallelism = if threads > 1 && n >= 256 { Parallelism::Rayon(threads) } else { Parallelism::None };
        let mut hidden: Option<Vec<f32>> = None;
        for (layer, norm) in &self.trunk {
            let mut h = vec![0.0; n * layer.fan_out()];
            layer.apply_parallel(hidden.as_deref().unwrap_or(x), &mut h, n, parallelism);
            if let Some(norm) = norm {
                norm.apply(&mut h);
            }
            h.iter_mut().for_each(|v| *v = v.max(0.0));
            hidden = Some(h);
        }
        let mut out = vec![0.0; n];
        self.out.apply_parallel(hidden.as_deref().unwrap_or(x), &mut out, n, parallelism);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn the_frozen_network_matches_the_trainable_one() {
        for layer_norm in [false, true] {
            frozen_matches_trainable(layer_norm);
        }
    }

    fn frozen_matches_trainable(layer_norm: bool) {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let net = QNet::new(&[16, 8], layer_norm, 4, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
        ope_nn::init_seeded(
            &varmap,
            "",
            &[],
            &mut ope_core::seeding::stream_rng(3, ope_core::seeding::Stream::Init, 0),
        )
        .unwrap();
        let tensors: HashMap<String, Tensor> =
            varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        let frozen = FrozenQNet::new(&[16, 8], layer_norm, 4, &tensors).unwrap();
        let x: Vec<f32> = (0..20).map(|i| (i as f32 * 0.41).sin() * 2.0).collect();
        let want: Vec<f32> = net
            .forward(&Tensor::from_vec(x.clone(), (5, 4), &dev).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (a, b) in frozen.forward(&x, 5).iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
        assert!(FrozenQNet::new(&[16, 9], layer_norm, 4, &tensors).is_err());
        if !layer_norm {
            assert!(FrozenQNet::new(&[16, 8], true, 4, &tensors).is_err(), "the normalisations are missing");
        }
    }
}
