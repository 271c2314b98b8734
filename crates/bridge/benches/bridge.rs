//! Throughput of the CDSB model: DSM training (examples/s at batch 256 and 512: the fused step
//! with the default rows per diffusion time and with one time per row, and candle autograd), a
//! bridge stage's steps/s (fused and autograd, trajectory caches included), sampling (next states/s at batch 4096) with Euler–Maruyama at the default N
//! and with DPM-Solver++(2M) and SDE-DPM-Solver++(2M) at 15 calls (and the last at batch 200, an
//! ensemble member's share of the rollouts, on one thread and on all), and the achieved GFLOP/s of each beside a plain large
//! f32 matmul's measured in the same run.
//!
//! `cargo bench -p ope-bridge --bench bridge`; `BENCH_THREADS` (default 2) sets the threads of
//! both the sampler and candle's matmuls.

use std::time::Instant;

use candle_core::{Device, Tensor};
use ope_bridge::{train_cdsb, CdsbConfig, CdsbModel, SamplerConfig, SigmaSchedule};
use ope_core::{Checkpoint, ControlFlow, Dataset, TrainingMonitor, TrainingProgress, TransitionModel};
use ope_nn::EpisodeSplit;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

// Hopper-v5 sizes.
const OBS: usize = 11;
const ACT: usize = 3;
const ROWS: usize = 20_000;
const EPISODE: usize = 200;
const BATCH: usize = 4096;
/// An ensemble member's share of 1000 rollouts with 5 members.
const SMALL_BATCH: usize = 200;
const TRAIN_STEPS: u64 = 600;

/// Remembers when each step of the stages whose names start with `stage` was reported.
struct Clock {
    stage: &'static str,
    marks: Vec<(u64, Instant)>,
}

impl Clock {
    fn new(stage: &'static str) -> Self {
        Clock { stage, marks: Vec::new() }
    }

    /// Steps per second between the first and the last mark.
    fn rate(&self) -> f64 {
        let ((s0, t0), (s1, t1)) = (self.marks[0], *self.marks.last().expect("steps were reported"));
        (s1 - s0) as f64 / (t1 - t0).as_secs_f64()
    }
}

impl TrainingMonitor for Clock {
    fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
        if p.stage.starts_with(self.stage) && p.validation_loss.is_none() {
            self.marks.push((p.step, Instant::now()));
        }
        ControlFlow::Continue
    }
    fn checkpoint(&mut self, _: Checkpoint) {}
}

fn dataset() -> Dataset {
    let mut rng = StdRng::seed_from_u64(0);
    let mut normal = move || rng.sample::<f32, _>(StandardNormal);
    let observations: Vec<f32> = (0..ROWS * OBS).map(|_| normal()).collect();
    let actions: Vec<f32> = (0..ROWS * ACT).map(|_| normal()).collect();
    let next_observations = (0..ROWS * OBS)
        .map(|i| {
            let (row, j) = (i / OBS, i % OBS);
            observations[i]
                + 0.1 * actions[row * ACT + j % ACT]
                + 0.05 * (observations[row * OBS + (j + 1) % OBS]).sin()
                + 0.02 * normal()
        })
        .collect();
    let episodes = ROWS / EPISODE;
    Dataset {
        observation_dim: OBS,
        action_dim: ACT,
        observations,
        actions,
        rewards: vec![1.0; ROWS],
        next_observations,
        terminals: vec![false; ROWS],
        truncations: (0..ROWS).map(|i| i % EPISODE == EPISODE - 1).collect(),
        behavior_log_probs: None,
        episode_ids: (0..episodes).map(|e| e.to_string()).collect(),
        episode_offsets: (0..=episodes).map(|e| e * EPISODE).collect(),
    }
}

fn matmul_gflops(m: usize, k: usize, n: usize) -> f64 {
    let a = Tensor::ones((m, k), candle_core::DType::F32, &Device::Cpu).unwrap();
    let b = Tensor::ones((k, n), candle_core::DType::F32, &Device::Cpu).unwrap();
    a.matmul(&b).unwrap();
    let reps = 10;
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(a.matmul(&b).unwrap());
    }
    2.0 * (m * k * n * reps) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// Seconds per `step` of `model` on the rows `obs`, `act`, averaged over `reps` after one warm-up.
fn seconds_per_step(model: &CdsbModel, obs: &[f32], act: &[f32], reps: usize) -> f64 {
    let mut rng = StdRng::seed_from_u64(2);
    model.step(obs, act, &mut rng).unwrap();
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(model.step(obs, act, &mut rng).unwrap());
    }
    t.elapsed().as_secs_f64() / reps as f64
}

/// Trains `TRAIN_STEPS` DSM steps of the default network at `batch` rows; returns the model and
/// the examples/s between the first and the last progress report (set-up and the final
/// validation excluded).
fn train_rate(
    data: &Dataset,
    batch: usize,
    fused: bool,
    rows_per_time: usize,
) -> (ope_bridge::CdsbModel, CdsbConfig, f64) {
    let mut config = CdsbConfig::default();
    config.dsm.steps = TRAIN_STEPS;
    config.dsm.eval_every = TRAIN_STEPS;
    config.dsm.fused = fused;
    config.dsm.rows_per_time = rows_per_time;
    config.optim.batch_size = batch;
    (config.bridge.stages, config.head_training.steps, config.progress_every) = (0, 1, 10);
    let mut clock = Clock::new("dsm");
    let split = EpisodeSplit::new(data.episode_count(), 0.1, 1).expect("split");
    let trained = train_cdsb(&split.select(data), &config, 1, &mut clock, None).expect("training");
    (trained.model, config, clock.rate() * batch as f64)
}

/// Trains one bridge stage at the default batch, cache size and grid after a few DSM steps;
/// returns the stage's optimiser steps per second, its trajectory caches' simulation included.
fn bridge_rate(data: &Dataset, fused: bool) -> f64 {
    let mut config = CdsbConfig::default();
    (config.dsm.steps, config.dsm.eval_every, config.dsm.fused) = (20, 20, fused);
    (config.bridge.stages, config.head_training.steps, config.progress_every) = (1, 1, 10);
    let mut clock = Clock::new("bridge");
    let split = EpisodeSplit::new(data.episode_count(), 0.1, 1).expect("split");
    train_cdsb(&split.select(data), &config, 1, &mut clock, None).expect("training");
    clock.rate()
}

fn main() {
    let threads: usize = std::env::var("BENCH_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    // candle's CPU matmuls run on the global rayon pool, sized from this variable at first use.
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    println!("threads: {threads} (the fused DSM step splits its batch over 2 threads when the machine has 2 cores)");

    let data = dataset();
    let defaults = CdsbConfig::default();
    let (h, blocks, te) = (defaults.network.hidden, defaults.network.blocks, defaults.network.time_embed);
    // Multiply-adds per example of one DSM step: the forward pass, the weight gradients (as
    // many), and the input gradients of every layer but the first two. The time path (the
    // time layer and each block's time projection) runs once per distinct time in the fused
    // step, once per row in autograd.
    let time_path = te * h + blocks * h * h;
    let rest = (2 * OBS + ACT) * h + blocks * 2 * h * h + h * OBS;
    let flops = |rows_per_time: usize| {
        let forward = rest as f64 + time_path as f64 / rows_per_time as f64;
        let backward_inputs = (blocks * 2 * h * h + h * OBS) as f64 + (blocks * h * h) as f64 / rows_per_time as f64;
        2.0 * (2.0 * forward + backward_inputs)
    };
    let shared = defaults.dsm.rows_per_time;
    let mut trained = None;
    for batch in [256, 512] {
        for (fused, rows_per_time) in [(true, shared), (true, 1), (false, shared)] {
            let (model, config, rate) = train_rate(&data, batch, fused, rows_per_time);
            let work = if fused { flops(rows_per_time) } else { flops(1) };
            println!(
                "training (DSM, hidden {h} x {blocks} blocks, batch {batch}, {}, {rows_per_time} rows per time): {rate:.0} examples/s ({:.2} ms/step, {:.1} GFLOP/s)",
                if fused { "fused" } else { "candle autograd" },
                batch as f64 * 1e3 / rate,
                rate * work / 1e9,
            );
            if fused && rows_per_time == shared && batch == defaults.optim.batch_size {
                trained = Some((model, config));
            }
        }
    }
    let (model, config) = trained.expect("the default batch was trained");
    let b = &defaults.bridge;
    for fused in [true, false] {
        let rate = bridge_rate(&data, fused);
        println!(
            "bridge stage ({} steps per direction at batch {}, caches of {} trajectories x {} steps, {}): {rate:.1} steps/s, {:.1} s per stage",
            b.epochs as u64 * b.steps_per_epoch,
            defaults.optim.batch_size,
            b.cache_trajectories,
            defaults.steps,
            if fused { "fused" } else { "candle autograd" },
            2.0 * (b.epochs as u64 * b.steps_per_epoch) as f64 / rate,
        );
    }

    let obs = &data.observations[..BATCH * OBS];
    let act = &data.actions[..BATCH * ACT];
    let (json, weights) = model.to_checkpoint();
    let mut meta: serde_json::Value = serde_json::from_str(&json).expect("model metadata");
    let (h, blocks) = (config.network.hidden, config.network.blocks);
    let mut rates = Vec::new();
    let dpm = SamplerConfig::DpmSolver2M { steps: 15, schedule: SigmaSchedule::default() };
    let dpm_sde = SamplerConfig::DpmSolver2MSde { steps: 15, schedule: SigmaSchedule::default() };
    for (name, sampler) in
        [("Euler–Maruyama", SamplerConfig::EulerMaruyama), ("DPM-Solver++(2M)", dpm), ("SDE-DPM-Solver++(2M)", dpm_sde)]
    {
        meta["config"]["sampler"] = serde_json::to_value(sampler).expect("sampler config");
        let model = CdsbModel::from_checkpoint(&meta.to_string(), &weights).expect("model").with_threads(threads);
        let n = model.sampler().network_calls();
        let secs = seconds_per_step(&model, obs, act, 3);
        // Multiply-adds per row: input y part and output layer per call, 2 h×h layers per block
        // per call, and the condition part once.
        let per_row = n * (2 * OBS * h + blocks * 2 * h * h) + (OBS + ACT) * h;
        let gflops = 2.0 * (per_row * BATCH) as f64 / secs / 1e9;
        println!(
            "sampling, {name} sampler {sampler:?} (batch {BATCH}, {n} network calls): {:.0} next states/s ({:.0} ms per step call, {gflops:.1} GFLOP/s)",
            BATCH as f64 / secs,
            secs * 1e3
        );
        rates.push(BATCH as f64 / secs);
    }
    println!(
        "DPM-Solver++(2M) and SDE-DPM-Solver++(2M) against Euler–Maruyama (N = {}): {:.2}x and {:.2}x the next states/s",
        config.steps,
        rates[1] / rates[0],
        rates[2] / rates[0]
    );
    // A member of a 5-member ensemble samples 200 of the 1000 rollouts a step: the batch is cut
    // into several chunks so that every thread has rows to work on.
    meta["config"]["sampler"] = serde_json::to_value(dpm_sde).expect("sampler config");
    let mut small_rates = Vec::new();
    for small_threads in [1, threads] {
        let model = CdsbModel::from_checkpoint(&meta.to_string(), &weights).expect("model").with_threads(small_threads);
        let (obs, act) = (&obs[..SMALL_BATCH * OBS], &act[..SMALL_BATCH * ACT]);
        let rate = SMALL_BATCH as f64 / seconds_per_step(&model, obs, act, 20);
        println!(
            "sampling, SDE-DPM-Solver++(2M) (batch {SMALL_BATCH}, {small_threads} threads): {rate:.0} next states/s"
        );
        small_rates.push(rate);
    }
    println!(
        "batch {SMALL_BATCH}: {threads} threads give {:.2}x one thread's next states/s",
        small_rates[1] / small_rates[0]
    );
    let plain = matmul_gflops(2048, 1024, 1024);
    let layer = matmul_gflops(4096, 256, 256);
    println!("plain f32 matmul 2048x1024x1024: {plain:.1} GFLOP/s (4096x256x256: {layer:.1})");
}
