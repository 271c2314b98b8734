//! Throughput of the Gaussian baseline with the default 4×256 configuration on a Hopper-sized
//! problem (11-D observations, 3-D actions): training examples/s and sampled transitions/s of a
//! 1000 × 200 evaluation.
//!
//! `cargo bench -p ope-gaussian --bench gaussian`; `BENCH_TRAIN_STEPS` (default 500) sets the
//! number of timed training steps, `RAYON_NUM_THREADS` the matmul threads. The calibration line
//! says how busy the machine was: figures scale roughly with it.

use std::time::Instant;

use ope_core::{Checkpoint, ControlFlow, Dataset, MlpPolicy, TrainingMonitor, TrainingProgress, TransitionModel};
use ope_estimators::{evaluate, RolloutConfig};
use ope_gaussian::{train_gaussian, GaussianConfig};
use ope_nn::EpisodeSplit;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

const OBS: usize = 11;
const ACT: usize = 3;
const EPISODES: usize = 100;
const EPISODE_LEN: usize = 1000;
const ROLLOUTS: u64 = 1000;
const HORIZON: u32 = 200;

struct Quiet;
impl TrainingMonitor for Quiet {
    fn progress(&mut self, _: &TrainingProgress) -> ControlFlow {
        ControlFlow::Continue
    }
    fn checkpoint(&mut self, _: Checkpoint) {}
}

/// A stable random linear system `s' = 0.9 s + 0.1 M a + 0.05 w`, `r = mean(s)`.
fn dataset() -> Dataset {
    let mut rng = StdRng::seed_from_u64(0);
    let m: Vec<f32> = (0..OBS * ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
    let n = EPISODES * EPISODE_LEN;
    let mut d = Dataset {
        observation_dim: OBS,
        action_dim: ACT,
        observations: Vec::with_capacity(n * OBS),
        actions: Vec::with_capacity(n * ACT),
        rewards: Vec::with_capacity(n),
        next_observations: Vec::with_capacity(n * OBS),
        terminals: vec![false; n],
        truncations: vec![false; n],
        behavior_log_probs: None,
        episode_ids: (0..EPISODES).map(|e| e.to_string()).collect(),
        episode_offsets: (0..=EPISODES).map(|e| e * EPISODE_LEN).collect(),
    };
    for e in 0..EPISODES {
        let mut s = vec![0.0f32; OBS];
        for _ in 0..EPISODE_LEN {
            let a: Vec<f32> = (0..ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
            let next: Vec<f32> = (0..OBS)
                .map(|i| {
                    let drive: f32 = (0..ACT).map(|j| m[i * ACT + j] * a[j]).sum();
                    let w: f32 = StandardNormal.sample(&mut rng);
                    0.9 * s[i] + 0.1 * drive + 0.05 * w
                })
                .collect();
            d.observations.extend_from_slice(&s);
            d.actions.extend_from_slice(&a);
            d.rewards.push(s.iter().sum::<f32>() / OBS as f32);
            d.next_observations.extend_from_slice(&next);
            s = next;
        }
        d.truncations[(e + 1) * EPISODE_LEN - 1] = true;
    }
    d
}

/// Single-thread GFLOP/s of a 4096×256·256×256 f32 gemm, to tell a slow build from a busy machine
/// (`docs/build.md#matrix-multiply-speed`: 155 on an idle core of the development machine).
fn calibration_gflops() -> f64 {
    let (m, k, n, reps) = (4096, 256, 256, 20);
    let (a, b) = (vec![0.5f32; m * k], vec![0.25f32; k * n]);
    let mut c = vec![0.0f32; m * n];
    let start = Instant::now();
    for _ in 0..reps {
        // SAFETY: row-major buffers of the stated sizes, alive for the call.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                1,
                n as isize,
                0.0f32,
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
    2.0 * (m * k * n * reps) as f64 / start.elapsed().as_secs_f64() / 1e9
}

fn main() {
    let steps: u64 = std::env::var("BENCH_TRAIN_STEPS").ok().and_then(|v| v.parse().ok()).unwrap_or(500);
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into());
    let data = dataset();
    let config = GaussianConfig { steps, eval_every: steps, checkpoint_every: steps, ..Default::default() };
    println!("config: hidden {:?}, batch {}, RAYON_NUM_THREADS={threads}", config.hidden_sizes, config.batch_size);
    println!("calibration: 4096x256x256 gemm, one thread: {:.0} GFLOP/s (idle reference 155)", calibration_gflops());

    let start = Instant::now();
    let split = EpisodeSplit::new(data.episode_count(), 0.0, 0).expect("split");
    let trained = train_gaussian(&split.select(&data), &config, 0, &mut Quiet, None).expect("training");
    let train_s = start.elapsed().as_secs_f64();
    let examples = steps as f64 * config.batch_size as f64;
    println!(
        "training: {steps} steps in {train_s:.2} s = {:.0} examples/s ({:.1} s per 10k steps)",
        examples / train_s,
        train_s / steps as f64 * 1e4
    );

    // The model alone at batch 1000.
    let obs: Vec<f32> = data.observations[..1000 * OBS].to_vec();
    let act: Vec<f32> = data.actions[..1000 * ACT].to_vec();
    let mut rng = StdRng::seed_from_u64(1);
    let calls = 200;
    let start = Instant::now();
    for _ in 0..calls {
        trained.model.step(&obs, &act, &mut rng).expect("step");
    }
    let step_s = start.elapsed().as_secs_f64();
    println!(
        "model.step at batch 1000: {:.2} ms per call = {:.0} transitions/s",
        step_s / calls as f64 * 1e3,
        1000.0 * calls as f64 / step_s
    );

    // A full evaluation: linear policy with exploration noise, no termination learned.
    let mut policy = MlpPolicy::linear(
        vec![0.0; OBS],
        vec![1.0; OBS],
        vec![vec![0.1; OBS]; ACT],
        vec![0.0; ACT],
        vec![0.1; ACT],
        vec![-1.0; ACT],
        vec![1.0; ACT],
    )
    .expect("policy");
    let rollout =
        RolloutConfig { horizon: HORIZON, gamma: 0.99, rollouts: ROLLOUTS, batch_size: 1000, ..Default::default() };
    let est =
        evaluate(&trained.model, &mut policy, &data.start_observations(), &rollout, &mut |_| ControlFlow::Continue)
            .expect("evaluation");
    let transitions = est.mean_episode_length * ROLLOUTS as f64;
    println!(
        "evaluation {ROLLOUTS} x {HORIZON}: {:.3} s = {:.0} transitions/s (mean length {:.1}, value {:.3} ± {:.3})",
        est.wall_time_s,
        transitions / est.wall_time_s,
        est.mean_episode_length,
        est.value,
        est.standard_error
    );
}
