//! The CSDI-style transformer over feature tokens, the backward network of the paper.
//!
//! Every entry of `x0 = [c, y]` is a token with two input channels (its condition value, zero on
//! target tokens, and its noisy value, zero on condition tokens) and side information: a learned
//! feature-index embedding and the mask channel (1 on target tokens). Attention across tokens
//! conditions every target entry on all of `c`. Each residual layer adds the diffusion-time
//! embedding, runs one post-norm transformer encoder layer over the tokens, adds the projected
//! side information and applies the gated `sigmoid · tanh` unit; the skip outputs are summed,
//! scaled by `1/sqrt(layers)`, and a zero-initialised head reads one value per target token.

use candle_core::{DType, Module, Result as CResult, Tensor, D};
use candle_nn::{Embedding, Linear, VarBuilder};
use ope_core::ModelError;
use serde::{Deserialize, Serialize};

use crate::net::{sinusoid, FrozenPolicy, PolicyNetwork};
use ope_nn::backend;
use ope_nn::kernels::{exp_approx, fill_rows, sigmoid, silu_inplace};
use ope_nn::{FrozenLayerNorm, FrozenLinear, LayerNorm};

// The two input channels of a token: condition value and noisy target value.
const INPUT_CHANNELS: usize = 2;

/// Shape of the feature-token transformer policy network (CSDI's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TransformerConfig {
    /// Channels per token (the model width).
    pub channels: usize,
    /// Attention heads; must divide `channels`.
    pub heads: usize,
    /// Residual layers.
    pub layers: usize,
    /// Width of the feed-forward sublayer of each encoder layer.
    pub feedforward: usize,
    /// Size of the sinusoidal diffusion-time embedding and of its projection (even).
    pub time_embed: usize,
    /// Size of the learned feature-index embedding.
    pub feature_embed: usize,
    /// The embedding sees `r · time_scale`.
    pub time_scale: f64,
    /// Longest period of the sinusoidal embedding.
    pub max_period: f64,
}

impl Default for TransformerConfig {
    fn default() -> Self {
        TransformerConfig {
            channels: 64,
            heads: 8,
            layers: 4,
            feedforward: 64,
            time_embed: 128,
            feature_embed: 16,
            time_scale: 1000.0,
            max_period: 10_000.0,
        }
    }
}

impl TransformerConfig {
    /// Checks the shape, naming the first invalid setting.
    pub fn validate(&self) -> Result<(), String> {
        let checks: [(bool, &str); 5] = [
            (self.channels >= 1 && self.heads >= 1, "transformer.channels and transformer.heads must be at least 1"),
            (self.channels.is_multiple_of(self.heads.max(1)), "transformer.heads must divide transformer.channels"),
            (
                self.layers >= 1 && self.feedforward >= 1,
                "transformer.layers and transformer.feedforward must be at least 1",
            ),
            (
                self.time_embed >= 2 && self.time_embed.is_multiple_of(2),
                "transformer.time_embed must be even and at least 2",
            ),
            (self.feature_embed >= 1, "transformer.feature_embed must be at least 1"),
        ];
        match checks.iter().find(|(ok, _)| !ok) {
            Some((_, msg)) => Err((*msg).to_string()),
            None => Ok(()),
        }
    }
}

/// One residual layer (keys `time`, `attn_in`, `attn_out`, `norm1`, `ff1`, `ff2`, `norm2`, `mid`,
/// `side`, `output`).
#[derive(Debug, Clone)]
pub struct TransformerLayer {
    time: Linear,
    attn_in: Linear,
    attn_out: Linear,
    norm1: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    norm2: LayerNorm,
    mid: Linear,
    side: Linear,
    output: Linear,
    heads: usize,
}

impl TransformerLayer {
    fn new(cfg: &TransformerConfig, vb: VarBuilder) -> CResult<Self> {
        let ch = cfg.channels;
        Ok(TransformerLayer {
            time: candle_nn::linear(cfg.time_embed, ch, vb.pp("time"))?,
            attn_in: candle_nn::linear(ch, 3 * ch, vb.pp("attn_in"))?,
            attn_out: candle_nn::linear(ch, ch, vb.pp("attn_out"))?,
            norm1: LayerNorm::new(ch, vb.pp("norm1"))?,
            ff1: candle_nn::linear(ch, cfg.feedforward, vb.pp("ff1"))?,
            ff2: candle_nn::linear(cfg.feedforward, ch, vb.pp("ff2"))?,
            norm2: LayerNorm::new(ch, vb.pp("norm2"))?,
            mid: candle_nn::linear(ch, 2 * ch, vb.pp("mid"))?,
            side: candle_nn::linear(cfg.feature_embed + 1, 2 * ch, vb.pp("side"))?,
            output: candle_nn::linear(ch, 2 * ch, vb.pp("output"))?,
            heads: cfg.heads,
        })
    }

    /// A post-norm encoder layer (PyTorch's `TransformerEncoderLayer`, GELU) over the `k` tokens
    /// of each of `b` rows; `x` is `(b k) × ch`.
    fn encoder(&self, x: &Tensor, b: usize, k: usize) -> CResult<Tensor> {
        let ch = x.dim(1)?;
        let hd = ch / self.heads;
        // (b k) × 3ch → 3 × b × heads × k × hd, in PyTorch's [q; k; v] order.
        let qkv = self.attn_in.forward(x)?.reshape((b, k, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let (q, kt, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.t()?.contiguous()?, qkv.get(2)?.contiguous()?);
        let att = (q.matmul(&kt)? / (hd as f64).sqrt())?;
        let att = candle_nn::ops::softmax(&att, D::Minus1)?;
        let o = att.matmul(&v)?.transpose(1, 2)?.reshape((b * k, ch))?;
        let x = self.norm1.forward(&(x + self.attn_out.forward(&o)?)?)?;
        let f = self.ff2.forward(&self.ff1.forward(&x)?.gelu_erf()?)?;
        self.norm2.forward(&(x + f)?)
    }

    /// Returns the layer's residual output and skip output, both `(b k) × ch`.
    fn forward(&self, x: &Tensor, temb: &Tensor, side: &Tensor, b: usize, k: usize) -> CResult<(Tensor, Tensor)> {
        let ch = x.dim(1)?;
        let t = self.time.forward(temb)?.unsqueeze(1)?;
        let y = x.reshape((b, k, ch))?.broadcast_add(&t)?.reshape((b * k, ch))?;
        let y = self.encoder(&y, b, k)?;
        // The side information does not depend on the row: projected once, broadcast over rows.
        let y =
            self.mid.forward(&y)?.reshape((b, k, 2 * ch))?.broadcast_add(&self.side.forward(side)?.unsqueeze(0)?)?;
        let (gate, filter) = (y.narrow(2, 0, ch)?, y.narrow(2, ch, ch)?);
        let y = (candle_nn::ops::sigmoid(&gate)? * filter.tanh()?)?.reshape((b * k, ch))?;
        let y = self.output.forward(&y)?;
        let residual = ((x + y.narrow(1, 0, ch)?)? / std::f64::consts::SQRT_2)?;
        Ok((residual, y.narrow(1, ch, ch)?))
    }
}

/// The feature-token transformer policy network (keys `features`, `time1`, `time2`, `input`,
/// `layers.{i}.*`, `hidden`, `out`).
#[derive(Debug, Clone)]
pub struct FeatureTransformer {
    features: Embedding,
    time1: Linear,
    time2: Linear,
    input: Linear,
    layers: Vec<TransformerLayer>,
    hidden: Linear,
    out: Linear,
    cfg: TransformerConfig,
    target_dim: usize,
    condition_dim: usize,
}

impl FeatureTransformer {
    /// Builds the network under `vb` for `condition_dim + target_dim` tokens.
    pub fn new(cfg: &TransformerConfig, target_dim: usize, condition_dim: usize, vb: VarBuilder) -> CResult<Self> {
        let (ch, te) = (cfg.channels, cfg.time_embed);
        Ok(FeatureTransformer {
            features: candle_nn::embedding(condition_dim + target_dim, cfg.feature_embed, vb.pp("features"))?,
            time1: candle_nn::linear(te, te, vb.pp("time1"))?,
            time2: candle_nn::linear(te, te, vb.pp("time2"))?,
            input: candle_nn::linear(INPUT_CHANNELS, ch, vb.pp("input"))?,
            layers: (0..cfg.layers)
                .map(|i| TransformerLayer::new(cfg, vb.pp(format!("layers.{i}"))))
                .collect::<CResult<_>>()?,
            hidden: candle_nn::linear(ch, ch, vb.pp("hidden"))?,
            out: candle_nn::linear(ch, 1, vb.pp("out"))?,
            cfg: cfg.clone(),
            target_dim,
            condition_dim,
        })
    }
}

impl PolicyNetwork for FeatureTransformer {
    type Frozen = FrozenTransformer;

    fn forward(&self, r: &[f32], y: &Tensor, c: &Tensor) -> CResult<Tensor> {
        let (b, dy) = y.dims2()?;
        let dc = c.dim(1)?;
        let k = dc + dy;
        let (dtype, dev) = (y.dtype(), y.device());
        // 1. Token inputs, b × k × 2: the condition value and the noisy target value.
        let cond_values = Tensor::cat(&[c, &Tensor::zeros((b, dy), dtype, dev)?], 1)?;
        let noisy_values = Tensor::cat(&[&Tensor::zeros((b, dc), dtype, dev)?, y], 1)?;
        let tokens = Tensor::stack(&[cond_values, noisy_values], 2)?.reshape((b * k, INPUT_CHANNELS))?;
        let mut x = self.input.forward(&tokens)?.relu()?;
        // 2. Side information per token: feature-index embedding and the mask (1 on targets).
        let mask = Tensor::cat(&[Tensor::zeros((dc, 1), dtype, dev)?, Tensor::ones((dy, 1), dtype, dev)?], 0)?;
        let side = Tensor::cat(&[self.features.embeddings(), &mask], 1)?;
        // 3. Diffusion-time embedding, one row per sample.
        let te = self.cfg.time_embed;
        let mut emb = vec![0.0f32; b * te];
        for (row, &ri) in emb.chunks_exact_mut(te).zip(r) {
            sinusoid(ri, self.cfg.time_scale, self.cfg.max_period, row);
        }
        let emb = Tensor::from_vec(emb, (b, te), dev)?.to_dtype(dtype)?;
        let temb = self.time2.forward(&self.time1.forward(&emb)?.silu()?)?.silu()?;
        // 4. Residual layers; the skip outputs are summed.
        let mut skip: Option<Tensor> = None;
        for layer in &self.layers {
            let (next, s) = layer.forward(&x, &temb, &side, b, k)?;
            x = next;
            skip = Some(match skip {
                Some(acc) => (acc + s)?,
                None => s,
            });
        }
        let skip = skip.ok_or_else(|| candle_core::Error::Msg("a transformer needs at least one layer".into()))?;
        let h = self.hidden.forward(&(skip / (self.layers.len() as f64).sqrt())?.contiguous()?)?.relu()?;
        // 5. One output per token; the target tokens are the last dy.
        self.out.forward(&h)?.reshape((b, k))?.narrow(1, dc, dy)?.contiguous()
    }

    fn freeze(&self) -> Result<FrozenTransformer, ModelError> {
        FrozenTransformer::new(self)
    }
}

/// The frozen [`FeatureTransformer`]: plain `f32` buffers evaluated by the `gemm` kernels of the
/// residual MLP, with attention, normalisation and the gated unit as loops over tokens.
#[derive(Debug, Clone)]
pub struct FrozenTransformer {
    cfg: TransformerConfig,
    target_dim: usize,
    condition_dim: usize,
    input: FrozenLinear,
    time1: FrozenLinear,
    time2: FrozenLinear,
    layers: Vec<FrozenLayer>,
    hidden: FrozenLinear,
    out: FrozenLinear,
}

#[derive(Debug, Clone)]
struct FrozenLayer {
    time: FrozenLinear,
    attn_in: FrozenLinear,
    attn_out: FrozenLinear,
    norm1: FrozenLayerNorm,
    ff1: FrozenLinear,
    ff2: FrozenLinear,
    norm2: FrozenLayerNorm,
    // `mid` without bias; its bias and the projected side information, `tokens × 2ch`, are added
    // per token.
    mid: FrozenLinear,
    token_bias: Vec<f32>,
    output: FrozenLinear,
}

fn host(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    t.to_dtype(DType::F32).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1::<f32>()).map_err(backend)
}

// Abramowitz & Stegun 7.1.26: erf to 1.5e-7 absolute error.
const ERF_P: f32 = 0.327_591_1;
const ERF_A: [f32; 5] = [0.254_829_6, -0.284_496_74, 1.421_413_7, -1.453_152_1, 1.061_405_4];

fn erf(x: f32) -> f32 {
    let t = 1.0 / (1.0 + ERF_P * x.abs());
    let poly = t * (ERF_A[0] + t * (ERF_A[1] + t * (ERF_A[2] + t * (ERF_A[3] + t * ERF_A[4]))));
    (1.0 - poly * exp_approx(-x * x)).copysign(x)
}

fn gelu_erf(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// Buffers of a [`FrozenTransformer`] for up to `capacity` rows.
#[derive(Debug)]
pub struct TransformerWorkspace {
    capacity: usize,
    rows: usize,
    cond: Vec<f32>,
    x: Vec<f32>,
    y: Vec<f32>,
    qkv: Vec<f32>,
    attn: Vec<f32>,
    tmp: Vec<f32>,
    ff: Vec<f32>,
    wide: Vec<f32>,
    skip: Vec<f32>,
    scores: Vec<f32>,
    emb: Vec<f32>,
    temb: Vec<f32>,
    th: Vec<f32>,
}

impl FrozenTransformer {
    fn new(net: &FeatureTransformer) -> Result<Self, ModelError> {
        let lin = FrozenLinear::from_linear;
        let (dy, dc) = (net.target_dim, net.condition_dim);
        let (k, fe) = (dy + dc, net.cfg.feature_embed);
        // Side information as in `forward`: each token's feature embedding, then its mask value.
        let features = host(net.features.embeddings())?;
        let side: Vec<f32> = (0..k)
            .flat_map(|j| features[j * fe..(j + 1) * fe].iter().copied().chain([if j < dc { 0.0 } else { 1.0 }]))
            .collect();
        let layers = net
            .layers
            .iter()
            .map(|l| {
                let mut mid = lin(&l.mid)?;
                let side_proj = lin(&l.side)?;
                let mut token_bias = vec![0.0; k * side_proj.fan_out()];
                side_proj.apply(&side, &mut token_bias, k);
                for row in token_bias.chunks_exact_mut(mid.fan_out()) {
                    row.iter_mut().zip(&mid.b).for_each(|(t, b)| *t += b);
                }
                mid.b.iter_mut().for_each(|b| *b = 0.0);
                Ok(FrozenLayer {
                    time: lin(&l.time)?,
                    attn_in: lin(&l.attn_in)?,
                    attn_out: lin(&l.attn_out)?,
                    norm1: l.norm1.frozen()?,
                    ff1: lin(&l.ff1)?,
                    ff2: lin(&l.ff2)?,
                    norm2: l.norm2.frozen()?,
                    mid,
                    token_bias,
                    output: lin(&l.output)?,
                })
            })
            .collect::<Result<_, ModelError>>()?;
        Ok(FrozenTransformer {
            cfg: net.cfg.clone(),
            target_dim: dy,
            condition_dim: dc,
            input: lin(&net.input)?,
            time1: lin(&net.time1)?,
            time2: lin(&net.time2)?,
            layers,
            hidden: lin(&net.hidden)?,
            out: lin(&net.out)?,
        })
    }
}

impl FrozenTransformer {
    fn tokens(&self) -> usize {
        self.target_dim + self.condition_dim
    }

    /// Multi-head self-attention over the tokens of each row: `qkv` is `(rows k) × 3ch` in
    /// `[q; k; v]` order; writes `(rows k) × ch` into `out`.
    fn attention(&self, qkv: &[f32], out: &mut [f32], scores: &mut [f32], rows: usize) {
        let (k, ch, heads) = (self.tokens(), self.cfg.channels, self.cfg.heads);
        let hd = ch / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        for i in 0..rows {
            let row = &qkv[i * k * 3 * ch..(i + 1) * k * 3 * ch];
            for h in 0..heads {
                for a in 0..k {
                    let q = &row[a * 3 * ch + h * hd..][..hd];
                    let mut max = f32::NEG_INFINITY;
                    for (b, s) in scores.iter_mut().enumerate() {
                        let key = &row[b * 3 * ch + ch + h * hd..][..hd];
                        *s = q.iter().zip(key).map(|(x, y)| x * y).sum::<f32>() * scale;
                        max = max.max(*s);
                    }
                    let mut total = 0.0;
                    for s in scores.iter_mut() {
                        *s = exp_approx(*s - max);
                        total += *s;
                    }
                    let o = &mut out[(i * k + a) * ch + h * hd..][..hd];
                    o.fill(0.0);
                    for (b, &s) in scores.iter().enumerate() {
                        let v = &row[b * 3 * ch + 2 * ch + h * hd..][..hd];
                        o.iter_mut().zip(v).for_each(|(o, v)| *o += s / total * v);
                    }
                }
            }
        }
    }
}

impl FrozenPolicy for FrozenTransformer {
    type Workspace = TransformerWorkspace;

    fn target_dim(&self) -> usize {
        self.target_dim
    }

    fn condition_dim(&self) -> usize {
        self.condition_dim
    }

    fn workspace(&self, rows: usize) -> TransformerWorkspace {
        let (n, ch, te) = (rows * self.tokens(), self.cfg.channels, self.cfg.time_embed);
        TransformerWorkspace {
            capacity: rows,
            rows: 0,
            cond: vec![0.0; rows * self.condition_dim],
            x: vec![0.0; n * ch],
            y: vec![0.0; n * ch],
            qkv: vec![0.0; n * 3 * ch],
            attn: vec![0.0; n * ch],
            tmp: vec![0.0; n * ch],
            ff: vec![0.0; n * self.cfg.feedforward],
            wide: vec![0.0; n * 2 * ch],
            skip: vec![0.0; n * ch],
            scores: vec![0.0; self.tokens()],
            emb: vec![0.0; te],
            temb: vec![0.0; te],
            th: vec![0.0; ch],
        }
    }

    fn set_condition(&self, ws: &mut TransformerWorkspace, c: &[f32]) {
        let rows = c.len() / self.condition_dim.max(1);
        assert!(rows <= ws.capacity, "{rows} rows exceed the workspace capacity {}", ws.capacity);
        ws.rows = rows;
        ws.cond[..c.len()].copy_from_slice(c);
    }

    fn evaluate(&self, ws: &mut TransformerWorkspace, r: f32, y: &[f32], out: &mut [f32]) {
        let (dy, dc, k, ch, rows) = (self.target_dim, self.condition_dim, self.tokens(), self.cfg.channels, ws.rows);
        let n = rows * k;
        // 1. Token inputs through the 2 → ch input layer, then ReLU.
        let (w, b) = (&self.input.w, &self.input.b);
        for i in 0..rows {
            for j in 0..k {
                let (wi, v) = if j < dc { (0, ws.cond[i * dc + j]) } else { (1, y[i * dy + j - dc]) };
                let x = &mut ws.x[(i * k + j) * ch..][..ch];
                for ((x, b), w) in x.iter_mut().zip(b).zip(&w[wi * ch..(wi + 1) * ch]) {
                    *x = (b + v * w).max(0.0);
                }
            }
        }
        // 2. Diffusion-time embedding, shared by all rows.
        sinusoid(r, self.cfg.time_scale, self.cfg.max_period, &mut ws.emb);
        self.time1.apply(&ws.emb, &mut ws.temb, 1);
        silu_inplace(&mut ws.temb);
        // `emb` now holds the projected embedding the layers read.
        self.time2.apply(&ws.temb, &mut ws.emb, 1);
        silu_inplace(&mut ws.emb);
        // 3. Residual layers.
        ws.skip[..n * ch].fill(0.0);
        for l in &self.layers {
            l.time.apply(&ws.emb, &mut ws.th, 1);
            fill_rows(&mut ws.y, Some(&ws.x), &ws.th, n);
            l.attn_in.apply(&ws.y, &mut ws.qkv, n);
            self.attention(&ws.qkv, &mut ws.attn, &mut ws.scores, rows);
            l.attn_out.apply(&ws.attn, &mut ws.tmp, n);
            ws.y[..n * ch].iter_mut().zip(&ws.tmp).for_each(|(y, a)| *y += a);
            l.norm1.apply(&mut ws.y[..n * ch]);
            l.ff1.apply(&ws.y, &mut ws.ff, n);
            ws.ff[..n * self.cfg.feedforward].iter_mut().for_each(|v| *v = gelu_erf(*v));
            l.ff2.apply(&ws.ff, &mut ws.tmp, n);
            ws.y[..n * ch].iter_mut().zip(&ws.tmp).for_each(|(y, f)| *y += f);
            l.norm2.apply(&mut ws.y[..n * ch]);
            l.mid.apply(&ws.y, &mut ws.wide, n);
            for (row, bias) in
                ws.wide[..n * 2 * ch].chunks_exact_mut(2 * ch).zip(l.token_bias.chunks_exact(2 * ch).cycle())
            {
                row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
            }
            for (g, m) in ws.tmp[..n * ch].chunks_exact_mut(ch).zip(ws.wide.chunks_exact(2 * ch)) {
                for (j, g) in g.iter_mut().enumerate() {
                    *g = sigmoid(m[j]) * m[ch + j].tanh();
                }
            }
            l.output.apply(&ws.tmp, &mut ws.wide, n);
            for ((x, s), o) in
                ws.x[..n * ch].chunks_exact_mut(ch).zip(ws.skip.chunks_exact_mut(ch)).zip(ws.wide.chunks_exact(2 * ch))
            {
                for j in 0..ch {
                    x[j] = (x[j] + o[j]) * std::f32::consts::FRAC_1_SQRT_2;
                    s[j] += o[ch + j];
                }
            }
        }
        // 4. Head on the scaled skip sum; keep the target tokens.
        let scale = 1.0 / (self.layers.len() as f32).sqrt();
        ws.skip[..n * ch].iter_mut().for_each(|v| *v *= scale);
        self.hidden.apply(&ws.skip, &mut ws.tmp, n);
        ws.tmp[..n * ch].iter_mut().for_each(|v| *v = v.max(0.0));
        self.out.apply(&ws.tmp, &mut ws.attn, n);
        for i in 0..rows {
            out[i * dy..(i + 1) * dy].copy_from_slice(&ws.attn[i * k + dc..(i + 1) * k]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::gradient_tests::check;
    use candle_core::Device;
    use candle_nn::VarMap;
    use ope_nn::init_seeded;
    use rand::SeedableRng;

    fn tiny() -> TransformerConfig {
        TransformerConfig {
            channels: 8,
            heads: 2,
            layers: 2,
            feedforward: 6,
            time_embed: 6,
            feature_embed: 3,
            ..Default::default()
        }
    }

    fn inputs(rows: usize, dy: usize, dc: usize, dtype: DType) -> (Tensor, Tensor) {
        let y: Vec<f64> = (0..rows * dy).map(|i| (i as f64 * 0.37).sin()).collect();
        let c: Vec<f64> = (0..rows * dc).map(|i| (i as f64 * 0.11).cos()).collect();
        let t = |v: Vec<f64>, cols: usize| {
            Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
        };
        (t(y, dy), t(c, dc))
    }

    #[test]
    fn frozen_transformer_matches_candle_and_is_detached() {
        let (dy, dc, rows) = (2, 3, 7);
        let vm = VarMap::new();
        let net =
            FeatureTransformer::new(&tiny(), dy, dc, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("bwd"))
                .unwrap();
        init_seeded(&vm, "bwd.", &[], &mut rand::rngs::StdRng::seed_from_u64(1)).unwrap();
        let (yt, ct) = inputs(rows, dy, dc, DType::F32);
        let r = 0.3f32;
        let want: Vec<f32> = net.forward(&vec![r; rows], &yt, &ct).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let frozen = net.freeze().unwrap();
        // Later updates of the variables do not reach the frozen copy.
        init_seeded(&vm, "bwd.", &[], &mut rand::rngs::StdRng::seed_from_u64(2)).unwrap();
        let mut ws = frozen.workspace(10);
        frozen.set_condition(&mut ws, &ct.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let mut got = vec![0.0; rows * dy];
        frozen.evaluate(&mut ws, r, &yt.flatten_all().unwrap().to_vec1::<f32>().unwrap(), &mut got);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }

    #[test]
    fn zero_head_gives_zero_output_and_every_token_sees_the_condition() {
        let (dy, dc, rows) = (2, 3, 4);
        let vm = VarMap::new();
        let net =
            FeatureTransformer::new(&tiny(), dy, dc, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("fwd"))
                .unwrap();
        init_seeded(&vm, "fwd.", &["fwd.out"], &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap();
        let (y, c) = inputs(rows, dy, dc, DType::F32);
        let out = net.forward(&[0.5; 4], &y, &c).unwrap();
        assert_eq!(out.dims(), &[rows, dy]);
        assert_eq!(out.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        // With a live head, changing one condition entry moves both target outputs.
        init_seeded(&vm, "fwd.", &[], &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap();
        let base: Vec<Vec<f32>> = net.forward(&[0.5; 4], &y, &c).unwrap().to_vec2().unwrap();
        let moved = c.slice_assign(&[0..rows, 2..3], &Tensor::full(3.0f32, (rows, 1), &Device::Cpu).unwrap()).unwrap();
        let other: Vec<Vec<f32>> = net.forward(&[0.5; 4], &y, &moved).unwrap().to_vec2().unwrap();
        for j in 0..dy {
            assert_ne!(base[0][j], other[0][j], "target {j} ignores the last condition entry");
        }
    }

    #[test]
    fn transformer_gradients_match_finite_differences() {
        let vm = VarMap::new();
        let net =
            FeatureTransformer::new(&tiny(), 2, 3, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu).pp("bwd"))
                .unwrap();
        init_seeded(&vm, "", &[], &mut rand::rngs::StdRng::seed_from_u64(9)).unwrap();
        let (y, c) = inputs(4, 2, 3, DType::F64);
        let target = (&y * 0.5).unwrap();
        let w = Tensor::from_vec(vec![1.0f64, 0.5, 2.0, 0.1], (4, 1), &Device::Cpu).unwrap();
        check(&vm, || {
            let d = (net.forward(&[0.1, 0.4, 0.7, 0.95], &y, &c).unwrap() - &target).unwrap();
            d.sqr().unwrap().broadcast_mul(&w).unwrap().mean_all().unwrap()
        });
    }
}
