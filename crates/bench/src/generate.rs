//! `bench-ope generate`: task folders in the shared-data format from the reference environments,
//! for CI and as the recipe for more data.

use std::{
    collections::BTreeMap,
    fs,
    io::BufWriter,
    path::{Path, PathBuf},
};

use ope_client::LinearPolicyFile;
use ope_envs::{BimodalWalk, Environment, LinearGaussian, LinearPolicy, Pendulum};
use serde::{Deserialize, Serialize};

use crate::{gamma_key, task::primary_horizon, BenchError, GroundTruth, PolicyTruth, TruthValue};

/// The reference environments a task can be generated from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum EnvKind {
    /// gymnasium's Pendulum-v1, step for step (Monte Carlo ground truth).
    Pendulum,
    /// The demo linear-Gaussian system (closed-form ground truth).
    LinearGaussian,
    /// A walk with two-point transitions, where a Gaussian model is wrong (Monte Carlo ground truth).
    Bimodal,
}

/// How to generate a task.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateSettings {
    /// The environment.
    pub env: EnvKind,
    /// Logged episodes of the behaviour policy.
    pub episodes: usize,
    /// On-policy episodes per Monte Carlo true value.
    pub truth_episodes: usize,
    /// Seed of the logged data; the ground truth uses `seed + 1_000_000`.
    pub seed: u64,
}

/// Discounts with true values, as in the shared data.
const GAMMAS: [f64; 2] = [1.0, 0.99];

/// Bounds written for the unbounded linear-Gaussian system: JSON has no infinity, and actions of
/// the demo policies never come near them, so the closed form still holds.
const FAR_BOUND: f64 = 1000.0;

/// One policy of a task: its file and, for the linear-Gaussian system, its closed-form parameters.
struct Spec {
    file: LinearPolicyFile,
    linear: Option<LinearPolicy>,
}

#[allow(clippy::too_many_arguments)]
fn policy(
    env_id: &str,
    name: &str,
    role: &str,
    description: &str,
    w: Vec<Vec<f64>>,
    b: Vec<f64>,
    noise: Vec<f64>,
    low: Vec<f64>,
    high: Vec<f64>,
) -> LinearPolicyFile {
    let n = w.first().map_or(0, Vec::len);
    let scales: Vec<f64> = low.iter().zip(&high).zip(&noise).map(|((l, h), s)| s / ((h - l) / 2.0)).collect();
    // The shared format states one scale for all coordinates.
    let noise_scale = scales.first().copied().filter(|s| scales.iter().all(|x| x == s));
    LinearPolicyFile {
        task: env_id.to_string(),
        env_id: env_id.to_string(),
        name: name.to_string(),
        role: role.to_string(),
        description: description.to_string(),
        formula: "a = clip(W (s - obs_mean) / obs_std + b + noise_std * eps, action_low, action_high)".into(),
        obs_mean: vec![0.0; n],
        obs_std: vec![1.0; n],
        w,
        b,
        noise_std: noise,
        action_low: low,
        action_high: high,
        noise_scale,
    }
}

/// Pendulum: a PD-style controller `u = -4 sin θ - θ̇` (gain 1), scaled and with several noise levels.
fn pendulum_specs() -> Vec<Spec> {
    let pd = |f: f64| vec![vec![0.0, -4.0 * f, -f]];
    let mk = |name: &str, role: &str, description: &str, w, noise: f64| Spec {
        file: policy("Pendulum-v1", name, role, description, w, vec![0.0], vec![noise], vec![-2.0], vec![2.0]),
        linear: None,
    };
    let mut specs = vec![mk("behavior", "behavior", "PD controller, gain 1, noise 0.4", pd(1.0), 0.4)];
    for f in [0.0, 0.5, 1.0, 2.0] {
        specs.push(mk(
            &format!("gain{f:.1}_noise0.2"),
            "target",
            &format!("PD controller, gain {f}, noise 0.2"),
            pd(f),
            0.2,
        ));
    }
    for noise in [0.6, 1.0] {
        specs.push(mk(
            &format!("gain1.0_noise{noise:.1}"),
            "target",
            &format!("PD controller, gain 1, noise {noise}"),
            pd(1.0),
            noise,
        ));
    }
    specs.push(mk("reversed_noise0.2", "target", "PD controller with the sign reversed, noise 0.2", pd(-1.0), 0.2));
    specs.push(mk("damping_noise0.2", "target", "damping only, u = -θ̇, noise 0.2", vec![vec![0.0, 0.0, -1.0]], 0.2));
    specs
}

/// Linear-Gaussian: the demo's behaviour and targets plus scaled gains and a noisier controller.
fn linear_gaussian_specs() -> Vec<Spec> {
    let demo = LinearGaussian::demo_policies();
    let lin = |k: [f64; 2], offset: f64, sd: f64| LinearPolicy {
        gain: vec![k.to_vec()],
        offset: vec![offset],
        noise_std: vec![sd],
    };
    let mut all: Vec<(String, &str, LinearPolicy)> = vec![("behavior".into(), "behavior", demo.behavior)];
    all.extend(demo.targets.into_iter().map(|(n, p)| (n.to_string(), "target", p)));
    all.push(("gain0.5".into(), "target", lin([-0.1, -0.2], 0.0, 0.2)));
    all.push(("gain1.5".into(), "target", lin([-0.3, -0.6], 0.0, 0.2)));
    all.push(("gain3.0".into(), "target", lin([-0.6, -1.2], 0.0, 0.2)));
    all.push(("noisy".into(), "target", lin([-0.4, -0.8], 0.0, 0.8)));
    all.into_iter()
        .map(|(name, role, p)| {
            let description =
                format!("a = K s + k + σ ε with K = {:?}, k = {:?}, σ = {:?}", p.gain, p.offset, p.noise_std);
            let file = policy(
                "linear-gaussian",
                &name,
                role,
                &description,
                p.gain.clone(),
                p.offset.clone(),
                p.noise_std.clone(),
                vec![-FAR_BOUND],
                vec![FAR_BOUND],
            );
            Spec { file, linear: Some(p) }
        })
        .collect()
}

/// Bimodal walk: `a = k s + b` for several gains `k` and offsets.
fn bimodal_specs() -> Vec<Spec> {
    let mk = |name: String, role: &str, k: f64, b: f64, noise: f64| Spec {
        file: policy(
            "bimodal-walk",
            &name,
            role,
            &format!("a = {k} s + {b} + {noise} ε"),
            vec![vec![k]],
            vec![b],
            vec![noise],
            vec![-2.0],
            vec![2.0],
        ),
        linear: None,
    };
    let mut specs = vec![mk("behavior".into(), "behavior", -0.5, 0.0, 0.4)];
    for k in [-1.0, -0.75, -0.5, -0.25, 0.0] {
        specs.push(mk(format!("gain{k:.2}_noise0.2"), "target", k, 0.0, 0.2));
    }
    specs.push(mk("gain-0.50_offset0.5".into(), "target", -0.5, 0.5, 0.2));
    specs.push(mk("gain-1.00_noise0.6".into(), "target", -1.0, 0.0, 0.6));
    specs
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), BenchError> {
    let text = serde_json::to_string_pretty(value).map_err(BenchError::json(path))?;
    fs::write(path, text).map_err(BenchError::io(path))
}

/// Horizons with true values: 50, 100, 200 and the time limit, those within the time limit.
fn horizons(time_limit: usize) -> Vec<usize> {
    let mut h: Vec<usize> =
        [50, 100, 200, time_limit, primary_horizon(time_limit)].into_iter().filter(|&h| h <= time_limit).collect();
    h.sort_unstable();
    h.dedup();
    h
}

fn generate_with<E: Environment>(
    env: &E,
    env_id: &str,
    specs: Vec<Spec>,
    exact: Option<&LinearGaussian>,
    settings: &GenerateSettings,
    out: &Path,
) -> Result<GroundTruth, BenchError> {
    let policy_dir = out.join("policies");
    fs::create_dir_all(&policy_dir).map_err(BenchError::io(&policy_dir))?;
    let behavior = specs.iter().find(|s| s.file.role == "behavior").expect("every spec list has a behaviour policy");
    let mut behavior_policy = behavior
        .file
        .to_mlp()
        .map_err(|source| BenchError::Policy { path: policy_dir.join("behavior.json"), source })?;
    let dataset = ope_envs::generate_dataset(env, &mut behavior_policy, settings.episodes, settings.seed)?;

    let seeds = serde_json::json!({"dataset": settings.seed, "ground_truth": settings.seed + 1_000_000});
    let metadata = BTreeMap::from([
        ("name".to_string(), env_id.to_string()),
        ("env_id".to_string(), env_id.to_string()),
        ("observation_dim".to_string(), env.observation_dim().to_string()),
        ("action_dim".to_string(), env.action_dim().to_string()),
        ("episodes".to_string(), settings.episodes.to_string()),
        ("steps".to_string(), dataset.len().to_string()),
        ("time_limit".to_string(), env.time_limit().to_string()),
        ("behavior_policy".to_string(), "behavior".to_string()),
        ("behavior_log_prob".to_string(), "censored Gaussian log-density of the executed action".to_string()),
        ("source".to_string(), "bench-ope generate (ope-envs reference environments)".to_string()),
        ("seeds".to_string(), seeds.to_string()),
    ]);
    let mcap = out.join("dataset.mcap");
    let file = fs::File::create(&mcap).map_err(BenchError::io(&mcap))?;
    ope_ingest::write_mcap(&dataset, &metadata, BufWriter::new(file))?;

    let time_limit = env.time_limit();
    let mut policies = BTreeMap::new();
    for spec in &specs {
        let path = policy_dir.join(format!("{}.json", spec.file.name));
        write_json(&path, &spec.file)?;
        let mut mlp = spec.file.to_mlp().map_err(|source| BenchError::Policy { path: path.clone(), source })?;
        let mut values = BTreeMap::new();
        for h in horizons(time_limit) {
            let mut by_gamma = BTreeMap::new();
            for gamma in GAMMAS {
                let value = match (exact, &spec.linear) {
                    (Some(system), Some(p)) => {
                        TruthValue { mean: system.exact_value(p, h, gamma)?, se: 0.0, n_episodes: 0 }
                    }
                    _ => {
                        let (mean, se) = ope_envs::monte_carlo_value(
                            env,
                            &mut mlp,
                            settings.truth_episodes,
                            h,
                            gamma,
                            settings.seed + 1_000_000,
                        )?;
                        TruthValue { mean, se, n_episodes: settings.truth_episodes as u64 }
                    }
                };
                by_gamma.insert(gamma_key(gamma), value);
            }
            values.insert(h.to_string(), by_gamma);
        }
        policies.insert(
            spec.file.name.clone(),
            PolicyTruth { role: spec.file.role.clone(), description: spec.file.description.clone(), values },
        );
    }
    let protocol = if exact.is_some() {
        "closed form: exact propagation of the state mean and covariance (LinearGaussian::exact_value); se = 0"
            .to_string()
    } else {
        format!("Monte Carlo: {} on-policy episodes per value (ope_envs::monte_carlo_value, seed {}); se = sample std / sqrt(n)", settings.truth_episodes, settings.seed + 1_000_000)
    };
    let truth = GroundTruth {
        task: env_id.to_string(),
        env_id: env_id.to_string(),
        time_limit,
        protocol,
        horizons: horizons(time_limit),
        gammas: GAMMAS.to_vec(),
        policies,
    };
    write_json(&out.join("ground_truth.json"), &truth)?;
    Ok(truth)
}

/// Writes a task folder (`dataset.mcap`, `policies/*.json`, `ground_truth.json`) into `out` and
/// returns its ground truth.
pub fn generate_task(out: &Path, settings: &GenerateSettings) -> Result<GroundTruth, BenchError> {
    fs::create_dir_all(out).map_err(BenchError::io(PathBuf::from(out)))?;
    match settings.env {
        EnvKind::Pendulum => generate_with(&Pendulum, "Pendulum-v1", pendulum_specs(), None, settings, out),
        EnvKind::LinearGaussian => {
            let system = LinearGaussian::demo();
            generate_with(&system, "linear-gaussian", linear_gaussian_specs(), Some(&system), settings, out)
        }
        EnvKind::Bimodal => {
            generate_with(&BimodalWalk::default(), "bimodal-walk", bimodal_specs(), None, settings, out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::load_task;

    #[test]
    fn generated_tasks_load_back() {
        for env in [EnvKind::LinearGaussian, EnvKind::Bimodal] {
            let dir = tempfile::tempdir().unwrap();
            let settings = GenerateSettings { env, episodes: 3, truth_episodes: 20, seed: 5 };
            let truth = generate_task(dir.path(), &settings).unwrap();
            let task = load_task(dir.path()).unwrap();
            assert!(task.targets.len() >= 5, "{env:?}");
            assert_eq!(truth.horizons, [50]);
            let bytes = fs::read(&task.dataset).unwrap();
            let read = ope_ingest::read_mcap(&bytes, Default::default()).unwrap();
            assert_eq!(read.dataset.episode_count(), 3);
            assert!(read.dataset.behavior_log_probs.is_some());
        }
    }

    #[test]
    fn linear_gaussian_truth_is_the_closed_form() {
        let dir = tempfile::tempdir().unwrap();
        let settings = GenerateSettings { env: EnvKind::LinearGaussian, episodes: 2, truth_episodes: 2, seed: 0 };
        let truth = generate_task(dir.path(), &settings).unwrap();
        let strong = &LinearGaussian::demo_policies().targets[0].1;
        let exact = LinearGaussian::demo().exact_value(strong, 50, 0.99).unwrap();
        assert_eq!(truth.policies["strong"].value(50, 0.99).unwrap().mean, exact);
    }
}
