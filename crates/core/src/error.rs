use thiserror::Error;

/// Why a set of logged steps does not form a valid [`crate::Dataset`].
///
/// Every variant names where the problem is (episode, step, field) so that the message can be
/// returned to the user unchanged.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum DatasetError {
    /// The dataset holds no steps at all.
    #[error("the dataset is empty: it holds no steps")]
    Empty,
    /// A vector field has a different length than the first step fixed.
    #[error("step {index} (episode {episode:?}, t={t}): field `{field}` has {got} values, expected {expected}")]
    DimensionMismatch {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id of the step.
        episode: String,
        /// Position of the step in its episode.
        t: u32,
        /// Field name, as in the `ope.v1.Step` message.
        field: &'static str,
        /// Number of values found.
        got: usize,
        /// Number of values expected.
        expected: usize,
    },
    /// A value is NaN or infinite.
    #[error(
        "step {index} (episode {episode:?}, t={t}): field `{field}` holds a non-finite value at position {position}"
    )]
    NonFinite {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id of the step.
        episode: String,
        /// Position of the step in its episode.
        t: u32,
        /// Field name.
        field: &'static str,
        /// Position inside the field (0 for scalars).
        position: usize,
    },
    /// The steps of an episode are not consecutive `t = 0, 1, 2, …`, or an episode is interleaved
    /// with another one.
    #[error("step {index} (episode {episode:?}): expected t={expected}, got t={got}; the steps of an episode must be contiguous and in order of t starting at 0")]
    NonContiguous {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id of the step.
        episode: String,
        /// The `t` that should have come next.
        expected: u32,
        /// The `t` found.
        got: u32,
    },
    /// An episode id appears again after another episode began.
    #[error("step {index}: episode {episode:?} appears again after other episodes; episodes must not be interleaved")]
    EpisodeReopened {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id.
        episode: String,
    },
    /// A step other than the last of its episode is marked terminal.
    #[error("step {index} (episode {episode:?}, t={t}) is marked terminal but is not the last step of its episode")]
    TerminalNotLast {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id.
        episode: String,
        /// Position of the step in its episode.
        t: u32,
    },
    /// The last step of an episode has no next observation and there is no following step to take it from.
    #[error("step {index} (episode {episode:?}, t={t}): `next_observation` is empty and no later step of the episode provides it")]
    MissingNextObservation {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id.
        episode: String,
        /// Position of the step in its episode.
        t: u32,
    },
    /// Some steps carry `behavior_log_prob` and others do not.
    #[error("step {index} (episode {episode:?}, t={t}): `behavior_log_prob` is missing while earlier steps have it (it must be given on all steps or none)")]
    PartialLogProbs {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id.
        episode: String,
        /// Position of the step in its episode.
        t: u32,
    },
    /// The dataset is larger than the configured limit.
    #[error("the dataset exceeds the limit of {limit} steps")]
    TooLarge {
        /// The configured limit.
        limit: usize,
    },
    /// The dataset's columns, decoded, would take more bytes than the configured limit: what a
    /// step count alone does not bound when steps are wide or the upload was compressed.
    #[error("step {index} (episode {episode:?}, t={t}) would grow the dataset's decoded columns to {reached} bytes, past the limit of {limit} bytes")]
    DecodedTooLarge {
        /// 0-based index of the step in upload order.
        index: usize,
        /// Episode id of the step.
        episode: String,
        /// Position of the step in its episode.
        t: u32,
        /// The size the columns would reach with this step, in bytes.
        reached: usize,
        /// The configured limit, in bytes.
        limit: usize,
    },
    /// An observation or action has zero dimensions.
    #[error("field `{field}` is empty on the first step; observations and actions need at least one value")]
    ZeroDimension {
        /// Field name.
        field: &'static str,
    },
}

/// Why a policy cannot be built or applied.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum PolicyError {
    /// The parameters do not fit together (layer shapes, vector lengths).
    #[error("invalid policy: {0}")]
    Invalid(String),
    /// The policy does not match the model or dataset it is used with.
    #[error("policy expects {policy_obs} observation and {policy_act} action dimensions, but the model has {model_obs} and {model_act}")]
    ShapeMismatch {
        /// Observation dimension of the policy.
        policy_obs: usize,
        /// Action dimension of the policy.
        policy_act: usize,
        /// Observation dimension of the model.
        model_obs: usize,
        /// Action dimension of the model.
        model_act: usize,
    },
    /// The policy's parameters turned a finite observation into a non-finite action: its mean
    /// overflowed (huge weights, tiny `obs_std`) or is undefined (`∞ − ∞`).
    #[error("the policy's action {dimension} for observation row {row} is not finite ({value:e}): its parameters overflow on this observation")]
    NonFiniteAction {
        /// 0-based row of the observation batch.
        row: usize,
        /// Action dimension.
        dimension: usize,
        /// The value computed.
        value: f64,
    },
    /// An external policy (one that lives with the client) failed to answer.
    #[error("the policy failed to act: {0}")]
    Failed(String),
    /// An external policy did not answer within its deadline.
    #[error("the policy did not act in time: {0}")]
    TimedOut(String),
}

/// Why a transition model could not be built, trained, loaded or sampled.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ModelError {
    /// The configuration (hyperparameters) is invalid.
    #[error("invalid model configuration: {0}")]
    InvalidConfig(String),
    /// The inputs do not have the shape the model expects.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A checkpoint could not be decoded.
    #[error("corrupt checkpoint: {0}")]
    Checkpoint(String),
    /// Training diverged (non-finite loss) or another numeric failure.
    #[error("numeric failure: {0}")]
    Numeric(String),
    /// The tensor backend failed.
    #[error("backend error: {0}")]
    Backend(String),
    /// Training was cancelled through its monitor.
    #[error("training was cancelled")]
    Cancelled,
}

/// `Err("field: v is outside [lo, hi]")` unless `lo ≤ v ≤ hi` (NaN is outside): the one form of
/// a range rule on a hyperparameter, so that every model kind's validation reads alike.
pub fn check_range<T: PartialOrd + std::fmt::Display>(field: &str, v: T, lo: T, hi: T) -> Result<(), String> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(format!("{field}: {v} is outside [{lo}, {hi}]"))
    }
}
