//! Task folders in the shared-data format: `dataset.mcap`, `policies/*.json`, `ground_truth.json`.

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

use ope_client::LinearPolicyFile;
use ope_core::MlpPolicy;
use serde::{Deserialize, Serialize};

use crate::BenchError;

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
    pub file: LinearPolicyFile,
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
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string());
    let bad = |message: String| BenchError::Task { task: name.clone(), message };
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
        let file: LinearPolicyFile = read_json(&path)?;
        if file.role.is_empty() {
            return Err(bad(format!("{} has no role (behavior or target)", path.display())));
        }
        if file.role != "target" {
            continue;
        }
        let policy = file.to_mlp().map_err(|source| BenchError::Policy { path: path.clone(), source })?;
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        targets.push(TaskPolicy { name: stem, file, policy });
    }
    if targets.len() < 2 {
        return Err(bad(format!("{} target policies; scoring needs at least two", targets.len())));
    }
    let h = primary_horizon(truth.time_limit);
    for t in &targets {
        let value = truth.policies.get(&t.name).and_then(|p| p.value(h, 1.0));
        if value.is_none() {
            return Err(bad(format!("ground_truth.json has no value of {} at H = {h}, γ = 1", t.name)));
        }
    }
    Ok(Task { name, dataset, targets, truth })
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
}
