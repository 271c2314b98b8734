//! AdamW with global-norm gradient clipping and an EMA of the weights, with state that can be
//! saved and restored exactly (candle's `AdamW` keeps its moments private).

use std::collections::HashMap;

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use ope_core::ModelError;

use crate::config::OptimConfig;
use crate::util::backend;

/// The variables of one or more modules with their optimiser moments and EMA shadows.
///
/// Moments and shadows live in host `f32` buffers and the update is one fused loop per variable:
/// candle would spend ~20 tensor ops (each a pass and an allocation) per variable and step.
pub(crate) struct Trainable {
    names: Vec<String>,
    vars: Vec<Var>,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    ema: Vec<Vec<f32>>,
    /// Optimiser steps taken.
    pub t: u64,
}

fn host(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    t.flatten_all().and_then(|t| t.to_dtype(DType::F32)).and_then(|t| t.to_vec1::<f32>()).map_err(backend)
}

impl Trainable {
    /// The variables of `varmap` whose names start with one of `prefixes`, in name order.
    pub fn new(varmap: &VarMap, prefixes: &[&str]) -> Result<Self, ModelError> {
        let data = varmap.data().lock().map_err(|_| ModelError::Backend("poisoned variable map".into()))?;
        let mut names: Vec<String> = data.keys().filter(|k| prefixes.iter().any(|p| k.starts_with(p))).cloned().collect();
        names.sort();
        let vars: Vec<Var> = names.iter().map(|n| data[n].clone()).collect();
        Ok(Trainable {
            m: vars.iter().map(|v| vec![0.0; v.elem_count()]).collect(),
            v: vars.iter().map(|v| vec![0.0; v.elem_count()]).collect(),
            ema: vars.iter().map(|v| host(v.as_tensor())).collect::<Result<_, _>>()?,
            names,
            vars,
            t: 0,
        })
    }

    fn tensor(&self, i: usize, values: &[f32]) -> Result<Tensor, ModelError> {
        let var = &self.vars[i];
        Tensor::from_slice(values, var.shape(), var.device()).and_then(|t| t.to_dtype(var.dtype())).map_err(backend)
    }

    /// One AdamW step on `loss` at learning rate `lr`, then the EMA update. Returns the
    /// gradient norm before clipping.
    pub fn step(&mut self, loss: &Tensor, lr: f64, cfg: &OptimConfig) -> Result<f64, ModelError> {
        let grads = loss.backward().map_err(backend)?;
        let gs: Vec<Option<Vec<f32>>> =
            self.vars.iter().map(|v| grads.get(v.as_tensor()).map(host).transpose()).collect::<Result<_, _>>()?;
        let norm = gs.iter().flatten().flat_map(|g| g.iter()).map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt();
        if !norm.is_finite() {
            return Err(ModelError::Numeric(format!("non-finite gradient norm {norm}")));
        }
        let scale = if cfg.grad_clip > 0.0 && norm > cfg.grad_clip { cfg.grad_clip / norm } else { 1.0 };
        self.t += 1;
        let (b1, b2) = (cfg.beta1 as f32, cfg.beta2 as f32);
        let (c1, c2) = (1.0 - cfg.beta1.powi(self.t as i32), 1.0 - cfg.beta2.powi(self.t as i32));
        // Bias corrections folded into the step size and the denominator.
        let (step_size, sqrt_c2) = ((lr / c1) as f32, c2.sqrt() as f32);
        let (decay, ema, eps, scale) = ((1.0 - lr * cfg.weight_decay) as f32, cfg.ema_decay as f32, cfg.eps as f32, scale as f32);
        for (i, g) in gs.iter().enumerate() {
            let Some(g) = g else { continue };
            let mut w = host(self.vars[i].as_tensor())?;
            let (m, v, e) = (&mut self.m[i], &mut self.v[i], &mut self.ema[i]);
            for j in 0..w.len() {
                let gj = g[j] * scale;
                m[j] = b1 * m[j] + (1.0 - b1) * gj;
                v[j] = b2 * v[j] + (1.0 - b2) * gj * gj;
                w[j] = w[j] * decay - step_size * m[j] / (v[j].sqrt() / sqrt_c2 + eps);
                e[j] = ema * e[j] + (1.0 - ema) * w[j];
            }
            let t = self.tensor(i, &w)?;
            self.vars[i].set(&t).map_err(backend)?;
        }
        Ok(norm)
    }

    /// The EMA weights by variable name.
    pub fn ema(&self) -> HashMap<String, Tensor> {
        (0..self.names.len()).map(|i| (self.names[i].clone(), self.tensor(i, &self.ema[i]).expect("host buffer matches its variable"))).collect()
    }

    /// Sets both the live and the EMA weights to `weights` (e.g. the best early-stopping snapshot).
    pub fn load_weights(&mut self, weights: &HashMap<String, Tensor>) -> Result<(), ModelError> {
        for (i, name) in self.names.iter().enumerate() {
            let w = weights.get(name).ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {name}")))?;
            self.vars[i].set(w).map_err(backend)?;
            self.ema[i] = host(w)?;
        }
        Ok(())
    }

    /// Adds the full state under `param.`, `ema.`, `adam_m.` and `adam_v.` prefixes.
    pub fn save(&self, out: &mut HashMap<String, Tensor>) -> Result<(), ModelError> {
        for (i, n) in self.names.iter().enumerate() {
            out.insert(format!("param.{n}"), self.vars[i].as_tensor().clone());
            out.insert(format!("ema.{n}"), self.tensor(i, &self.ema[i])?);
            out.insert(format!("adam_m.{n}"), self.tensor(i, &self.m[i])?);
            out.insert(format!("adam_v.{n}"), self.tensor(i, &self.v[i])?);
        }
        Ok(())
    }

    /// Restores the state written by [`Trainable::save`] (the step count `t` is restored by the caller).
    pub fn restore(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), ModelError> {
        let get = |key: String| saved.get(&key).ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {key}")));
        for (i, n) in self.names.iter().enumerate() {
            self.vars[i].set(get(format!("param.{n}"))?).map_err(backend)?;
            self.ema[i] = host(get(format!("ema.{n}"))?)?;
            self.m[i] = host(get(format!("adam_m.{n}"))?)?;
            self.v[i] = host(get(format!("adam_v.{n}"))?)?;
        }
        Ok(())
    }
}
