//! AdamW (decoupled weight decay, as PyTorch's `AdamW`) with optional global-norm gradient
//! clipping and an optional exponential moving average (EMA) of the weights, whose whole state
//! can be saved and restored exactly.
//!
//! The update is one fused host loop per variable over host copies of the weights, moments and
//! shadows: candle's `AdamW` runs a dozen allocating tensor ops per variable and step (more than
//! the matmuls of a small MLP cost) and keeps its moments private, so a resumed run could not
//! continue where it stopped.

use std::collections::HashMap;

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use ope_core::ModelError;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::backend;

/// AdamW hyperparameters (the learning rate is given per step, so schedules stay with the caller).
/// Missing fields of a serialised one take [`AdamW::default`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AdamW {
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator offset.
    pub eps: f64,
    /// Clip the global gradient norm to this value (0 disables clipping).
    pub grad_clip: f64,
    /// Decay of the weight EMA (0 keeps no EMA). Step `t` uses `min(ema_decay, (1 + t)/(10 + t))`
    /// (the warm-up of `torch_ema` and TensorFlow's `ExponentialMovingAverage` with
    /// `num_updates`), so that a short run's EMA does not keep the initial weights.
    pub ema_decay: f64,
}

impl AdamW {
    /// PyTorch's defaults (β = 0.9, 0.999, ε = 1e-8) with `weight_decay`, no clipping, no EMA.
    pub fn new(weight_decay: f64) -> Self {
        AdamW { weight_decay, beta1: 0.9, beta2: 0.999, eps: 1e-8, grad_clip: 0.0, ema_decay: 0.0 }
    }

    /// Checks the ranges; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        ope_core::check_range("weight_decay", self.weight_decay, 0.0, 1.0)?;
        ope_core::check_range("beta1", self.beta1, 0.0, 0.999_999)?;
        ope_core::check_range("beta2", self.beta2, 0.0, 0.999_999_999)?;
        ope_core::check_range("eps", self.eps, 0.0, 1.0)?;
        ope_core::check_range("grad_clip", self.grad_clip, 0.0, f64::MAX)?;
        ope_core::check_range("ema_decay", self.ema_decay, 0.0, 0.999_999)
    }
}

impl Default for AdamW {
    /// PyTorch's `AdamW` defaults (weight decay 0.01), no clipping, no EMA.
    fn default() -> Self {
        AdamW::new(0.01)
    }
}

fn host(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    t.flatten_all().and_then(|t| t.to_dtype(DType::F32)).and_then(|t| t.to_vec1::<f32>()).map_err(backend)
}

/// Weights per task of the parallel update: large enough that a task outweighs its scheduling,
/// small enough that the default network's 0.6M weights spread over the cores.
const UPDATE_CHUNK: usize = 1 << 14;

/// `Σ x²` in f64, in eight lanes so that the loop vectorises.
fn sum_of_squares(x: &[f32]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let body = x.chunks_exact(8);
    let tail: f64 = body.remainder().iter().map(|&v| (v as f64) * (v as f64)).sum();
    for c in body {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += (v as f64) * (v as f64);
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// The scalars of one AdamW + EMA step.
#[derive(Clone, Copy)]
struct AdamStep {
    b1: f32,
    b2: f32,
    step_size: f32,
    sqrt_c2: f32,
    decay: f32,
    eps: f32,
    /// Gradient clipping factor.
    scale: f32,
    /// EMA decay of this step.
    ema: f32,
}

impl AdamStep {
    /// Updates one chunk of weights, their moments and (when kept) their EMA shadows.
    fn apply(&self, w: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], shadow: Option<&mut [f32]>) {
        let AdamStep { b1, b2, step_size, sqrt_c2, decay, eps, scale, ema } = *self;
        // Zipped iterators (no bounds checks) so that the loops vectorise.
        for ((w, (m, v)), &g) in w.iter_mut().zip(m.iter_mut().zip(v.iter_mut())).zip(g) {
            let g = g * scale;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *w = *w * decay - step_size * *m / (v.sqrt() / sqrt_c2 + eps);
        }
        if let Some(shadow) = shadow {
            for (e, &w) in shadow.iter_mut().zip(w.iter()) {
                *e = ema * *e + (1.0 - ema) * w;
            }
        }
    }
}

/// The variables of one or more modules with their optimiser state.
pub struct Trainable {
    names: Vec<String>,
    vars: Vec<Var>,
    /// Host copies of the weights: the optimiser is their only writer.
    values: Vec<Vec<f32>>,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    /// EMA shadows (empty without an EMA).
    ema: Vec<Vec<f32>>,
    params: AdamW,
    /// Whether host-gradient steps have moved `values` past the candle variables.
    vars_behind: bool,
    /// Optimiser steps taken.
    pub steps: u64,
}

impl Trainable {
    /// The variables of `varmap` whose names start with one of `prefixes` (all with `&[""]`),
    /// in name order, as they are now.
    pub fn new(varmap: &VarMap, prefixes: &[&str], params: AdamW) -> Result<Self, ModelError> {
        let data = varmap.data().lock().map_err(|_| ModelError::Backend("poisoned variable map".into()))?;
        let mut names: Vec<String> =
            data.keys().filter(|k| prefixes.iter().any(|p| k.starts_with(p))).cloned().collect();
        names.sort();
        let vars: Vec<Var> = names.iter().map(|n| data[n].clone()).collect();
        let values: Vec<Vec<f32>> = vars.iter().map(|v| host(v.as_tensor())).collect::<Result<_, _>>()?;
        Ok(Trainable {
            m: values.iter().map(|v| vec![0.0; v.len()]).collect(),
            v: values.iter().map(|v| vec![0.0; v.len()]).collect(),
            ema: if params.ema_decay > 0.0 { values.clone() } else { Vec::new() },
            values,
            names,
            vars,
            params,
            vars_behind: false,
            steps: 0,
        })
    }

    fn tensor(&self, i: usize, values: &[f32]) -> Result<Tensor, ModelError> {
        let var = &self.vars[i];
        Tensor::from_slice(values, var.shape(), var.device()).and_then(|t| t.to_dtype(var.dtype())).map_err(backend)
    }

    fn write_back(&self, i: usize) -> Result<(), ModelError> {
        self.vars[i].set(&self.tensor(i, &self.values[i])?).map_err(backend)
    }

    /// Back-propagates `loss`, applies one AdamW step at learning rate `lr` (then the EMA
    /// update) and returns the gradient norm before clipping.
    pub fn step(&mut self, loss: &Tensor, lr: f64) -> Result<f64, ModelError> {
        if self.vars_behind {
            return Err(ModelError::Backend(
                "the candle variables lag the host weights: call sync_variables after step_with_gradients".into(),
            ));
        }
        let grads = loss.backward().map_err(backend)?;
        let gs: Vec<Option<Vec<f32>>> =
            self.vars.iter().map(|v| grads.get(v.as_tensor()).map(host).transpose()).collect::<Result<_, _>>()?;
        let norm = self.update(&gs.iter().map(Option::as_deref).collect::<Vec<_>>(), lr)?;
        for (i, g) in gs.iter().enumerate() {
            if g.is_some() {
                self.write_back(i)?;
            }
        }
        Ok(norm)
    }

    /// [`Trainable::step`] with gradients computed on the host, one per variable in the order of
    /// [`Trainable::names`]: the same update, clipping and EMA. The candle variables are left
    /// as they were (copying every weight into a tensor each step costs as much as a small
    /// network's update); [`Trainable::sync_variables`] brings them up to date before they are
    /// used again, and [`Trainable::step`] refuses to run until then.
    pub fn step_with_gradients(&mut self, grads: &[Vec<f32>], lr: f64) -> Result<f64, ModelError> {
        if grads.len() != self.values.len() {
            return Err(ModelError::Shape(format!("{} gradients for {} variables", grads.len(), self.values.len())));
        }
        if let Some(i) = (0..grads.len()).find(|&i| grads[i].len() != self.values[i].len()) {
            return Err(ModelError::Shape(format!(
                "the gradient of {} has {} values, the variable {}",
                self.names[i],
                grads[i].len(),
                self.values[i].len()
            )));
        }
        let norm = self.update(&grads.iter().map(|g| Some(g.as_slice())).collect::<Vec<_>>(), lr)?;
        self.vars_behind = true;
        Ok(norm)
    }

    /// Copies the host weights into the candle variables (after [`Trainable::step_with_gradients`]).
    pub fn sync_variables(&mut self) -> Result<(), ModelError> {
        if self.vars_behind {
            for i in 0..self.vars.len() {
                self.write_back(i)?;
            }
            self.vars_behind = false;
        }
        Ok(())
    }

    /// The variable names, in the order of [`Trainable::values`].
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The live host weights, one flat buffer per variable in its candle layout.
    pub fn values(&self) -> &[Vec<f32>] {
        &self.values
    }

    /// One AdamW + EMA update of the host weights from per-variable gradients (a variable
    /// without one is left alone); returns the gradient norm before clipping.
    ///
    /// The update reads and writes five buffers per weight and is bound by memory bandwidth, so
    /// it runs in fixed chunks on rayon's pool; each weight's arithmetic, and the norm's sum
    /// (fixed chunks added in order), are the same whatever the thread count.
    fn update(&mut self, gs: &[Option<&[f32]>], lr: f64) -> Result<f64, ModelError> {
        let chunks: Vec<&[f32]> = gs.iter().flatten().flat_map(|g| g.chunks(UPDATE_CHUNK)).collect();
        let partial: Vec<f64> = chunks.par_iter().map(|g| sum_of_squares(g)).collect();
        let norm = partial.iter().sum::<f64>().sqrt();
        if !norm.is_finite() {
            return Err(ModelError::Numeric(format!("non-finite gradient norm {norm}")));
        }
        let p = self.params;
        let scale = if p.grad_clip > 0.0 && norm > p.grad_clip { p.grad_clip / norm } else { 1.0 };
        self.steps += 1;
        let t = self.steps.min(i32::MAX as u64) as i32;
        // Bias corrections folded into the step size and the denominator.
        let step = AdamStep {
            b1: p.beta1 as f32,
            b2: p.beta2 as f32,
            step_size: (lr / (1.0 - p.beta1.powi(t))) as f32,
            sqrt_c2: (1.0 - p.beta2.powi(t)).sqrt() as f32,
            decay: (1.0 - lr * p.weight_decay) as f32,
            eps: p.eps as f32,
            scale: scale as f32,
            ema: p.ema_decay.min((1.0 + self.steps as f64) / (10.0 + self.steps as f64)) as f32,
        };
        let has_ema = !self.ema.is_empty();
        let mut shadows = self.ema.iter_mut();
        let mut work = Vec::new();
        for (((w, m), v), g) in self.values.iter_mut().zip(&mut self.m).zip(&mut self.v).zip(gs) {
            let shadow = if has_ema { shadows.next() } else { None };
            let Some(g) = g else { continue };
            let mut shadow = shadow.map(|e| e.chunks_mut(UPDATE_CHUNK));
            for (((w, m), v), g) in w
                .chunks_mut(UPDATE_CHUNK)
                .zip(m.chunks_mut(UPDATE_CHUNK))
                .zip(v.chunks_mut(UPDATE_CHUNK))
                .zip(g.chunks(UPDATE_CHUNK))
            {
                work.push((w, m, v, g, shadow.as_mut().and_then(Iterator::next)));
            }
        }
        work.into_par_iter().for_each(|(w, m, v, g, shadow)| step.apply(w, m, v, g, shadow));
        Ok(norm)
    }

    /// The weights used for sampling and validation by variable name: the EMA shadows, or the
    /// live weights without an EMA.
    pub fn averaged(&self) -> HashMap<String, Tensor> {
        let source = if self.ema.is_empty() { &self.values } else { &self.ema };
        (0..self.names.len())
            .map(|i| (self.names[i].clone(), self.tensor(i, &source[i]).expect("host buffer matches its variable")))
            .collect()
    }

    /// Sets the live weights (and the EMA shadows) to `weights`, e.g. the best early-stopping
    /// snapshot; the moments are kept.
    pub fn load_weights(&mut self, weights: &HashMap<String, Tensor>) -> Result<(), ModelError> {
        for i in 0..self.names.len() {
            let w = weights
                .get(&self.names[i])
                .ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {}", self.names[i])))?;
            self.values[i] = host(w)?;
            if let Some(shadow) = self.ema.get_mut(i) {
                shadow.clone_from(&self.values[i]);
            }
            self.write_back(i)?;
        }
        self.vars_behind = false;
        Ok(())
    }

    /// Adds the full state under the `param.`, `ema.`, `adam_m.` and `adam_v.` prefixes.
    pub fn save(&self, out: &mut HashMap<String, Tensor>) -> Result<(), ModelError> {
        for (i, n) in self.names.iter().enumerate() {
            out.insert(format!("param.{n}"), self.tensor(i, &self.values[i])?);
            if let Some(shadow) = self.ema.get(i) {
                out.insert(format!("ema.{n}"), self.tensor(i, shadow)?);
            }
            out.insert(format!("adam_m.{n}"), self.tensor(i, &self.m[i])?);
            out.insert(format!("adam_v.{n}"), self.tensor(i, &self.v[i])?);
        }
        Ok(())
    }

    /// Restores the state written by [`Trainable::save`] (the caller restores [`Trainable::steps`]).
    pub fn restore(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), ModelError> {
        let get = |key: String| saved.get(&key).ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {key}")));
        for i in 0..self.names.len() {
            let n = &self.names[i];
            let values = host(get(format!("param.{n}"))?)?;
            if values.len() != self.values[i].len() {
                return Err(ModelError::Checkpoint(format!(
                    "tensor param.{n} has {} values, expected {}",
                    values.len(),
                    self.values[i].len()
                )));
            }
            self.values[i] = values;
            if !self.ema.is_empty() {
                self.ema[i] = host(get(format!("ema.{n}"))?)?;
            }
            self.m[i] = host(get(format!("adam_m.{n}"))?)?;
            self.v[i] = host(get(format!("adam_v.{n}"))?)?;
            self.write_back(i)?;
        }
        self.vars_behind = false;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::{Optimizer, VarBuilder};

    fn quadratic(params: AdamW) -> (VarMap, Trainable, Var) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let _ = vb.get_with_hints(3, "x", candle_nn::Init::Const(0.0)).unwrap();
        let var = vm.data().lock().unwrap()["x"].clone();
        var.set(&Tensor::new(&[1.0f32, -2.0, 0.5], &Device::Cpu).unwrap()).unwrap();
        let opt = Trainable::new(&vm, &[""], params).unwrap();
        (vm, opt, var)
    }

    #[test]
    fn matches_candle_adamw() {
        let (_vm, mut ours, a) = quadratic(AdamW::new(0.1));
        let b = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0, 0.5], &Device::Cpu).unwrap()).unwrap();
        let candle_params = candle_nn::ParamsAdamW { lr: 0.05, weight_decay: 0.1, ..Default::default() };
        let mut theirs = candle_nn::AdamW::new(vec![b.clone()], candle_params).unwrap();
        for _ in 0..5 {
            ours.step(&a.sqr().unwrap().sum_all().unwrap(), 0.05).unwrap();
            theirs.backward_step(&b.sqr().unwrap().sum_all().unwrap()).unwrap();
        }
        let (x, y): (Vec<f32>, Vec<f32>) = (a.to_vec1().unwrap(), b.to_vec1().unwrap());
        for (u, w) in x.iter().zip(&y) {
            assert!((u - w).abs() < 1e-5, "{x:?} {y:?}");
        }
    }

    #[test]
    fn host_gradients_give_the_candle_step_exactly() {
        let params = AdamW { grad_clip: 1.0, ema_decay: 0.9, ..AdamW::new(0.01) };
        let (_vm, mut candle, a) = quadratic(params);
        let (_vm2, mut hosted, b) = quadratic(params);
        for _ in 0..4 {
            let na = candle.step(&a.sqr().unwrap().sum_all().unwrap(), 0.1).unwrap();
            // ∂/∂x Σ x² = 2x, exact in f32 as autograd computes it.
            let grad: Vec<f32> = hosted.values()[0].iter().map(|&x| 2.0 * x).collect();
            let nb = hosted.step_with_gradients(&[grad], 0.1).unwrap();
            assert_eq!(na, nb);
        }
        assert_eq!(hosted.values()[0], a.to_vec1::<f32>().unwrap());
        assert_eq!(hosted.averaged()["x"].to_vec1::<f32>().unwrap(), candle.averaged()["x"].to_vec1::<f32>().unwrap());
        // The variable lags until synced, and the candle step refuses to run on it meanwhile.
        assert_ne!(b.to_vec1::<f32>().unwrap(), hosted.values()[0]);
        assert!(hosted.step(&b.sqr().unwrap().sum_all().unwrap(), 0.1).is_err());
        hosted.sync_variables().unwrap();
        assert_eq!(b.to_vec1::<f32>().unwrap(), hosted.values()[0]);
        assert!(hosted.step_with_gradients(&[vec![0.0; 2]], 0.1).is_err());
        assert!(hosted.step_with_gradients(&[], 0.1).is_err());
    }

    #[test]
    fn save_and_restore_continue_exactly() {
        let params = AdamW { grad_clip: 1.0, ema_decay: 0.9, ..AdamW::new(0.01) };
        let (_vm, mut first, a) = quadratic(params);
        let loss = |v: &Var| v.sqr().unwrap().sum_all().unwrap();
        for _ in 0..3 {
            first.step(&loss(&a), 0.1).unwrap();
        }
        let mut saved = HashMap::new();
        first.save(&mut saved).unwrap();
        first.step(&loss(&a), 0.1).unwrap();
        let want: Vec<f32> = a.to_vec1().unwrap();

        let (_vm2, mut second, b) = quadratic(params);
        second.restore(&saved).unwrap();
        second.steps = 3;
        second.step(&loss(&b), 0.1).unwrap();
        assert_eq!(b.to_vec1::<f32>().unwrap(), want);
        let ema: Vec<f32> = second.averaged()["x"].to_vec1().unwrap();
        assert_ne!(ema, want, "the EMA lags the live weights");
    }
}
