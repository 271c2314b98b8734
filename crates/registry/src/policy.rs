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
    let mlp = match &p.kind {
        Some(pb::policy::Kind::Mlp(mlp)) => mlp,
        Some(pb::policy::Kind::Onnx(_)) => {
            return Err(bad(
                "onnx",
                "an ONNX policy is evaluated by model-based rollouts (EvaluatePolicy, EvaluatePolicySet) only; \
                 importance sampling, FQE and DR need the policy's density in closed form: send it as an MlpPolicy"
                    .into(),
            ))
        }
        None => return Err(bad("kind", format!("an inline policy ({prefix}.mlp or {prefix}.onnx) is required"))),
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

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::{Policy, PolicyError};
    use proptest::prelude::*;
    use prost::Message;
    use rand::SeedableRng;

    fn number() -> impl Strategy<Value = f64> {
        prop_oneof![
            12 => -3.0f64..3.0,
            1 => prop::sample::select(vec![1e300, -1e300, 0.0, f64::INFINITY, f64::NEG_INFINITY, f64::NAN]),
        ]
    }

    /// Mostly `usual` values, sometimes none (the documented default) or one too many.
    fn numbers(usual: usize) -> impl Strategy<Value = Vec<f64>> {
        prop_oneof![8 => Just(usual), 2 => Just(0usize), 1 => Just(usual + 1)]
            .prop_flat_map(|n| prop::collection::vec(number(), n))
    }

    /// Enum values as a client may send them: known ones and any other.
    fn enum_value() -> impl Strategy<Value = i32> {
        prop_oneof![8 => 0i32..7, 1 => any::<i32>()]
    }

    /// Policy messages as a client may send them: layers of consistent or broken shapes, empty
    /// fields meaning defaults, unknown enum values, numbers JSON could not even hold.
    fn policy_message() -> impl Strategy<Value = pb::Policy> {
        (1usize..4, prop::collection::vec(1usize..4, 0..4)).prop_flat_map(|(obs_dim, widths)| {
            let act_dim = widths.last().copied().unwrap_or(1);
            let mut inputs = vec![obs_dim];
            inputs.extend(widths.iter().copied());
            let layers: Vec<_> = inputs
                .iter()
                .zip(&widths)
                .map(|(&input, &out)| {
                    (numbers(input * out), numbers(out), enum_value())
                        .prop_map(|(weights, bias, activation)| pb::DenseLayer { weights, bias, activation })
                })
                .collect();
            let mlp = (
                numbers(obs_dim),
                numbers(obs_dim).prop_map(|v| v.into_iter().map(f64::abs).collect::<Vec<_>>()),
                layers,
                enum_value(),
                numbers(act_dim).prop_map(|v| v.into_iter().map(f64::abs).collect::<Vec<_>>()),
                numbers(act_dim),
                numbers(act_dim),
            )
                .prop_map(|(obs_mean, obs_std, layers, output, noise_std, low, high)| {
                    // Ordered where both are given, so that bounds are often valid.
                    let (action_low, action_high) = if low.len() == high.len() {
                        low.iter().zip(&high).map(|(&a, &b)| if a <= b { (a, b) } else { (b, a) }).unzip()
                    } else {
                        (low, high)
                    };
                    pb::MlpPolicy { obs_mean, obs_std, layers, output, noise_std, action_low, action_high }
                });
            (prop::option::weighted(0.95, mlp), ".{0,8}")
                .prop_map(|(mlp, name)| pb::Policy { name, kind: mlp.map(pb::policy::Kind::Mlp) })
        })
    }

    /// An accepted policy acts on finite observations with finite actions, or names the action
    /// that overflowed.
    fn acts_finitely(policy: &mut MlpPolicy, observation_value: f32) -> Result<(), TestCaseError> {
        let observations = vec![observation_value; 3 * policy.observation_dim()];
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        match policy.act(&observations, &mut rng) {
            Ok(actions) => {
                prop_assert_eq!(actions.len(), 3 * policy.action_dim());
                prop_assert!(actions.iter().all(|a| a.is_finite()), "{:?}", actions);
            }
            Err(e) => prop_assert!(matches!(e, PolicyError::NonFiniteAction { .. }), "{e:?}"),
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ope_testing::proptest_config(512))]

        /// Any policy message gives a policy or an error naming a field under the prefix; an
        /// accepted policy has the shapes the message implies and acts finitely or says why.
        #[test]
        fn policy_messages_give_a_policy_or_name_the_field(
            message in policy_message(),
            observation_value in prop_oneof![-10.0f32..10.0, prop::num::f32::NORMAL],
        ) {
            match policy_from_proto(&message, "policies[3]") {
                Ok(mut policy) => {
                    let Some(pb::policy::Kind::Mlp(mlp)) = &message.kind else { panic!("accepted without an MLP") };
                    prop_assert_eq!(policy.layers.len(), mlp.layers.len());
                    prop_assert_eq!(policy.action_dim(), mlp.layers.last().unwrap().bias.len());
                    acts_finitely(&mut policy, observation_value)?;
                }
                Err(e) => {
                    prop_assert!(e.field.starts_with("policies[3]."), "{e}");
                    prop_assert!(!e.reason.is_empty(), "{e}");
                }
            }
        }

        /// Encoded policy messages with bytes flipped, cut or inserted either fail to decode or
        /// decode to a message that converts or is refused as above; never a panic.
        #[test]
        fn mutated_policy_bytes_never_panic(
            message in policy_message(),
            edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..3), 1..4),
        ) {
            let mut bytes = message.encode_to_vec();
            for (at, byte, kind) in &edits {
                let at = at.index(bytes.len() + 1);
                match kind {
                    0 if at < bytes.len() => bytes[at] ^= byte | 1,
                    1 => bytes.truncate(at),
                    _ => bytes.insert(at, *byte),
                }
            }
            if let Ok(decoded) = pb::Policy::decode(bytes.as_slice()) {
                match policy_from_proto(&decoded, "policy") {
                    Ok(mut policy) => acts_finitely(&mut policy, 0.5)?,
                    Err(e) => prop_assert!(e.field.starts_with("policy."), "{e}"),
                }
            }
        }
    }
}
