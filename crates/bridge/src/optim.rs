//! AdamW with global-norm gradient clipping and an EMA of the weights, with state that can be
//! saved and restored exactly (candle's `AdamW` keeps its moments private).

use std::collections::HashMap;

use candle_core::{Tensor, Var};
use candle_nn::VarMap;
use ope_core::ModelError;

use crate::config::OptimConfig;
use crate::util::backend;

/// The variables of one or more modules with their optimiser moments and EMA shadows.
pub(crate) struct Trainable {
    names: Vec<String>,
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    ema: Vec<Tensor>,
    /// Optimiser steps taken.
    pub t: u64,
}

impl Trainable {
    /// The variables of `varmap` whose names start with one of `prefixes`, in name order.
    pub fn new(varmap: &VarMap, prefixes: &[&str]) -> Result<Self, ModelError> {
        let data = varmap.data().lock().map_err(|_| ModelError::Backend("poisoned variable map".into()))?;
        let mut names: Vec<String> = data.keys().filter(|k| prefixes.iter().any(|p| k.starts_with(p))).cloned().collect();
        names.sort();
        let vars: Vec<Var> = names.iter().map(|n| data[n].clone()).collect();
        let zeros = |v: &Var| v.zeros_like().map_err(backend);
        Ok(Trainable {
            m: vars.iter().map(zeros).collect::<Result<_, _>>()?,
            v: vars.iter().map(zeros).collect::<Result<_, _>>()?,
            ema: vars.iter().map(|v| v.as_tensor().copy().map_err(backend)).collect::<Result<_, _>>()?,
            names,
            vars,
            t: 0,
        })
    }

    /// One AdamW step on `loss` at learning rate `lr`, then the EMA update. Returns the
    /// gradient norm before clipping.
    pub fn step(&mut self, loss: &Tensor, lr: f64, cfg: &OptimConfig) -> Result<f64, ModelError> {
        let grads = loss.backward().map_err(backend)?;
        let gs: Vec<Option<&Tensor>> = self.vars.iter().map(|v| grads.get(v.as_tensor())).collect();
        let mut sq = 0.0f64;
        for g in gs.iter().flatten() {
            sq += g.sqr().and_then(|s| s.sum_all()).and_then(|s| s.to_dtype(candle_core::DType::F64)).and_then(|s| s.to_scalar::<f64>()).map_err(backend)?;
        }
        let norm = sq.sqrt();
        if !norm.is_finite() {
            return Err(ModelError::Numeric(format!("non-finite gradient norm {norm}")));
        }
        let scale = if cfg.grad_clip > 0.0 && norm > cfg.grad_clip { cfg.grad_clip / norm } else { 1.0 };
        self.t += 1;
        let (b1, b2) = (cfg.beta1, cfg.beta2);
        let (c1, c2) = (1.0 - b1.powi(self.t as i32), 1.0 - b2.powi(self.t as i32));
        for (i, g) in gs.iter().enumerate() {
            let Some(g) = g else { continue };
            let mut update = || -> candle_core::Result<()> {
                let g = (*g * scale)?;
                self.m[i] = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
                self.v[i] = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
                let step = ((&self.m[i] / c1)? / ((&self.v[i] / c2)?.sqrt()? + cfg.eps)?)?;
                let w = self.vars[i].as_tensor();
                let next = ((w * (1.0 - lr * cfg.weight_decay))? - (step * lr)?)?;
                self.vars[i].set(&next)?;
                self.ema[i] = ((&self.ema[i] * cfg.ema_decay)? + (&next * (1.0 - cfg.ema_decay))?)?;
                Ok(())
            };
            update().map_err(backend)?;
        }
        Ok(norm)
    }

    /// The EMA weights by variable name.
    pub fn ema(&self) -> HashMap<String, Tensor> {
        self.names.iter().cloned().zip(self.ema.iter().cloned()).collect()
    }

    /// Sets both the live and the EMA weights to `weights` (e.g. the best early-stopping snapshot).
    pub fn load_weights(&mut self, weights: &HashMap<String, Tensor>) -> Result<(), ModelError> {
        for (i, name) in self.names.iter().enumerate() {
            let w = weights.get(name).ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {name}")))?;
            self.vars[i].set(w).map_err(backend)?;
            self.ema[i] = w.copy().map_err(backend)?;
        }
        Ok(())
    }

    /// Adds the full state under `param.`, `ema.`, `adam_m.` and `adam_v.` prefixes.
    pub fn save(&self, out: &mut HashMap<String, Tensor>) {
        for (i, n) in self.names.iter().enumerate() {
            out.insert(format!("param.{n}"), self.vars[i].as_tensor().clone());
            out.insert(format!("ema.{n}"), self.ema[i].clone());
            out.insert(format!("adam_m.{n}"), self.m[i].clone());
            out.insert(format!("adam_v.{n}"), self.v[i].clone());
        }
    }

    /// Restores the state written by [`Trainable::save`] (the step count `t` is restored by the caller).
    pub fn restore(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), ModelError> {
        let get = |key: String| saved.get(&key).cloned().ok_or_else(|| ModelError::Checkpoint(format!("missing tensor {key}")));
        for (i, n) in self.names.iter().enumerate() {
            self.vars[i].set(&get(format!("param.{n}"))?).map_err(backend)?;
            self.ema[i] = get(format!("ema.{n}"))?;
            self.m[i] = get(format!("adam_m.{n}"))?;
            self.v[i] = get(format!("adam_v.{n}"))?;
        }
        Ok(())
    }
}
