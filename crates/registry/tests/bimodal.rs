//! The reason for a generative transition model, side by side: on a bimodal transition
//! `s' = s + a ± 1` (equal odds) the CDSB model samples both modes, while the Gaussian model,
//! fitted through the same registry, can only put a bell between them.
// Configs are built by overriding a few fields of the defaults, which reads clearer than a literal.
#![allow(clippy::field_reassign_with_default)]

use ope_bridge::{CdsbConfig, HeadConfig, ResidualMlpConfig, SdeConfig, VeSde};
use ope_core::{Checkpoint, ControlFlow, Dataset, TrainingMonitor, TrainingProgress, TransitionModel};
use ope_gaussian::GaussianConfig;
use ope_registry::{Kind, LoadOptions, TrainingSpec};
use rand::{rngs::StdRng, Rng, SeedableRng};

struct Quiet;

impl TrainingMonitor for Quiet {
    fn progress(&mut self, _: &TrainingProgress) -> ControlFlow {
        ControlFlow::Continue
    }
    fn checkpoint(&mut self, _: Checkpoint) {}
}

/// 40 episodes of 100 i.i.d. steps, `s, a ~ U(−1, 1)`, `s' = s + a ± 1`.
fn bimodal_data() -> Dataset {
    let mut rng = StdRng::seed_from_u64(17);
    let mut d = Dataset::empty(1, 1, false);
    for e in 0..40 {
        for t in 0..100 {
            let (s, a) = (rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0));
            let jump = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            d.observations.push(s);
            d.actions.push(a);
            d.rewards.push(s + a);
            d.next_observations.push(s + a + jump);
            d.terminals.push(false);
            d.truncations.push(t == 99);
        }
        d.episode_ids.push(e.to_string());
        d.episode_offsets.push(d.rewards.len());
    }
    d
}

fn cdsb() -> TrainingSpec {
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
    c.head_training.steps = 300;
    c.metric.rows = 128;
    c.checkpoint_every = 0;
    TrainingSpec::new(Kind::from_name("cdsb").unwrap(), &c, 1).unwrap()
}

fn gaussian() -> TrainingSpec {
    let c = GaussianConfig { hidden_sizes: vec![64, 64], steps: 1500, ..Default::default() };
    TrainingSpec::new(Kind::from_name("gaussian").unwrap(), &c, 1).unwrap()
}

/// Share of sampled `s'` within 0.25 of a mode `s + a ± 1`, over a grid of conditions.
fn near_mode_share(model: &dyn TransitionModel) -> f64 {
    let (mut obs, mut act) = (Vec::new(), Vec::new());
    for &s in &[-0.5f32, 0.0, 0.5] {
        for &a in &[-0.5f32, 0.0, 0.5] {
            for _ in 0..400 {
                obs.push(s);
                act.push(a);
            }
        }
    }
    let out = model.step(&obs, &act, &mut StdRng::seed_from_u64(5)).expect("sample");
    let near = out
        .next_observations
        .iter()
        .zip(obs.iter().zip(&act))
        .filter(|(y, (s, a))| ((*y - (*s + *a)).abs() - 1.0).abs() < 0.25)
        .count();
    near as f64 / obs.len() as f64
}

#[test]
fn the_bridge_samples_both_modes_and_the_gaussian_cannot() {
    let data = bimodal_data();
    let mut shares = Vec::new();
    for spec in [cdsb(), gaussian()] {
        let trained = ope_registry::train(&spec, &data, 0.1, 1, &mut Quiet, None).expect("train");
        let model = ope_registry::load(spec.kind, &trained.config_json, &trained.weights, &LoadOptions::default())
            .expect("load");
        shares.push(near_mode_share(model.transition_members().expect("a transition model")[0].as_ref()));
    }
    let (bridge, gauss) = (shares[0], shares[1]);
    println!("share of samples within 0.25 of a mode: cdsb {bridge:.3}, gaussian {gauss:.3}");
    // The truth puts all its mass on the modes. A Gaussian with the right mean and variance
    // (std 1) puts 2·(Φ(1.25) − Φ(0.75)) ≈ 0.24 there, and more only by shrinking its variance.
    assert!(bridge > 0.75, "cdsb: {bridge:.3}");
    assert!(gauss < 0.4, "gaussian: {gauss:.3}");
}
