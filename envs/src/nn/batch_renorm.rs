//! Batch Renormalization (Ioffe 2017, "Batch Renormalization: Towards Reducing Minibatch Dependence in
//! Batch-Normalized Models"), as CrossQ uses it (Bhatt et al. 2024) and RL-X implements it
//! (`rl_x/algorithms/crossq/flax/batch_renorm.py`, after the CrossQ authors' Flax code).
//!
//! In training mode a layer normalises with its batch's statistics; once its running statistics have seen
//! `warmup_steps` batches it corrects them towards the running ones by the factors
//! `r = clip(std_B / std_run, 1/r_max, r_max)` and `d = clip((mean_B - mean_run) / std_run, -d_max, d_max)`
//! (both outside the gradient), i.e. it normalises with variance `var_B / r^2` and mean
//! `mean_B - d sqrt(var_B) / r`, which equals the running statistics whenever the clips do not bind. In
//! evaluation mode it uses the running statistics. Either way the result is scaled and shifted by learned
//! `scale` and `bias`. The running statistics follow each training batch with `momentum`.
//!
//! One candle op per layer (forward and a hand-written backward, no graph of elementwise ops): the batch
//! statistics, corrections and running-statistics update are plain loops over the (batch, features) values,
//! where candle's ops took a dozen passes and allocations per layer, and its reductions over the batch
//! dimension ran on a slow strided path (a third of a CrossQ update at 2048 units: BENCHMARKS.md, "CrossQ
//! update speed"). The running statistics are `Var`s so that checkpoints hold them, but no optimiser trains
//! them.
//!
//! The gradient treats `r` and `d` as constants (Ioffe's `stop_gradient`) and flows through the batch mean
//! and variance. With `s = sqrt(var_B)`, the normalising mean `m = mean_B - d s / r`, variance
//! `v = var_B / r^2`, `D = sqrt(v + eps)` and `g` the output gradient times `scale`, per feature:
//! `dx = (g - mean(g) + d / (r s) (x - mean_B) mean(g)) / D - (x - mean_B) sum(g (x - m)) / (N r^2 D^3)`
//! (before the warm-up ends `r = 1`, `d = 0`: batch normalisation's gradient). A feature that is constant over
//! the batch (a ReLU unit no sample activates) has `s = 0` and `x - mean_B = 0`: its `d / (r s)` term is 0
//! here, where differentiating `sqrt(var_B)` as RL-X's and candle's graphs do gives 0 times infinity, NaN.

use super::{f32_slice, with_f32};
use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Shape, Tensor, Var};

/// RL-X's (Flax's) epsilon inside the square roots.
pub const EPSILON: f64 = 1e-3;
/// The largest correction factors (RL-X's `r_max`, `d_max`).
pub const R_MAX: f64 = 3.0;
pub const D_MAX: f64 = 5.0;

pub struct BatchRenorm {
    /// Learned, init 1 and 0 (trained by the network's optimiser).
    pub scale: Var,
    pub bias: Var,
    /// Running statistics, init 0 and 1, and the number of training batches they have seen.
    pub running_mean: Var,
    pub running_var: Var,
    pub steps: Var,
    pub momentum: f64,
    pub warmup_steps: u64,
}

impl BatchRenorm {
    pub fn new(features: usize, momentum: f64, warmup_steps: u64) -> candle_core::Result<Self> {
        let device = &Device::Cpu;
        Ok(BatchRenorm {
            scale: Var::ones(features, DType::F32, device)?,
            bias: Var::zeros(features, DType::F32, device)?,
            running_mean: Var::zeros(features, DType::F32, device)?,
            running_var: Var::ones(features, DType::F32, device)?,
            steps: Var::zeros(1, DType::F32, device)?,
            momentum,
            warmup_steps,
        })
    }

    /// The learned parameters (for the optimiser).
    pub fn params(&self) -> Vec<Var> {
        vec![self.scale.clone(), self.bias.clone()]
    }

    /// The running statistics and step count (for checkpoints only).
    pub fn state(&self) -> Vec<Var> {
        vec![self.running_mean.clone(), self.running_var.clone(), self.steps.clone()]
    }

    fn apply(&self, x: &Tensor, op: Normalise) -> candle_core::Result<Tensor> {
        x.contiguous()?.apply_op3(self.scale.as_tensor(), self.bias.as_tensor(), op)
    }

    /// Evaluation mode, (batch, features): the running statistics, nothing updated.
    pub fn forward_eval(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mean = self.running_mean.as_tensor().to_vec1::<f32>()?;
        let var = self.running_var.as_tensor().to_vec1::<f32>()?;
        let inv_std = var.iter().map(|&v| (1.0 / (f64::from(v) + EPSILON).sqrt()) as f32).collect();
        self.apply(x, Normalise { center: mean, inv_std, batch: None })
    }

    /// Training mode, (batch, features): the batch's statistics (renormalised once warmed up), in the
    /// graph; the running statistics take one step towards the batch's.
    pub fn forward_train(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (rows, features) = x.dims2()?;
        let (mean, var) = with_f32("batch-renorm", x, |x| Ok(column_statistics(x, features)))?;
        let running_mean = self.running_mean.as_tensor().to_vec1::<f32>()?;
        let running_var = self.running_var.as_tensor().to_vec1::<f32>()?;
        let steps = self.steps.as_tensor().to_vec1::<f32>()?[0] as u64;
        let warmed_up = steps >= self.warmup_steps;

        let mut op = Normalise {
            center: vec![0.0; features],
            inv_std: vec![0.0; features],
            batch: Some(BatchTerms {
                mean: mean.iter().map(|&m| m as f32).collect(),
                correction: vec![0.0; features],
                variance_term: vec![0.0; features],
            }),
        };
        let terms = op.batch.as_mut().expect("just set");
        for j in 0..features {
            let (mean, var) = (mean[j], var[j]);
            let (r, d) = match warmed_up {
                true => {
                    let running_std = (f64::from(running_var[j]) + EPSILON).sqrt();
                    let r = ((var + EPSILON).sqrt() / running_std).clamp(1.0 / R_MAX, R_MAX);
                    let d =
                        ((mean - f64::from(running_mean[j])) / running_std).clamp(-D_MAX, D_MAX);
                    (r, d)
                }
                false => (1.0, 0.0),
            };
            let s = var.sqrt();
            let norm_std = (var / (r * r) + EPSILON).sqrt();
            op.center[j] = (mean - d * s / r) as f32;
            op.inv_std[j] = (1.0 / norm_std) as f32;
            terms.correction[j] = if s > 0.0 { (d / (r * s)) as f32 } else { 0.0 };
            terms.variance_term[j] = (1.0 / (rows as f64 * r * r * norm_std * norm_std)) as f32;
        }
        let y = self.apply(x, op)?;

        let m = self.momentum;
        let step = |running: &[f32], batch: &[f64]| -> Vec<f32> {
            running
                .iter()
                .zip(batch)
                .map(|(&a, &b)| (m * f64::from(a) + (1.0 - m) * b) as f32)
                .collect()
        };
        let device = x.device();
        self.running_mean.set(&Tensor::from_vec(step(&running_mean, &mean), features, device)?)?;
        self.running_var.set(&Tensor::from_vec(step(&running_var, &var), features, device)?)?;
        self.steps.set(&Tensor::new(&[(steps + 1) as f32], device)?)?;
        Ok(y)
    }

    /// [`BatchRenorm::forward_train`] or [`BatchRenorm::forward_eval`].
    pub fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        match train {
            true => self.forward_train(x),
            false => self.forward_eval(x),
        }
    }
}

/// Each column's mean and biased variance over the rows of a row-major (rows, features) matrix, summed in
/// f64 (two passes: the variance of centred values, not E[x^2] - E[x]^2, which cancels badly).
fn column_statistics(x: &[f32], features: usize) -> (Vec<f64>, Vec<f64>) {
    let rows = (x.len() / features.max(1)).max(1) as f64;
    let mut mean = vec![0.0f64; features];
    for row in x.chunks_exact(features) {
        mean.iter_mut().zip(row).for_each(|(sum, &v)| *sum += f64::from(v));
    }
    mean.iter_mut().for_each(|sum| *sum /= rows);
    let mut var = vec![0.0f64; features];
    for row in x.chunks_exact(features) {
        for ((sum, &v), &mu) in var.iter_mut().zip(row).zip(&mean) {
            let centred = f64::from(v) - mu;
            *sum += centred * centred;
        }
    }
    var.iter_mut().for_each(|sum| *sum /= rows);
    (mean, var)
}

/// `y = scale (x - center) inv_std + bias` per feature, as one op. `batch`: the statistics came from this
/// batch (training mode), so the gradient flows through them too.
struct Normalise {
    center: Vec<f32>,
    inv_std: Vec<f32>,
    batch: Option<BatchTerms>,
}

/// Per feature, what the training-mode gradient needs besides `center` and `inv_std` (see the module's
/// formula): the batch mean, `d / (r s)` and `1 / (N r^2 D^2)`.
struct BatchTerms {
    mean: Vec<f32>,
    correction: Vec<f32>,
    variance_term: Vec<f32>,
}

impl CustomOp3 for Normalise {
    fn name(&self) -> &'static str {
        "batch-renorm"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        scale: &CpuStorage,
        sl: &Layout,
        bias: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (x, scale, bias) =
            (f32_slice(op, x, xl)?, f32_slice(op, scale, sl)?, f32_slice(op, bias, bl)?);
        let features = self.center.len();
        if xl.dims().len() != 2
            || xl.dims()[1] != features
            || scale.len() != features
            || bias.len() != features
        {
            candle_core::bail!("{op}: x {:?} does not have {features} features", xl.dims());
        }
        let mut y = vec![0.0f32; x.len()];
        for (y_row, x_row) in y.chunks_exact_mut(features).zip(x.chunks_exact(features)) {
            for j in 0..features {
                y_row[j] = scale[j] * (x_row[j] - self.center[j]) * self.inv_std[j] + bias[j];
            }
        }
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        bias: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = self.name();
        let features = self.center.len();
        let (x_track, params_track) = (x.track_op(), scale.track_op() || bias.track_op());
        let scale_values = scale.to_vec1::<f32>()?;
        let (dx, dscale, dbias) = with_f32(op, x, |x| {
            with_f32(op, dy, |dy| {
                // Per feature: sum of g (the bias gradient) and of g * xhat (the scale's).
                let (mut dbias, mut dscale) = (vec![0.0f32; features], vec![0.0f32; features]);
                for (x_row, g_row) in x.chunks_exact(features).zip(dy.chunks_exact(features)) {
                    for j in 0..features {
                        dbias[j] += g_row[j];
                        dscale[j] += g_row[j] * (x_row[j] - self.center[j]) * self.inv_std[j];
                    }
                }
                let gain: Vec<f32> =
                    (0..features).map(|j| scale_values[j] * self.inv_std[j]).collect();
                let dx = x_track.then(|| {
                    let mut dx = vec![0.0f32; x.len()];
                    let rows = dx.chunks_exact_mut(features).zip(x.chunks_exact(features));
                    let rows = rows.zip(dy.chunks_exact(features));
                    match &self.batch {
                        // Evaluation: the statistics are constants, dx = scale inv_std g.
                        None => {
                            for ((dx_row, _), g_row) in rows {
                                for j in 0..features {
                                    dx_row[j] = gain[j] * g_row[j];
                                }
                            }
                        }
                        // dx = scale inv_std (g - mean(g) + c (x - mu) mean(g))
                        //      - (x - mu) scale dscale / (N r^2 D^2)
                        Some(b) => {
                            let n = (x.len() / features.max(1)).max(1) as f32;
                            let mean_g: Vec<f32> = dbias.iter().map(|sum| sum / n).collect();
                            let slope: Vec<f32> = (0..features)
                                .map(|j| {
                                    b.correction[j] * mean_g[j] * scale_values[j] * self.inv_std[j]
                                        - scale_values[j] * dscale[j] * b.variance_term[j]
                                })
                                .collect();
                            for ((dx_row, x_row), g_row) in rows {
                                for j in 0..features {
                                    dx_row[j] = gain[j] * (g_row[j] - mean_g[j])
                                        + slope[j] * (x_row[j] - b.mean[j]);
                                }
                            }
                        }
                    }
                    dx
                });
                Ok((dx, dscale, dbias))
            })
        })?;
        let dx = dx.map(|dx| Tensor::from_vec(dx, x.shape(), x.device())).transpose()?;
        let (dscale, dbias) = match params_track {
            true => (
                Some(Tensor::from_vec(dscale, scale.shape(), scale.device())?),
                Some(Tensor::from_vec(dbias, bias.shape(), bias.device())?),
            ),
            false => (None, None),
        };
        Ok((dx, dscale, dbias))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testing::close;

    fn column(values: &[f32]) -> Tensor {
        Tensor::from_slice(values, (values.len(), 1), &Device::Cpu).unwrap()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn scalar(v: &Var) -> f32 {
        values(v.as_tensor())[0]
    }

    /// Before the warm-up ends it is batch normalisation: x = [1, 2, 3, 6], mean 3, biased variance
    /// (4 + 1 + 0 + 9) / 4 = 3.5, y = (x - 3) / sqrt(3.5 + 0.001); the running statistics move by 1 - 0.99.
    #[test]
    fn during_the_warmup_it_normalises_with_the_batch_statistics() {
        let layer = BatchRenorm::new(1, 0.99, 10).unwrap();
        let y = values(&layer.forward_train(&column(&[1.0, 2.0, 3.0, 6.0])).unwrap());
        let std = (3.5f32 + 0.001).sqrt();
        for (got, x) in y.iter().zip([1.0f32, 2.0, 3.0, 6.0]) {
            assert!((got - (x - 3.0) / std).abs() < 1e-6, "{y:?}");
        }
        assert!((scalar(&layer.running_mean) - 0.01 * 3.0).abs() < 1e-7);
        assert!((scalar(&layer.running_var) - (0.99 + 0.01 * 3.5)).abs() < 1e-6);
        assert_eq!(scalar(&layer.steps), 1.0);
    }

    /// After the warm-up, with running mean 2 and variance 2.999 (std 1.732 with epsilon): for the batch
    /// above, r = sqrt(3.501) / sqrt(3) = 1.08028, d = (3 - 2) / 1.73205 = 0.57735, the variance used is
    /// 3.5 / r^2 = 2.99914 and the mean 3 - d sqrt(3.5) / r = 2.0 (the running statistics, as no clip binds).
    #[test]
    fn after_the_warmup_it_renormalises_towards_the_running_statistics() {
        let layer = BatchRenorm::new(1, 0.99, 0).unwrap();
        layer.running_mean.set(&Tensor::new(&[2.0f32], &Device::Cpu).unwrap()).unwrap();
        layer.running_var.set(&Tensor::new(&[2.999f32], &Device::Cpu).unwrap()).unwrap();
        let y = values(&layer.forward_train(&column(&[1.0, 2.0, 3.0, 6.0])).unwrap());
        let r = (3.501f64).sqrt() / 3f64.sqrt();
        let d = 1.0 / 3f64.sqrt();
        let (var, mean) = (3.5 / (r * r), 3.0 - d * 3.5f64.sqrt() / r);
        assert!((mean - 2.0).abs() < 2e-3 && (var - 2.999).abs() < 2e-3, "{mean} {var}");
        for (got, x) in y.iter().zip([1.0f64, 2.0, 3.0, 6.0]) {
            let expected = (x - mean) / (var + 0.001).sqrt();
            assert!((f64::from(*got) - expected).abs() < 1e-5, "{y:?}");
        }
    }

    /// Clips bind: running std 1 and a batch of std ~10 and mean 100 give r = 3 and d = 5.
    #[test]
    fn the_corrections_are_clipped() {
        let layer = BatchRenorm::new(1, 0.99, 0).unwrap();
        layer.running_var.set(&Tensor::new(&[0.999f32], &Device::Cpu).unwrap()).unwrap();
        let x = [90.0f32, 110.0, 90.0, 110.0];
        let y = values(&layer.forward_train(&column(&x)).unwrap());
        // batch mean 100, variance 100: r = clip(10.00005, ., 3) = 3, d = clip(100, -5, 5) = 5.
        let (var, mean) = (100.0 / 9.0, 100.0 - 5.0 * 10.0 / 3.0);
        for (got, x) in y.iter().zip(x) {
            let expected = (f64::from(x) - mean) / (var + 0.001f64).sqrt();
            assert!((f64::from(*got) - expected).abs() < 1e-4, "{y:?}");
        }
    }

    /// Evaluation uses the running statistics and the learned scale and shift, and changes nothing.
    #[test]
    fn evaluation_uses_the_running_statistics() {
        let layer = BatchRenorm::new(2, 0.99, 0).unwrap();
        layer.running_mean.set(&Tensor::new(&[1.0f32, -1.0], &Device::Cpu).unwrap()).unwrap();
        layer.running_var.set(&Tensor::new(&[3.999f32, 0.249], &Device::Cpu).unwrap()).unwrap();
        layer.scale.set(&Tensor::new(&[2.0f32, 1.0], &Device::Cpu).unwrap()).unwrap();
        layer.bias.set(&Tensor::new(&[0.5f32, 0.0], &Device::Cpu).unwrap()).unwrap();
        let x = Tensor::new(&[[3.0f32, 0.0]], &Device::Cpu).unwrap();
        let y = values(&layer.forward_eval(&x).unwrap());
        // (3 - 1) / 2 * 2 + 0.5 = 2.5; (0 + 1) / 0.5 = 2
        assert!((y[0] - 2.5).abs() < 1e-5 && (y[1] - 2.0).abs() < 1e-5, "{y:?}");
        assert_eq!(scalar(&layer.steps), 0.0);
    }

    /// The layer as RL-X's graph computes it (candle's ops, autograd through the batch mean and variance):
    /// the reference for the hand-written gradient. `running`: mean and variance before the step.
    fn reference(
        layer: &BatchRenorm,
        x: &Tensor,
        running: (&Tensor, &Tensor),
        warm: bool,
    ) -> Tensor {
        let batch_mean = |t: &Tensor| t.mean_keepdim(0).unwrap();
        let mean = batch_mean(x);
        let var = batch_mean(&x.broadcast_sub(&mean).unwrap().sqr().unwrap());
        let (norm_mean, norm_var) = if warm {
            let running_std = (running.1 + EPSILON).unwrap().sqrt().unwrap();
            let batch_std = (var.detach() + EPSILON).unwrap().sqrt().unwrap();
            let r =
                batch_std.broadcast_div(&running_std).unwrap().clamp(1.0 / R_MAX, R_MAX).unwrap();
            let d = mean
                .detach()
                .broadcast_sub(running.0)
                .unwrap()
                .broadcast_div(&running_std)
                .unwrap();
            let d = d.clamp(-D_MAX, D_MAX).unwrap();
            let norm_var = (&var / r.sqr().unwrap()).unwrap();
            let norm_mean = (&mean - (d * var.sqrt().unwrap()).unwrap().div(&r).unwrap()).unwrap();
            (norm_mean, norm_var)
        } else {
            (mean, var)
        };
        let normalised = x
            .broadcast_sub(&norm_mean)
            .unwrap()
            .broadcast_div(&(norm_var + EPSILON).unwrap().sqrt().unwrap())
            .unwrap();
        normalised
            .broadcast_mul(layer.scale.as_tensor())
            .unwrap()
            .broadcast_add(layer.bias.as_tensor())
            .unwrap()
    }

    /// Output and the gradients of x, scale and bias against [`reference`], on 9 x 4 inputs whose features
    /// have different means and spreads: during the warm-up, after it with no clip binding, and with both
    /// clips binding (running statistics far from the batch's). A loss weighting every output differently,
    /// so no gradient vanishes by symmetry.
    #[test]
    fn the_gradient_matches_autograd_through_the_batch_statistics() {
        let (rows, features) = (9, 4);
        let x_values: Vec<f32> = (0..rows * features)
            .map(|i| {
                ((i * 37 % 23) as f32 - 11.0) * 0.3 * (1 + i % features) as f32
                    + (i % features) as f32
            })
            .collect();
        let weights = Tensor::from_vec(
            (0..rows * features).map(|i| ((i * 13 % 7) as f32 - 3.0) * 0.25).collect::<Vec<f32>>(),
            (rows, features),
            &Device::Cpu,
        )
        .unwrap();
        let cases: [(&str, u64, [f32; 4], [f32; 4]); 3] = [
            ("warm-up", 10, [0.0; 4], [1.0; 4]),
            ("renormalised", 0, [0.5, 1.2, 1.8, 3.4], [3.0, 10.0, 20.0, 40.0]),
            ("clipped", 0, [-30.0, 40.0, 2.0, 3.0], [0.01, 0.02, 500.0, 900.0]),
        ];
        for (name, warmup, running_mean, running_var) in cases {
            let layer = BatchRenorm::new(features, 0.99, warmup).unwrap();
            layer.running_mean.set(&Tensor::new(&running_mean, &Device::Cpu).unwrap()).unwrap();
            layer.running_var.set(&Tensor::new(&running_var, &Device::Cpu).unwrap()).unwrap();
            layer
                .scale
                .set(&Tensor::new(&[1.5f32, -0.5, 2.0, 0.7], &Device::Cpu).unwrap())
                .unwrap();
            layer.bias.set(&Tensor::new(&[0.1f32, 0.2, -0.3, 0.0], &Device::Cpu).unwrap()).unwrap();
            let x = Var::from_tensor(
                &Tensor::from_vec(x_values.clone(), (rows, features), &Device::Cpu).unwrap(),
            )
            .unwrap();
            let running = (
                layer.running_mean.as_tensor().copy().unwrap(),
                layer.running_var.as_tensor().copy().unwrap(),
            );
            let expected = reference(&layer, x.as_tensor(), (&running.0, &running.1), warmup == 0);
            let got = layer.forward_train(x.as_tensor()).unwrap();
            assert!(
                close(&got, &expected, 1e-4),
                "{name}: {:?} vs {:?}",
                values(&got),
                values(&expected)
            );
            let loss = |y: &Tensor| (y * &weights).unwrap().sum_all().unwrap();
            let (got_grads, expected_grads) =
                (loss(&got).backward().unwrap(), loss(&expected).backward().unwrap());
            for (what, t) in [
                ("x", x.as_tensor()),
                ("scale", layer.scale.as_tensor()),
                ("bias", layer.bias.as_tensor()),
            ] {
                let (g, e) = (got_grads.get(t).unwrap(), expected_grads.get(t).unwrap());
                assert!(close(g, e, 1e-4), "{name}, d{what}: {:?} vs {:?}", values(g), values(e));
                assert!(
                    values(e).iter().any(|v| v.abs() > 1e-3),
                    "{name}, d{what} is zero: shows nothing"
                );
            }
        }
    }

    /// A feature constant over the batch (a dead ReLU unit) after the warm-up: its variance is 0, where
    /// autograd through sqrt(var) gives NaN; here every gradient stays finite.
    #[test]
    fn a_constant_feature_keeps_the_gradient_finite() {
        let layer = BatchRenorm::new(2, 0.99, 0).unwrap();
        let x = Var::from_tensor(
            &Tensor::new(&[[0.0f32, 1.0], [0.0, 2.0], [0.0, 4.0]], &Device::Cpu).unwrap(),
        )
        .unwrap();
        let weights = Tensor::new(&[[1.0f32, 2.0], [-1.0, 0.5], [3.0, 1.0]], &Device::Cpu).unwrap();
        let y = layer.forward_train(x.as_tensor()).unwrap();
        let grads = (y * weights).unwrap().sum_all().unwrap().backward().unwrap();
        for t in [x.as_tensor(), layer.scale.as_tensor(), layer.bias.as_tensor()] {
            assert!(values(grads.get(t).unwrap()).iter().all(|g| g.is_finite()));
        }
        // The constant column's input gradient is scale / D (g - mean(g)), D = sqrt(0 / r^2 + eps) = sqrt(eps).
        let dx = values(grads.get(x.as_tensor()).unwrap());
        let d_std = 0.001f32.sqrt();
        for (i, g) in [1.0f32, -1.0, 3.0].iter().enumerate() {
            assert!((dx[2 * i] - (g - 1.0) / d_std).abs() < 1e-3, "{dx:?}");
        }
    }

    /// The gradient flows through the batch statistics: normalised outputs sum to zero over the batch
    /// whatever x is, so a loss of sum(y) has zero gradient on x (but not on the bias).
    #[test]
    fn gradients_flow_through_the_batch_statistics() {
        let layer = BatchRenorm::new(1, 0.99, 10).unwrap();
        let x = Var::from_tensor(&column(&[1.0, 2.0, 3.0, 6.0])).unwrap();
        let y = layer.forward_train(x.as_tensor()).unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert!(values(grads.get(x.as_tensor()).unwrap()).iter().all(|g| g.abs() < 1e-5));
        assert_eq!(values(grads.get(layer.bias.as_tensor()).unwrap()), [4.0]);
    }
}
