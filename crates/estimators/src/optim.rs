//! AdamW (decoupled weight decay, as `candle_nn::AdamW` and PyTorch's `AdamW`) with one fused
//! host loop per parameter: candle's version runs a dozen allocating tensor ops per parameter and
//! step, which costs more than the matmuls of a small MLP.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

/// AdamW hyperparameters.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AdamWParams {
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl AdamWParams {
    /// PyTorch's defaults for the moment decay rates and `eps`.
    pub(crate) fn new(lr: f64, weight_decay: f64) -> Self {
        AdamWParams { lr, weight_decay, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// One parameter: the variable, a host copy of its value (the optimiser is its only writer) and
/// the two moment estimates.
struct Slot {
    var: Var,
    value: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
}

pub(crate) struct FusedAdamW {
    slots: Vec<Slot>,
    params: AdamWParams,
    t: i32,
}

impl FusedAdamW {
    pub(crate) fn new(vars: Vec<Var>, params: AdamWParams) -> Result<Self> {
        let slots = vars
            .into_iter()
            .map(|var| {
                let value: Vec<f32> = var.flatten_all()?.to_vec1()?;
                let zeros = vec![0.0; value.len()];
                Ok(Slot { var, value, m: zeros.clone(), v: zeros })
            })
            .collect::<Result<_>>()?;
        Ok(FusedAdamW { slots, params, t: 0 })
    }

    /// Back-propagates `loss` and applies one update.
    pub(crate) fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.t += 1;
        let p = self.params;
        let (b1, b2) = (p.beta1 as f32, p.beta2 as f32);
        let step_size = (p.lr / (1.0 - p.beta1.powi(self.t))) as f32;
        let v_scale = (1.0 / (1.0 - p.beta2.powi(self.t))) as f32;
        let decay = (1.0 - p.lr * p.weight_decay) as f32;
        let eps = p.eps as f32;
        for slot in &mut self.slots {
            let Some(g) = grads.get(&slot.var) else { continue };
            let g: Vec<f32> = g.flatten_all()?.to_vec1()?;
            // Zipped iterators (no bounds checks) so that the loop vectorises.
            let moments = slot.m.iter_mut().zip(slot.v.iter_mut());
            for ((theta, (m, v)), &g) in slot.value.iter_mut().zip(moments).zip(&g) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *theta = *theta * decay - step_size * *m / ((*v * v_scale).sqrt() + eps);
            }
            let shape = slot.var.shape().clone();
            slot.var.set(&Tensor::from_slice(&slot.value, shape, slot.var.device())?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::Optimizer;

    #[test]
    fn matches_candle_adamw() {
        let dev = Device::Cpu;
        let init = Tensor::new(&[1.0f32, -2.0, 0.5], &dev).unwrap();
        let (a, b) = (Var::from_tensor(&init).unwrap(), Var::from_tensor(&init).unwrap());
        let params = AdamWParams::new(0.05, 0.1);
        let mut ours = FusedAdamW::new(vec![a.clone()], params).unwrap();
        let candle_params = candle_nn::ParamsAdamW { lr: 0.05, weight_decay: 0.1, ..Default::default() };
        let mut theirs = candle_nn::AdamW::new(vec![b.clone()], candle_params).unwrap();
        for _ in 0..5 {
            ours.backward_step(&a.sqr().unwrap().sum_all().unwrap()).unwrap();
            theirs.backward_step(&b.sqr().unwrap().sum_all().unwrap()).unwrap();
        }
        let (x, y): (Vec<f32>, Vec<f32>) = (a.to_vec1().unwrap(), b.to_vec1().unwrap());
        for (u, w) in x.iter().zip(&y) {
            assert!((u - w).abs() < 1e-5, "{x:?} {y:?}");
        }
    }
}
