//! Inline policies of evaluation requests.

use ope_core::{Activation, MlpPolicy, OutputTransform};
use ope_proto::v1 as pb;

/// The `ope.v1.Policy` message of a domain policy, named `name`: what `EvaluatePolicy` takes.
pub fn policy_message(name: &str, p: &MlpPolicy) -> pb::Policy {
    let activation = |a: Activation| match a {
        Activation::Identity => pb::ActivationFunction::Identity,
        Activation::Relu => pb::ActivationFunction::Relu,
        Activation::Tanh => pb::ActivationFunction::Tanh,
        Activation::Sigmoid => pb::ActivationFunction::Sigmoid,
        Activation::Silu => pb::ActivationFunction::Silu,
        Activation::Elu => pb::ActivationFunction::Elu,
    };
    let layers = p.layers.iter().map(|l| pb::DenseLayer {
        weights: l.weights.clone(),
        bias: l.bias.clone(),
        activation: activation(l.activation) as i32,
    });
    let output = match p.output {
        OutputTransform::Identity => pb::OutputTransform::Identity,
        OutputTransform::TanhToBounds => pb::OutputTransform::TanhToBounds,
    };
    pb::Policy {
        name: name.to_string(),
        kind: Some(pb::policy::Kind::Mlp(pb::MlpPolicy {
            obs_mean: p.obs_mean.clone(),
            obs_std: p.obs_std.clone(),
            layers: layers.collect(),
            output: output as i32,
            noise_std: p.noise_std.clone(),
            action_low: p.action_low.clone(),
            action_high: p.action_high.clone(),
        })),
    }
}

/// The `ope.v1.Policy` message of an ONNX model of the action mean (the bytes of an `.onnx` file
/// mapping `[N, observation_dim]` to `[N, action_dim]`), with the noise and bounds the service
/// adds to it as to an MLP's mean. Empty `noise_std` is deterministic, empty bounds unbounded.
pub fn onnx_policy_message(
    name: &str,
    model: Vec<u8>,
    noise_std: Vec<f64>,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
) -> pb::Policy {
    pb::Policy {
        name: name.to_string(),
        kind: Some(pb::policy::Kind::Onnx(pb::OnnxPolicy { model, noise_std, action_low, action_high })),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn carries_every_field() {
        let p = MlpPolicy::linear(vec![0.5], vec![2.0], vec![vec![1.5]], vec![0.1], vec![0.2], vec![-1.0], vec![1.0])
            .unwrap();
        let message = policy_message("p", &p);
        assert_eq!(message.name, "p");
        let Some(pb::policy::Kind::Mlp(m)) = message.kind else { panic!("an MLP policy") };
        assert_eq!((m.obs_mean, m.obs_std, m.noise_std), (vec![0.5], vec![2.0], vec![0.2]));
        assert_eq!((m.action_low, m.action_high), (vec![-1.0], vec![1.0]));
        assert_eq!(m.layers.len(), 1);
        assert_eq!((m.layers[0].weights.clone(), m.layers[0].bias.clone()), (vec![1.5], vec![0.1]));
        assert_eq!(m.layers[0].activation, pb::ActivationFunction::Identity as i32);
        assert_eq!(m.output, pb::OutputTransform::Identity as i32);
    }
}
