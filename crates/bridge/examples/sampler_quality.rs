//! Sample quality against network calls on real data: the validation energy score of next states
//! drawn by each sampler from one trained model.
//!
//! ```sh
//! cargo run --release -p ope-bridge --example sampler_quality -- DATASET.mcap MODEL_DIR [ROWS [DSM_STEPS]]
//! ```
//!
//! Trains a model at the defaults (`DSM_STEPS` DSM steps when given) with no bridge stages (DSM only: the samplers differ only in
//! how they use the backward network) on the service's default split (10% of the episodes held
//! out, seed 0) unless `MODEL_DIR` already holds one (`model.json`, `weights.safetensors`), then
//! draws 8 next states for each of `ROWS` (default 2048) evenly spaced validation transitions
//! with every sampler and prints the energy score of the standardised residuals
//! (`crates/bridge/README.md`, "Sampler"). Every sampler sees the same conditions; the score's
//! own noise shows in the repeated Euler–Maruyama row.

use std::path::Path;
use std::time::Instant;

use ope_bridge::{energy_score, train_cdsb, CdsbConfig, CdsbModel, SamplerConfig, SigmaSchedule};
use ope_core::{Checkpoint, ControlFlow, TrainingMonitor, TrainingProgress, TransitionModel};
use ope_ingest::{read_mcap, McapLimits};
use ope_nn::{column_moments, EpisodeSplit};
use rand::rngs::StdRng;
use rand::SeedableRng;

const SAMPLES: usize = 8;

/// Prints a line every 1000 steps of training.
struct Log(Instant);

impl TrainingMonitor for Log {
    fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
        if p.step.is_multiple_of(1000) || p.validation_loss.is_some() {
            eprintln!(
                "{:7.1} s  {} step {} loss {:?} val {:?}",
                self.0.elapsed().as_secs_f64(),
                p.stage,
                p.step,
                p.train_loss,
                p.validation_loss
            );
        }
        ControlFlow::Continue
    }
    fn checkpoint(&mut self, _: Checkpoint) {}
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, mcap, dir, rest @ ..] = args.as_slice() else {
        return Err("usage: sampler_quality DATASET.mcap MODEL_DIR [ROWS [DSM_STEPS]]".into());
    };
    let rows: usize = rest.first().map(|r| r.parse()).transpose()?.unwrap_or(2048);
    let dsm_steps: Option<u64> = rest.get(1).map(|r| r.parse()).transpose()?;
    let data = read_mcap(&std::fs::read(mcap)?, McapLimits::default())?.dataset;
    let split = EpisodeSplit::new(data.episode_count(), 0.1, 0)?;
    let selected = split.select(&data);

    let (json_path, weights_path) = (Path::new(dir).join("model.json"), Path::new(dir).join("weights.safetensors"));
    let (json, weights) = if json_path.exists() {
        (std::fs::read_to_string(&json_path)?, std::fs::read(&weights_path)?)
    } else {
        let mut config = CdsbConfig::default();
        config.bridge.stages = 0;
        config.dsm.steps = dsm_steps.unwrap_or(config.dsm.steps);
        let start = Instant::now();
        let trained = train_cdsb(&selected, &config, 0, &mut Log(start), None)?;
        eprintln!("trained in {:.0} s: {}", start.elapsed().as_secs_f64(), trained.metrics);
        let (json, weights) = trained.model.to_checkpoint();
        std::fs::create_dir_all(dir)?;
        std::fs::write(&json_path, &json)?;
        std::fs::write(&weights_path, &weights)?;
        (json, weights)
    };

    // Validation conditions, each repeated SAMPLES times, and their standardised residuals.
    let (train, val) = (&selected.train, &selected.validation);
    let (od, ad) = (data.observation_dim, data.action_dim);
    let residual = |d: &ope_core::Dataset, i: usize, j: usize| d.next_observation(i)[j] - d.observation(i)[j];
    let (mean, std) = column_moments(od, train.len(), |i, j| residual(train, i, j));
    let picked: Vec<usize> = (0..rows.min(val.len())).map(|k| k * val.len() / rows.min(val.len())).collect();
    let (mut obs, mut act, mut targets) = (Vec::new(), Vec::new(), Vec::new());
    for &i in &picked {
        for _ in 0..SAMPLES {
            obs.extend_from_slice(val.observation(i));
            act.extend_from_slice(val.action(i));
        }
        targets.extend((0..od).map(|j| (residual(val, i, j) - mean[j]) / std[j]));
    }
    println!("{} validation transitions × {SAMPLES} samples, {od}-dim states, {ad}-dim actions", picked.len());
    println!("| sampler | network calls | energy score | s per step call | next states/s |");
    println!("|---|---|---|---|---|");

    let (karras, log_uniform) = (SigmaSchedule::Karras, SigmaSchedule::LogUniform);
    let dpm = |steps, schedule| SamplerConfig::DpmSolver2M { steps, schedule };
    let dpm_sde = |steps, schedule| SamplerConfig::DpmSolver2MSde { steps, schedule };
    let em = SamplerConfig::EulerMaruyama;
    // (name, Euler–Maruyama grid N, sampler, rng seed)
    let mut runs: Vec<(&str, usize, SamplerConfig, u64)> = vec![
        ("Euler–Maruyama", 20, em, 1),
        ("Euler–Maruyama", 50, em, 1),
        ("Euler–Maruyama, another seed", 50, em, 2),
        ("Euler–Maruyama", 100, em, 1),
    ];
    for steps in [10, 15] {
        runs.push(("DPM-Solver++(2M), log-uniform", 50, dpm(steps, log_uniform), 1));
    }
    for steps in [5, 8, 10, 15, 20, 30] {
        runs.push(("SDE-DPM-Solver++(2M), log-uniform", 50, dpm_sde(steps, log_uniform), 1));
    }
    runs.push(("SDE-DPM-Solver++(2M), log-uniform, another seed", 50, dpm_sde(15, log_uniform), 2));
    for steps in [10, 15] {
        runs.push(("SDE-DPM-Solver++(2M), Karras", 50, dpm_sde(steps, karras), 1));
    }

    let mut meta: serde_json::Value = serde_json::from_str(&json)?;
    for (name, grid, sampler, seed) in runs {
        meta["config"]["steps"] = grid.into();
        meta["config"]["sampler"] = serde_json::to_value(sampler)?;
        let model = CdsbModel::from_checkpoint(&meta.to_string(), &weights)?.with_threads(2);
        let calls = model.sampler().network_calls();
        let start = Instant::now();
        let out = model.step(&obs, &act, &mut StdRng::seed_from_u64(seed))?;
        let secs = start.elapsed().as_secs_f64();
        let mut samples = Vec::with_capacity(obs.len());
        for (next, s) in out.next_observations.chunks_exact(od).zip(obs.chunks_exact(od)) {
            samples.extend((0..od).map(|j| (next[j] - s[j] - mean[j]) / std[j]));
        }
        let score = energy_score(&samples, &targets, od, SAMPLES);
        println!("| {name} | {calls} | {score:.4} | {secs:.2} | {:.0} |", obs.len() as f64 / od as f64 / secs);
    }
    Ok(())
}
