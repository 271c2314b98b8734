//! Seeded weight initialisation: candle's own initialisers draw from a CPU generator that cannot
//! be seeded, so every trainable module is re-initialised through here.

use std::collections::HashMap;

use candle_core::Tensor;
use candle_nn::VarMap;
use ope_core::ModelError;
use rand::Rng;

use crate::backend;

/// Overwrites every variable of `varmap` whose name starts with `prefix`, in name order:
/// weights and biases uniform in `±1/√fan_in` (PyTorch's `nn.Linear` default), zero for the
/// layers named in `zero_layers` (e.g. an output layer that must start at 0), and normalisation
/// layers (a one-dimensional `weight`) as the identity: gain 1, bias 0. The result depends only
/// on `rng` and the variables' names and shapes.
pub fn init_seeded(varmap: &VarMap, prefix: &str, zero_layers: &[&str], rng: &mut impl Rng) -> Result<(), ModelError> {
    let data = varmap.data().lock().map_err(|_| ModelError::Backend("poisoned variable map".into()))?;
    let mut names: Vec<&String> = data.keys().filter(|k| k.starts_with(prefix)).collect();
    names.sort();
    let fan_in: HashMap<&str, usize> = names
        .iter()
        .filter_map(|n| n.strip_suffix(".weight").map(|layer| (layer, data[*n].dim(1).unwrap_or(1))))
        .collect();
    let norms: Vec<&str> =
        names.iter().filter_map(|n| n.strip_suffix(".weight").filter(|_| data[*n].rank() == 1)).collect();
    for name in &names {
        let var = &data[*name];
        let layer = name.rsplit_once('.').map_or(name.as_str(), |(l, _)| l);
        let count = var.elem_count();
        let values: Vec<f64> = if norms.contains(&layer) {
            vec![if name.ends_with(".weight") { 1.0 } else { 0.0 }; count]
        } else if zero_layers.contains(&layer) {
            vec![0.0; count]
        } else {
            let bound = 1.0 / (*fan_in.get(layer).unwrap_or(&1) as f64).sqrt();
            (0..count).map(|_| rng.random_range(-bound..bound)).collect()
        };
        let t = Tensor::from_vec(values, var.shape(), var.device())
            .and_then(|t| t.to_dtype(var.dtype()))
            .map_err(backend)?;
        var.set(&t).map_err(backend)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;
    use ope_core::seeding::{stream_rng, Stream};

    fn layer_values(seed: u64, zero: &[&str]) -> Vec<f32> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let layer = candle_nn::linear(16, 4, vb.pp("l")).unwrap();
        init_seeded(&varmap, "", zero, &mut stream_rng(seed, Stream::Init, 0)).unwrap();
        layer.weight().flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn init_is_seeded_bounded_and_zeroes_named_layers() {
        let a = layer_values(7, &[]);
        assert_eq!(a, layer_values(7, &[]));
        assert_ne!(a, layer_values(8, &[]));
        // bound = 1/√16.
        assert!(a.iter().all(|v| v.abs() <= 0.25));
        assert!(layer_values(7, &["l"]).iter().all(|&v| v == 0.0));
    }
}
