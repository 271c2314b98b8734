use serde::{Deserialize, Serialize};

/// A progress report from a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingProgress {
    /// Stage name, e.g. `"dynamics"`, `"dsm"` or `"bridge-3/backward"`.
    pub stage: String,
    /// Steps done so far, over all stages.
    pub step: u64,
    /// Total steps planned, over all stages.
    pub total_steps: u64,
    /// Recent training loss.
    pub train_loss: f64,
    /// Latest validation loss, when one was computed.
    pub validation_loss: Option<f64>,
}

/// Whether training should go on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlFlow {
    /// Keep training.
    Continue,
    /// Stop as soon as possible (the job was cancelled or lost its lease).
    Stop,
}

/// A resumable snapshot of a training run.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// Steps done when the snapshot was taken.
    pub step: u64,
    /// Weights as a safetensors blob.
    pub weights: Vec<u8>,
    /// Trainer state needed to continue (JSON), e.g. normalisation constants and the config.
    pub state: String,
}

/// Where a trainer reports progress, saves checkpoints and learns it should stop.
pub trait TrainingMonitor {
    /// Called every few steps; returning [`ControlFlow::Stop`] makes the trainer stop with
    /// [`crate::ModelError::Cancelled`].
    fn progress(&mut self, progress: &TrainingProgress) -> ControlFlow;
    /// Called periodically with a snapshot from which training can resume.
    fn checkpoint(&mut self, checkpoint: Checkpoint);
    /// Called after every training step, so that a stop is heard between progress reports (which
    /// can be thousands of steps apart); `true` makes the trainer stop with
    /// [`crate::ModelError::Cancelled`]. It must be cheap: read a flag, touch nothing else.
    fn should_stop(&mut self) -> bool {
        false
    }
}
