//! Small helpers shared by the modules: error mapping and seed derivation.

use ope_core::ModelError;

/// Maps a candle error to [`ModelError::Backend`].
pub(crate) fn backend(e: candle_core::Error) -> ModelError {
    ModelError::Backend(e.to_string())
}

/// A seed for the random stream `(seed, tag, index)`, so that every training step, cache and
/// evaluation draws from its own reproducible stream (and a resumed run redraws the same ones).
pub(crate) fn derive_seed(seed: u64, tag: u64, index: u64) -> u64 {
    // SplitMix64 finaliser over a combination of the three words.
    let mut z = seed ^ tag.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
