use ope_core::{check_range, ModelError};

/// Widest hidden layer.
const MAX_WIDTH: usize = 4096;
/// Most hidden layers: deeper plain ReLU MLPs do not train without normalisation or skips, and
/// an unbounded count would let one job exhaust a worker's memory.
const MAX_LAYERS: usize = 16;
/// Most optimiser steps (and the longest report or checkpoint interval).
const MAX_STEPS: u64 = 10_000_000;
/// Largest mini-batch.
const MAX_BATCH: usize = 65_536;
use serde::{Deserialize, Serialize};

/// Hyperparameters of the Gaussian MLP dynamics model and its training run.
///
/// The defaults follow the Kostrikov & Nachum model-based baseline (google-research
/// `policy_eval/model_based.py`): a 4×256 ReLU trunk trained for 10k Adam steps on mini-batches of
/// 256 transitions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GaussianConfig {
    /// Widths of the ReLU hidden layers of the shared trunk (default `[256, 256, 256, 256]`).
    pub hidden_sizes: Vec<usize>,
    /// Number of optimiser steps (default 10 000).
    pub steps: u64,
    /// Transitions per mini-batch, drawn uniformly with replacement (default 256).
    pub batch_size: usize,
    /// AdamW learning rate (default 1e-3).
    pub learning_rate: f64,
    /// Decoupled AdamW weight decay (default 1e-5).
    pub weight_decay: f64,
    /// Steps between progress reports with a validation loss (default 500).
    pub eval_every: u64,
    /// Steps between resumable checkpoints (default 2000).
    pub checkpoint_every: u64,
    /// Lower bound of the predicted log-variance, in standardised units (default -10).
    pub min_log_var: f64,
    /// Upper bound of the predicted log-variance, in standardised units (default 1: the residual
    /// is never predicted to be much noisier than its marginal spread).
    pub max_log_var: f64,
    /// Share of each mini-batch drawn from the terminal transitions (default 1/16: 16 terminal
    /// rows in a batch of 256 where uniform batches see one in six batches on Hopper). The
    /// dynamics NLL weights every row back to the data's distribution; the termination BCE does
    /// not, so the rare class shapes the classifier, and its logit is then corrected by the known
    /// shift of the prior. 0 keeps uniform batches.
    pub terminal_share: f64,
    /// Platt-scale the termination logit on the validation episodes, kept only where its
    /// cross-fitted log loss beats the raw logit's (default true).
    pub calibrate_termination: bool,
}

impl Default for GaussianConfig {
    fn default() -> Self {
        GaussianConfig {
            hidden_sizes: vec![256; 4],
            steps: 10_000,
            batch_size: 256,
            learning_rate: 1e-3,
            weight_decay: 1e-5,
            eval_every: 500,
            checkpoint_every: 2000,
            min_log_var: -10.0,
            max_log_var: 1.0,
            terminal_share: 1.0 / 16.0,
            calibrate_termination: true,
        }
    }
}

impl GaussianConfig {
    /// Checks every field against its range; the error names the first offending one.
    pub fn validate(&self) -> Result<(), ModelError> {
        self.check().map_err(ModelError::InvalidConfig)
    }

    fn check(&self) -> Result<(), String> {
        check_range("hidden_sizes (layer count)", self.hidden_sizes.len(), 0, MAX_LAYERS)?;
        for (i, &h) in self.hidden_sizes.iter().enumerate() {
            check_range(&format!("hidden_sizes[{i}]"), h, 1, MAX_WIDTH)?;
        }
        check_range("steps", self.steps, 1, MAX_STEPS)?;
        check_range("batch_size", self.batch_size, 1, MAX_BATCH)?;
        check_range("learning_rate", self.learning_rate, 1e-8, 1.0)?;
        check_range("weight_decay", self.weight_decay, 0.0, 1.0)?;
        check_range("eval_every", self.eval_every, 1, MAX_STEPS)?;
        check_range("checkpoint_every", self.checkpoint_every, 1, MAX_STEPS)?;
        check_range("terminal_share", self.terminal_share, 0.0, 0.5)?;
        if !(self.min_log_var.is_finite() && self.max_log_var.is_finite() && self.min_log_var < self.max_log_var) {
            return Err(format!(
                "min_log_var ({}) must be finite and below max_log_var ({})",
                self.min_log_var, self.max_log_var
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_partial_json_fills_defaults() {
        GaussianConfig::default().validate().unwrap();
        let c: GaussianConfig = serde_json::from_str(r#"{"hidden_sizes":[32,32],"steps":300}"#).unwrap();
        assert_eq!(c.hidden_sizes, vec![32, 32]);
        assert_eq!(c.batch_size, 256);
    }

    #[test]
    fn invalid_fields_are_named() {
        let c = GaussianConfig { hidden_sizes: vec![8, 0], ..Default::default() };
        assert!(matches!(c.validate(), Err(ModelError::InvalidConfig(m)) if m.contains("hidden_sizes[1]")));
        let deep = GaussianConfig { hidden_sizes: vec![8; 10_000], ..Default::default() };
        assert!(matches!(deep.validate(), Err(ModelError::InvalidConfig(m)) if m.contains("layer count")));
        let c = GaussianConfig { learning_rate: -1.0, ..Default::default() };
        assert!(matches!(c.validate(), Err(ModelError::InvalidConfig(m)) if m.contains("learning_rate")));
        let c = GaussianConfig { min_log_var: 2.0, ..Default::default() };
        assert!(matches!(c.validate(), Err(ModelError::InvalidConfig(m)) if m.contains("min_log_var")));
    }
}
