use ope_core::PolicyError;
use thiserror::Error;

/// Why an environment could not be built, or a rollout or closed form could not be computed.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum EnvError {
    /// A parameter is out of range or matrices do not fit together.
    #[error("invalid parameter `{name}`: {reason}")]
    InvalidParameter {
        /// Name of the parameter.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The policy does not fit the environment, or failed to act.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The policy is not linear-Gaussian without clipping, so it has no closed-form value.
    #[error("the policy has no closed-form value: {0}")]
    NotLinearGaussian(String),
}

pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> EnvError {
    EnvError::InvalidParameter { name, reason: reason.into() }
}
