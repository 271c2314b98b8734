//! The shared training toolkit of bridge-ope's model kinds (`ope-gaussian`, `ope-bridge`, and the
//! ones to come): everything two trainers would otherwise each write.
//!
//! - [`Trainable`] / [`AdamW`]: a fused host AdamW with optional gradient clipping and weight EMA,
//!   whose state saves and restores exactly (resumed runs continue where they stopped), stepped
//!   from candle autograd or from gradients computed on the host;
//! - [`init_seeded`]: seeded weight initialisation (candle's own generator cannot be seeded);
//!   the random streams themselves are [`ope_core::seeding`];
//! - [`kernels`] and [`FrozenLinear`]: gemm matmuls and vectorised activations on preallocated
//!   buffers, the sampling hot path of every kind;
//! - [`dense`]: a dense layer's forward and backward pass on the optimiser's host weights, for
//!   hand-written training steps that skip candle's autograd;
//! - [`column_moments`] / [`column_range`]: standardisation constants and clipping ranges;
//! - [`bce_with_logits`] / [`weighted_bce_with_logits`], [`StratifiedBatches`] (a rare class
//!   drawn to a fixed share of each batch, with weights that keep the loss unbiased), and
//!   [`PlattScaling`] / [`HeldOutCalibration`]: held-out calibration of a binary classifier
//!   (scored by `ope_core::BinaryScores`), kept only where it helps out of sample;
//! - [`EpisodeSplit`] / [`TrainingData`]: the episode-level validation split and the bootstrap
//!   resample drawn from the training episodes only;
//! - [`ProgressLog`] and [`due`]: the progress/checkpoint cadence against a
//!   [`ope_core::TrainingMonitor`], with the count of training examples every kind reports;
//! - [`save_tensors`] / [`load_tensors`]: safetensors blobs for weights and checkpoints.
//!
//! ```
//! use ope_nn::EpisodeSplit;
//! let split = EpisodeSplit::new(20, 0.1, 7).unwrap();
//! assert_eq!(split.validation.len(), 2);
//! let member = split.bootstrap(7, 0);
//! assert!(member.train.iter().all(|e| !split.validation.contains(e)));
//! ```
#![deny(missing_docs)]

mod batches;
mod cadence;
mod calibration;
pub mod dense;
mod frozen;
mod init;
pub mod kernels;
mod loss;
mod norm;
mod optim;
mod split;
mod standardize;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use ope_core::ModelError;

pub use batches::StratifiedBatches;
pub use cadence::{due, ProgressLog};
pub use calibration::{HeldOutCalibration, PlattScaling};
pub use frozen::FrozenLinear;
pub use init::init_seeded;
pub use loss::{bce_with_logits, weighted_bce_with_logits};
pub use norm::{FrozenLayerNorm, LayerNorm, LAYER_NORM_EPS};
pub use optim::{AdamW, Trainable};
pub use split::{EpisodeSplit, TrainingData};
pub use standardize::{column_moments, column_range, CONSTANT_COLUMN_STD};

/// Maps a candle error to [`ModelError::Backend`].
pub fn backend(e: candle_core::Error) -> ModelError {
    ModelError::Backend(e.to_string())
}

/// Tensors as a safetensors blob, in name order (so equal maps give equal bytes).
pub fn save_tensors(tensors: &HashMap<String, Tensor>) -> Result<Vec<u8>, ModelError> {
    let mut entries: Vec<(&String, &Tensor)> = tensors.iter().collect();
    entries.sort_by(|a, b| a.0.cmp(b.0));
    safetensors::serialize(entries, None).map_err(|e| ModelError::Checkpoint(e.to_string()))
}

/// The tensors of a safetensors blob, on the CPU.
pub fn load_tensors(bytes: &[u8]) -> Result<HashMap<String, Tensor>, ModelError> {
    candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .map_err(|e| ModelError::Checkpoint(format!("weights: {e}")))
}
