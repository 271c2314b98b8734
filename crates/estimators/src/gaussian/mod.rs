//! The Kostrikov & Nachum Gaussian MLP dynamics model: training and sampling.

mod config;
mod dense;
mod model;
mod net;
mod normalization;
mod train;

pub use config::GaussianConfig;
pub use model::{GaussianModel, GaussianPrediction};
pub use train::{train_gaussian, TrainedGaussian};

/// Wraps a tensor-backend failure.
pub(crate) fn backend(e: candle_core::Error) -> ope_core::ModelError {
    ope_core::ModelError::Backend(e.to_string())
}
