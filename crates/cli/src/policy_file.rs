//! Policy files: either the linear format of the shared development data (`W`, `b`, `obs_mean`,
//! `obs_std`, `noise_std`, `action_low`, `action_high`) or an `MlpPolicy` as JSON.

use std::path::Path;

use anyhow::Context;
use ope_core::MlpPolicy;
use serde::Deserialize;

/// A linear policy file as `shared/data/*/policies/*.json` writes it.
#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
struct LinearPolicyFile {
    name: Option<String>,
    obs_mean: Vec<f64>,
    obs_std: Vec<f64>,
    #[serde(rename = "W")]
    w: Vec<Vec<f64>>,
    b: Vec<f64>,
    noise_std: Vec<f64>,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
}

/// A named policy read from a file.
pub struct NamedPolicy {
    pub name: String,
    pub policy: MlpPolicy,
}

pub fn read(path: &Path) -> anyhow::Result<NamedPolicy> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    if value.get("W").is_some() {
        let f: LinearPolicyFile = serde_json::from_value(value).with_context(|| format!("{}: not a linear policy file", path.display()))?;
        let policy = MlpPolicy::linear(f.obs_mean, f.obs_std, f.w, f.b, f.noise_std, f.action_low, f.action_high)
            .with_context(|| format!("{}", path.display()))?;
        Ok(NamedPolicy { name: f.name.unwrap_or(stem), policy })
    } else {
        let policy: MlpPolicy = serde_json::from_value(value).with_context(|| format!("{}: neither a linear policy file nor an MlpPolicy", path.display()))?;
        let policy = MlpPolicy::new(policy.obs_mean, policy.obs_std, policy.layers, policy.output, policy.noise_std, policy.action_low, policy.action_high)
            .with_context(|| format!("{}", path.display()))?;
        Ok(NamedPolicy { name: stem, policy })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_shared_linear_format() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.json");
        std::fs::write(
            &path,
            r#"{"name":"base","obs_mean":[0.0,1.0],"obs_std":[1.0,2.0],"W":[[1.0,0.5]],"b":[0.1],
               "noise_std":[0.2],"action_low":[-1.0],"action_high":[1.0],"role":"target"}"#,
        )
        .unwrap();
        let p = read(&path).unwrap();
        assert_eq!(p.name, "base");
        // z = [(0.4-0)/1, (3-1)/2] = [0.4, 1]; m = 0.4 + 0.5 + 0.1 = 1.0
        assert!((p.policy.mean_action(&[0.4, 3.0])[0] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn rejects_inconsistent_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.json");
        std::fs::write(&path, r#"{"obs_mean":[0.0],"obs_std":[1.0],"W":[[1.0,2.0]],"b":[0.0],"noise_std":[0.1],"action_low":[-1],"action_high":[1]}"#).unwrap();
        assert!(read(&path).is_err());
    }
}
