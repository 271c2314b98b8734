//! The regression step of the residual MLP ([`crate::ResidualMlp`] behind
//! [`crate::BridgeNetwork`]'s input preconditioning) as a hand-written forward and backward pass
//! on the optimiser's host weights, without candle tensors: the DSM step, and with per-row
//! weights the bridge stages' steps, which regress either policy on targets from a trajectory
//! cache.
//!
//! candle's autograd builds a graph of allocating tensor ops each step, and its elementwise ops
//! (SiLU, the broadcasts) run one element at a time; for a 256-wide MLP they cost more than the
//! matmuls. Here every layer is one gemm call on preallocated buffers and SiLU and its derivative
//! are vectorised passes (`ope_nn::dense`, `ope_nn::kernels`). Consecutive rows that share a
//! diffusion time (`DsmConfig::rows_per_time`) share the time path too: the embedding, the time
//! layer and each block's time projection run once per distinct time and are broadcast to its
//! rows, and their gradients are summed over those rows first. The batch is split into two halves
//! whatever the thread count, each half's gradients are computed as a task of rayon's pool (on
//! two threads when it has them) and summed in a fixed order, so a seed gives the same weights
//! on any machine.
//! The tests compare every gradient with candle's autograd on the same weights and batch.

use gemm::Parallelism;
use ope_core::ModelError;
use ope_nn::dense::Dense;
use ope_nn::kernels::{add_silu_backward, column_sums, silu_backward, silu_into};
use ope_nn::Trainable;

use crate::config::CdsbConfig;
use crate::net::{frequencies, sinusoid_at, ResidualMlpConfig};
use crate::policy::{InputScale, NetworkKind};

/// A DSM mini-batch on the host, reused from step to step.
#[derive(Debug, Default)]
pub(crate) struct DsmBatch {
    /// One diffusion time per row; consecutive rows with the same time share its time path.
    pub r: Vec<f32>,
    /// The network input (`rows × target_dim`), before preconditioning: in DSM the noised
    /// targets `m y + s ε`, in a bridge stage the cached states.
    pub noised: Vec<f32>,
    /// What the network regresses on (`rows × target_dim`): in DSM the noise `ε`.
    pub noise: Vec<f32>,
    /// The clean conditions (`rows × condition_dim`).
    pub cond: Vec<f32>,
    /// Per-row loss weights; empty weighs every row 1.
    pub weight: Vec<f32>,
}

impl DsmBatch {
    pub fn clear(&mut self) {
        self.r.clear();
        self.noised.clear();
        self.noise.clear();
        self.cond.clear();
        self.weight.clear();
    }
}

/// The weight and bias of one layer, as indices into the optimiser's variables.
#[derive(Debug, Clone, Copy)]
struct Layer {
    weight: usize,
    bias: usize,
}

impl Layer {
    fn find(names: &[String], layer: &str) -> Result<Self, ModelError> {
        let index = |suffix: &str| {
            let name = format!("{layer}.{suffix}");
            names.iter().position(|n| *n == name).ok_or_else(|| ModelError::Backend(format!("no variable {name}")))
        };
        Ok(Layer { weight: index("weight")?, bias: index("bias")? })
    }

    fn dense<'a>(&self, weights: &'a [Vec<f32>]) -> Dense<'a> {
        Dense { weight: &weights[self.weight], bias: &weights[self.bias] }
    }

    /// The layer's weight and bias gradients.
    fn grads<'a>(&self, grads: &'a mut [Vec<f32>]) -> (&'a mut [f32], &'a mut [f32]) {
        let (w, b) = (self.weight, self.bias);
        assert_ne!(w, b);
        if w < b {
            let (lo, hi) = grads.split_at_mut(b);
            (&mut lo[w], &mut hi[0])
        } else {
            let (lo, hi) = grads.split_at_mut(w);
            (&mut hi[0], &mut lo[b])
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Block {
    lin1: Layer,
    time: Layer,
    lin2: Layer,
}

/// What both halves of a batch share: the shape and where each layer's variables are.
#[derive(Debug)]
struct Shape {
    cfg: ResidualMlpConfig,
    target_dim: usize,
    condition_dim: usize,
    scale: InputScale,
    freqs: Vec<f64>,
    time: Layer,
    input: Layer,
    blocks: Vec<Block>,
    out: Layer,
    variables: usize,
}

/// The residual MLP's DSM loss and its gradients, computed by hand for the variables of one
/// [`Trainable`] (the backward policy's, under `prefix`).
#[derive(Debug)]
pub(crate) struct FusedDsm {
    shape: Shape,
    halves: [Half; 2],
}

impl FusedDsm {
    /// The step for the network `config` selects, or `None` for a network it does not cover
    /// (the transformer) or when `config.dsm.fused` is off.
    pub fn new(
        config: &CdsbConfig,
        target_dim: usize,
        condition_dim: usize,
        opt: &Trainable,
        prefix: &str,
    ) -> Result<Option<Self>, ModelError> {
        if config.network_kind != NetworkKind::ResidualMlp || !config.dsm.fused {
            return Ok(None);
        }
        let names = opt.names();
        let layer = |name: &str| Layer::find(names, &format!("{prefix}.{name}"));
        let blocks = (0..config.network.blocks)
            .map(|i| {
                let b = format!("blocks.{i}");
                Ok(Block {
                    lin1: layer(&format!("{b}.lin1"))?,
                    time: layer(&format!("{b}.time"))?,
                    lin2: layer(&format!("{b}.lin2"))?,
                })
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
        let shape = Shape {
            cfg: config.network.clone(),
            target_dim,
            condition_dim,
            scale: InputScale::of(config),
            freqs: frequencies(config.network.time_embed, config.network.max_period),
            time: layer("time")?,
            input: layer("input")?,
            out: layer("out")?,
            variables: 2 * (3 + 3 * blocks.len()),
            blocks,
        };
        if shape.variables != names.len() {
            return Err(ModelError::Backend(format!(
                "the residual MLP has {} variables, the optimiser {}",
                shape.variables,
                names.len()
            )));
        }
        let grads: Vec<Vec<f32>> = opt.values().iter().map(|v| vec![0.0; v.len()]).collect();
        let half = || Half { rows: 0, grads: grads.clone(), sq_err: 0.0, buf: Buffers::default() };
        Ok(Some(FusedDsm { shape, halves: [half(), half()] }))
    }

    /// The mean (row-weighted) squared error between the network output on `batch` and its
    /// targets, at the weights `weights` (the optimiser's [`Trainable::values`]); its gradients are then in
    /// [`FusedDsm::gradients`]. Runs the two halves of the batch on two threads when `threads > 1`.
    pub fn loss_and_gradients(&mut self, weights: &[Vec<f32>], batch: &DsmBatch, threads: usize) -> f64 {
        let (dy, dc) = (self.shape.target_dim, self.shape.condition_dim);
        let rows = batch.r.len();
        assert!(batch.noised.len() == rows * dy && batch.noise.len() == rows * dy && batch.cond.len() == rows * dc);
        assert!(batch.weight.is_empty() || batch.weight.len() == rows);
        // d loss / d output = 2 (output − ε) / (rows · dy) for the mean over all entries.
        let grad_scale = 2.0 / (rows * dy).max(1) as f32;
        let split = rows.div_ceil(2);
        let part = |lo: usize, hi: usize| Rows {
            r: &batch.r[lo..hi],
            noised: &batch.noised[lo * dy..hi * dy],
            noise: &batch.noise[lo * dy..hi * dy],
            cond: &batch.cond[lo * dc..hi * dc],
            weight: if batch.weight.is_empty() { &[] } else { &batch.weight[lo..hi] },
            grad_scale,
        };
        let (first, second) = (part(0, split), part(split, rows));
        let shape = &self.shape;
        let [h0, h1] = &mut self.halves;
        if threads > 1 && rows > split {
            // rayon's threads live on from step to step, and so do gemm's thread-local packing
            // buffers; a thread spawned per step page-faulted both in anew each time.
            rayon::join(|| h0.run(shape, weights, &first), || h1.run(shape, weights, &second));
        } else {
            h0.run(shape, weights, &first);
            h1.run(shape, weights, &second);
        }
        for (total, part) in h0.grads.iter_mut().zip(&h1.grads) {
            total.iter_mut().zip(part).for_each(|(t, &p)| *t += p);
        }
        (h0.sq_err + h1.sq_err) / (rows * dy).max(1) as f64
    }

    /// The gradients of the last [`FusedDsm::loss_and_gradients`], in the optimiser's variable order.
    pub fn gradients(&self) -> &[Vec<f32>] {
        &self.halves[0].grads
    }
}

/// One half of a batch.
struct Rows<'a> {
    r: &'a [f32],
    noised: &'a [f32],
    noise: &'a [f32],
    cond: &'a [f32],
    /// Empty, or one loss weight per row.
    weight: &'a [f32],
    grad_scale: f32,
}

/// The activations and gradients of one half of a batch.
#[derive(Debug)]
struct Half {
    /// Rows the buffers hold.
    rows: usize,
    grads: Vec<Vec<f32>>,
    sq_err: f64,
    buf: Buffers,
}

/// Activations kept for the backward pass, and its scratch.
#[derive(Debug, Default)]
struct Buffers {
    /// Each run of rows with one time: its first row and its length.
    runs: Vec<(usize, usize)>,
    /// Per run: the embedding, the time layer's pre-activation and `th = silu(·)`.
    emb: Vec<f32>,
    time_pre: Vec<f32>,
    th: Vec<f32>,
    /// `[c_in(r) y, c]`.
    input: Vec<f32>,
    /// The residual stream before each block and after the last one.
    h: Vec<Vec<f32>>,
    /// `silu(h)` of each entry of `h`.
    a: Vec<Vec<f32>>,
    /// Each block's inner pre-activation and `u = silu(·)`.
    pre: Vec<Vec<f32>>,
    u: Vec<Vec<f32>>,
    /// The output, then the loss gradient with respect to it.
    out: Vec<f32>,
    dh: Vec<f32>,
    dpre: Vec<f32>,
    /// Per run: the gradient of `th`, and a block's time projection or its gradient.
    dth: Vec<f32>,
    per_run: Vec<f32>,
    scratch: Vec<f32>,
}

impl Half {
    /// Sizes the buffers for `rows` rows; allocates only when the batch grows.
    fn reserve(&mut self, shape: &Shape, rows: usize) {
        if rows <= self.rows {
            return;
        }
        let (h, blocks) = (shape.cfg.hidden, shape.blocks.len());
        let hidden = || vec![0.0f32; rows * h];
        self.buf = Buffers {
            runs: Vec::with_capacity(rows),
            emb: vec![0.0; rows * shape.cfg.time_embed],
            time_pre: hidden(),
            th: hidden(),
            input: vec![0.0; rows * (shape.target_dim + shape.condition_dim)],
            h: (0..=blocks).map(|_| hidden()).collect(),
            a: (0..=blocks).map(|_| hidden()).collect(),
            pre: (0..blocks).map(|_| hidden()).collect(),
            u: (0..blocks).map(|_| hidden()).collect(),
            out: vec![0.0; rows * shape.target_dim],
            dh: hidden(),
            dpre: hidden(),
            dth: hidden(),
            per_run: hidden(),
            scratch: hidden(),
        };
        self.rows = rows;
    }

    /// Forward and backward pass on `rows`: sets `sq_err` (the summed squared error) and
    /// `grads` (this half's share of the mean's gradients).
    fn run(&mut self, shape: &Shape, w: &[Vec<f32>], rows: &Rows) {
        let n_rows = rows.r.len();
        if n_rows == 0 {
            // The second half of a one-row batch.
            self.grads.iter_mut().for_each(|g| g.fill(0.0));
            self.sq_err = 0.0;
            return;
        }
        self.reserve(shape, n_rows);
        let (dy, dc, hidden, te) = (shape.target_dim, shape.condition_dim, shape.cfg.hidden, shape.cfg.time_embed);
        let n = n_rows * hidden;
        let seq = Parallelism::None;
        let b = &mut self.buf;
        let g = &mut self.grads;

        // Forward: th = silu(time(emb(r))) once per run of rows sharing r; h₀ = input([c_in y, c]) + th.
        b.runs.clear();
        for (i, &r) in rows.r.iter().enumerate() {
            match b.runs.last_mut() {
                Some((start, len)) if rows.r[*start] == r => *len += 1,
                _ => b.runs.push((i, 1)),
            }
        }
        let n_runs = b.runs.len();
        let nr = n_runs * hidden;
        for (row, &(start, _)) in b.emb.chunks_exact_mut(te).zip(&b.runs) {
            sinusoid_at(rows.r[start], shape.cfg.time_scale, &shape.freqs, row);
        }
        shape.time.dense(w).forward(&b.emb, &mut b.time_pre, n_runs, false, seq);
        silu_into(&b.time_pre[..nr], &mut b.th[..nr]);
        for (i, row) in b.input.chunks_exact_mut(dy + dc).take(n_rows).enumerate() {
            let c_in = shape.scale.at(rows.r[i] as f64);
            row[..dy].iter_mut().zip(&rows.noised[i * dy..(i + 1) * dy]).for_each(|(x, &y)| *x = c_in * y);
            row[dy..].copy_from_slice(&rows.cond[i * dc..(i + 1) * dc]);
        }
        shape.input.dense(w).forward(&b.input, &mut b.h[0], n_rows, false, seq);
        broadcast_add(&b.runs, &b.th, &mut b.h[0], hidden);
        // Blocks: u = silu(lin1(silu(h)) + time(th)); h ← h + lin2(u).
        for (l, block) in shape.blocks.iter().enumerate() {
            silu_into(&b.h[l][..n], &mut b.a[l][..n]);
            block.lin1.dense(w).forward(&b.a[l], &mut b.pre[l], n_rows, false, seq);
            block.time.dense(w).forward(&b.th, &mut b.per_run, n_runs, false, seq);
            broadcast_add(&b.runs, &b.per_run, &mut b.pre[l], hidden);
            silu_into(&b.pre[l][..n], &mut b.u[l][..n]);
            let (before, after) = b.h.split_at_mut(l + 1);
            after[0][..n].copy_from_slice(&before[l][..n]);
            block.lin2.dense(w).forward(&b.u[l], &mut after[0], n_rows, true, seq);
        }
        let last = shape.blocks.len();
        silu_into(&b.h[last][..n], &mut b.a[last][..n]);
        shape.out.dense(w).forward(&b.a[last], &mut b.out, n_rows, false, seq);

        // Loss, and its gradient with respect to the output in place of the output.
        let mut sq_err = 0.0f64;
        for (i, (out, target)) in b.out[..n_rows * dy].chunks_exact_mut(dy).zip(rows.noise.chunks_exact(dy)).enumerate()
        {
            let weight = rows.weight.get(i).copied().unwrap_or(1.0);
            for (o, &e) in out.iter_mut().zip(target) {
                let d = *o - e;
                sq_err += weight as f64 * (d as f64) * (d as f64);
                *o = rows.grad_scale * weight * d;
            }
        }
        self.sq_err = sq_err;

        // Backward.
        let (gw, gb) = shape.out.grads(g);
        shape.out.dense(w).backward(&b.a[last], &b.out, n_rows, gw, gb, Some((&mut b.dh[..], false)), seq);
        silu_backward(&mut b.dh[..n], &b.h[last][..n]);
        b.dth[..nr].fill(0.0);
        for (l, block) in shape.blocks.iter().enumerate().rev() {
            // dh reaches h through the residual connection and through lin2 ∘ silu ∘ lin1 ∘ silu.
            let (gw, gb) = block.lin2.grads(g);
            block.lin2.dense(w).backward(&b.u[l], &b.dh, n_rows, gw, gb, Some((&mut b.dpre[..], false)), seq);
            silu_backward(&mut b.dpre[..n], &b.pre[l][..n]);
            run_sums(&b.runs, &b.dpre, &mut b.per_run, hidden, false);
            let (gw, gb) = block.time.grads(g);
            block.time.dense(w).backward(&b.th, &b.per_run, n_runs, gw, gb, Some((&mut b.dth[..], true)), seq);
            let (gw, gb) = block.lin1.grads(g);
            block.lin1.dense(w).backward(&b.a[l], &b.dpre, n_rows, gw, gb, Some((&mut b.scratch[..], false)), seq);
            add_silu_backward(&mut b.dh[..n], &b.scratch[..n], &b.h[l][..n]);
        }
        let (gw, gb) = shape.input.grads(g);
        shape.input.dense(w).backward(&b.input, &b.dh, n_rows, gw, gb, None, seq);
        // th feeds h₀ directly and every block's time layer.
        run_sums(&b.runs, &b.dh, &mut b.dth, hidden, true);
        silu_backward(&mut b.dth[..nr], &b.time_pre[..nr]);
        let (gw, gb) = shape.time.grads(g);
        shape.time.dense(w).backward(&b.emb, &b.dth, n_runs, gw, gb, None, seq);
    }
}

/// Adds row `k` of `per_run` (`width` wide) to every row of run `k` of `rows`.
fn broadcast_add(runs: &[(usize, usize)], per_run: &[f32], rows: &mut [f32], width: usize) {
    for (k, &(start, len)) in runs.iter().enumerate() {
        let src = &per_run[k * width..(k + 1) * width];
        for row in rows[start * width..(start + len) * width].chunks_exact_mut(width) {
            row.iter_mut().zip(src).for_each(|(r, &s)| *r += s);
        }
    }
}

/// Writes (or with `accumulate` adds) the sum of each run's rows of `rows` into row `k` of `per_run`.
fn run_sums(runs: &[(usize, usize)], rows: &[f32], per_run: &mut [f32], width: usize, accumulate: bool) {
    for (k, &(start, len)) in runs.iter().enumerate() {
        column_sums(&rows[start * width..(start + len) * width], &mut per_run[k * width..(k + 1) * width], accumulate);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};
    use ope_nn::{init_seeded, AdamW};
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    use crate::net::PolicyNetwork;
    use crate::policy::BridgeNetwork;
    use crate::sde::Sde;

    const DY: usize = 3;
    const DC: usize = 4;

    fn config() -> CdsbConfig {
        CdsbConfig {
            network: ResidualMlpConfig { hidden: 16, blocks: 2, time_embed: 8, ..Default::default() },
            ..Default::default()
        }
    }

    /// A seeded backward policy with its optimiser.
    fn network(c: &CdsbConfig) -> (VarMap, BridgeNetwork, Trainable) {
        let vm = VarMap::new();
        let net =
            BridgeNetwork::new(c, DY, DC, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("bwd")).unwrap();
        init_seeded(&vm, "", &[], &mut rand::rngs::StdRng::seed_from_u64(11)).unwrap();
        let opt = Trainable::new(&vm, &["bwd."], AdamW { grad_clip: 1.0, ..AdamW::new(1e-4) }).unwrap();
        (vm, net, opt)
    }

    /// A DSM batch at times spread over (0, 1), the noised targets at their VE marginals.
    fn batch(c: &CdsbConfig, rows: usize, seed: u64) -> DsmBatch {
        batch_sharing_times(c, rows, 1, seed)
    }

    /// [`batch`] with each run of `per_time` rows at one time.
    fn batch_sharing_times(c: &CdsbConfig, rows: usize, per_time: usize, seed: u64) -> DsmBatch {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut b = DsmBatch::default();
        let mut r = 0.0;
        for row in 0..rows {
            if row % per_time == 0 {
                r = rng.random_range(c.t0..1.0);
            }
            let (m, s) = c.sde.marginal(r);
            b.r.push(r as f32);
            for _ in 0..DY {
                let (y, e): (f32, f32) = (rng.random_range(-2.0..2.0), rng.sample(StandardNormal));
                b.noise.push(e);
                b.noised.push(m as f32 * y + s as f32 * e);
            }
            b.cond.extend((0..DC).map(|_| rng.random_range(-1.5f32..1.5)));
        }
        b
    }

    fn candle_loss(net: &BridgeNetwork, b: &DsmBatch) -> Tensor {
        let n = b.r.len();
        let t = |v: &[f32], cols| Tensor::from_slice(v, (n, cols), &Device::Cpu).unwrap();
        let pred = net.forward(&b.r, &t(&b.noised, DY), &t(&b.cond, DC)).unwrap();
        let sq = (pred - t(&b.noise, DY)).unwrap().sqr().unwrap();
        let sq = if b.weight.is_empty() { sq } else { sq.broadcast_mul(&t(&b.weight, 1)).unwrap() };
        sq.mean_all().unwrap()
    }

    #[test]
    fn gradients_match_candle_autograd() {
        // Odd, so that the halves differ in size.
        gradients_match_candle_autograd_on(9, 1, false);
    }

    #[test]
    fn gradients_match_candle_autograd_when_rows_share_times() {
        // Runs of 3 rows over 14 rows: the halves (7 rows each) cut a run, and the last run is short.
        gradients_match_candle_autograd_on(14, 3, false);
    }

    #[test]
    fn gradients_match_candle_autograd_with_row_weights() {
        // The bridge stages' weighted regression.
        gradients_match_candle_autograd_on(11, 2, true);
    }

    fn gradients_match_candle_autograd_on(rows: usize, per_time: usize, weighted: bool) {
        let c = config();
        let (vm, net, opt) = network(&c);
        let mut b = batch_sharing_times(&c, rows, per_time, 3);
        if weighted {
            // Weights from 0.1 to 4, as the forward phase's (s/g)² spans.
            b.weight = (0..rows).map(|i| 0.1 + 3.9 * i as f32 / (rows - 1) as f32).collect();
        }
        let loss = candle_loss(&net, &b);
        let grads = loss.backward().unwrap();
        let mut fused = FusedDsm::new(&c, DY, DC, &opt, "bwd").unwrap().expect("the residual MLP is covered");
        let ours = fused.loss_and_gradients(opt.values(), &b, 2);
        let theirs = loss.to_scalar::<f32>().unwrap() as f64;
        assert!((ours - theirs).abs() <= 1e-5 * theirs, "loss {ours} vs {theirs}");
        let vars = vm.data().lock().unwrap();
        for (name, got) in opt.names().iter().zip(fused.gradients()) {
            let want: Vec<f32> = grads.get(vars[name].as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            // Both sides are f32 sums of at most a few hundred products in different orders
            // (about 1e-6 relative each) through 2 blocks, and the fused SiLU's exp is accurate
            // to 2e-7: 2e-5 of the variable's largest gradient bounds that with room, while a
            // wrong term (a missing path, a transposed weight) is off by O(1).
            let scale = want.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            assert!(scale > 0.0, "{name} gets a gradient");
            for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!((g - w).abs() <= 2e-5 * scale, "{name}[{j}]: fused {g} vs autograd {w} (scale {scale})");
            }
        }
    }

    #[test]
    fn the_thread_count_does_not_change_the_gradients() {
        let c = config();
        let (_vm, _net, opt) = network(&c);
        let b = batch(&c, 16, 4);
        let run = |threads| {
            let mut fused = FusedDsm::new(&c, DY, DC, &opt, "bwd").unwrap().unwrap();
            let loss = fused.loss_and_gradients(opt.values(), &b, threads);
            (loss, fused.gradients().to_vec())
        };
        assert_eq!(run(1), run(2));
        // A one-row batch leaves the second half empty.
        let mut fused = FusedDsm::new(&c, DY, DC, &opt, "bwd").unwrap().unwrap();
        assert!(fused.loss_and_gradients(opt.values(), &batch(&c, 1, 5), 2).is_finite());
    }

    #[test]
    fn only_the_residual_mlp_with_the_flag_on_is_covered() {
        let mut c = config();
        let (_vm, _net, opt) = network(&c);
        c.dsm.fused = false;
        assert!(FusedDsm::new(&c, DY, DC, &opt, "bwd").unwrap().is_none());
        c.dsm.fused = true;
        c.network_kind = NetworkKind::Transformer;
        assert!(FusedDsm::new(&c, DY, DC, &opt, "bwd").unwrap().is_none());
        // Variables the network does not have.
        c.network_kind = NetworkKind::ResidualMlp;
        assert!(FusedDsm::new(&c, DY, DC, &opt, "fwd").is_err());
    }
}
