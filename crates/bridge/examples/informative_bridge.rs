//! The bridge stages on a short, informative reference, against DSM only: a synthetic transition
//! whose answer is known (`crates/bridge/README.md`, "The bridge on a short reference").
//!
//! ```sh
//! cargo run --release -p ope-bridge --example informative_bridge -- SIGMA_MAX STAGES BRIDGE_LR SAMPLER_STEPS
//! ```
//!
//! `s' = s + 2 s² − 2/3 + 0.3 a + 0.05 ε` with `s, a ~ U(−1, 1)`. With `SIGMA_MAX` > 0 the model
//! diffuses around the linear reference (which misses the `2 s²` term) on a VE SDE from σ 0.01 to
//! `SIGMA_MAX`, far below the whitened targets' spread, so that the noised data never reaches the
//! prior; `SIGMA_MAX` = 0 is the default recipe instead (the residual itself, σmax from the data).
//! Trains a 64 × 2 network (2000 DSM steps, then `STAGES` bridge stages at `BRIDGE_LR`), samples
//! with SDE-DPM-Solver++(2M) at `SAMPLER_STEPS`, and prints the validation energy score of every
//! stage and the sampled mean and std of `s'` at five conditions against the truth.

use ope_bridge::{train_cdsb, CdsbConfig, HeadConfig, ReferenceMean, ResidualMlpConfig, SdeConfig, VeSde};
use ope_core::{Checkpoint, ControlFlow, Dataset, TrainingMonitor, TrainingProgress, TransitionModel};
use ope_nn::EpisodeSplit;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

const NOISE: f64 = 0.05;
const SAMPLES: usize = 2000;

struct Quiet;

impl TrainingMonitor for Quiet {
    fn progress(&mut self, _: &TrainingProgress) -> ControlFlow {
        ControlFlow::Continue
    }
    fn checkpoint(&mut self, _: Checkpoint) {}
}

fn mean_next_state(s: f64, a: f64) -> f64 {
    s + 2.0 * s * s - 2.0 / 3.0 + 0.3 * a
}

/// 40 episodes of 100 i.i.d. steps.
fn dataset() -> Dataset {
    let (episodes, len) = (40, 100);
    let n = episodes * len;
    let mut rng = StdRng::seed_from_u64(1);
    let (mut s, mut a, mut next) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let (si, ai) = (rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0));
        let noise: f64 = rng.sample(StandardNormal);
        s.push(si);
        a.push(ai);
        next.push((mean_next_state(si as f64, ai as f64) + NOISE * noise) as f32);
    }
    Dataset {
        observation_dim: 1,
        action_dim: 1,
        rewards: vec![0.0; n],
        observations: s,
        actions: a,
        next_observations: next,
        terminals: vec![false; n],
        truncations: (0..n).map(|i| i % len == len - 1).collect(),
        behavior_log_probs: None,
        episode_ids: (0..episodes).map(|e| format!("e{e}")).collect(),
        episode_offsets: (0..=episodes).map(|e| e * len).collect(),
    }
}

fn arg<T: std::str::FromStr>(args: &[String], i: usize, name: &str) -> T {
    args.get(i).and_then(|v| v.parse().ok()).unwrap_or_else(|| {
        eprintln!("usage: informative_bridge SIGMA_MAX STAGES BRIDGE_LR SAMPLER_STEPS (could not read {name})");
        std::process::exit(2)
    })
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sigma_max: f64 = arg(&args, 1, "SIGMA_MAX");
    let stages: usize = arg(&args, 2, "STAGES");
    let bridge_lr: f64 = arg(&args, 3, "BRIDGE_LR");
    let sampler_steps: usize = arg(&args, 4, "SAMPLER_STEPS");

    let mut c = CdsbConfig::default();
    if sigma_max > 0.0 {
        c.sde = SdeConfig::Ve(VeSde { sigma_min: 0.01, sigma_max });
        c.sigma_max_from_data = false;
        c.reference = ReferenceMean::Linear;
    }
    c.sampler = c.sampler.with_steps(sampler_steps);
    c.network = ResidualMlpConfig { hidden: 64, blocks: 2, time_embed: 16, ..Default::default() };
    c.heads = HeadConfig { hidden: 32, layers: 2, use_next_state: true };
    c.steps = 30;
    (c.dsm.steps, c.dsm.lr, c.dsm.eval_every) = (2000, 2e-3, 250);
    c.optim.adamw.ema_decay = 0.995;
    (c.bridge.stages, c.bridge.lr, c.bridge.epochs, c.bridge.steps_per_epoch) = (stages, bridge_lr, 2, 200);
    (c.bridge.cache_trajectories, c.bridge.keep_best) = (1024, false);
    (c.head_training.steps, c.metric.rows, c.checkpoint_every) = (200, 512, 0);

    let d = dataset();
    let split = EpisodeSplit::new(d.episode_count(), 0.2, 11).expect("a valid split");
    let trained = train_cdsb(&split.select(&d), &c, 11, &mut Quiet, None).expect("training succeeds");
    println!("reference SDE {:?}", trained.model.config().sde);
    for stage in trained.metrics["stages"].as_array().into_iter().flatten() {
        println!(
            "stage {} validation energy score {:.4}",
            stage["stage"],
            stage["energy_score"].as_f64().unwrap_or(f64::NAN)
        );
    }
    let mut rng = StdRng::seed_from_u64(5);
    let conditions = [(-0.8, 0.0), (-0.3, 0.5), (0.0, 0.0), (0.4, -0.5), (0.9, 0.3)];
    let (mut bias, mut ratio) = (0.0, 0.0);
    for &(s, a) in &conditions {
        let next = trained
            .model
            .step(&[s as f32; SAMPLES], &[a as f32; SAMPLES], &mut rng)
            .expect("sampling succeeds")
            .next_observations;
        let mean = next.iter().map(|&v| v as f64).sum::<f64>() / SAMPLES as f64;
        let std = (next.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / SAMPLES as f64).sqrt();
        let want = mean_next_state(s, a);
        println!("s {s:5.2} a {a:5.2}: mean {mean:.4} (true {want:.4}), std {std:.4} (true {NOISE})");
        bias += (mean - want).abs() / conditions.len() as f64;
        ratio += std / NOISE / conditions.len() as f64;
    }
    println!("mean |bias| {bias:.4}, mean std / true std {ratio:.3}");
}
