//! The inline policy message (`ope.v1.Policy`) as a domain [`MlpPolicy`]: shared by the FQE
//! kind's hyperparameters, which carry the target policy, and by the server's evaluations.

use ope_core::{Activation, DenseLayer, MlpPolicy, OutputTransform};
use ope_proto::v1 as pb;

/// A policy message that does not describe a valid policy: the field (under the prefix given to
/// [`policy_from_proto`]) and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct PolicyMessageError {
    /// The offending field, e.g. `policy.mlp.layers[0].activation`.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

fn activation(a: i32, field: impl Fn() -> String) -> Result<Activation, PolicyMessageError> {
    Ok(match pb::ActivationFunction::try_from(a) {
        Ok(pb::ActivationFunction::Unspecified | pb::ActivationFunction::Identity) => Activation::Identity,
        Ok(pb::ActivationFunction::Relu) => Activation::Relu,
        Ok(pb::ActivationFunction::Tanh) => Activation::Tanh,
        Ok(pb::ActivationFunction::Sigmoid) => Activation::Sigmoid,
        Ok(pb::ActivationFunction::Silu) => Activation::Silu,
        Ok(pb::ActivationFunction::Elu) => Activation::Elu,
        Err(_) => return Err(PolicyMessageError { field: field(), reason: format!("unknown value {a}") }),
    })
}

/// Builds the domain policy from an inline policy message found at `prefix` (e.g. `policy` or
/// `fqe.policy`), filling the documented defaults: empty normalisation is the identity, empty
/// noise deterministic, empty bounds unbounded.
pub fn policy_from_proto(p: &pb::Policy, prefix: &str) -> Result<MlpPolicy, PolicyMessageError> {
    let bad = |field: &str, reason: String| PolicyMessageError { field: format!("{prefix}.{field}"), reason };
    let Some(pb::policy::Kind::Mlp(mlp)) = &p.kind else {
        return Err(bad("kind", format!("an inline policy ({prefix}.mlp) is required")));
    };
    let Some(first) = mlp.layers.first() else {
        return Err(bad("mlp.layers", "at least one layer is required".into()));
    };
    let obs_dim = if !mlp.obs_mean.is_empty() {
        mlp.obs_mean.len()
    } else if !mlp.obs_std.is_empty() {
        mlp.obs_std.len()
    } else if first.bias.is_empty() {
        return Err(bad("mlp.layers[0].bias", "must not be empty".into()));
    } else {
        first.weights.len() / first.bias.len()
    };
    let act_dim = mlp.layers.last().map(|l| l.bias.len()).unwrap_or(0);
    let or = |v: &Vec<f64>, fill: f64, n: usize| if v.is_empty() { vec![fill; n] } else { v.clone() };
    let layers = mlp
        .layers
        .iter()
        .enumerate()
        .map(|(i, l)| {
            Ok(DenseLayer {
                weights: l.weights.clone(),
                bias: l.bias.clone(),
                activation: activation(l.activation, || format!("{prefix}.mlp.layers[{i}].activation"))?,
            })
        })
        .collect::<Result<Vec<_>, PolicyMessageError>>()?;
    let output = match pb::OutputTransform::try_from(mlp.output) {
        Ok(pb::OutputTransform::Unspecified | pb::OutputTransform::Identity) => OutputTransform::Identity,
        Ok(pb::OutputTransform::TanhToBounds) => OutputTransform::TanhToBounds,
        Err(_) => return Err(bad("mlp.output", format!("unknown value {}", mlp.output))),
    };
    MlpPolicy::new(
        or(&mlp.obs_mean, 0.0, obs_dim),
        or(&mlp.obs_std, 1.0, obs_dim),
        layers,
        output,
        or(&mlp.noise_std, 0.0, act_dim),
        or(&mlp.action_low, f64::NEG_INFINITY, act_dim),
        or(&mlp.action_high, f64::INFINITY, act_dim),
    )
    .map_err(|e| bad("mlp", e.to_string()))
}
