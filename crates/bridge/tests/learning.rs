//! End-to-end tests: the model learns transitions whose answer is known, its checkpoints
//! round-trip bit for bit, and training cancels and resumes through the monitor.
// Configs are built by overriding a few fields of the defaults, which reads clearer than a literal.
#![allow(clippy::field_reassign_with_default)]

use ope_bridge::{
    train_cdsb, CdsbConfig, CdsbModel, HeadConfig, NetworkKind, ReferenceMean, ResidualMlpConfig, SdeConfig,
    TrainedCdsb, TransformerConfig, VeSde, VpSde,
};
use ope_core::{Checkpoint, ControlFlow, Dataset, ModelError, TrainingMonitor, TrainingProgress, TransitionModel};
use ope_envs::{rare_termination_dataset, rare_termination_scores};
use ope_gaussian::GaussianConfig;
use ope_nn::EpisodeSplit;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// Trains on the episode split the service would draw for `validation_fraction` and `seed`.
fn fit(
    d: &Dataset,
    c: &CdsbConfig,
    validation_fraction: f64,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<TrainedCdsb, ModelError> {
    let split = EpisodeSplit::new(d.episode_count(), validation_fraction, seed)?;
    train_cdsb(&split.select(d), c, seed, monitor, resume)
}

#[derive(Default)]
struct Recorder {
    progress: Vec<TrainingProgress>,
    checkpoints: Vec<Checkpoint>,
    stop_after: Option<usize>,
}

impl TrainingMonitor for Recorder {
    fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
        self.progress.push(p.clone());
        match self.stop_after {
            Some(n) if self.progress.len() >= n => ControlFlow::Stop,
            _ => ControlFlow::Continue,
        }
    }
    fn checkpoint(&mut self, c: Checkpoint) {
        self.checkpoints.push(c);
    }
}

/// A tiny model that trains in seconds.
fn tiny() -> CdsbConfig {
    let mut c = CdsbConfig::default();
    c.sde = SdeConfig::Ve(VeSde { sigma_min: 0.01, sigma_max: 5.0 });
    c.network = ResidualMlpConfig { hidden: 64, blocks: 2, time_embed: 16, ..Default::default() };
    c.heads = HeadConfig { hidden: 32, layers: 2, use_next_state: true };
    c.steps = 40;
    c.dsm.steps = 2000;
    c.dsm.lr = 2e-3;
    c.dsm.eval_every = 250;
    c.optim.adamw.ema_decay = 0.995;
    c.bridge.stages = 0;
    c.head_training.steps = 600;
    c.metric.rows = 128;
    c.progress_every = 100;
    c.checkpoint_every = 0;
    c
}

/// [`tiny`] with a small feature-token transformer for both policies.
fn tiny_transformer() -> CdsbConfig {
    let mut c = tiny();
    c.network_kind = NetworkKind::Transformer;
    c.transformer = TransformerConfig {
        channels: 16,
        heads: 2,
        layers: 2,
        feedforward: 16,
        time_embed: 16,
        feature_embed: 4,
        ..Default::default()
    };
    c
}

/// 40 episodes of 100 steps, `s, a ~ U(−1, 1)` i.i.d. per step, `s' = next(s, a, rng)`, reward `s + a`.
fn dataset(seed: u64, next: impl Fn(f32, f32, &mut StdRng) -> f32) -> Dataset {
    let (episodes, len) = (40, 100);
    let n = episodes * len;
    let mut rng = StdRng::seed_from_u64(seed);
    let (mut s, mut a, mut sn) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for _ in 0..n {
        let (si, ai) = (rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0));
        s.push(si);
        a.push(ai);
        sn.push(next(si, ai, &mut rng));
    }
    Dataset {
        observation_dim: 1,
        action_dim: 1,
        rewards: s.iter().zip(&a).map(|(s, a)| s + a).collect(),
        observations: s,
        actions: a,
        next_observations: sn,
        terminals: vec![false; n],
        truncations: (0..n).map(|i| i % len == len - 1).collect(),
        behavior_log_probs: None,
        episode_ids: (0..episodes).map(|e| format!("e{e}")).collect(),
        episode_offsets: (0..=episodes).map(|e| e * len).collect(),
    }
}

fn train(d: &Dataset, c: &CdsbConfig) -> TrainedCdsb {
    fit(d, c, 0.2, 11, &mut Recorder::default(), None).unwrap()
}

/// `k` samples of s' at `(s, a)`.
fn samples(m: &CdsbModel, s: f32, a: f32, k: usize, seed: u64) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(seed);
    m.step(&vec![s; k], &vec![a; k], &mut rng).unwrap().next_observations
}

fn mean_std(x: &[f32]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    (m, (x.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n).sqrt())
}

fn check_linear_gaussian(c: &CdsbConfig) -> TrainedCdsb {
    let sigma = 0.1;
    let d = dataset(1, |s, a, r| 0.8 * s + 0.5 * a + 0.2 + sigma * r.sample::<f32, _>(StandardNormal));
    let t = train(&d, c);
    for s in [-0.5f32, 0.0, 0.5] {
        for a in [-0.5f32, 0.0, 0.5] {
            let (m, sd) = mean_std(&samples(&t.model, s, a, 2000, 3));
            let want = 0.8 * s as f64 + 0.5 * a as f64 + 0.2;
            // Sampling error of the mean is 0.1/√2000 ≈ 0.002; the rest is model error.
            assert!((m - want).abs() < 0.03, "mean at ({s}, {a}): {m} vs {want}");
            assert!((sd / sigma as f64 - 1.0).abs() < 0.25, "std at ({s}, {a}): {sd} vs {sigma}");
        }
    }
    t
}

#[test]
fn learns_a_linear_gaussian_transition() {
    let t = check_linear_gaussian(&tiny());
    // The reward head learns r = s + a.
    let mut rng = StdRng::seed_from_u64(5);
    let out = t.model.step(&[0.5, -0.3], &[0.2, -0.4], &mut rng).unwrap();
    assert!((out.rewards[0] - 0.7).abs() < 0.1 && (out.rewards[1] + 0.7).abs() < 0.1, "{:?}", out.rewards);
    assert!(out.terminal_probs.iter().all(|&p| p < 0.05), "{:?}", out.terminal_probs);
}

#[test]
fn transformer_learns_a_linear_gaussian_transition_and_round_trips() {
    let mut c = tiny_transformer();
    // Half the MLP's batch keeps a debug build of this test well under a minute.
    c.optim.batch_size = 128;
    let t = check_linear_gaussian(&c);
    let (json, weights) = t.model.to_checkpoint();
    assert!(json.contains(r#""network_kind":"transformer""#), "{json}");
    let back = CdsbModel::from_checkpoint(&json, &weights).unwrap().with_threads(1);
    let obs: Vec<f32> = (0..600).map(|i| (i as f32 * 0.01).sin()).collect();
    let act: Vec<f32> = (0..600).map(|i| (i as f32 * 0.02).cos()).collect();
    let a = t.model.step(&obs, &act, &mut StdRng::seed_from_u64(8)).unwrap();
    let b = back.step(&obs, &act, &mut StdRng::seed_from_u64(8)).unwrap();
    assert_eq!(a, b, "transformer samples differ after save and load (or across thread counts)");
}

#[test]
fn learns_a_linear_gaussian_transition_around_the_linear_reference() {
    let c = CdsbConfig { reference: ReferenceMean::Linear, ..tiny() };
    let t = check_linear_gaussian(&c);
    let (json, _) = t.model.to_checkpoint();
    assert!(json.contains(r#""linear_reference":{"coef""#), "the reference is stored with the model: {json}");
}

/// [`tiny`] whitening its targets by a small Gaussian reference model.
fn tiny_gaussian_reference() -> CdsbConfig {
    let mut c = tiny();
    c.reference = ReferenceMean::Gaussian;
    c.reference_model = GaussianConfig { hidden_sizes: vec![32, 32], steps: 1500, ..Default::default() };
    // The DSM stage corrects what the reference's fit misses (most at the action bounds): 2000
    // steps left up to 0.03 of it there, at the check's limit; 3000 leave 0.024.
    c.dsm.steps = 3000;
    c
}

/// The Gaussian reference is right here (up to its fit), so the diffused target is near
/// standard noise; the model is stored with it and samples the same after a round trip.
#[test]
fn learns_a_linear_gaussian_transition_around_the_gaussian_reference() {
    let d = dataset(1, |s, a, r| 0.8 * s + 0.5 * a + 0.2 + 0.1 * r.sample::<f32, _>(StandardNormal));
    let mut recorder = Recorder::default();
    fit(&d, &tiny_gaussian_reference(), 0.2, 11, &mut recorder, None).unwrap();
    let stages: Vec<&str> = recorder.progress.iter().map(|p| p.stage.as_str()).collect();
    assert_eq!(stages.first(), Some(&"reference"), "the reference trains first: {stages:?}");
    assert!(stages.contains(&"dsm"), "{stages:?}");
    // One count over the whole job: steps only go up, to the reference's and the rest's total.
    let c = tiny_gaussian_reference();
    let total = c.reference_model.steps + c.dsm.steps + c.head_training.steps;
    assert!(recorder.progress.windows(2).all(|w| w[0].step <= w[1].step), "{:?}", recorder.progress);
    assert!(recorder.progress.iter().all(|p| p.total_steps == total));
    assert_eq!(recorder.progress.last().unwrap().step, total);

    let t = check_linear_gaussian(&tiny_gaussian_reference());
    assert!(t.metrics["reference_model"]["validation_nll"].is_number(), "{}", t.metrics);
    let (json, weights) = t.model.to_checkpoint();
    assert!(json.contains(r#""gaussian_reference":"{"#), "the reference is stored with the model: {json}");
    let back = CdsbModel::from_checkpoint(&json, &weights).unwrap().with_threads(1);
    let obs: Vec<f32> = (0..600).map(|i| (i as f32 * 0.01).sin()).collect();
    let act: Vec<f32> = (0..600).map(|i| (i as f32 * 0.02).cos()).collect();
    let a = t.model.step(&obs, &act, &mut StdRng::seed_from_u64(8)).unwrap();
    assert_eq!(a, back.step(&obs, &act, &mut StdRng::seed_from_u64(8)).unwrap());
    // Without its tensors the reference cannot be rebuilt: a clear error, not a silent default.
    let mut bare = CdsbModel::from_checkpoint(&json, &weights).unwrap().to_checkpoint();
    bare.1 = {
        let mut all = ope_nn::load_tensors(&weights).unwrap();
        all.retain(|k, _| !k.starts_with("reference."));
        ope_nn::save_tensors(&all).unwrap()
    };
    assert!(matches!(CdsbModel::from_checkpoint(&bare.0, &bare.1), Err(ModelError::Checkpoint(_))));
}

/// A resumed run reads the reference from its checkpoint instead of training it again, and ends
/// with the same model as an uninterrupted one.
#[test]
fn resumes_with_the_stored_gaussian_reference() {
    let d = dataset(1, |s, a, r| s + a + 0.1 * r.sample::<f32, _>(StandardNormal));
    let mut c = tiny_gaussian_reference();
    c.reference_model.steps = 200;
    (c.dsm.steps, c.dsm.eval_every, c.head_training.steps) = (120, 40, 40);
    (c.progress_every, c.checkpoint_every) = (10, 30);
    let full = fit(&d, &c, 0.2, 5, &mut Recorder::default(), None).unwrap();
    let mut first = Recorder::default();
    fit(&d, &c, 0.2, 5, &mut first, None).unwrap();
    let ck = first.checkpoints.iter().find(|c| c.step > 30 && c.step < 120).expect("a checkpoint inside DSM").clone();
    let mut resumed_log = Recorder::default();
    let resumed = fit(&d, &c, 0.2, 5, &mut resumed_log, Some(&ck)).unwrap();
    assert!(resumed_log.progress.iter().all(|p| p.stage != "reference"), "the reference was trained again");
    let obs = vec![0.3f32; 300];
    assert_eq!(
        full.model.step(&obs, &obs, &mut StdRng::seed_from_u64(2)).unwrap(),
        resumed.model.step(&obs, &obs, &mut StdRng::seed_from_u64(2)).unwrap()
    );
}

#[test]
fn learns_a_bimodal_transition() {
    check_bimodal(&tiny());
}

/// The linear reference is wrong in a known way here (one mode at the centre): the diffusion has
/// to put the two modes back around it.
#[test]
fn learns_a_bimodal_transition_around_the_linear_reference() {
    check_bimodal(&CdsbConfig { reference: ReferenceMean::Linear, ..tiny() });
}

/// The Gaussian reference is wrong in the same known way (one wide mode at the centre).
#[test]
fn learns_a_bimodal_transition_around_the_gaussian_reference() {
    check_bimodal(&tiny_gaussian_reference());
}

fn check_bimodal(c: &CdsbConfig) {
    let d = dataset(2, |s, a, r| s + a + if r.random_bool(0.5) { 1.0 } else { -1.0 });
    let t = train(&d, c);
    for (s, a) in [(0.0f32, 0.0f32), (0.5, -0.5), (-0.5, 0.8)] {
        let x = samples(&t.model, s, a, 2000, 4);
        let centre = s + a;
        let upper = x.iter().filter(|&&v| v > centre).count() as f64 / x.len() as f64;
        let near = x.iter().filter(|&&v| ((v - centre).abs() - 1.0).abs() < 0.25).count() as f64 / x.len() as f64;
        // Binomial error of the fraction is 0.011; allow for model error.
        assert!((upper - 0.5).abs() < 0.1, "upper-mode fraction at ({s}, {a}): {upper}");
        let between = x.iter().filter(|&&v| (v - centre).abs() < 0.3).count() as f64 / x.len() as f64;
        // The modes are point masses, which a smooth model spreads a little.
        assert!(near > 0.75, "mass near the modes at ({s}, {a}): {near}");
        assert!(between < 0.05, "mass between the modes at ({s}, {a}): {between}");
    }
}

#[test]
fn learns_heteroscedastic_noise() {
    let sd = |s: f32| 0.05 + 0.25 * s * s;
    let d = dataset(3, move |s, _a, r| s + sd(s) * r.sample::<f32, _>(StandardNormal));
    let mut c = tiny();
    c.sde = SdeConfig::Vp(VpSde { beta_min: 0.1, beta_max: 20.0 });
    let t = train(&d, &c);
    for s in [-0.8f32, -0.3, 0.4, 0.8, 0.0] {
        let (m, got) = mean_std(&samples(&t.model, s, 0.0, 2000, 6));
        let want = sd(s) as f64;
        assert!((m - s as f64).abs() < 0.03 + 0.1 * want, "mean at {s}: {m}");
        assert!((got / want - 1.0).abs() < 0.3, "std at {s}: {got} vs {want}");
    }
}

#[test]
fn bridge_stages_run_and_are_scored() {
    let d = dataset(2, |s, a, r| s + a + if r.random_bool(0.5) { 1.0 } else { -1.0 });
    let mut c = tiny();
    c.dsm.steps = 800;
    c.head_training.steps = 50;
    c.bridge.stages = 2;
    c.bridge.epochs = 1;
    c.bridge.steps_per_epoch = 40;
    c.bridge.cache_trajectories = 256;
    c.bridge.lr = 3e-5;
    c.progress_every = 20;
    let mut rec = Recorder::default();
    let t = fit(&d, &c, 0.2, 11, &mut rec, None).unwrap();
    let stages: Vec<&str> = rec.progress.iter().map(|p| p.stage.as_str()).collect();
    for s in ["dsm", "bridge-1/backward", "bridge-1/forward", "bridge-2/backward", "bridge-2/forward", "heads"] {
        assert!(stages.contains(&s), "no progress from stage {s}: {stages:?}");
    }
    assert!(rec.progress.windows(2).all(|w| w[0].step <= w[1].step));
    assert_eq!(rec.progress.last().unwrap().step, 800 + 2 * 2 * 40 + 50);
    let scores = t.metrics["stages"].as_array().unwrap();
    assert_eq!(scores.len(), 3);
    assert!(scores.iter().all(|s| s["energy_score"].as_f64().unwrap().is_finite()));
    assert!(t.metrics["bridge_improved"].is_boolean());
}

/// `s' = s + 2 s² − 2/3 + 0.3 a + 0.05 ε`: the linear reference misses the `2 s²` term.
fn quadratic_mean(s: f32, a: f32) -> f32 {
    s + 2.0 * s * s - 2.0 / 3.0 + 0.3 * a
}

/// [`tiny`] around the linear reference on a short VE SDE (σ 0.01 to 0.3, below the whitened
/// targets' spread): the noised data never reaches the prior, so the bridge has work to do.
fn tiny_short_reference(stages: usize) -> CdsbConfig {
    let mut c = tiny();
    c.sde = SdeConfig::Ve(VeSde { sigma_min: 0.01, sigma_max: 0.3 });
    c.sigma_max_from_data = false;
    c.reference = ReferenceMean::Linear;
    c.steps = 30;
    c.head_training.steps = 100;
    (c.bridge.stages, c.bridge.lr, c.bridge.epochs, c.bridge.steps_per_epoch) = (stages, 3e-4, 2, 200);
    (c.bridge.cache_trajectories, c.bridge.keep_best) = (1024, false);
    c.metric.rows = 512;
    c
}

/// Mean over five conditions of |sampled mean − true mean| and of sampled std / true std.
fn quadratic_errors(m: &CdsbModel, noise: f64) -> (f64, f64) {
    let conditions = [(-0.8f32, 0.0f32), (-0.3, 0.5), (0.0, 0.0), (0.4, -0.5), (0.9, 0.3)];
    let (mut bias, mut ratio) = (0.0, 0.0);
    for (i, &(s, a)) in conditions.iter().enumerate() {
        let (mean, std) = mean_std(&samples(m, s, a, 2000, 20 + i as u64));
        bias += (mean - quadratic_mean(s, a) as f64).abs() / conditions.len() as f64;
        ratio += std / noise / conditions.len() as f64;
    }
    (bias, ratio)
}

/// The bridge's own work, on a reference that is wrong in a known way. Whitened by the linear
/// fit, `s'` given `(s, a)` is a narrow Gaussian (std w ≈ 0.084) away from 0, while sampling starts
/// from the reference's marginal `N(0, 1 + σmax²)`. DSM only learns the score of the noised data
/// but starts from that wrong marginal: the exact backward SDE from `x₁` ends at
/// `N(μ + k²(x₁ − μ), w²(1 − k²))` with `k² = w² / (w² + σmax²) ≈ 0.072`, so over the prior its
/// samples are shrunk 7% towards 0 with std √(w²(1 − k²) + k⁴(1 + σmax²)) ≈ 1.32 w. The
/// alternating stages learn the forward policy that carries the data to the prior and a backward
/// policy that carries the prior back: the held-out energy score falls and the samples match the
/// truth (`crates/bridge/README.md`, "The bridge on a short reference").
#[test]
fn bridge_stages_correct_a_short_reference_that_dsm_only_gets_wrong() {
    let noise = 0.05;
    let d = dataset(7, |s, a, r| quadratic_mean(s, a) + noise as f32 * r.sample::<f32, _>(StandardNormal));
    let dsm_only = train(&d, &tiny_short_reference(0));
    let (dsm_bias, dsm_ratio) = quadratic_errors(&dsm_only.model, noise);
    assert!(dsm_ratio > 1.2, "DSM only from the wrong marginal is too wide by about 1.32: {dsm_ratio}");
    assert!(dsm_bias > 0.02, "and shrunk towards the reference: mean |bias| {dsm_bias}");

    let bridge = train(&d, &tiny_short_reference(6));
    let scores: Vec<f64> =
        bridge.metrics["stages"].as_array().unwrap().iter().map(|s| s["energy_score"].as_f64().unwrap()).collect();
    assert_eq!(scores.len(), 7, "{scores:?}");
    assert!(scores[6] < 0.8 * scores[0], "the stages lower the held-out energy score: {scores:?}");
    let (bias, ratio) = quadratic_errors(&bridge.model, noise);
    // Sampling error of a mean is 0.05/√2000 ≈ 0.001 and of a std ratio 1/√4000 ≈ 0.016.
    assert!(bias < 0.02, "mean |bias| after the stages: {bias} (DSM only {dsm_bias})");
    assert!((ratio - 1.0).abs() < 0.15, "std / true std after the stages: {ratio} (DSM only {dsm_ratio})");
}

#[test]
fn checkpoints_round_trip_bit_for_bit() {
    let d = dataset(1, |s, a, r| s + a + 0.1 * r.sample::<f32, _>(StandardNormal));
    let mut c = tiny();
    (c.dsm.steps, c.head_training.steps) = (30, 10);
    let t = train(&d, &c);
    let (json, weights) = t.model.to_checkpoint();
    let back = CdsbModel::from_checkpoint(&json, &weights).unwrap().with_threads(1);
    let obs: Vec<f32> = (0..600).map(|i| (i as f32 * 0.01).sin()).collect();
    let act: Vec<f32> = (0..600).map(|i| (i as f32 * 0.02).cos()).collect();
    let a = t.model.step(&obs, &act, &mut StdRng::seed_from_u64(8)).unwrap();
    let b = back.step(&obs, &act, &mut StdRng::seed_from_u64(8)).unwrap();
    assert_eq!(a, b, "samples differ after save and load (or across thread counts)");
    // A checkpoint written before the network kind existed loads as the same residual MLP.
    let mut old: serde_json::Value = serde_json::from_str(&json).unwrap();
    let config = old["config"].as_object_mut().unwrap();
    assert!(config.remove("network_kind").is_some() && config.remove("transformer").is_some());
    let legacy = CdsbModel::from_checkpoint(&old.to_string(), &weights).unwrap();
    assert_eq!(legacy.step(&obs, &act, &mut StdRng::seed_from_u64(8)).unwrap(), a);
    assert!(CdsbModel::from_checkpoint("{}", &weights).is_err());
    assert!(CdsbModel::from_checkpoint(&json, &weights[..10]).is_err());
    let shape = t.model.step(&[0.0, 1.0], &[0.0], &mut StdRng::seed_from_u64(1));
    assert!(matches!(shape, Err(ModelError::Shape(_))));
}

#[test]
fn cancels_and_resumes_to_the_same_model() {
    let d = dataset(1, |s, a, r| s + a + 0.1 * r.sample::<f32, _>(StandardNormal));
    let mut c = tiny();
    (c.dsm.steps, c.dsm.eval_every, c.head_training.steps) = (120, 40, 40);
    (c.bridge.stages, c.bridge.epochs, c.bridge.steps_per_epoch, c.bridge.cache_trajectories) = (1, 1, 20, 64);
    (c.progress_every, c.checkpoint_every) = (10, 30);
    let full = fit(&d, &c, 0.2, 5, &mut Recorder::default(), None).unwrap();

    // 16 reports in DSM, 5 in the bridge stage: the 23rd comes from the heads.
    let mut stopped = Recorder { stop_after: Some(23), ..Default::default() };
    let err = fit(&d, &c, 0.2, 5, &mut stopped, None).unwrap_err();
    assert!(matches!(err, ModelError::Cancelled));
    // Resume from a checkpoint inside the bridge stage, and from one inside DSM.
    let steps: Vec<u64> = stopped.checkpoints.iter().map(|c| c.step).collect();
    let in_bridge = stopped
        .checkpoints
        .iter()
        .find(|c| c.step > 120 && c.step < 160)
        .unwrap_or_else(|| panic!("no checkpoint inside the bridge stage: {steps:?} {:?}", stopped.progress));
    for ck in [in_bridge.clone(), stopped.checkpoints[0].clone()] {
        let resumed = fit(&d, &c, 0.2, 5, &mut Recorder::default(), Some(&ck)).unwrap();
        let obs = vec![0.3f32; 300];
        let (x, y) = (
            full.model.step(&obs, &obs, &mut StdRng::seed_from_u64(2)).unwrap(),
            resumed.model.step(&obs, &obs, &mut StdRng::seed_from_u64(2)).unwrap(),
        );
        assert_eq!(x, y, "resumed from step {} differs", ck.step);
    }
    let mut other = c.clone();
    other.dsm.lr *= 2.0;
    assert!(fit(&d, &other, 0.2, 5, &mut Recorder::default(), Some(&stopped.checkpoints[0])).is_err());
}

/// Residual MLP against feature-token transformers on the three synthetic tasks above, with
/// the same data, SDE, grid and DSM budget. Prints validation energy score, error against the
/// known answer, training time and sampling throughput (one thread):
/// `RAYON_NUM_THREADS=1 cargo test -p ope-bridge --release --test learning compare_networks -- --ignored --nocapture`
/// (`COMPARE_ONLY=<substring of a network name>` runs a subset).
#[test]
#[ignore = "measurement; run in release"]
fn compare_networks() {
    let small = tiny_transformer();
    let mut medium = tiny_transformer();
    medium.transformer = TransformerConfig {
        channels: 32,
        heads: 4,
        layers: 3,
        feedforward: 32,
        time_embed: 32,
        feature_embed: 8,
        ..Default::default()
    };
    let mut paper = tiny_transformer();
    paper.transformer = TransformerConfig::default();
    // COMPARE_ONLY=<substring> keeps the networks whose name contains it.
    let only = std::env::var("COMPARE_ONLY").unwrap_or_default();
    let networks: Vec<(&str, CdsbConfig)> = [
        ("residual MLP 64x2", tiny()),
        ("transformer 16ch x2", small),
        ("transformer 32ch x3", medium),
        ("transformer 64ch x4 (paper)", paper),
    ]
    .into_iter()
    .filter(|(name, _)| name.contains(&only))
    .collect();
    let sd_h = |s: f32| 0.05 + 0.25 * s * s;
    type Next = Box<dyn Fn(f32, f32, &mut StdRng) -> f32>;
    let tasks: [(&str, Next, bool); 3] = [
        (
            "linear-Gaussian",
            Box::new(|s, a, r| 0.8 * s + 0.5 * a + 0.2 + 0.1 * r.sample::<f32, _>(StandardNormal)),
            false,
        ),
        ("bimodal", Box::new(|s, a, r| s + a + if r.random_bool(0.5) { 1.0 } else { -1.0 }), false),
        ("heteroscedastic", Box::new(move |s, _a, r| s + sd_h(s) * r.sample::<f32, _>(StandardNormal)), true),
    ];
    println!("task | network | val energy score | error vs truth | train s | samples/s");
    for (ti, (task, next, vp)) in tasks.iter().enumerate() {
        let d = dataset(1 + ti as u64, next);
        for (name, base) in &networks {
            let mut c = base.clone();
            if *vp {
                c.sde = SdeConfig::Vp(VpSde { beta_min: 0.1, beta_max: 20.0 });
            }
            let start = std::time::Instant::now();
            let t = fit(&d, &c, 0.2, 11, &mut Recorder::default(), None).unwrap();
            let train_s = start.elapsed().as_secs_f64();
            let m = t.model.with_threads(1);
            let error = match ti {
                0 => {
                    let (mut mean_err, mut std_err) = (0.0f64, 0.0f64);
                    for s in [-0.5f32, 0.0, 0.5] {
                        for a in [-0.5f32, 0.0, 0.5] {
                            let (mu, sd) = mean_std(&samples(&m, s, a, 2000, 3));
                            mean_err = mean_err.max((mu - (0.8 * s as f64 + 0.5 * a as f64 + 0.2)).abs());
                            std_err = std_err.max((sd / 0.1 - 1.0).abs());
                        }
                    }
                    format!("max |mean err| {mean_err:.4}, max |std/true-1| {std_err:.3}")
                }
                1 => {
                    let (mut frac_err, mut between) = (0.0f64, 0.0f64);
                    for (s, a) in [(0.0f32, 0.0f32), (0.5, -0.5), (-0.5, 0.8)] {
                        let x = samples(&m, s, a, 2000, 4);
                        let n = x.len() as f64;
                        frac_err = frac_err.max((x.iter().filter(|&&v| v > s + a).count() as f64 / n - 0.5).abs());
                        between = between.max(x.iter().filter(|&&v| (v - s - a).abs() < 0.3).count() as f64 / n);
                    }
                    format!("max |upper frac-0.5| {frac_err:.3}, max mass between {between:.3}")
                }
                _ => {
                    let (mut mean_err, mut std_err) = (0.0f64, 0.0f64);
                    for s in [-0.8f32, -0.3, 0.4, 0.8, 0.0] {
                        let (mu, sd) = mean_std(&samples(&m, s, 0.0, 2000, 6));
                        mean_err = mean_err.max((mu - s as f64).abs());
                        std_err = std_err.max((sd / sd_h(s) as f64 - 1.0).abs());
                    }
                    format!("max |mean err| {mean_err:.4}, max |std/true-1| {std_err:.3}")
                }
            };
            let (obs, act) = (vec![0.1f32; 4096], vec![-0.2f32; 4096]);
            let start = std::time::Instant::now();
            m.step(&obs, &act, &mut StdRng::seed_from_u64(9)).unwrap();
            let rate = 4096.0 / start.elapsed().as_secs_f64();
            let es = t.metrics["dsm_energy_score"].as_f64().unwrap();
            println!("{task} | {name} | {es:.4} | {error} | {train_s:.1} | {rate:.0}");
        }
    }
}

/// Data without a single terminal step makes a model that never terminates: a classifier fitted
/// on negatives only would still leak a small probability that cuts rollouts short.
#[test]
fn no_terminal_in_the_data_means_no_termination() {
    let d = dataset(9, |s, a, rng| 0.8 * s + 0.5 * a + 0.1 * rng.random_range(-1.0f32..1.0));
    assert!(d.terminals.iter().all(|&t| !t));
    let mut c = tiny();
    c.dsm.steps = 50;
    c.head_training.steps = 20;
    let trained = fit(&d, &c, 0.1, 1, &mut Recorder::default(), None).unwrap();
    let out = trained.model.step(&[0.0, 0.5], &[0.1, -0.1], &mut StdRng::seed_from_u64(0)).unwrap();
    assert_eq!(out.terminal_probs, vec![0.0, 0.0]);
}

#[test]
fn learns_a_rare_termination_rate_where_it_is_and_not_elsewhere() {
    // Rare terminations with a known rate (`ope_envs::rare_termination_dataset`).
    let d = rare_termination_dataset(500, 100, 21);
    let positives = d.terminals.iter().filter(|&&t| t).count();
    let mut c = tiny();
    // The heads read (s, a), so the test measures them and not the sampled next state.
    c.heads.use_next_state = false;
    (c.dsm.steps, c.head_training.steps) = (50, 1500);
    let trained = fit(&d, &c, 0.2, 3, &mut Recorder::default(), None).unwrap();

    // Predicted against true probabilities on fresh conditions.
    // With the heads on (s, a) the probabilities do not depend on the sampled next states.
    let mut rng = StdRng::seed_from_u64(23);
    let scores = rare_termination_scores(20_000, 22, |s, a| trained.model.step(s, a, &mut rng).unwrap().terminal_probs);
    let (predicted, truth) = (scores.predicted, scores.truth);
    // The level is learned from about 0.8 × positives training events: relative standard error
    // 1/√(0.8 positives) ≈ 0.12 at the 105 or so this data has; four of them.
    let tolerance = 4.0 / (0.8 * positives as f64).sqrt();
    assert!((predicted / truth - 1.0).abs() < tolerance, "mean P(terminal) {predicted:.5} vs {truth:.5}");
    // Where s < −0.5 the true rate is below 2% of the average: a head that learned only the base
    // rate would put 100% of it there, so 25% means the risk is placed where it is.
    let safe = scores.predicted_where_safe;
    assert!(safe < 0.25 * truth, "P(terminal) where it is nearly 0: {safe:.5} against the average {truth:.5}");
    // Validation scores are reported. The best possible AUC here is E[u | terminal] = 5/6.
    let reported = &trained.metrics["termination"]["raw"];
    assert!(reported["auc"].as_f64().unwrap() > 0.65, "{reported}");
    assert!(reported["positives"].as_u64().unwrap() > 0, "{reported}");
}
