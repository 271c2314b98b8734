//! Policy files: the linear format of the development data (`W`, `b`, `obs_mean`, `obs_std`,
//! `noise_std`, `action_low`, `action_high`) or an [`MlpPolicy`] as JSON. This is the one parser
//! of the format; the benchmark's task folders and the `evaluate` command both read it here.

use std::path::{Path, PathBuf};

use ope_core::{MlpPolicy, PolicyError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// A linear policy file (extra fields such as `test_vectors` are ignored on reading).
/// Acting: `a = clip(W (s − obs_mean)/obs_std + b + noise_std · ε, low, high)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearPolicyFile {
    /// The task the policy belongs to.
    #[serde(default)]
    pub task: String,
    /// The simulator id.
    #[serde(default)]
    pub env_id: String,
    /// The policy's name; empty where the file does not say (the file stem is used then).
    #[serde(default)]
    pub name: String,
    /// `behavior` or `target`; empty where the file does not say.
    #[serde(default)]
    pub role: String,
    /// What the policy is.
    #[serde(default)]
    pub description: String,
    /// How it acts, as text.
    #[serde(default)]
    pub formula: String,
    /// Observation normalisation offsets.
    pub obs_mean: Vec<f64>,
    /// Observation normalisation scales (positive).
    pub obs_std: Vec<f64>,
    /// `action_dim` rows of `obs_dim` weights on the normalised observation.
    #[serde(rename = "W")]
    pub w: Vec<Vec<f64>>,
    /// Bias of the pre-clip mean.
    pub b: Vec<f64>,
    /// Standard deviation of the Gaussian noise before clipping.
    pub noise_std: Vec<f64>,
    /// Lower action bounds.
    pub action_low: Vec<f64>,
    /// Upper action bounds.
    pub action_high: Vec<f64>,
    /// `noise_std / ((high − low)/2)`, one scale for every coordinate, where the file states it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_scale: Option<f64>,
}

impl LinearPolicyFile {
    /// The policy as an [`MlpPolicy`], validated.
    pub fn to_mlp(&self) -> Result<MlpPolicy, PolicyError> {
        MlpPolicy::linear(
            self.obs_mean.clone(),
            self.obs_std.clone(),
            self.w.clone(),
            self.b.clone(),
            self.noise_std.clone(),
            self.action_low.clone(),
            self.action_high.clone(),
        )
    }
}

/// Takes the bounds `key` out of `value`, reading `null` as `unbounded`: JSON has no infinity, so
/// serde_json writes an unbounded coordinate of an [`MlpPolicy`] as `null`. `None` when `key` is
/// absent (deserialising the policy then says so).
fn unbounded_as_null(value: &mut Value, key: &str, unbounded: f64) -> Result<Option<Vec<f64>>, serde_json::Error> {
    let Some(bounds) = value.get_mut(key) else {
        return Ok(None);
    };
    let bounds: Vec<Option<f64>> = serde_json::from_value(std::mem::replace(bounds, Value::Array(Vec::new())))?;
    Ok(Some(bounds.into_iter().map(|b| b.unwrap_or(unbounded)).collect()))
}

/// A policy file of either format.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyFile {
    /// The linear format (it has a `W` field).
    Linear(LinearPolicyFile),
    /// An [`MlpPolicy`] as its JSON form.
    Mlp(MlpPolicy),
}

impl PolicyFile {
    /// Parses either format: a file with a `W` field is linear, any other an `MlpPolicy`.
    pub fn from_json(text: &str) -> Result<PolicyFile, serde_json::Error> {
        let mut value: Value = serde_json::from_str(text)?;
        if value.get("W").is_some() {
            return serde_json::from_value(value).map(PolicyFile::Linear);
        }
        let low = unbounded_as_null(&mut value, "action_low", f64::NEG_INFINITY)?;
        let high = unbounded_as_null(&mut value, "action_high", f64::INFINITY)?;
        let mut policy: MlpPolicy = serde_json::from_value(value)?;
        policy.action_low = low.unwrap_or(policy.action_low);
        policy.action_high = high.unwrap_or(policy.action_high);
        Ok(PolicyFile::Mlp(policy))
    }

    /// The policy, validated (deserialising an `MlpPolicy` does not check its shapes).
    pub fn to_mlp(&self) -> Result<MlpPolicy, PolicyError> {
        match self {
            PolicyFile::Linear(f) => f.to_mlp(),
            PolicyFile::Mlp(p) => MlpPolicy::new(
                p.obs_mean.clone(),
                p.obs_std.clone(),
                p.layers.clone(),
                p.output,
                p.noise_std.clone(),
                p.action_low.clone(),
                p.action_high.clone(),
            ),
        }
    }

    /// The name the file gives, if any.
    pub fn name(&self) -> Option<&str> {
        match self {
            PolicyFile::Linear(f) if !f.name.is_empty() => Some(&f.name),
            _ => None,
        }
    }
}

/// Why a policy file cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyFileError {
    /// The file could not be read.
    #[error("reading {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not JSON of either format.
    #[error("{}: neither a linear policy file nor an MlpPolicy: {source}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parse error.
        source: serde_json::Error,
    },
    /// The file parses but describes no valid policy.
    #[error("{}: {source}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Why the policy is invalid.
        source: PolicyError,
    },
}

/// A named, validated policy read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedPolicy {
    /// The file's `name`, else its stem.
    pub name: String,
    /// The policy.
    pub policy: MlpPolicy,
}

/// Reads a policy file of either format.
pub fn read_policy(path: &Path) -> Result<NamedPolicy, PolicyFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| PolicyFileError::Read { path: path.into(), source })?;
    let file = PolicyFile::from_json(&text).map_err(|source| PolicyFileError::Parse { path: path.into(), source })?;
    let policy = file.to_mlp().map_err(|source| PolicyFileError::Invalid { path: path.into(), source })?;
    let stem = || path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(NamedPolicy { name: file.name().map_or_else(stem, str::to_string), policy })
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINEAR: &str = r#"{"task":"T","name":"base","role":"target","obs_mean":[0.0,1.0],"obs_std":[1.0,2.0],
        "W":[[1.0,0.5]],"b":[0.1],"noise_std":[0.2],"action_low":[-1.0],"action_high":[1.0],
        "noise_scale":0.1,"checkpoint":{"fraction":1.0},"test_vectors":[]}"#;

    fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> PathBuf {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn reads_the_linear_format_and_ignores_extra_fields() {
        let Ok(PolicyFile::Linear(file)) = PolicyFile::from_json(LINEAR) else { panic!("a linear file") };
        assert_eq!((file.name.as_str(), file.role.as_str(), file.noise_scale), ("base", "target", Some(0.1)));
        // z = [(0.4 - 0)/1, (3 - 1)/2] = [0.4, 1]; m = 0.4 + 0.5 + 0.1 = 1.0
        assert!((file.to_mlp().unwrap().mean_action(&[0.4, 3.0])[0] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn reads_a_file_by_its_name_or_its_stem() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(read_policy(&write(&dir, "p.json", LINEAR)).unwrap().name, "base");
        let unnamed = LINEAR.replace(r#""name":"base","#, "");
        assert_eq!(read_policy(&write(&dir, "strong.json", &unnamed)).unwrap().name, "strong");
    }

    #[test]
    fn reads_an_mlp_policy() {
        let mlp = MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![2.0]], vec![0.0], vec![0.1], vec![-1.0], vec![1.0])
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let read = read_policy(&write(&dir, "mlp.json", &serde_json::to_string(&mlp).unwrap())).unwrap();
        assert_eq!(read, NamedPolicy { name: "mlp".into(), policy: mlp });
    }

    #[test]
    fn unbounded_actions_survive_json() {
        let unbounded = MlpPolicy::linear(
            vec![0.0],
            vec![1.0],
            vec![vec![0.5]],
            vec![0.0],
            vec![0.1],
            vec![f64::NEG_INFINITY],
            vec![f64::INFINITY],
        )
        .unwrap();
        let text = serde_json::to_string(&unbounded).unwrap();
        assert!(text.contains(r#""action_low":[null]"#), "{text}");
        assert_eq!(PolicyFile::from_json(&text).unwrap(), PolicyFile::Mlp(unbounded));
    }

    #[test]
    fn a_linear_file_round_trips() {
        let Ok(PolicyFile::Linear(file)) = PolicyFile::from_json(LINEAR) else { panic!("a linear file") };
        let again = PolicyFile::from_json(&serde_json::to_string(&file).unwrap()).unwrap();
        assert_eq!(again, PolicyFile::Linear(file));
    }

    #[test]
    fn rejects_bad_files_with_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let wide = r#"{"obs_mean":[0.0],"obs_std":[1.0],"W":[[1.0,2.0]],"b":[0.0],"noise_std":[0.1],
            "action_low":[-1],"action_high":[1]}"#;
        let err = read_policy(&write(&dir, "wide.json", wide)).unwrap_err();
        assert!(matches!(err, PolicyFileError::Invalid { .. }) && err.to_string().contains("wide.json"), "{err}");
        let shapeless = MlpPolicy {
            layers: vec![],
            ..MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![1.0]], vec![0.0], vec![0.0], vec![-1.0], vec![1.0])
                .unwrap()
        };
        let err = read_policy(&write(&dir, "empty.json", &serde_json::to_string(&shapeless).unwrap())).unwrap_err();
        assert!(matches!(err, PolicyFileError::Invalid { .. }), "{err}");
        let err = read_policy(&write(&dir, "text.json", "not json")).unwrap_err();
        assert!(matches!(err, PolicyFileError::Parse { .. }), "{err}");
        let err = read_policy(&write(&dir, "partial.json", r#"{"W":[[1.0]]}"#)).unwrap_err();
        assert!(err.to_string().contains("missing field"), "{err}");
        let err = read_policy(&dir.path().join("missing.json")).unwrap_err();
        assert!(matches!(err, PolicyFileError::Read { .. }), "{err}");
    }

    /// The linear test file, an unbounded MLP policy (its bounds written as `null`) and a
    /// two-layer tanh policy, as JSON.
    fn policy_texts() -> Vec<String> {
        let unbounded = MlpPolicy::linear(
            vec![0.0, 1.0],
            vec![1.0, 2.0],
            vec![vec![0.5, -0.5]],
            vec![0.0],
            vec![0.1],
            vec![f64::NEG_INFINITY],
            vec![f64::INFINITY],
        )
        .unwrap();
        let layers = vec![
            ope_core::DenseLayer {
                weights: vec![1.0, -1.0],
                bias: vec![0.0, 0.5],
                activation: ope_core::Activation::Tanh,
            },
            ope_core::DenseLayer {
                weights: vec![2.0, 1.0],
                bias: vec![0.1],
                activation: ope_core::Activation::Identity,
            },
        ];
        let tanh = MlpPolicy::new(
            vec![0.0],
            vec![1.0],
            layers,
            ope_core::OutputTransform::TanhToBounds,
            vec![0.2],
            vec![-1.0],
            vec![1.0],
        )
        .unwrap();
        vec![LINEAR.to_string(), serde_json::to_string(&unbounded).unwrap(), serde_json::to_string(&tanh).unwrap()]
    }

    /// Text spliced into a policy file: structure, numbers JSON cannot hold, wrong types.
    const SPLICES: [&str; 16] =
        ["", "[", "]", "{", "}", ",", ":", "null", "1e400", "-1e400", "1e-400", "0", "-0", "\"W\":", "[[]]", "\"x\""];

    proptest::proptest! {
        #![proptest_config(ope_testing::proptest_config(512))]

        /// Policy files cut, widened or spliced anywhere (up to three times) parse to a policy
        /// or are refused with an error naming what is wrong; a policy that validates acts on a
        /// finite observation with finite actions or says which action overflowed.
        #[test]
        fn mutated_policy_files_are_refused_or_act_finitely(
            file in 0usize..3,
            edits in proptest::collection::vec(
                (proptest::prelude::any::<proptest::sample::Index>(), 0usize..4, proptest::sample::select(SPLICES.to_vec())),
                1..4,
            ),
            observation_value in -1e6f32..1e6,
        ) {
            let mut text = policy_texts().swap_remove(file);
            for (at, removed, inserted) in &edits {
                // The files are ASCII, so every byte is a character boundary.
                let at = at.index(text.len() + 1);
                text = format!("{}{inserted}{}", &text[..at], &text[(at + removed).min(text.len())..]);
            }
            let parsed = match PolicyFile::from_json(&text) {
                Ok(parsed) => parsed,
                Err(e) => {
                    proptest::prop_assert!(!e.to_string().is_empty());
                    return Ok(());
                }
            };
            let mut policy = match parsed.to_mlp() {
                Ok(policy) => policy,
                Err(e) => {
                    proptest::prop_assert!(matches!(&e, PolicyError::Invalid(m) if !m.is_empty()), "{e:?}");
                    return Ok(());
                }
            };
            let observation = vec![observation_value; ope_core::Policy::observation_dim(&policy)];
            let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(7);
            match ope_core::Policy::act(&mut policy, &observation, &mut rng) {
                Ok(actions) => proptest::prop_assert!(actions.iter().all(|a| a.is_finite()), "{actions:?}"),
                Err(e) => proptest::prop_assert!(matches!(e, PolicyError::NonFiniteAction { .. }), "{e:?}"),
            }
        }

        /// Arbitrary text is refused or parsed, never a panic.
        #[test]
        fn arbitrary_text_never_panics(text in "\\PC{0,200}") {
            if let Ok(parsed) = PolicyFile::from_json(&text) {
                let _ = parsed.to_mlp();
            }
        }
    }
}
