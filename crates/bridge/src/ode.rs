//! Few-step samplers on a σ schedule suited to few steps: the probability-flow ODE of the
//! backward process, solved by DPM-Solver++(2M) or EDM's Heun method, and the backward SDE
//! solved by SDE-DPM-Solver++(2M).
//!
//! In the scaled variables `x̃ = x / m(r)` and `σ̃ = s(r) / m(r)` both SDEs (VE: `m = 1`,
//! `σ̃ = σ`) have the probability-flow ODE `dx̃/dσ̃ = (x̃ − D(x̃, σ̃)) / σ̃ = n̂`, where `n̂` is
//! the backward network's noise prediction and `D = x̃ − σ̃ n̂` its denoiser (the data
//! prediction), so one solver serves both schedules.

use rand::rngs::SmallRng;
use rand::{Rng, RngCore, SeedableRng};
use rand_distr::StandardNormal;

use crate::config::{CdsbConfig, SigmaSchedule};
use crate::net::FrozenPolicy;
use crate::sampler::{for_each_chunk, prior_std, DenoisedBounds};
use crate::sde::{Sde, SdeConfig};

/// ρ of EDM's schedule (Karras et al. 2022, the value they found best for few steps).
const KARRAS_RHO: f64 = 7.0;

/// Which solver a [`FewStepSampler`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FewStepMethod {
    /// DPM-Solver++(2M) on the probability-flow ODE: `x̃' = q x̃ + (1 − q) D̄` with
    /// `q = σ̃'/σ̃`, `D̄` extrapolated from this step's and the previous step's denoised
    /// estimates in `λ = −ln σ̃`; one call per step.
    DpmSolver2M,
    /// SDE-DPM-Solver++(2M) (Lu et al. 2022, §5; k-diffusion's `dpmpp_2m_sde`, midpoint form) on
    /// the backward SDE: `x̃' = q² x̃ + (1 − q²) D̄ + σ̃' √(1 − q²) ξ`, one call per step. Its
    /// first-order form is the exact Gaussian posterior step `q(x̃' | x̃, x̂₀ = D)` (ancestral
    /// sampling), so it converges to the SDE's samples, not the ODE's: with a learned denoiser
    /// the two limits differ, and the SDE's scored better on Hopper (`crates/bridge/README.md`).
    DpmSolver2MSde,
    /// Heun's method in σ̃, two calls per step and one for the last (Euler) step to σ̃ = 0.
    Heun,
}

/// A few-step sampler of `p(y | c)`: the prior draw at `r = 1` carried to the data by the
/// probability-flow ODE or the backward SDE, ending with the denoised estimate at the smallest
/// noise level.
#[derive(Debug, Clone, PartialEq)]
pub struct FewStepSampler {
    /// The reference SDE.
    pub sde: SdeConfig,
    /// The solver.
    pub method: FewStepMethod,
    /// Standard deviation of the Gaussian the samples start from (at `r = 1`).
    pub prior_std: f64,
    /// Diffusion times `r_i` of the σ levels visited, from 1 down to `t0`.
    pub times: Vec<f64>,
    /// Bounds on the denoised estimates (none: unbounded).
    pub denoised_bounds: Option<DenoisedBounds>,
}

impl FewStepSampler {
    /// `steps` σ levels from `σ̃(1)` down to `σ̃(t0)` of `config`'s SDE, placed by `schedule`.
    pub fn new(config: &CdsbConfig, method: FewStepMethod, steps: usize, schedule: SigmaSchedule) -> Self {
        let sde = config.sde;
        let (high, low) = (scaled_sigma(&sde, 1.0), scaled_sigma(&sde, config.t0));
        let times = sigma_levels(high, low, steps.max(1), schedule)
            .into_iter()
            .enumerate()
            // The ends exactly, so that the first call sees the prior's time and the last t0.
            .map(|(i, sigma)| match i {
                0 => 1.0,
                i if i + 1 == steps => config.t0,
                _ => time_of_scaled_sigma(&sde, sigma, config.t0),
            })
            .collect();
        FewStepSampler { sde, method, prior_std: prior_std(config), times, denoised_bounds: None }
    }

    /// Network calls per sample.
    pub fn network_calls(&self) -> usize {
        match self.method {
            FewStepMethod::DpmSolver2M | FewStepMethod::DpmSolver2MSde => self.times.len(),
            FewStepMethod::Heun => 2 * self.times.len() - 1,
        }
    }

    /// Draws one `y ~ p(y | c)` per row of `conditions` (`n × condition_dim`); returns
    /// `n × target_dim` values. Each chunk of at most [`crate::SAMPLE_CHUNK`] rows draws its prior from
    /// its own generator, seeded from `rng` in chunk order: the result depends on `rng` only.
    pub fn sample<P: FrozenPolicy>(
        &self,
        policy: &P,
        conditions: &[f32],
        rng: &mut dyn RngCore,
        threads: usize,
    ) -> Vec<f32> {
        let parts = for_each_chunk(policy, conditions, rng, threads, |ws, rows, c, seed| {
            self.chunk(policy, ws, rows.len(), c, seed)
        });
        parts.concat()
    }

    fn chunk<P: FrozenPolicy>(&self, policy: &P, ws: &mut P::Workspace, rows: usize, c: &[f32], seed: u64) -> Vec<f32> {
        let len = rows * policy.target_dim();
        let mut rng = SmallRng::seed_from_u64(seed);
        let (m1, _) = self.sde.marginal(1.0);
        let start = (self.prior_std / m1) as f32;
        // x̃ = x / m: the state the ODE is solved in.
        let mut x: Vec<f32> = (0..len).map(|_| start * rng.sample::<f32, _>(StandardNormal)).collect();
        let (mut input, mut noise, mut denoised, mut previous) =
            (vec![0.0f32; len], vec![0.0f32; len], vec![0.0f32; len], vec![0.0f32; len]);
        policy.set_condition(ws, c);
        // The network sees the unscaled state m x̃ at its time r, and predicts the noise n̂.
        let mut predict = |ws: &mut P::Workspace, r: f64, x: &[f32], out: &mut [f32]| {
            let m = self.sde.marginal(r).0 as f32;
            input.iter_mut().zip(x).for_each(|(d, &v)| *d = m * v);
            policy.evaluate(ws, r as f32, &input, out);
        };
        let sigmas: Vec<f64> = self.times.iter().map(|&r| scaled_sigma(&self.sde, r)).collect();
        for (i, (&r, &sigma)) in self.times.iter().zip(&sigmas).enumerate() {
            let next = sigmas.get(i + 1).copied().unwrap_or(0.0);
            predict(ws, r, &x, &mut noise);
            match self.method {
                FewStepMethod::DpmSolver2M | FewStepMethod::DpmSolver2MSde => {
                    let sig = sigma as f32;
                    denoised.iter_mut().zip(&x).zip(&noise).for_each(|((d, &xv), &nv)| *d = xv - sig * nv);
                    if let Some(bounds) = &self.denoised_bounds {
                        bounds.clamp(&mut denoised);
                    }
                    // Second order once a previous estimate exists, except for the last step to
                    // σ̃ = 0 (h = ∞), where the update is the denoised estimate itself.
                    let (w_now, w_prev) = if i > 0 && next > 0.0 {
                        let h = (sigma / next).ln();
                        let h_last = (sigmas[i - 1] / sigma).ln();
                        let half_ratio = 0.5 * h / h_last;
                        ((1.0 + half_ratio) as f32, half_ratio as f32)
                    } else {
                        (1.0, 0.0)
                    };
                    let q = next / sigma;
                    let stochastic = self.method == FewStepMethod::DpmSolver2MSde;
                    let keep = if stochastic { q * q } else { q } as f32;
                    for ((xv, &d), &dp) in x.iter_mut().zip(&denoised).zip(&previous) {
                        *xv = keep * *xv + (1.0 - keep) * (w_now * d - w_prev * dp);
                    }
                    if stochastic && next > 0.0 {
                        let spread = (next * (1.0 - q * q).sqrt()) as f32;
                        x.iter_mut().for_each(|xv| *xv += spread * rng.sample::<f32, _>(StandardNormal));
                    }
                    std::mem::swap(&mut denoised, &mut previous);
                }
                FewStepMethod::Heun => {
                    // dx̃/dσ̃ = n̂: an Euler step, then (except to σ̃ = 0) the trapezoidal correction.
                    let dsig = (next - sigma) as f32;
                    if let Some(bounds) = &self.denoised_bounds {
                        bounds.bound_noise(&x, &mut noise, 1.0, sigma as f32);
                    }
                    previous.iter_mut().zip(&x).zip(&noise).for_each(|((p, &xv), &nv)| *p = xv + dsig * nv);
                    if next > 0.0 {
                        predict(ws, self.times[i + 1], &previous, &mut denoised);
                        if let Some(bounds) = &self.denoised_bounds {
                            bounds.bound_noise(&previous, &mut denoised, 1.0, next as f32);
                        }
                        for ((xv, &n0), &n1) in x.iter_mut().zip(&noise).zip(&denoised) {
                            *xv += 0.5 * dsig * (n0 + n1);
                        }
                    } else {
                        x.copy_from_slice(&previous);
                    }
                }
            }
        }
        x
    }
}

/// `σ̃(r) = s(r) / m(r)`, increasing in `r`.
fn scaled_sigma(sde: &SdeConfig, r: f64) -> f64 {
    let (m, s) = sde.marginal(r);
    s / m
}

/// The time in `[t0, 1]` at which `σ̃(r) = sigma`, by bisection (σ̃ is increasing for both SDEs).
fn time_of_scaled_sigma(sde: &SdeConfig, sigma: f64, t0: f64) -> f64 {
    let (mut lo, mut hi) = (t0, 1.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if scaled_sigma(sde, mid) < sigma {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// `steps` levels from `high` down to `low` (one level: `high` alone).
fn sigma_levels(high: f64, low: f64, steps: usize, schedule: SigmaSchedule) -> Vec<f64> {
    if steps == 1 {
        return vec![high];
    }
    let at = |i: usize| i as f64 / (steps - 1) as f64;
    match schedule {
        SigmaSchedule::Karras => {
            let (a, b) = (high.powf(1.0 / KARRAS_RHO), low.powf(1.0 / KARRAS_RHO));
            (0..steps).map(|i| (a + at(i) * (b - a)).powf(KARRAS_RHO)).collect()
        }
        SigmaSchedule::LogUniform => (0..steps).map(|i| (high.ln() + at(i) * (low.ln() - high.ln())).exp()).collect(),
    }
}

#[cfg(test)]
mod tests {
    use rand::rngs::StdRng;

    use super::*;
    use crate::config::SamplerConfig;
    use crate::sampler::{Sampler, DENOISED_BOUNDS_MARGIN};
    use crate::sde::{VeSde, VpSde};

    /// The exact noise prediction `E[ε | x_r]` for targets `y ~ N(μ_j + c, v_j)` per dimension `j`
    /// (`c` the one condition value): `x_r ~ N(m (μ + c), m² v + s²)`, so `E[ε | x] = s (x − m μ) / (m² v + s²)`.
    struct GaussianTarget {
        sde: SdeConfig,
        mean: Vec<f64>,
        var: Vec<f64>,
    }

    impl FrozenPolicy for GaussianTarget {
        type Workspace = Vec<f32>;
        fn target_dim(&self) -> usize {
            self.mean.len()
        }
        fn condition_dim(&self) -> usize {
            1
        }
        fn workspace(&self, _rows: usize) -> Vec<f32> {
            Vec::new()
        }
        fn set_condition(&self, ws: &mut Vec<f32>, c: &[f32]) {
            *ws = c.to_vec();
        }
        fn evaluate(&self, ws: &mut Vec<f32>, r: f32, y: &[f32], out: &mut [f32]) {
            let (m, s) = self.sde.marginal(r as f64);
            let dim = self.mean.len();
            for (i, (o, &x)) in out.iter_mut().zip(y).enumerate() {
                let (j, c) = (i % dim, ws[i / dim] as f64);
                let mu = self.mean[j] + c;
                *o = (s * (x as f64 - m * mu) / (m * m * self.var[j] + s * s)) as f32;
            }
        }
    }

    fn config(sde: SdeConfig, sampler: SamplerConfig) -> CdsbConfig {
        CdsbConfig { sde, sampler, ..CdsbConfig::default() }
    }

    fn ve() -> SdeConfig {
        SdeConfig::Ve(VeSde { sigma_min: 0.01, sigma_max: 18.0 })
    }

    fn vp() -> SdeConfig {
        SdeConfig::Vp(VpSde { beta_min: 0.1, beta_max: 20.0 })
    }

    fn target(sde: SdeConfig) -> GaussianTarget {
        GaussianTarget { sde, mean: vec![0.7, -0.8], var: vec![0.3f64.powi(2), 1.5f64.powi(2)] }
    }

    fn draw(sampler: &Sampler, policy: &GaussianTarget, conditions: &[f32], seed: u64, threads: usize) -> Vec<f32> {
        sampler.sample(policy, conditions, &mut StdRng::seed_from_u64(seed), threads)
    }

    /// Mean and standard deviation of column `j` of `dim`-column `x`.
    fn column_moments(x: &[f32], dim: usize, j: usize) -> (f64, f64) {
        let col: Vec<f64> = x.iter().skip(j).step_by(dim).map(|&v| v as f64).collect();
        let n = col.len() as f64;
        let mean = col.iter().sum::<f64>() / n;
        (mean, (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt())
    }

    /// The exact probability flow is linear for a Gaussian target: `ỹ − μ = k (x̃_1 − μ)` with
    /// `k = √(v / (v + σ̃(1)²))`. From the sampler's prior `x̃_1 ~ N(0, (P/m(1))²)` it ends at
    /// `N(μ (1 − k), (k P / m(1))²)`, which differs from the target `N(μ, v)` by the prior's
    /// mismatch (the prior assumes zero-mean, unit-variance data).
    fn exact_flow_moments(flow: &FewStepSampler, mean: f64, var: f64) -> (f64, f64) {
        let (m1, _) = flow.sde.marginal(1.0);
        let k = (var / (var + scaled_sigma(&flow.sde, 1.0).powi(2))).sqrt();
        (mean * (1.0 - k), k * flow.prior_std / m1)
    }

    #[test]
    fn dpm_solver_reproduces_a_gaussian_target_with_the_exact_denoiser() {
        let n = 20_000;
        for (sde, method) in [(ve(), "VE"), (vp(), "VP")] {
            // Enough steps that the discretisation bias is far below the standard errors (at 15
            // steps it is 1.5–2.5% of the std here; `solvers_converge…` covers the steps).
            let sampler_config = SamplerConfig::DpmSolver2M { steps: 60, schedule: SigmaSchedule::LogUniform };
            let sampler = Sampler::new(&config(sde, sampler_config));
            let Sampler::FewStep(flow) = &sampler else { panic!("an ODE sampler") };
            let policy = target(sde);
            let x = draw(&sampler, &policy, &vec![0.0; n], 3, 2);
            for j in 0..2 {
                let (mean, std) = column_moments(&x, 2, j);
                let (true_mean, true_std) = (policy.mean[j], policy.var[j].sqrt());
                let (flow_mean, flow_std) = exact_flow_moments(flow, true_mean, policy.var[j]);
                // The setup: the exact flow from this prior is close to the target.
                assert!((flow_mean - true_mean).abs() < 0.05 * true_std, "{method} flow mean {flow_mean}");
                assert!((flow_std / true_std - 1.0).abs() < 0.02, "{method} flow std {flow_std}");
                // Four standard errors of the sample mean and of the sample std (≈ σ/√(2n)).
                let se_mean = flow_std / (n as f64).sqrt();
                let se_std = flow_std / (2.0 * n as f64).sqrt();
                assert!((mean - flow_mean).abs() < 4.0 * se_mean, "{method} dim {j}: mean {mean} vs {flow_mean}");
                assert!((std - flow_std).abs() < 4.0 * se_std, "{method} dim {j}: std {std} vs {flow_std}");
            }
        }
    }

    /// The exact backward SDE carries any `x̃_1` to the forward process's posterior
    /// `x̃_0 | x̃_1 ~ N(μ + k² (x̃_1 − μ), v (1 − k²))`, `k² = v / (v + σ̃(1)²)`; from the sampler's
    /// prior `N(0, (P/m(1))²)` it ends at `N(μ (1 − k²), v (1 − k²) + k⁴ (P/m(1))²)`.
    fn exact_sde_moments(sampler: &FewStepSampler, mean: f64, var: f64) -> (f64, f64) {
        let (m1, _) = sampler.sde.marginal(1.0);
        let k2 = var / (var + scaled_sigma(&sampler.sde, 1.0).powi(2));
        let prior = sampler.prior_std / m1;
        (mean * (1.0 - k2), (var * (1.0 - k2) + k2 * k2 * prior * prior).sqrt())
    }

    #[test]
    fn sde_dpm_solver_reproduces_a_gaussian_target_with_the_exact_denoiser() {
        let n = 20_000;
        for (sde, name) in [(ve(), "VE"), (vp(), "VP")] {
            let sampler_config = SamplerConfig::DpmSolver2MSde { steps: 100, schedule: SigmaSchedule::LogUniform };
            let sampler = Sampler::new(&config(sde, sampler_config));
            let Sampler::FewStep(few) = &sampler else { panic!("a few-step sampler") };
            let policy = target(sde);
            let x = draw(&sampler, &policy, &vec![0.0; n], 3, 2);
            for j in 0..2 {
                let (mean, std) = column_moments(&x, 2, j);
                let (exact_mean, exact_std) = exact_sde_moments(few, policy.mean[j], policy.var[j]);
                // Four standard errors, plus 1% of the std for the discretisation at 100 steps
                // (first order in the step's noise: the step is 0.08 in ln σ̃ here).
                let se_mean = exact_std / (n as f64).sqrt();
                let se_std = exact_std / (2.0 * n as f64).sqrt();
                let allowance = 0.01 * exact_std;
                assert!(
                    (mean - exact_mean).abs() < 4.0 * se_mean + allowance,
                    "{name} dim {j}: mean {mean} vs {exact_mean}"
                );
                assert!((std - exact_std).abs() < 4.0 * se_std + allowance, "{name} dim {j}: std {std} vs {exact_std}");
            }
        }
    }

    #[test]
    fn solvers_converge_at_second_order_as_steps_grow() {
        // The same prior draws through ever finer schedules: the largest deviation from a
        // 2000-step solution must shrink about 4× per doubling of the steps (second order; from
        // 16 steps on, the asymptotic regime on these schedules).
        let conditions: Vec<f32> = (0..512).map(|i| (i % 7) as f32 * 0.3 - 1.0).collect();
        for sde in [ve(), vp()] {
            let policy = target(sde);
            for (name, make) in [
                (
                    "dpm_solver_2m",
                    (|steps| SamplerConfig::DpmSolver2M { steps, schedule: SigmaSchedule::Karras })
                        as fn(usize) -> SamplerConfig,
                ),
                ("heun", |steps| SamplerConfig::Heun { steps, schedule: SigmaSchedule::Karras }),
            ] {
                let run = |steps| draw(&Sampler::new(&config(sde, make(steps))), &policy, &conditions, 9, 1);
                let reference = run(2000);
                let errors: Vec<f64> = [16, 32, 64, 128]
                    .iter()
                    .map(|&steps| {
                        run(steps).iter().zip(&reference).map(|(a, b)| (a - b).abs() as f64).fold(0.0, f64::max)
                    })
                    .collect();
                for w in errors.windows(2) {
                    assert!(w[1] < w[0] / 3.0, "{name} on {sde:?}: errors {errors:?} do not fall at second order");
                }
            }
        }
    }

    #[test]
    fn samples_depend_on_the_rng_only_not_on_threads() {
        let conditions: Vec<f32> = (0..1000).map(|i| (i % 5) as f32 * 0.5).collect();
        let policy = target(ve());
        let schedule = SigmaSchedule::default();
        // The SDE solver also draws its step noise from the chunks' generators.
        for sampler_config in
            [SamplerConfig::DpmSolver2M { steps: 15, schedule }, SamplerConfig::DpmSolver2MSde { steps: 15, schedule }]
        {
            let sampler = Sampler::new(&config(ve(), sampler_config));
            let one = draw(&sampler, &policy, &conditions, 4, 1);
            assert_eq!(one, draw(&sampler, &policy, &conditions, 4, 3));
            assert_ne!(one, draw(&sampler, &policy, &conditions, 5, 1));
        }
    }

    /// The exact noise prediction of a [`GaussianTarget`], except on inputs beyond
    /// `3` standard deviations of the noisy marginal, where it extrapolates as badly as a network
    /// can: `−1000 ×` the exact prediction, a denoised value a thousand times the noise level
    /// away, on the far side of the target.
    struct ExtrapolatesBadly(GaussianTarget);

    impl FrozenPolicy for ExtrapolatesBadly {
        type Workspace = Vec<f32>;
        fn target_dim(&self) -> usize {
            self.0.target_dim()
        }
        fn condition_dim(&self) -> usize {
            1
        }
        fn workspace(&self, rows: usize) -> Vec<f32> {
            self.0.workspace(rows)
        }
        fn set_condition(&self, ws: &mut Vec<f32>, c: &[f32]) {
            self.0.set_condition(ws, c)
        }
        fn evaluate(&self, ws: &mut Vec<f32>, r: f32, y: &[f32], out: &mut [f32]) {
            self.0.evaluate(ws, r, y, out);
            let (m, s) = self.0.sde.marginal(r as f64);
            let dim = self.0.mean.len();
            for (i, (o, &x)) in out.iter_mut().zip(y).enumerate() {
                let sd = (m * m * self.0.var[i % dim] + s * s).sqrt();
                if (x as f64 - m * (self.0.mean[i % dim] + ws[i / dim] as f64)).abs() > 3.0 * sd {
                    *o *= -1000.0;
                }
            }
        }
    }

    /// Every sampler the bounds apply to: the three few-step solvers at 15 steps and
    /// Euler–Maruyama on the default grid.
    fn all_samplers(sde: SdeConfig) -> Vec<Sampler> {
        let schedule = SigmaSchedule::LogUniform;
        [
            SamplerConfig::DpmSolver2M { steps: 15, schedule },
            SamplerConfig::DpmSolver2MSde { steps: 15, schedule },
            SamplerConfig::Heun { steps: 15, schedule },
            SamplerConfig::EulerMaruyama,
        ]
        .into_iter()
        .map(|solver| Sampler::new(&config(sde, solver)))
        .collect()
    }

    /// Bounds `width` target standard deviations either side of each dimension's mean.
    fn bounds_around(policy: &GaussianTarget, width: f64) -> DenoisedBounds {
        let at = |sign: f64| -> Vec<f32> {
            policy.mean.iter().zip(&policy.var).map(|(&m, &v)| (m + sign * width * v.sqrt()) as f32).collect()
        };
        DenoisedBounds { low: at(-1.0), high: at(1.0) }
    }

    #[test]
    fn bounded_denoising_keeps_a_network_that_extrapolates_badly_from_overflowing() {
        let n = 4000;
        for sde in [ve(), vp()] {
            let policy = ExtrapolatesBadly(target(sde));
            let bounds = bounds_around(&policy.0, 6.0);
            for sampler in all_samplers(sde) {
                let name = format!("{sde:?} {sampler:?}");
                let free = sampler.sample(&policy, &vec![0.0; n], &mut StdRng::seed_from_u64(1), 2);
                let runaway = free.iter().filter(|v| !v.is_finite() || v.abs() >= 1e6).count();
                assert!(runaway > 0, "{name}: the unbounded sampler should run away on some tail draws");
                let bounded = sampler.clone().with_denoised_bounds(Some(bounds.clone()));
                let x = bounded.sample(&policy, &vec![0.0; n], &mut StdRng::seed_from_u64(1), 2);
                // The samples are finite and inside the bounds: a few-step solver's last step
                // returns the denoised estimate itself. Euler–Maruyama's last state is a step
                // towards it, off by its discretisation, so it is only held from running away:
                // within the bounds' own width of them.
                let em = matches!(sampler, Sampler::EulerMaruyama(_));
                for (i, v) in x.iter().enumerate() {
                    let j = i % 2;
                    let slack = if em { bounds.high[j] - bounds.low[j] } else { 1e-4 };
                    assert!(v.is_finite(), "{name}: sample {i} is {v}");
                    assert!(
                        *v >= bounds.low[j] - slack && *v <= bounds.high[j] + slack,
                        "{name}: sample {i} = {v} outside [{}, {}]",
                        bounds.low[j],
                        bounds.high[j]
                    );
                }
            }
        }
    }

    #[test]
    fn bounds_the_exact_denoiser_keeps_within_change_no_sample() {
        let conditions: Vec<f32> = (0..2000).map(|i| (i % 5) as f32 * 0.1).collect();
        for sde in [ve(), vp()] {
            let policy = target(sde);
            // The targets' means move with the condition by up to 0.4; 12 standard deviations
            // of room hold every posterior mean the exact denoiser gives.
            let bounds = bounds_around(&policy, 12.0);
            for sampler in all_samplers(sde) {
                let free = draw(&sampler, &policy, &conditions, 2, 2);
                let bounded =
                    draw(&sampler.clone().with_denoised_bounds(Some(bounds.clone())), &policy, &conditions, 2, 2);
                assert_eq!(free, bounded, "{sde:?} {sampler:?}");
            }
        }
    }

    #[test]
    fn bounds_of_targets_widen_their_range_by_the_margin() {
        let targets = [0.0, -1.0, 2.0, 1.0, 1.0, 3.0];
        let bounds = DenoisedBounds::of_targets(&targets, 2);
        let m = DENOISED_BOUNDS_MARGIN;
        assert_eq!(bounds.low, vec![-2.0 * m, -1.0 - 4.0 * m]);
        assert_eq!(bounds.high, vec![2.0 + 2.0 * m, 3.0 + 4.0 * m]);
    }

    #[test]
    fn schedules_span_the_prior_to_t0_and_count_calls() {
        let c = config(vp(), SamplerConfig::Heun { steps: 6, schedule: SigmaSchedule::LogUniform });
        let Sampler::FewStep(flow) = Sampler::new(&c) else { panic!("an ODE sampler") };
        assert_eq!((flow.times.len(), flow.network_calls()), (6, 11));
        assert_eq!((flow.times[0], flow.times[5]), (1.0, c.t0));
        assert!(flow.times.windows(2).all(|w| w[1] < w[0]), "{:?}", flow.times);
        // Log-uniform levels in σ̃: equal ratios between neighbours.
        let ratios: Vec<f64> =
            flow.times.windows(2).map(|w| scaled_sigma(&c.sde, w[0]) / scaled_sigma(&c.sde, w[1])).collect();
        assert!(ratios.iter().all(|q| (q / ratios[0] - 1.0).abs() < 1e-6), "{ratios:?}");
        // Karras levels: small steps in σ at the data end, large ones at the prior (in ln σ the
        // other way round: the last ratio exceeds the first).
        let karras = sigma_levels(80.0, 0.002, 10, SigmaSchedule::Karras);
        assert!((karras[0] - 80.0).abs() < 1e-9 && (karras[9] - 0.002).abs() < 1e-12);
        assert!(karras[8] - karras[9] < karras[0] - karras[1]);
        assert!(karras[8] / karras[9] > karras[0] / karras[1]);
    }
}
