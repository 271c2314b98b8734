//! Losses shared by the model kinds.

use candle_core::{Result, Tensor};

/// Numerically stable `mean(softplus(z) − t z)`: the binary cross-entropy of logits `z` against
/// 0/1 labels `t`.
pub fn bce_with_logits(z: &Tensor, t: &Tensor) -> Result<Tensor> {
    // softplus(z) = max(z, 0) + ln(1 + e^{−|z|}).
    let softplus = (z.relu()? + ((z.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
    (softplus - (t * z)?)?.mean_all()
}

/// `mean(w · (softplus(z) − t z))`: [`bce_with_logits`] with a weight per row, as when a batch
/// oversamples a rare class and weights each row back by `population share / batch share` so that
/// the loss still estimates the plain cross-entropy over the data.
pub fn weighted_bce_with_logits(z: &Tensor, t: &Tensor, w: &Tensor) -> Result<Tensor> {
    let softplus = (z.relu()? + ((z.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
    ((softplus - (t * z)?)? * w)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_the_naive_formula_and_survives_large_logits() {
        let dev = Device::Cpu;
        let z = Tensor::new(&[-2.0f32, 0.0, 3.0], &dev).unwrap();
        let t = Tensor::new(&[0.0f32, 1.0, 1.0], &dev).unwrap();
        let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
        let want = -((1.0 - sigmoid(-2.0)).ln() + sigmoid(0.0).ln() + sigmoid(3.0).ln()) / 3.0;
        let got = bce_with_logits(&z, &t).unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        let big = Tensor::new(&[500.0f32, -500.0], &dev).unwrap();
        let labels = Tensor::new(&[1.0f32, 0.0], &dev).unwrap();
        assert_eq!(bce_with_logits(&big, &labels).unwrap().to_scalar::<f32>().unwrap(), 0.0);
        // Unit weights give the plain loss; weights (2, 0, 1) count the first row twice.
        let ones = Tensor::new(&[1.0f32, 1.0, 1.0], &dev).unwrap();
        let plain = weighted_bce_with_logits(&z, &t, &ones).unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((plain - want).abs() < 1e-6);
        let w = Tensor::new(&[2.0f32, 0.0, 1.0], &dev).unwrap();
        let got = weighted_bce_with_logits(&z, &t, &w).unwrap().to_scalar::<f32>().unwrap() as f64;
        let want = -(2.0 * (1.0 - sigmoid(-2.0)).ln() + sigmoid(3.0).ln()) / 3.0;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
}
