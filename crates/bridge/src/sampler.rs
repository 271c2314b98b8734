//! Euler–Maruyama simulation of the forward SDE (6) and the backward SDE (7), batched in chunks
//! over threads, with noise from seeded generators, and the [`Sampler`] a config selects
//! (Euler–Maruyama or a probability-flow solver of `crate::ode`).

use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};

use rand::rngs::SmallRng;
use rand::{Rng, RngCore, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::config::{CdsbConfig, SamplerConfig};
use crate::net::FrozenPolicy;
use crate::ode::{FewStepMethod, FewStepSampler};
use crate::sde::{Sde, SdeConfig, TimeGrid};

/// Most rows per independently seeded chunk.
pub const SAMPLE_CHUNK: usize = 256;

/// Fewest chunks a batch is cut into, while its chunks keep at least [`MIN_CHUNK_ROWS`] rows: a
/// small batch (an ensemble member's share of the rollouts, the rollouts still running late in a
/// task that terminates) still keeps a few cores busy.
const MIN_CHUNKS: usize = 4;

/// Fewest rows per chunk, where a chunk's matrix products stop paying for its thread.
const MIN_CHUNK_ROWS: usize = 32;

/// Rows per chunk of a batch of `n` rows: a function of `n` alone, so that samples do not depend
/// on the thread count. A multiple of 8 (the f32 lanes of an AVX register) up to [`SAMPLE_CHUNK`];
/// batches of 993 rows and more keep chunks of [`SAMPLE_CHUNK`].
pub(crate) fn chunk_rows(n: usize) -> usize {
    n.div_ceil(MIN_CHUNKS).next_multiple_of(8).clamp(MIN_CHUNK_ROWS, SAMPLE_CHUNK)
}

/// Share of the diffused training targets' range that [`DenoisedBounds`] adds on each side: room
/// for targets the training rows did not reach.
pub const DENOISED_BOUNDS_MARGIN: f32 = 0.1;

/// Per-dimension bounds on a sampler's denoised estimate `D = E[y | x]` (in the scaled variables
/// of `crate::ode`): the range of the diffused training targets, widened by
/// [`DENOISED_BOUNDS_MARGIN`] of its width on each side.
///
/// The exact denoiser is a posterior mean of targets, so it lies in the targets' range and the
/// bound costs a network that has learnt it nothing. It stops one that extrapolates badly: on a
/// far tail draw of the prior a network can predict a denoised value hundreds of times the data's
/// scale, the solver steps towards it, the next input is further out still, and within the
/// sampler's steps the sample overflows to NaN (`crates/bridge/README.md`, "Sampler").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenoisedBounds {
    /// Lower bound per target dimension.
    pub low: Vec<f32>,
    /// Upper bound per target dimension.
    pub high: Vec<f32>,
}

impl DenoisedBounds {
    /// The bounds of `targets` (rows of `dim` values), widened by [`DENOISED_BOUNDS_MARGIN`].
    pub fn of_targets(targets: &[f32], dim: usize) -> Self {
        let (mut low, mut high) = ope_nn::column_range(targets, dim);
        for (l, h) in low.iter_mut().zip(high.iter_mut()) {
            let room = DENOISED_BOUNDS_MARGIN * (*h - *l);
            (*l, *h) = (*l - room, *h + room);
        }
        DenoisedBounds { low, high }
    }

    /// Clamps rows of denoised estimates into the bounds.
    pub(crate) fn clamp(&self, denoised: &mut [f32]) {
        for row in denoised.chunks_exact_mut(self.low.len()) {
            for ((d, &l), &h) in row.iter_mut().zip(&self.low).zip(&self.high) {
                *d = d.clamp(l, h);
            }
        }
    }

    /// Bounds the denoiser a noise prediction `n̂` implies at a state `x = m y + s ε`
    /// (`D = (x − s n̂) / m`): where `D` lies outside, `n̂` becomes the prediction whose `D` is
    /// the bound.
    pub(crate) fn bound_noise(&self, x: &[f32], noise: &mut [f32], m: f32, s: f32) {
        let dim = self.low.len();
        for (xr, nr) in x.chunks_exact(dim).zip(noise.chunks_exact_mut(dim)) {
            for (((&xv, n), &l), &h) in xr.iter().zip(nr.iter_mut()).zip(&self.low).zip(&self.high) {
                let d = (xv - s * *n) / m;
                let bounded = d.clamp(l, h);
                if bounded != d {
                    *n = (xv - m * bounded) / s;
                }
            }
        }
    }
}

/// `Ẑ = −(g/s) · n̂`: the backward network predicts the DSM noise `ε`, whose optimum is `−s ∇log p`.
pub(crate) fn backward_scale(sde: &SdeConfig, r: f64) -> f64 {
    -sde.diffusion(r) / sde.marginal(r).1
}

/// The standard deviation of the distribution sampling starts from at `r = 1`: with
/// preconditioning the marginal of unit-variance data, otherwise the SDE's prior.
pub(crate) fn prior_std(config: &CdsbConfig) -> f64 {
    if config.precondition {
        let (m, s) = config.sde.marginal(1.0);
        (m * m + s * s).sqrt()
    } else {
        config.sde.prior_std()
    }
}

/// Runs `chunk` on every block of [`chunk_rows`] rows of `conditions` (with the block's row
/// range, its conditions and its own seed, drawn from `rng` in block order) on up to `threads`
/// threads, and returns the results in block order: they depend on `rng`, never on `threads`.
pub(crate) fn for_each_chunk<P, T, F>(
    policy: &P,
    conditions: &[f32],
    rng: &mut dyn RngCore,
    threads: usize,
    chunk: F,
) -> Vec<T>
where
    P: FrozenPolicy,
    T: Send,
    F: Fn(&mut P::Workspace, Range<usize>, &[f32], u64) -> T + Sync,
{
    let dc = policy.condition_dim();
    let n = conditions.len().checked_div(dc).unwrap_or(0);
    let rows_per_chunk = chunk_rows(n);
    let chunks = n.div_ceil(rows_per_chunk);
    let seeds: Vec<u64> = (0..chunks).map(|_| rng.next_u64()).collect();
    let next = AtomicUsize::new(0);
    let threads = threads.clamp(1, chunks.max(1));
    let run = || {
        let mut ws = policy.workspace(rows_per_chunk);
        let mut done = Vec::new();
        loop {
            let ci = next.fetch_add(1, Ordering::Relaxed);
            if ci >= chunks {
                return done;
            }
            let rows = ci * rows_per_chunk..((ci + 1) * rows_per_chunk).min(n);
            let c = &conditions[rows.start * dc..rows.end * dc];
            done.push((ci, chunk(&mut ws, rows, c, seeds[ci])));
        }
    };
    let mut results: Vec<(usize, T)> = if threads == 1 {
        run()
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads).map(|_| s.spawn(run)).collect();
            handles.into_iter().flat_map(|h| h.join().expect("sampler thread panicked")).collect()
        })
    };
    results.sort_by_key(|(ci, _)| *ci);
    results.into_iter().map(|(_, r)| r).collect()
}

/// Which SDE a simulation integrates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Direction {
    /// `dX = [f + g Z] dr + g dW` from data at `r_0` up to `r_N`; the policy is `Z` (raw output).
    Forward,
    /// `dX = [f − g Ẑ] dr + g dW` from the prior at `r_N` down to `r_0`; the policy is `Ẑ`.
    Backward,
}

/// Simulated trajectories, trajectory-major: row `i`, time index `k` lives at `(i (N+1) + k) · dim`.
#[derive(Debug, Clone, Default)]
pub(crate) struct Trajectories {
    /// `n × (N+1) × dim` states `X_k`.
    pub states: Vec<f32>,
    /// `n × N × dim` standard normal draws; `ξ_k` drives the step between `r_k` and `r_{k+1}`.
    pub noise: Vec<f32>,
    /// `n × (N+1) × dim` values of the frozen policy (`Z` or `Ẑ`) at `(r_k, X_k)`.
    pub policy: Vec<f32>,
}

/// A chunk's final states and, when recorded, its trajectories.
pub(crate) type ChunkResult = (Vec<f32>, Option<Trajectories>);

/// Euler–Maruyama integrator of the bridge's SDEs on a fixed time grid.
#[derive(Debug, Clone, PartialEq)]
pub struct EulerMaruyama {
    /// The reference SDE.
    pub sde: SdeConfig,
    /// The time grid.
    pub grid: TimeGrid,
    /// Standard deviation of the Gaussian prior the backward SDE starts from.
    pub prior_std: f64,
    /// Bounds on the denoiser the backward policy implies, in every backward simulation (samples
    /// and the bridge's cached trajectories, so that they record the process the model samples).
    pub denoised_bounds: Option<DenoisedBounds>,
}

impl EulerMaruyama {
    /// The integrator a config describes: its SDE, grid and prior.
    pub fn new(config: &CdsbConfig) -> Self {
        EulerMaruyama {
            sde: config.sde,
            grid: TimeGrid { t0: config.t0, steps: config.steps },
            prior_std: prior_std(config),
            denoised_bounds: None,
        }
    }

    /// Draws one `y ~ p(y | c)` per row of `conditions` (`n × condition_dim`) by integrating the
    /// backward SDE with `Ẑ` from the prior at `r = 1` to `r = t0`. Returns `n × target_dim` values.
    ///
    /// Each chunk of at most [`SAMPLE_CHUNK`] rows draws its noise from its own generator, seeded from
    /// `rng` in chunk order, and chunks run on up to `threads` threads: the result depends on
    /// `rng` only.
    pub fn sample<P: FrozenPolicy>(
        &self,
        policy: &P,
        conditions: &[f32],
        rng: &mut dyn RngCore,
        threads: usize,
    ) -> Vec<f32> {
        let parts = self.simulate(policy, Direction::Backward, conditions, None, rng, threads, false);
        parts.into_iter().flat_map(|(y, _)| y).collect()
    }

    /// Simulates all rows; returns per chunk the final states (at `r_0` backward, `r_N` forward)
    /// and, with `record`, the whole trajectories.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn simulate<P: FrozenPolicy>(
        &self,
        policy: &P,
        direction: Direction,
        conditions: &[f32],
        init: Option<&[f32]>,
        rng: &mut dyn RngCore,
        threads: usize,
        record: bool,
    ) -> Vec<ChunkResult> {
        let dy = policy.target_dim();
        for_each_chunk(policy, conditions, rng, threads, |ws, rows, c, seed| {
            let y0 = init.map(|y| &y[rows.start * dy..rows.end * dy]);
            self.chunk(policy, ws, direction, c, y0, seed, record)
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn chunk<P: FrozenPolicy>(
        &self,
        policy: &P,
        ws: &mut P::Workspace,
        direction: Direction,
        c: &[f32],
        y0: Option<&[f32]>,
        seed: u64,
        record: bool,
    ) -> ChunkResult {
        let (dim, steps) = (policy.target_dim(), self.grid.steps);
        let rows = c.len() / policy.condition_dim();
        let len = rows * dim;
        let mut rng = SmallRng::seed_from_u64(seed);
        let mut x: Vec<f32> = match y0 {
            Some(y) => y.to_vec(),
            None => {
                let std = self.prior_std as f32;
                (0..len).map(|_| std * rng.sample::<f32, _>(StandardNormal)).collect()
            }
        };
        let (mut p, mut xi) = (vec![0.0f32; len], vec![0.0f32; len]);
        let mut traj = record.then(|| Trajectories {
            states: vec![0.0; len * (steps + 1)],
            noise: vec![0.0; len * steps],
            policy: vec![0.0; len * (steps + 1)],
        });
        let put = |dst: &mut Vec<f32>, per_row: usize, k: usize, src: &[f32]| {
            for (i, row) in src.chunks_exact(dim).enumerate() {
                let o = (i * per_row + k) * dim;
                dst[o..o + dim].copy_from_slice(row);
            }
        };
        policy.set_condition(ws, c);
        let dt = self.grid.dt();
        // Backward runs k = N..1 (state at r_k steps to r_{k−1}); forward runs k = 0..N−1.
        let order: Vec<usize> = match direction {
            Direction::Backward => (1..=steps).rev().collect(),
            Direction::Forward => (0..steps).collect(),
        };
        for &k in &order {
            let r = self.grid.time(k);
            policy.evaluate(ws, r as f32, &x, &mut p);
            if let (Some(bounds), Direction::Backward) = (&self.denoised_bounds, direction) {
                let (m, s) = self.sde.marginal(r);
                bounds.bound_noise(&x, &mut p, m as f32, s as f32);
            }
            let (a, g) = (self.sde.drift_coef(r), self.sde.diffusion(r));
            for v in xi.iter_mut() {
                *v = rng.sample(StandardNormal);
            }
            // x' = x (1 ± a dt) + c_p p + g sqrt(dt) ξ, fused in one pass. A sample's last step
            // (to r_0) adds no noise: its output is the step's mean, as in score-SDE samplers.
            let last_sample_step = !record && direction == Direction::Backward && k == 1;
            let noise = if last_sample_step { 0.0 } else { (g * dt.sqrt()) as f32 };
            let (keep, coef) = match direction {
                Direction::Forward => ((1.0 + a * dt) as f32, (g * dt) as f32),
                Direction::Backward => {
                    let zs = backward_scale(&self.sde, r);
                    // Ẑ = zs · n̂, and the backward drift carries +g Ẑ dt.
                    p.iter_mut().for_each(|v| *v *= zs as f32);
                    ((1.0 - a * dt) as f32, (g * dt) as f32)
                }
            };
            if let Some(t) = traj.as_mut() {
                put(&mut t.states, steps + 1, k, &x);
                put(&mut t.policy, steps + 1, k, &p);
                let noise_index = if direction == Direction::Forward { k } else { k - 1 };
                put(&mut t.noise, steps, noise_index, &xi);
            }
            for ((xv, &pv), &nv) in x.iter_mut().zip(&p).zip(&xi) {
                *xv = *xv * keep + coef * pv + noise * nv;
            }
        }
        if let Some(t) = traj.as_mut() {
            // The policy at the last state, needed by the losses.
            let k_end = if direction == Direction::Forward { steps } else { 0 };
            let r = self.grid.time(k_end);
            policy.evaluate(ws, r as f32, &x, &mut p);
            if direction == Direction::Backward {
                let zs = backward_scale(&self.sde, r) as f32;
                p.iter_mut().for_each(|v| *v *= zs);
            }
            put(&mut t.states, steps + 1, k_end, &x);
            put(&mut t.policy, steps + 1, k_end, &p);
        }
        (x, traj)
    }
}

/// The sampler a config's [`SamplerConfig`] selects: what [`crate::CdsbModel`] draws next
/// states with.
#[derive(Debug, Clone, PartialEq)]
pub enum Sampler {
    /// Euler–Maruyama of the backward SDE.
    EulerMaruyama(EulerMaruyama),
    /// A few-step solver of the probability-flow ODE or of the backward SDE.
    FewStep(FewStepSampler),
}

impl Sampler {
    /// The sampler `config.sampler` names, on `config`'s SDE and prior.
    pub fn new(config: &CdsbConfig) -> Self {
        match config.sampler {
            SamplerConfig::EulerMaruyama => Sampler::EulerMaruyama(EulerMaruyama::new(config)),
            SamplerConfig::DpmSolver2M { steps, schedule } => {
                Sampler::FewStep(FewStepSampler::new(config, FewStepMethod::DpmSolver2M, steps, schedule))
            }
            SamplerConfig::DpmSolver2MSde { steps, schedule } => {
                Sampler::FewStep(FewStepSampler::new(config, FewStepMethod::DpmSolver2MSde, steps, schedule))
            }
            SamplerConfig::Heun { steps, schedule } => {
                Sampler::FewStep(FewStepSampler::new(config, FewStepMethod::Heun, steps, schedule))
            }
        }
    }

    /// The sampler with its denoised estimates bounded by `bounds` (none: unbounded).
    pub fn with_denoised_bounds(self, bounds: Option<DenoisedBounds>) -> Self {
        match self {
            Sampler::EulerMaruyama(em) => Sampler::EulerMaruyama(EulerMaruyama { denoised_bounds: bounds, ..em }),
            Sampler::FewStep(few) => Sampler::FewStep(FewStepSampler { denoised_bounds: bounds, ..few }),
        }
    }

    /// Network calls per sample.
    pub fn network_calls(&self) -> usize {
        match self {
            Sampler::EulerMaruyama(em) => em.grid.steps,
            Sampler::FewStep(few) => few.network_calls(),
        }
    }

    /// Draws one `y ~ p(y | c)` per row of `conditions`; the result depends on `rng` only, not
    /// on `threads` (see [`EulerMaruyama::sample`], [`FewStepSampler::sample`]).
    pub fn sample<P: FrozenPolicy>(
        &self,
        policy: &P,
        conditions: &[f32],
        rng: &mut dyn RngCore,
        threads: usize,
    ) -> Vec<f32> {
        match self {
            Sampler::EulerMaruyama(em) => em.sample(policy, conditions, rng, threads),
            Sampler::FewStep(few) => few.sample(policy, conditions, rng, threads),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_batches_are_cut_into_several_chunks_and_large_ones_keep_the_full_size() {
        // The default evaluation's 1000 rollouts keep chunks of 256 rows.
        assert_eq!(chunk_rows(1000), SAMPLE_CHUNK);
        assert_eq!(chunk_rows(100_000), SAMPLE_CHUNK);
        // An ensemble member's 200 rollouts: four chunks (56, 56, 56, 32) for the cores.
        assert_eq!(chunk_rows(200), 56);
        assert_eq!(200usize.div_ceil(chunk_rows(200)), MIN_CHUNKS);
        assert_eq!(chunk_rows(1), MIN_CHUNK_ROWS);
        for n in 1..3000 {
            let rows = chunk_rows(n);
            assert!(rows.is_multiple_of(8) && (MIN_CHUNK_ROWS..=SAMPLE_CHUNK).contains(&rows), "{n}: {rows}");
            if n >= MIN_CHUNKS * MIN_CHUNK_ROWS {
                assert!(n.div_ceil(rows) >= MIN_CHUNKS, "{n}: {rows}");
            }
        }
    }
}
