//! The quantile Huber loss (Dabney et al. 2018) as one candle custom op, forward and backward in one pass
//! each. Written with candle's elementwise ops it would build (batch x atoms x targets) temporaries, about
//! ten of them per critic and update; here nothing of that size is ever allocated.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};

/// `mean over (b, i, m) of |tau_i - 1{u < 0}| * huber_kappa(u) / kappa`, with `u = target[b, m] - pred[b, i]`
/// and `tau_i = (i + 0.5) / atoms`. `pred` is (batch, atoms), `target` (batch, targets) and carries no
/// gradient.
pub struct QuantileHuberLoss {
    pub kappa: f32,
}

fn data<'a>(storage: &'a CpuStorage, layout: &Layout) -> candle_core::Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(values), Some((start, end))) => Ok(&values[start..end]),
        _ => candle_core::bail!("quantile-huber-loss: needs contiguous f32 tensors"),
    }
}

impl QuantileHuberLoss {
    /// The loss and, if `grad_scale` is given, dLoss/dpred times it.
    fn evaluate(
        &self,
        pred: &[f32],
        target: &[f32],
        (batch, atoms, targets): (usize, usize, usize),
        grad_scale: Option<f32>,
    ) -> (f32, Vec<f32>) {
        let kappa = self.kappa;
        let normaliser = 1.0 / (batch * atoms * targets) as f32;
        let mut total = 0.0f64;
        let mut grad = if grad_scale.is_some() { vec![0.0f32; batch * atoms] } else { Vec::new() };
        for b in 0..batch {
            let row_target = &target[b * targets..(b + 1) * targets];
            for i in 0..atoms {
                let p = pred[b * atoms + i];
                let tau = (i as f32 + 0.5) / atoms as f32;
                let (mut loss, mut slope) = (0.0f32, 0.0f32);
                for &t in row_target {
                    let u = t - p;
                    let weight = if u < 0.0 { 1.0 - tau } else { tau };
                    let (huber, dhuber) = if u.abs() <= kappa {
                        (0.5 * u * u, u)
                    } else {
                        (kappa * (u.abs() - 0.5 * kappa), kappa * u.signum())
                    };
                    loss += weight * huber;
                    slope += weight * dhuber;
                }
                total += f64::from(loss);
                if let Some(scale) = grad_scale {
                    // d/dpred of huber(target - pred) is -dhuber.
                    grad[b * atoms + i] = -slope / kappa * normaliser * scale;
                }
            }
        }
        ((total as f32) / kappa * normaliser, grad)
    }
}

impl CustomOp2 for QuantileHuberLoss {
    fn name(&self) -> &'static str {
        "quantile-huber-loss"
    }

    fn cpu_fwd(
        &self,
        pred: &CpuStorage,
        pl: &Layout,
        target: &CpuStorage,
        tl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (batch, atoms) = pl.shape().dims2()?;
        let (target_batch, targets) = tl.shape().dims2()?;
        if batch != target_batch {
            candle_core::bail!("quantile-huber-loss: {batch} predictions, {target_batch} targets");
        }
        let (loss, _) =
            self.evaluate(data(pred, pl)?, data(target, tl)?, (batch, atoms, targets), None);
        Ok((CpuStorage::F32(vec![loss]), Shape::from(())))
    }

    fn bwd(
        &self,
        pred: &Tensor,
        target: &Tensor,
        _loss: &Tensor,
        grad_loss: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (batch, atoms) = pred.dims2()?;
        let targets = target.dim(1)?;
        let scale = grad_loss.to_scalar::<f32>()?;
        let (pred_c, target_c) = (pred.contiguous()?, target.contiguous()?);
        let (ps, pl) = pred_c.storage_and_layout();
        let (ts, tl) = target_c.storage_and_layout();
        let (candle_core::Storage::Cpu(ps), candle_core::Storage::Cpu(ts)) = (&*ps, &*ts) else {
            candle_core::bail!("quantile-huber-loss runs on the CPU only");
        };
        let (_, grad) =
            self.evaluate(data(ps, pl)?, data(ts, tl)?, (batch, atoms, targets), Some(scale));
        let grad = Tensor::from_vec(grad, (batch, atoms), pred.device())?;
        Ok((Some(grad), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    /// The op agrees with the loss written in candle's own ops, value and gradient, on both sides of kappa.
    #[test]
    fn matches_the_loss_written_with_candle_ops() {
        let device = Device::Cpu;
        let (batch, atoms, targets, kappa) = (3, 4, 5, 1.0f32);
        let pred_values: Vec<f32> =
            (0..batch * atoms).map(|i| ((i * 7) % 11) as f32 * 0.4 - 2.0).collect();
        let target_values: Vec<f32> =
            (0..batch * targets).map(|i| ((i * 5) % 13) as f32 * 0.3 - 1.5).collect();
        let pred =
            Var::from_tensor(&Tensor::from_vec(pred_values, (batch, atoms), &device).unwrap())
                .unwrap();
        let target = Tensor::from_vec(target_values, (batch, targets), &device).unwrap();

        let fused = pred.as_tensor().apply_op2(&target, QuantileHuberLoss { kappa }).unwrap();
        let u = target
            .unsqueeze(1)
            .unwrap()
            .broadcast_sub(&pred.as_tensor().unsqueeze(D::Minus1).unwrap())
            .unwrap(); // (batch, atoms, targets)
        let abs = u.abs().unwrap();
        let quadratic = (u.sqr().unwrap() * 0.5).unwrap();
        let linear = ((&abs - 0.5 * kappa as f64).unwrap() * kappa as f64).unwrap();
        let huber = abs.le(kappa as f64).unwrap().where_cond(&quadratic, &linear).unwrap();
        let taus: Vec<f32> = (0..atoms).map(|i| (i as f32 + 0.5) / atoms as f32).collect();
        let tau = Tensor::from_vec(taus, (1, atoms, 1), &device).unwrap();
        let below = u.lt(0.0).unwrap().to_dtype(candle_core::DType::F32).unwrap();
        let weight = tau.broadcast_sub(&below).unwrap().abs().unwrap();
        let reference = ((weight * huber).unwrap().mean_all().unwrap() / kappa as f64).unwrap();

        let (a, b) = (fused.to_scalar::<f32>().unwrap(), reference.to_scalar::<f32>().unwrap());
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        let fused_grad = fused
            .backward()
            .unwrap()
            .get(&pred)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let reference_grad = reference
            .backward()
            .unwrap()
            .get(&pred)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (x, y) in fused_grad.iter().zip(&reference_grad) {
            assert!((x - y).abs() < 1e-5, "{fused_grad:?} vs {reference_grad:?}");
        }
    }
}
