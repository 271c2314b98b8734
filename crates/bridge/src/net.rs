//! Networks for the policies `Ẑ(r, y; c)` and `Z(r, y; c)` and for the reward and termination heads.
//!
//! Each network exists twice: as a candle module (trained with autograd) and frozen, as plain `f32`
//! buffers evaluated by the kernels of `fast.rs` on the sampling hot path.

use candle_core::{Module, Result as CResult, Tensor};
use candle_nn::{Linear, VarBuilder};
use ope_core::ModelError;
use serde::{Deserialize, Serialize};

use ope_nn::kernels::{fill_rows, matmul, silu_inplace, silu_then_bias};
use ope_nn::FrozenLinear;

/// A policy network `(r, y; c) ↦ ℝ^{dim y}` trained with candle.
pub trait PolicyNetwork {
    /// Its frozen, fast-to-evaluate form.
    type Frozen: FrozenPolicy;
    /// Evaluates the network on a batch: `r` holds one diffusion time per row, `y` is
    /// `batch × target_dim` (the diffusing block), `c` is `batch × condition_dim` (fed clean).
    fn forward(&self, r: &[f32], y: &Tensor, c: &Tensor) -> CResult<Tensor>;
    /// Copies the current weights into the frozen form.
    fn freeze(&self) -> Result<Self::Frozen, ModelError>;
}

/// A frozen policy network evaluated on preallocated buffers.
///
/// All rows of one `evaluate` call share the diffusion time `r`, as on a simulation grid, so
/// per-time work is done once per call; the condition's contribution is computed once per
/// `set_condition` and reused at every time step.
pub trait FrozenPolicy: Send + Sync {
    /// Buffers for up to a fixed number of rows.
    type Workspace: Send;
    /// Dimension of the target `y`.
    fn target_dim(&self) -> usize;
    /// Dimension of the condition `c`.
    fn condition_dim(&self) -> usize;
    /// Allocates buffers for up to `rows` rows.
    fn workspace(&self, rows: usize) -> Self::Workspace;
    /// Sets the conditions (`rows × condition_dim`) of the next evaluations.
    fn set_condition(&self, ws: &mut Self::Workspace, c: &[f32]);
    /// Writes the network output at time `r` for `y` (`rows × target_dim`) into `out`.
    fn evaluate(&self, ws: &mut Self::Workspace, r: f32, y: &[f32], out: &mut [f32]);
}

/// Shape of the residual MLP policy network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ResidualMlpConfig {
    /// Width of the hidden layers.
    pub hidden: usize,
    /// Number of residual blocks.
    pub blocks: usize,
    /// Size of the sinusoidal time embedding (even).
    pub time_embed: usize,
    /// The embedding sees `r · time_scale` (DDPM's discrete times run to 1000).
    pub time_scale: f64,
    /// Longest period of the sinusoidal embedding.
    pub max_period: f64,
}

impl Default for ResidualMlpConfig {
    fn default() -> Self {
        ResidualMlpConfig { hidden: 256, blocks: 3, time_embed: 128, time_scale: 1000.0, max_period: 10_000.0 }
    }
}

/// Sinusoidal embedding `[sin(r' ω_i), cos(r' ω_i)]`, `ω_i = max_period^{−i/half}`, `r' = r·scale`,
/// computed in f64 so that the candle and frozen networks see identical inputs.
/// `out.len()` is the embedding size.
pub(crate) fn sinusoid(r: f32, time_scale: f64, max_period: f64, out: &mut [f32]) {
    let half = out.len() / 2;
    let t = r as f64 * time_scale;
    for i in 0..half {
        let (sin, cos) = (t * frequency(i, half, max_period)).sin_cos();
        out[i] = sin as f32;
        out[half + i] = cos as f32;
    }
}

fn frequency(i: usize, half: usize, max_period: f64) -> f64 {
    (-(max_period.ln()) * i as f64 / half as f64).exp()
}

/// The frequencies `ω_i` of a [`sinusoid`] embedding of size `size`.
pub(crate) fn frequencies(size: usize, max_period: f64) -> Vec<f64> {
    (0..size / 2).map(|i| frequency(i, size / 2, max_period)).collect()
}

/// [`sinusoid`] with its frequencies computed once (the same values): the training step embeds
/// one time per row.
pub(crate) fn sinusoid_at(r: f32, time_scale: f64, freqs: &[f64], out: &mut [f32]) {
    let half = freqs.len();
    let t = r as f64 * time_scale;
    for (i, &w) in freqs.iter().enumerate() {
        let (sin, cos) = (t * w).sin_cos();
        out[i] = sin as f32;
        out[half + i] = cos as f32;
    }
}

/// One residual block: `h ← h + lin2(silu(lin1(silu(h)) + time(t_h)))`.
#[derive(Debug, Clone)]
pub struct ResidualBlock {
    lin1: Linear,
    time: Linear,
    lin2: Linear,
}

impl ResidualBlock {
    fn new(hidden: usize, vb: VarBuilder) -> CResult<Self> {
        Ok(ResidualBlock {
            lin1: candle_nn::linear(hidden, hidden, vb.pp("lin1"))?,
            time: candle_nn::linear(hidden, hidden, vb.pp("time"))?,
            lin2: candle_nn::linear(hidden, hidden, vb.pp("lin2"))?,
        })
    }
}

/// Residual MLP with a sinusoidal time embedding: the default policy network.
#[derive(Debug, Clone)]
pub struct ResidualMlp {
    time: Linear,
    input: Linear,
    blocks: Vec<ResidualBlock>,
    out: Linear,
    cfg: ResidualMlpConfig,
    target_dim: usize,
    condition_dim: usize,
}

impl ResidualMlp {
    /// Builds the network under `vb` (keys `time`, `input`, `blocks.{i}.{lin1,time,lin2}`, `out`).
    pub fn new(cfg: &ResidualMlpConfig, target_dim: usize, condition_dim: usize, vb: VarBuilder) -> CResult<Self> {
        let h = cfg.hidden;
        Ok(ResidualMlp {
            time: candle_nn::linear(cfg.time_embed, h, vb.pp("time"))?,
            input: candle_nn::linear(target_dim + condition_dim, h, vb.pp("input"))?,
            blocks: (0..cfg.blocks)
                .map(|i| ResidualBlock::new(h, vb.pp(format!("blocks.{i}"))))
                .collect::<CResult<_>>()?,
            out: candle_nn::linear(h, target_dim, vb.pp("out"))?,
            cfg: cfg.clone(),
            target_dim,
            condition_dim,
        })
    }
}

impl PolicyNetwork for ResidualMlp {
    type Frozen = FrozenResidualMlp;

    fn forward(&self, r: &[f32], y: &Tensor, c: &Tensor) -> CResult<Tensor> {
        // 1. Time embedding, one row per sample.
        let te = self.cfg.time_embed;
        let mut emb = vec![0.0f32; r.len() * te];
        for (row, &ri) in emb.chunks_exact_mut(te).zip(r) {
            sinusoid(ri, self.cfg.time_scale, self.cfg.max_period, row);
        }
        let emb = Tensor::from_vec(emb, (r.len(), te), y.device())?.to_dtype(y.dtype())?;
        let th = self.time.forward(&emb)?.silu()?;
        // 2. Input layer on [y, c], plus the time features.
        let mut h = (self.input.forward(&Tensor::cat(&[y, c], 1)?)? + &th)?;
        // 3. Residual blocks.
        for b in &self.blocks {
            let u = (b.lin1.forward(&h.silu()?)? + b.time.forward(&th)?)?.silu()?;
            h = (h + b.lin2.forward(&u)?)?;
        }
        // 4. Output layer.
        self.out.forward(&h.silu()?)
    }

    fn freeze(&self) -> Result<FrozenResidualMlp, ModelError> {
        let input = FrozenLinear::from_linear(&self.input)?;
        let (dy, dc, h) = (self.target_dim, self.condition_dim, self.cfg.hidden);
        // Split the (transposed) input weight into its y and c rows: the c part is computed once
        // per condition.
        let (w_y, w_c) = (input.w[..dy * h].to_vec(), input.w[dy * h..].to_vec());
        debug_assert_eq!(w_c.len(), dc * h);
        let blocks = self
            .blocks
            .iter()
            .map(|b| {
                let mut lin1 = FrozenLinear::from_linear(&b.lin1)?;
                let time = FrozenLinear::from_linear(&b.time)?;
                // Both biases of the first inner layer are added to the same pre-activation.
                lin1.b.iter_mut().zip(&time.b).for_each(|(a, t)| *a += t);
                Ok(FrozenBlock { lin1, time_w: time.w, lin2: FrozenLinear::from_linear(&b.lin2)? })
            })
            .collect::<Result<_, ModelError>>()?;
        Ok(FrozenResidualMlp {
            cfg: self.cfg.clone(),
            target_dim: dy,
            condition_dim: dc,
            time: FrozenLinear::from_linear(&self.time)?,
            w_y,
            w_c,
            b_in: input.b,
            blocks,
            out: FrozenLinear::from_linear(&self.out)?,
            zeros: vec![0.0; h],
        })
    }
}

#[derive(Debug, Clone)]
struct FrozenBlock {
    // Bias holds lin1.b + time.b.
    lin1: FrozenLinear,
    time_w: Vec<f32>,
    lin2: FrozenLinear,
}

/// The frozen [`ResidualMlp`].
#[derive(Debug, Clone)]
pub struct FrozenResidualMlp {
    cfg: ResidualMlpConfig,
    target_dim: usize,
    condition_dim: usize,
    time: FrozenLinear,
    w_y: Vec<f32>,
    w_c: Vec<f32>,
    b_in: Vec<f32>,
    blocks: Vec<FrozenBlock>,
    out: FrozenLinear,
    zeros: Vec<f32>,
}

/// Buffers of a [`FrozenResidualMlp`] for up to `capacity` rows.
#[derive(Debug)]
pub struct MlpWorkspace {
    capacity: usize,
    rows: usize,
    cond: Vec<f32>,
    h: Vec<f32>,
    a: Vec<f32>,
    u: Vec<f32>,
    emb: Vec<f32>,
    th: Vec<f32>,
    block_bias: Vec<f32>,
}

impl FrozenPolicy for FrozenResidualMlp {
    type Workspace = MlpWorkspace;

    fn target_dim(&self) -> usize {
        self.target_dim
    }

    fn condition_dim(&self) -> usize {
        self.condition_dim
    }

    fn workspace(&self, rows: usize) -> MlpWorkspace {
        let h = self.cfg.hidden;
        MlpWorkspace {
            capacity: rows,
            rows: 0,
            cond: vec![0.0; rows * h],
            h: vec![0.0; rows * h],
            a: vec![0.0; rows * h],
            u: vec![0.0; rows * h],
            emb: vec![0.0; self.cfg.time_embed],
            th: vec![0.0; h],
            block_bias: vec![0.0; self.blocks.len() * h],
        }
    }

    fn set_condition(&self, ws: &mut MlpWorkspace, c: &[f32]) {
        let rows = c.len() / self.condition_dim.max(1);
        assert!(rows <= ws.capacity, "{rows} rows exceed the workspace capacity {}", ws.capacity);
        ws.rows = rows;
        fill_rows(&mut ws.cond, None, &self.b_in, rows);
        matmul(c, &self.w_c, &mut ws.cond, rows, self.condition_dim, self.cfg.hidden, true);
    }

    fn evaluate(&self, ws: &mut MlpWorkspace, r: f32, y: &[f32], out: &mut [f32]) {
        let (h, rows, n) = (self.cfg.hidden, ws.rows, ws.rows * self.cfg.hidden);
        // 1. Per-time work, shared by all rows: time features and the blocks' time biases.
        sinusoid(r, self.cfg.time_scale, self.cfg.max_period, &mut ws.emb);
        ws.th.copy_from_slice(&self.time.b);
        matmul(&ws.emb, &self.time.w, &mut ws.th, 1, self.time.fan_in, h, true);
        silu_inplace(&mut ws.th);
        for (b, bias) in self.blocks.iter().zip(ws.block_bias.chunks_exact_mut(h)) {
            bias.copy_from_slice(&b.lin1.b);
            matmul(&ws.th, &b.time_w, bias, 1, h, h, true);
        }
        // 2. Input layer: cached condition part + time features + y part.
        fill_rows(&mut ws.h, Some(&ws.cond), &ws.th, rows);
        matmul(y, &self.w_y, &mut ws.h, rows, self.target_dim, h, true);
        // 3. Residual blocks; lin2's bias joins h in the same pass that takes silu(h).
        for (b, bias) in self.blocks.iter().zip(ws.block_bias.chunks_exact(h)) {
            silu_then_bias(&mut ws.h[..n], &mut ws.a[..n], &b.lin2.b);
            fill_rows(&mut ws.u, None, bias, rows);
            matmul(&ws.a, &b.lin1.w, &mut ws.u, rows, h, h, true);
            silu_inplace(&mut ws.u[..n]);
            matmul(&ws.u, &b.lin2.w, &mut ws.h, rows, h, h, true);
        }
        // 4. Output layer.
        silu_then_bias(&mut ws.h[..n], &mut ws.a[..n], &self.zeros);
        fill_rows(out, None, &self.out.b, rows);
        matmul(&ws.a, &self.out.w, out, rows, h, self.out.fan_out(), true);
    }
}

/// Shape of the reward and termination heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct HeadConfig {
    /// Width of the hidden layers.
    pub hidden: usize,
    /// Number of hidden layers.
    pub layers: usize,
    /// Whether the heads also see the (sampled) standardised residual `s' − s`: rewards and
    /// terminations of MuJoCo tasks depend on the next state.
    pub use_next_state: bool,
}

impl Default for HeadConfig {
    fn default() -> Self {
        HeadConfig { hidden: 256, layers: 2, use_next_state: true }
    }
}

/// A plain MLP with SiLU hidden layers and one output: the reward and termination heads.
#[derive(Debug, Clone)]
pub struct MlpHead {
    layers: Vec<Linear>,
}

impl MlpHead {
    /// Builds the head under `vb` (keys `layers.{i}`).
    pub fn new(cfg: &HeadConfig, input_dim: usize, vb: VarBuilder) -> CResult<Self> {
        let mut layers = Vec::with_capacity(cfg.layers + 1);
        let mut fan_in = input_dim;
        for i in 0..cfg.layers {
            layers.push(candle_nn::linear(fan_in, cfg.hidden, vb.pp(format!("layers.{i}")))?);
            fan_in = cfg.hidden;
        }
        layers.push(candle_nn::linear(fan_in, 1, vb.pp(format!("layers.{}", cfg.layers)))?);
        Ok(MlpHead { layers })
    }

    /// The frozen form.
    pub fn freeze(&self) -> Result<FrozenHead, ModelError> {
        Ok(FrozenHead { layers: self.layers.iter().map(FrozenLinear::from_linear).collect::<Result<_, _>>()? })
    }
}

impl Module for MlpHead {
    /// `batch × input_dim ↦ batch × 1`.
    fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let last = self.layers.len() - 1;
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i < last {
                h = h.silu()?;
            }
        }
        Ok(h)
    }
}

/// The frozen [`MlpHead`].
#[derive(Debug, Clone)]
pub struct FrozenHead {
    layers: Vec<FrozenLinear>,
}

impl FrozenHead {
    /// One output per row of `x` (`rows × input_dim`).
    pub fn evaluate(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let last = self.layers.len() - 1;
        let mut cur = x[..rows * self.layers[0].fan_in].to_vec();
        for (i, l) in self.layers.iter().enumerate() {
            let mut next = vec![0.0; rows * l.fan_out()];
            fill_rows(&mut next, None, &l.b, rows);
            matmul(&cur, &l.w, &mut next, rows, l.fan_in, l.fan_out(), true);
            if i < last {
                silu_inplace(&mut next);
            }
            cur = next;
        }
        cur
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use ope_nn::init_seeded;
    use rand::SeedableRng;

    fn tiny() -> ResidualMlpConfig {
        ResidualMlpConfig { hidden: 16, blocks: 2, time_embed: 8, ..Default::default() }
    }

    #[test]
    fn frozen_network_matches_candle() {
        let (dy, dc, rows) = (3, 4, 7);
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let net = ResidualMlp::new(&tiny(), dy, dc, vb.pp("bwd")).unwrap();
        init_seeded(&vm, "bwd.", &[], &mut rand::rngs::StdRng::seed_from_u64(1)).unwrap();
        let y: Vec<f32> = (0..rows * dy).map(|i| (i as f32 * 0.37).sin()).collect();
        let c: Vec<f32> = (0..rows * dc).map(|i| (i as f32 * 0.11).cos()).collect();
        let r = 0.3f32;
        let yt = Tensor::from_vec(y.clone(), (rows, dy), &Device::Cpu).unwrap();
        let ct = Tensor::from_vec(c.clone(), (rows, dc), &Device::Cpu).unwrap();
        let want: Vec<f32> = net.forward(&vec![r; rows], &yt, &ct).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let frozen = net.freeze().unwrap();
        let mut ws = frozen.workspace(10);
        frozen.set_condition(&mut ws, &c);
        let mut got = vec![0.0; rows * dy];
        frozen.evaluate(&mut ws, r, &y, &mut got);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }

    #[test]
    fn zero_layers_start_at_zero_and_init_is_seeded() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let net = ResidualMlp::new(&tiny(), 2, 2, vb.pp("fwd")).unwrap();
        init_seeded(&vm, "fwd.", &["fwd.out"], &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap();
        let y = Tensor::ones((5, 2), DType::F32, &Device::Cpu).unwrap();
        let out = net.forward(&[0.5; 5], &y, &y).unwrap();
        assert_eq!(out.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        let first = |vm: &VarMap| {
            vm.data().lock().unwrap()["fwd.input.weight"].flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let vm2 = VarMap::new();
        let _ =
            ResidualMlp::new(&tiny(), 2, 2, VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu).pp("fwd")).unwrap();
        init_seeded(&vm2, "fwd.", &["fwd.out"], &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap();
        assert_eq!(first(&vm), first(&vm2));
    }

    #[test]
    fn frozen_head_matches_candle() {
        let vm = VarMap::new();
        let cfg = HeadConfig { hidden: 8, layers: 2, use_next_state: true };
        let head = MlpHead::new(&cfg, 3, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("reward")).unwrap();
        init_seeded(&vm, "reward.", &[], &mut rand::rngs::StdRng::seed_from_u64(5)).unwrap();
        let x: Vec<f32> = (0..12).map(|i| i as f32 * 0.1 - 0.5).collect();
        let want: Vec<f32> = head
            .forward(&Tensor::from_vec(x.clone(), (4, 3), &Device::Cpu).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let got = head.freeze().unwrap().evaluate(&x, 4);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }
}

#[cfg(test)]
pub(crate) mod gradient_tests {
    //! Autograd against central finite differences in f64, once per trained module: candle has
    //! fused ops that silently drop gradients, so every module's backward pass is checked.
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;
    use ope_nn::init_seeded;
    use rand::SeedableRng;

    /// Compares the gradient of `loss` with central finite differences at a few entries of every
    /// variable of `vm` (which must be `f64`).
    pub(crate) fn check(vm: &VarMap, loss: impl Fn() -> Tensor) {
        let grads = loss().backward().unwrap();
        let vars: Vec<(String, Var)> = {
            let data = vm.data().lock().unwrap();
            let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let h = 1e-6;
        for (name, var) in vars {
            let g: Vec<f64> = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"))
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f64> = var.flatten_all().unwrap().to_vec1().unwrap();
            // A few entries per variable, spread over it.
            for j in [0, base.len() / 2, base.len() - 1] {
                let eval = |delta: f64| {
                    let mut w = base.clone();
                    w[j] += delta;
                    var.set(&Tensor::from_vec(w, var.shape(), &Device::Cpu).unwrap()).unwrap();
                    let l = loss().to_scalar::<f64>().unwrap();
                    var.set(&Tensor::from_vec(base.clone(), var.shape(), &Device::Cpu).unwrap()).unwrap();
                    l
                };
                let fd = (eval(h) - eval(-h)) / (2.0 * h);
                assert!(
                    (fd - g[j]).abs() <= 1e-6 + 1e-5 * fd.abs().max(g[j].abs()),
                    "{name}[{j}]: autograd {} vs finite difference {fd}",
                    g[j]
                );
            }
        }
    }

    #[test]
    fn residual_mlp_gradients_match_finite_differences() {
        let vm = VarMap::new();
        let cfg = ResidualMlpConfig { hidden: 6, blocks: 2, time_embed: 4, ..Default::default() };
        let net =
            ResidualMlp::new(&cfg, 2, 3, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu).pp("bwd")).unwrap();
        init_seeded(&vm, "", &[], &mut rand::rngs::StdRng::seed_from_u64(9)).unwrap();
        let y =
            Tensor::from_vec((0..8).map(|i| (i as f64 * 0.7).sin()).collect::<Vec<_>>(), (4, 2), &Device::Cpu).unwrap();
        let c = Tensor::from_vec((0..12).map(|i| (i as f64 * 0.3).cos()).collect::<Vec<_>>(), (4, 3), &Device::Cpu)
            .unwrap();
        let target = (&y * 0.5).unwrap();
        // The weighted squared error of the DSM and bridge losses.
        let w = Tensor::from_vec(vec![1.0f64, 0.5, 2.0, 0.1], (4, 1), &Device::Cpu).unwrap();
        check(&vm, || {
            let d = (net.forward(&[0.1, 0.4, 0.7, 0.95], &y, &c).unwrap() - &target).unwrap();
            d.sqr().unwrap().broadcast_mul(&w).unwrap().mean_all().unwrap()
        });
    }

    #[test]
    fn head_gradients_match_finite_differences() {
        let vm = VarMap::new();
        let cfg = HeadConfig { hidden: 5, layers: 2, use_next_state: true };
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
        let reward = MlpHead::new(&cfg, 3, vb.pp("reward")).unwrap();
        let terminal = MlpHead::new(&cfg, 3, vb.pp("terminal")).unwrap();
        init_seeded(&vm, "", &[], &mut rand::rngs::StdRng::seed_from_u64(4)).unwrap();
        let x =
            Tensor::from_vec((0..15).map(|i| (i as f64 * 0.9).sin() * 2.0).collect::<Vec<_>>(), (5, 3), &Device::Cpu)
                .unwrap();
        let r = Tensor::from_vec(vec![0.5f64, -1.0, 0.0, 2.0, 1.0], (5, 1), &Device::Cpu).unwrap();
        let t = Tensor::from_vec(vec![0.0f64, 1.0, 0.0, 0.0, 1.0], (5, 1), &Device::Cpu).unwrap();
        check(&vm, || {
            let mse = (reward.forward(&x).unwrap() - &r).unwrap().sqr().unwrap().mean_all().unwrap();
            (mse + ope_nn::bce_with_logits(&terminal.forward(&x).unwrap(), &t).unwrap()).unwrap()
        });
    }
}
