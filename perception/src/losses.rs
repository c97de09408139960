//! Detection losses written on numerically stable primitives: candle's
//! `binary_cross_entropy_with_logit` goes NaN past |logit| ~ 17
//! (../shared/notes/candle-0.11.md), so BCE here is
//! `relu(x) - x t + log(1 + exp(-|x|))`.

use candle_core::{D, Result, Tensor};

/// Elementwise stable binary cross-entropy with logits.
pub fn bce_with_logits(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    let softplus_neg_abs = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    (x.relu()? - (x * t)?)? + softplus_neg_abs
}

/// Sigmoid focal loss (Lin et al.), elementwise, times `weights`, summed.
pub fn focal_loss_sum(logits: &Tensor, targets: &Tensor, weights: &Tensor, alpha: f64, gamma: f64) -> Result<Tensor> {
    let p = candle_nn::ops::sigmoid(logits)?;
    let one = targets.ones_like()?;
    let pt = ((&p * targets)? + ((&one - &p)? * (&one - targets)?)?)?;
    let alpha_t = ((targets * alpha)? + ((&one - targets)? * (1.0 - alpha))?)?;
    let modulator = (&one - &pt)?.clamp(0.0f32, 1.0f32)?.powf(gamma)?;
    let loss = (alpha_t * modulator)?.mul(&bce_with_logits(logits, targets)?)?;
    (loss * weights)?.sum_all()
}

/// Smooth-L1 (Huber with transition `beta`), summed.
pub fn smooth_l1_sum(pred: &Tensor, target: &Tensor, beta: f64) -> Result<Tensor> {
    let d = (pred - target)?.abs()?;
    let quad = ((&d * &d)? * (0.5 / beta))?;
    let lin = (&d - 0.5 * beta)?;
    let small = d.lt(beta)?;
    small.where_cond(&quad, &lin)?.sum_all()
}

/// The sin-difference trick for the yaw channel (last of `pred`/`target`,
/// shape [N, 7]): sin(a - b) = sin a cos b - cos a sin b, so the regression
/// compares sin(p) cos(t) with cos(p) sin(t) and ignores half-turn flips.
pub fn sin_difference(pred: &Tensor, target: &Tensor) -> Result<(Tensor, Tensor)> {
    let n = pred.dim(D::Minus1)?;
    let (pp, pt) = (pred.narrow(D::Minus1, n - 1, 1)?, target.narrow(D::Minus1, n - 1, 1)?);
    let p_enc = (pp.sin()? * pt.cos()?)?;
    let t_enc = (pp.cos()? * pt.sin()?)?;
    Ok((
        Tensor::cat(&[&pred.narrow(D::Minus1, 0, n - 1)?, &p_enc], D::Minus1)?,
        Tensor::cat(&[&target.narrow(D::Minus1, 0, n - 1)?, &t_enc], D::Minus1)?,
    ))
}

/// Cross-entropy of logits [N, K] against class indices [N] (u32), summed.
pub fn cross_entropy_sum(logits: &Tensor, classes: &Tensor) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let picked = logp.gather(&classes.unsqueeze(1)?, 1)?;
    picked.neg()?.sum_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn focal_and_bce_are_finite_for_huge_logits_and_match_hand_values() {
        let dev = Device::Cpu;
        let x = Var::new(&[100f32, -100.0, 0.0, 2.0], &dev).unwrap();
        let t = Tensor::new(&[0f32, 1.0, 1.0, 1.0], &dev).unwrap();
        let bce = bce_with_logits(x.as_tensor(), &t).unwrap().to_vec1::<f32>().unwrap();
        assert!((bce[0] - 100.0).abs() < 1e-3 && (bce[1] - 100.0).abs() < 1e-3);
        assert!((bce[2] - std::f32::consts::LN_2).abs() < 1e-6);
        assert!((bce[3] - (1.0 + (-2f32).exp()).ln()).abs() < 1e-6);
        let w = Tensor::ones(4, candle_core::DType::F32, &dev).unwrap();
        let loss = focal_loss_sum(x.as_tensor(), &t, &w, 0.25, 2.0).unwrap();
        let v = loss.to_scalar::<f32>().unwrap();
        assert!(v.is_finite());
        // Logit 0, target 1: 0.25 * 0.5^2 * ln 2.
        let l0 = focal_loss_sum(
            &Tensor::new(&[0f32], &dev).unwrap(),
            &Tensor::new(&[1f32], &dev).unwrap(),
            &Tensor::new(&[1f32], &dev).unwrap(),
            0.25,
            2.0,
        )
        .unwrap();
        assert!((l0.to_scalar::<f32>().unwrap() - 0.25 * 0.25 * std::f32::consts::LN_2).abs() < 1e-6);
        let g = loss.backward().unwrap();
        let gx = g.get(&x).unwrap().to_vec1::<f32>().unwrap();
        assert!(gx.iter().all(|v| v.is_finite()), "{gx:?}");
        assert!(gx[0] > 0.0 && gx[1] < 0.0, "gradients push wrong logits back: {gx:?}");
    }

    #[test]
    fn smooth_l1_and_cross_entropy_hand_values() {
        let dev = Device::Cpu;
        let p = Tensor::new(&[0.0f32, 0.05, 1.0], &dev).unwrap();
        let t = Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap();
        let beta = 1.0 / 9.0;
        let want = 0.5 * 0.05f64 * 0.05 / beta + (1.0 - 0.5 * beta);
        let got = smooth_l1_sum(&p, &t, beta).unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((got - want).abs() < 1e-6);
        let logits = Tensor::new(&[[2f32, 0.0], [0.0, 0.0]], &dev).unwrap();
        let cls = Tensor::new(&[0u32, 1], &dev).unwrap();
        let ce = cross_entropy_sum(&logits, &cls).unwrap().to_scalar::<f32>().unwrap() as f64;
        let want = (1.0 + (-2f64).exp()).ln() + 2f64.ln();
        assert!((ce - want).abs() < 1e-6);
    }
}
