//! Task folders in the shared-data format: `dataset.mcap`, `policies/*.json`, `ground_truth.json`.

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

use ope_core::MlpPolicy;
use serde::{Deserialize, Serialize};

use crate::BenchError;

/// A linear policy file as the shared data writes it (extra fields such as `test_vectors` are
/// ignored on reading). Acting: `a = clip(W (s − obs_mean)/obs_std + b + noise_std · ε, low, high)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyFile {
    /// The task the policy belongs to.
    #[serde(default)]
    pub task: String,
    /// The simulator id.
    #[serde(default)]
    pub env_id: String,
    /// The policy's name (the file stem).
    #[serde(default)]
    pub name: String,
    /// `behavior` or `target`.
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

impl PolicyFile {
    /// The policy as the service's [`MlpPolicy`].
    pub fn to_mlp(&self) -> Result<MlpPolicy, ope_core::PolicyError> {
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

/// One true value: the mean over on-policy episodes and its standard error (0 for a closed form).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthValue {
    /// The value `E[Σ_{t<min(H,T)} γ^t r_t]` in return units.
    pub mean: f64,
    /// Its standard error (sample std / √n).
    pub se: f64,
    /// Episodes behind the mean (0 for a closed-form value).
    pub n_episodes: u64,
}

/// The ground truth of one policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyTruth {
    /// `behavior` or `target`.
    pub role: String,
    /// What the policy is.
    #[serde(default)]
    pub description: String,
    /// `values[H][γ]`, keys as strings (`"200"`, `"1.0"`, `"0.99"`).
    pub values: BTreeMap<String, BTreeMap<String, TruthValue>>,
}

impl PolicyTruth {
    /// The true value at horizon `h` and discount `gamma`, if the file has it.
    pub fn value(&self, h: usize, gamma: f64) -> Option<TruthValue> {
        self.values.get(&h.to_string())?.get(&gamma_key(gamma)).copied()
    }
}

/// `ground_truth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// The task name.
    pub task: String,
    /// The simulator id.
    pub env_id: String,
    /// Steps after which an episode is truncated.
    pub time_limit: usize,
    /// How the values were computed.
    #[serde(default)]
    pub protocol: String,
    /// Horizons with values.
    pub horizons: Vec<usize>,
    /// Discounts with values.
    pub gammas: Vec<f64>,
    /// Truth per policy name.
    pub policies: BTreeMap<String, PolicyTruth>,
}

/// A named policy of a task.
#[derive(Debug, Clone)]
pub struct TaskPolicy {
    /// The file stem.
    pub name: String,
    /// The policy file as read.
    pub file: PolicyFile,
    /// The policy, validated.
    pub policy: MlpPolicy,
}

/// A task folder, read and checked.
#[derive(Debug, Clone)]
pub struct Task {
    /// The folder's name.
    pub name: String,
    /// The MCAP file.
    pub dataset: PathBuf,
    /// The target policies (role `target`), by name.
    pub targets: Vec<TaskPolicy>,
    /// The ground truth.
    pub truth: GroundTruth,
}

/// The key the ground truth uses for a discount: Python's `str(float)` (`"1.0"`, `"0.99"`).
pub fn gamma_key(gamma: f64) -> String {
    if gamma.fract() == 0.0 {
        format!("{gamma:.1}")
    } else {
        format!("{gamma}")
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, BenchError> {
    let text = std::fs::read_to_string(path).map_err(BenchError::io(path))?;
    serde_json::from_str(&text).map_err(BenchError::json(path))
}

/// Reads one task folder and checks that every target has a true value at the primary setting.
pub fn load_task(dir: &Path) -> Result<Task, BenchError> {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string());
    let bad = |message: String| BenchError::Task {
        task: name.clone(),
        message,
    };
    let dataset = dir.join("dataset.mcap");
    if !dataset.is_file() {
        return Err(bad(format!("{} is missing", dataset.display())));
    }
    let truth: GroundTruth = read_json(&dir.join("ground_truth.json"))?;
    let policy_dir = dir.join("policies");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&policy_dir)
        .map_err(BenchError::io(&policy_dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    let mut targets = Vec::new();
    for path in files {
        let file: PolicyFile = read_json(&path)?;
        if file.role != "target" {
            continue;
        }
        let policy = file.to_mlp().map_err(|source| BenchError::Policy {
            path: path.clone(),
            source,
        })?;
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        targets.push(TaskPolicy {
            name: stem,
            file,
            policy,
        });
    }
    if targets.len() < 2 {
        return Err(bad(format!(
            "{} target policies; scoring needs at least two",
            targets.len()
        )));
    }
    let h = primary_horizon(truth.time_limit);
    for t in &targets {
        let value = truth.policies.get(&t.name).and_then(|p| p.value(h, 1.0));
        if value.is_none() {
            return Err(bad(format!(
                "ground_truth.json has no value of {} at H = {h}, γ = 1",
                t.name
            )));
        }
    }
    Ok(Task {
        name,
        dataset,
        targets,
        truth,
    })
}

/// Every task folder (a subfolder with a `dataset.mcap`) under `data`, by name.
pub fn load_tasks(data: &Path) -> Result<Vec<Task>, BenchError> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(data)
        .map_err(BenchError::io(data))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("dataset.mcap").is_file())
        .collect();
    dirs.sort();
    dirs.iter().map(|d| load_task(d)).collect()
}

/// The primary horizon: 200 steps, or the time limit when episodes are shorter (the truth is
/// capped at the time limit, a model rollout is not).
pub fn primary_horizon(time_limit: usize) -> usize {
    time_limit.min(200)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gamma_keys_match_python() {
        assert_eq!(gamma_key(1.0), "1.0");
        assert_eq!(gamma_key(0.99), "0.99");
    }

    #[test]
    fn reads_the_shared_policy_format() {
        let text = r#"{"task":"T","name":"p","role":"target","obs_mean":[0.0,1.0],"obs_std":[1.0,2.0],
            "W":[[1.0,0.5]],"b":[0.1],"noise_std":[0.2],"action_low":[-1.0],"action_high":[1.0],
            "noise_scale":0.1,"checkpoint":{"fraction":1.0},"test_vectors":[]}"#;
        let file: PolicyFile = serde_json::from_str(text).unwrap();
        // z = [0.4, (3 - 1)/2] = [0.4, 1]; m = 0.4 + 0.5 + 0.1
        assert!((file.to_mlp().unwrap().mean_action(&[0.4, 3.0])[0] - 1.0).abs() < 1e-6);
    }
}
