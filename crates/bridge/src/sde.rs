//! Reference SDEs `dX = f(X, r) dr + g(r) dW` with linear drift, and the time grid they are solved on.

use serde::{Deserialize, Serialize};

/// A reference SDE with linear drift `f(x, r) = drift_coef(r) · x` and scalar diffusion `g(r)`.
///
/// `marginal(r)` is the Gaussian perturbation kernel `x_r | x_0 ~ N(m(r) x_0, s(r)² I)` used by
/// denoising score matching, and `prior_std` the scale of `p_prior = N(0, prior_std² I)`.
pub trait Sde {
    /// The drift coefficient `a(r)` in `f(x, r) = a(r) x`.
    fn drift_coef(&self, r: f64) -> f64;
    /// The diffusion `g(r)`.
    fn diffusion(&self, r: f64) -> f64;
    /// Mean scale `m(r)` and standard deviation `s(r)` of `x_r` given `x_0`.
    fn marginal(&self, r: f64) -> (f64, f64);
    /// Standard deviation of the prior at `r = 1`.
    fn prior_std(&self) -> f64;
}

/// Variance-exploding SDE: `σ(r) = σmin (σmax/σmin)^r`, `g = σ(r) sqrt(2 ln(σmax/σmin))`, `f = 0`.
///
/// Following the reference code (score_sde, CSBI), the marginal std is `σ(r)` itself: `x_0` is taken
/// to carry noise of scale `σmin`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VeSde {
    /// Smallest noise scale, at `r = 0`.
    pub sigma_min: f64,
    /// Largest noise scale, at `r = 1`; also the prior's std.
    pub sigma_max: f64,
}

impl VeSde {
    fn sigma(&self, r: f64) -> f64 {
        self.sigma_min * (self.sigma_max / self.sigma_min).powf(r)
    }
}

impl Sde for VeSde {
    fn drift_coef(&self, _r: f64) -> f64 {
        0.0
    }
    fn diffusion(&self, r: f64) -> f64 {
        self.sigma(r) * (2.0 * (self.sigma_max / self.sigma_min).ln()).sqrt()
    }
    fn marginal(&self, r: f64) -> (f64, f64) {
        (1.0, self.sigma(r))
    }
    fn prior_std(&self) -> f64 {
        self.sigma_max
    }
}

/// Variance-preserving SDE with linear `β(r) = βmin + r (βmax − βmin)`: `f = −β x / 2`, `g = sqrt β`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VpSde {
    /// `β(0)`.
    pub beta_min: f64,
    /// `β(1)`.
    pub beta_max: f64,
}

impl VpSde {
    fn beta(&self, r: f64) -> f64 {
        self.beta_min + r * (self.beta_max - self.beta_min)
    }
}

impl Sde for VpSde {
    fn drift_coef(&self, r: f64) -> f64 {
        -0.5 * self.beta(r)
    }
    fn diffusion(&self, r: f64) -> f64 {
        self.beta(r).sqrt()
    }
    fn marginal(&self, r: f64) -> (f64, f64) {
        // ∫₀ʳ β = βmin r + (βmax − βmin) r² / 2; m = exp(−½ ∫β), s² = 1 − m².
        let integral = self.beta_min * r + 0.5 * (self.beta_max - self.beta_min) * r * r;
        let m = (-0.5 * integral).exp();
        (m, (1.0 - m * m).sqrt())
    }
    fn prior_std(&self) -> f64 {
        1.0
    }
}

/// The SDE of a model, as stored in its configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SdeConfig {
    /// Variance exploding.
    Ve(VeSde),
    /// Variance preserving.
    Vp(VpSde),
}

impl Default for SdeConfig {
    /// VE with σ from 0.01 to 18, the setting of the PyTorch Diff-MB reference.
    fn default() -> Self {
        SdeConfig::Ve(VeSde { sigma_min: 0.01, sigma_max: 18.0 })
    }
}

impl SdeConfig {
    /// Checks that the parameters describe a valid SDE.
    pub fn validate(&self) -> Result<(), String> {
        match self {
            SdeConfig::Ve(s) if !(s.sigma_min > 0.0 && s.sigma_max > s.sigma_min) => {
                Err(format!("VE SDE needs 0 < sigma_min < sigma_max, got {} and {}", s.sigma_min, s.sigma_max))
            }
            SdeConfig::Vp(s) if !(s.beta_min > 0.0 && s.beta_max >= s.beta_min) => {
                Err(format!("VP SDE needs 0 < beta_min <= beta_max, got {} and {}", s.beta_min, s.beta_max))
            }
            _ => Ok(()),
        }
    }
}

impl Sde for SdeConfig {
    fn drift_coef(&self, r: f64) -> f64 {
        match self {
            SdeConfig::Ve(s) => s.drift_coef(r),
            SdeConfig::Vp(s) => s.drift_coef(r),
        }
    }
    fn diffusion(&self, r: f64) -> f64 {
        match self {
            SdeConfig::Ve(s) => s.diffusion(r),
            SdeConfig::Vp(s) => s.diffusion(r),
        }
    }
    fn marginal(&self, r: f64) -> (f64, f64) {
        match self {
            SdeConfig::Ve(s) => s.marginal(r),
            SdeConfig::Vp(s) => s.marginal(r),
        }
    }
    fn prior_std(&self) -> f64 {
        match self {
            SdeConfig::Ve(s) => s.prior_std(),
            SdeConfig::Vp(s) => s.prior_std(),
        }
    }
}

/// The uniform grid `r_k = t0 + k (1 − t0) / N`, `k = 0..=N`, on which trajectories are simulated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeGrid {
    /// Smallest time `r_0` (the data end; 0 itself is avoided because `s(0)` may vanish).
    pub t0: f64,
    /// Number of Euler–Maruyama steps `N`.
    pub steps: usize,
}

impl TimeGrid {
    /// Step size `dt = (1 − t0) / N`.
    pub fn dt(&self) -> f64 {
        (1.0 - self.t0) / self.steps as f64
    }
    /// Time `r_k`.
    pub fn time(&self, k: usize) -> f64 {
        self.t0 + k as f64 * self.dt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-9 * b.abs().max(1.0), "{a} vs {b}");
    }

    #[test]
    fn ve_matches_hand_computed_values() {
        let s = VeSde { sigma_min: 0.01, sigma_max: 100.0 };
        // σ(½) = 0.01 · 10⁴^½ = 1; g(½) = 1 · sqrt(2 ln 10⁴) = sqrt(18.420680743952367).
        close(s.marginal(0.5).1, 1.0);
        close(s.diffusion(0.5), 4.291932052578694);
        close(s.marginal(1.0).1, 100.0);
        close(s.marginal(0.0).1, 0.01);
        assert_eq!(s.marginal(0.3).0, 1.0);
        assert_eq!(s.drift_coef(0.7), 0.0);
        assert_eq!(s.prior_std(), 100.0);
    }

    #[test]
    fn vp_matches_hand_computed_values() {
        let s = VpSde { beta_min: 0.1, beta_max: 20.0 };
        // β(½) = 10.05; ∫₀^½ β = 0.05 + 19.9/8 = 2.5375; m = e^{−1.26875} = 0.281183
        close(s.drift_coef(0.5), -5.025);
        close(s.diffusion(0.5), 10.05f64.sqrt());
        let (m, std) = s.marginal(0.5);
        close(m, (-1.26875f64).exp());
        close(m, 0.28118288079675235);
        close(std, (1.0 - m * m).sqrt());
        assert_eq!(s.prior_std(), 1.0);
    }

    #[test]
    fn vp_marginal_variance_solves_its_ode() {
        // For x_0 = 0 the variance obeys d Var/dr = 2 a(r) Var + g(r)², with Var = s².
        let s = VpSde { beta_min: 0.1, beta_max: 20.0 };
        let (r, h) = (0.37, 1e-6);
        let var = |r: f64| s.marginal(r).1.powi(2);
        let lhs = (var(r + h) - var(r - h)) / (2.0 * h);
        let rhs = 2.0 * s.drift_coef(r) * var(r) + s.diffusion(r).powi(2);
        assert!((lhs - rhs).abs() < 1e-6, "{lhs} vs {rhs}");
    }

    #[test]
    fn grid_spans_t0_to_one() {
        let g = TimeGrid { t0: 0.001, steps: 50 };
        close(g.time(0), 0.001);
        close(g.time(50), 1.0);
        close(g.dt(), 0.999 / 50.0);
    }

    #[test]
    fn config_round_trips_through_json() {
        let c = SdeConfig::Vp(VpSde { beta_min: 0.1, beta_max: 20.0 });
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(json, r#"{"kind":"vp","beta_min":0.1,"beta_max":20.0}"#);
        assert_eq!(serde_json::from_str::<SdeConfig>(&json).unwrap(), c);
        assert!(SdeConfig::Ve(VeSde { sigma_min: 1.0, sigma_max: 0.5 }).validate().is_err());
    }
}
