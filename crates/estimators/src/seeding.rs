//! Seeded randomness: independent streams derived from one user seed, and seeded weight init
//! (candle's own CPU RNG cannot be seeded).

use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// What a derived stream is used for; distinct values give independent streams.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Stream {
    /// Train/validation split of the episodes.
    Split = 1,
    /// Initial weights.
    Init = 2,
    /// Mini-batch indices; the index is the step, so a resumed run draws the same batches.
    Batch = 3,
}

/// SplitMix64 finaliser: a bijective mix, so nearby `(seed, stream, index)` give unrelated seeds.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// An RNG for item `index` of `stream` under `seed`.
pub(crate) fn stream_rng(seed: u64, stream: Stream, index: u64) -> StdRng {
    StdRng::seed_from_u64(mix(mix(seed ^ mix(stream as u64)) ^ index))
}

/// Re-draws every `<layer>.weight` (`out × in`) and `<layer>.bias` of `varmap` as PyTorch's
/// `nn.Linear` initialises them: `U(-1/√in, 1/√in)` (Kaiming-uniform with `a = √5`). Layers are
/// visited in name order, so the result depends only on `rng`.
pub(crate) fn init_linear_layers(varmap: &VarMap, rng: &mut StdRng) -> Result<()> {
    let vars = varmap.data().lock().expect("the VarMap lock is never poisoned").clone();
    let mut weight_names: Vec<&String> = vars.keys().filter(|k| k.ends_with(".weight")).collect();
    weight_names.sort();
    for name in weight_names {
        let weight = &vars[name];
        let (out_dim, in_dim) = weight.dims2()?;
        let bound = 1.0 / (in_dim as f32).sqrt();
        let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-bound..bound)).collect() };
        weight.set(&Tensor::from_vec(draw(out_dim * in_dim), (out_dim, in_dim), weight.device())?)?;
        let bias_name = format!("{}.bias", name.trim_end_matches(".weight"));
        if let Some(bias) = vars.get(&bias_name) {
            bias.set(&Tensor::from_vec(draw(out_dim), out_dim, bias.device())?)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;

    fn layer_values(seed: u64) -> Vec<f32> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let layer = candle_nn::linear(16, 4, vb.pp("l")).unwrap();
        init_linear_layers(&varmap, &mut stream_rng(seed, Stream::Init, 0)).unwrap();
        layer.weight().flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn init_is_seeded_and_bounded() {
        let a = layer_values(7);
        assert_eq!(a, layer_values(7));
        assert_ne!(a, layer_values(8));
        // bound = 1/√16.
        assert!(a.iter().all(|v| v.abs() <= 0.25));
    }

    #[test]
    fn streams_differ() {
        let draw = |s, st, i| stream_rng(s, st, i).random::<u64>();
        assert_ne!(draw(0, Stream::Batch, 0), draw(0, Stream::Batch, 1));
        assert_ne!(draw(0, Stream::Batch, 0), draw(0, Stream::Init, 0));
        assert_eq!(draw(5, Stream::Split, 3), draw(5, Stream::Split, 3));
    }
}
