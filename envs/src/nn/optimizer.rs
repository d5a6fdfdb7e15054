//! Adam (optionally behind global-norm gradient clipping), Polyak averaging and hard copies, each one pass
//! over a parameter's memory, in place.
//!
//! candle-nn's AdamW builds about a dozen temporary tensors per parameter and step, and its moments are
//! private (so a checkpoint could not hold them). Here the moments are plain vectors and each update is a
//! candle in-place op: no allocation per step.

use super::{f32_slice, f32_slice_mut};
use anyhow::{bail, Result};
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, Layout, Tensor, Var};
use std::cell::{Cell, RefCell};

/// Adam (Kingma & Ba 2015) exactly as PyTorch's default `torch.optim.Adam` and optax's `adam` (no weight
/// decay), with the gradient optionally clipped to a global L2 norm first (optax's `clip_by_global_norm`
/// chained before `adam`, as RL-X's PPO, ESPO and MPO do).
pub struct Adam {
    pub learning_rate: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// The largest global L2 norm a gradient keeps; larger ones are scaled down to it. `None`: no clipping.
    pub max_grad_norm: Option<f64>,
    /// Steps taken, for the bias corrections.
    pub steps: u64,
    params: Vec<Var>,
    /// First and second moment estimates, one vector per parameter.
    pub first_moments: Vec<Vec<f32>>,
    pub second_moments: Vec<Vec<f32>>,
}

/// The update of one parameter, as an in-place op on it with its gradient as the operand.
struct AdamStep<'a> {
    first_moment: RefCell<&'a mut [f32]>,
    second_moment: RefCell<&'a mut [f32]>,
    beta1: f32,
    beta2: f32,
    eps: f32,
    /// lr / (1 - beta1^t)
    step_size: f32,
    /// sqrt(1 - beta2^t)
    bias_correction2_sqrt: f32,
    /// The clipping factor min(1, max_norm / global norm), applied to every gradient entry (1 unclipped).
    grad_scale: f32,
    /// Sum of the squared gradient entries, computed in the same pass for the logged gradient norm.
    squared_norm: Cell<f64>,
}

impl InplaceOp2 for AdamStep<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(
        &self,
        param: &mut CpuStorage,
        pl: &Layout,
        grad: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<()> {
        let param = f32_slice_mut(self.name(), param, pl)?;
        let grad = f32_slice(self.name(), grad, gl)?;
        let mut m = self.first_moment.borrow_mut();
        let mut v = self.second_moment.borrow_mut();
        let squared_norm = adam_kernel(self, param, grad, &mut m, &mut v);
        self.squared_norm.set(f64::from(squared_norm));
        Ok(())
    }
}

/// The Adam arithmetic over one parameter; returns the sum of its squared (unscaled) gradients. Compiled a
/// second time with AVX-512 enabled, picked at run time: the baseline x86-64 build would do the square root
/// and division one element at a time, which made this loop 15% of a whole SAC update.
fn adam_kernel(s: &AdamStep, param: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        return unsafe { adam_kernel_avx512(s, param, grad, m, v) };
    }
    adam_kernel_portable(s, param, grad, m, v)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_kernel_avx512(
    s: &AdamStep,
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) -> f32 {
    adam_kernel_portable(s, param, grad, m, v)
}

#[inline(always)]
fn adam_kernel_portable(
    s: &AdamStep,
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) -> f32 {
    let n = param.len().min(grad.len()).min(m.len()).min(v.len());
    let (param, grad, m, v) = (&mut param[..n], &grad[..n], &mut m[..n], &mut v[..n]);
    for i in 0..n {
        let g = grad[i] * s.grad_scale;
        m[i] = s.beta1 * m[i] + (1.0 - s.beta1) * g;
        v[i] = s.beta2 * v[i] + (1.0 - s.beta2) * g * g;
        param[i] -= s.step_size * m[i] / (v[i].sqrt() / s.bias_correction2_sqrt + s.eps);
    }
    sum_of_squares(grad)
}

/// Sum of squares with sixteen partial sums, so the reduction vectorises too (a single running sum cannot be
/// reordered).
#[inline(always)]
fn sum_of_squares(values: &[f32]) -> f32 {
    let mut partial = [0.0f32; 16];
    let chunks = values.chunks_exact(16);
    let rest: f32 = chunks.remainder().iter().map(|g| g * g).sum();
    for chunk in chunks {
        for (sum, g) in partial.iter_mut().zip(chunk) {
            *sum += g * g;
        }
    }
    partial.iter().sum::<f32>() + rest
}

impl Adam {
    /// PyTorch's defaults: betas (0.9, 0.999), eps 1e-8; no clipping.
    pub fn new(params: Vec<Var>, learning_rate: f64) -> Adam {
        let zeros = |p: &Var| vec![0.0; p.elem_count()];
        Adam {
            learning_rate,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            max_grad_norm: None,
            steps: 0,
            first_moments: params.iter().map(zeros).collect(),
            second_moments: params.iter().map(zeros).collect(),
            params,
        }
    }

    /// The same optimiser with another first-moment decay (CrossQ's 0.5: a shorter memory of past
    /// gradients).
    pub fn with_beta1(mut self, beta1: f64) -> Adam {
        self.beta1 = beta1;
        self
    }

    /// The same optimiser, clipping every gradient to global L2 norm `max_norm` before the step.
    pub fn with_max_grad_norm(mut self, max_norm: f64) -> Adam {
        self.max_grad_norm = Some(max_norm);
        self
    }

    /// The parameters it trains, in the order of its moments.
    pub fn params(&self) -> &[Var] {
        &self.params
    }

    /// Backpropagates `loss` and takes one step; returns the gradient's global L2 norm before clipping
    /// (for logging).
    pub fn minimize(&mut self, loss: &Tensor) -> Result<f64> {
        let grads = loss.backward()?;
        self.step(&[grads])
    }

    /// One step on gradients spread over several stores (of losses that add up to the one minimised,
    /// computed apart, e.g. on two threads); each parameter's gradient is in one of them. Returns the
    /// global L2 norm before clipping.
    pub fn step(&mut self, stores: &[GradStore]) -> Result<f64> {
        let mut gradients = Vec::with_capacity(self.params.len());
        for param in &self.params {
            let Some(grad) = stores.iter().find_map(|grads| grads.get(param)) else {
                bail!(
                    "no gradient for a parameter of shape {:?}: it does not affect the loss",
                    param.dims()
                );
            };
            gradients.push(grad.contiguous()?);
        }
        // Clipping needs the global norm before any parameter moves: one extra pass over the gradients.
        let clip_scale = match self.max_grad_norm {
            None => None,
            Some(max_norm) => {
                let mut squared_norm = 0.0;
                for grad in &gradients {
                    squared_norm +=
                        f64::from(super::with_f32("gradient", grad, |g| Ok(sum_of_squares(g)))?);
                }
                let norm = squared_norm.sqrt();
                Some((norm, if norm > max_norm { max_norm / norm } else { 1.0 }))
            }
        };
        self.steps += 1;
        let t = self.steps as i32;
        let mut squared_norm = 0.0;
        for (((param, grad), m), v) in self
            .params
            .iter()
            .zip(&gradients)
            .zip(&mut self.first_moments)
            .zip(&mut self.second_moments)
        {
            let step = AdamStep {
                first_moment: RefCell::new(m),
                second_moment: RefCell::new(v),
                beta1: self.beta1 as f32,
                beta2: self.beta2 as f32,
                eps: self.eps as f32,
                step_size: (self.learning_rate / (1.0 - self.beta1.powi(t))) as f32,
                bias_correction2_sqrt: (1.0 - self.beta2.powi(t)).sqrt() as f32,
                grad_scale: clip_scale.map_or(1.0, |(_, scale)| scale as f32),
                squared_norm: Cell::new(0.0),
            };
            param.as_tensor().inplace_op2(grad, &step)?;
            squared_norm += step.squared_norm.get();
        }
        Ok(clip_scale.map_or(squared_norm.sqrt(), |(norm, _)| norm))
    }
}

/// target <- (1 - tau) target + tau source, in place on the target.
struct Polyak {
    tau: f32,
}

impl InplaceOp2 for Polyak {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(
        &self,
        target: &mut CpuStorage,
        tl: &Layout,
        source: &CpuStorage,
        sl: &Layout,
    ) -> candle_core::Result<()> {
        let target = f32_slice_mut(self.name(), target, tl)?;
        let source = f32_slice(self.name(), source, sl)?;
        for (t, &s) in target.iter_mut().zip(source) {
            *t = (1.0 - self.tau) * *t + self.tau * s;
        }
        Ok(())
    }
}

/// Polyak averaging of target networks: target <- (1 - tau) target + tau source, variable by variable.
pub fn polyak_update(targets: &[Var], sources: &[Var], tau: f64) -> Result<()> {
    let op = Polyak { tau: tau as f32 };
    for (target, source) in targets.iter().zip(sources) {
        target.as_tensor().inplace_op2(source.as_tensor(), &op)?;
    }
    Ok(())
}

/// Copies every value of `source`'s variables into `target`'s (same order and shapes): a hard target update.
pub fn copy_vars(target: &[Var], source: &[Var]) -> Result<()> {
    for (t, s) in target.iter().zip(source) {
        t.set(s.as_tensor())?;
    }
    Ok(())
}

/// Fresh variables holding copies of `vars`' values (a target network's weights).
pub fn duplicate_vars(vars: &[Var]) -> candle_core::Result<Vec<Var>> {
    vars.iter().map(|v| Var::from_tensor(&v.as_tensor().copy()?)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn zeros(n: usize) -> Var {
        Var::from_tensor(&Tensor::zeros(n, candle_core::DType::F32, &Device::Cpu).unwrap()).unwrap()
    }

    /// f(x) = sum((x - 3)^2): its gradient at 0 is -6 per coordinate.
    fn quadratic(x: &Var) -> Tensor {
        (x.as_tensor() - 3.0).unwrap().sqr().unwrap().sum_all().unwrap()
    }

    /// Adam from x = 0: the first step moves each coordinate by exactly lr (Adam's first step is
    /// lr * sign(gradient)), the returned norm is the unclipped one, and many steps reach the minimum.
    #[test]
    fn adam_first_step_is_lr_times_sign_and_it_converges() {
        for clipped in [false, true] {
            let x = zeros(4);
            let mut adam = Adam::new(vec![x.clone()], 0.1);
            if clipped {
                adam = adam.with_max_grad_norm(0.5);
            }
            let norm = adam.minimize(&quadratic(&x)).unwrap();
            assert!((norm - 12.0).abs() < 1e-6, "{norm}");
            let after_one: Vec<f32> = x.as_tensor().to_vec1().unwrap();
            assert!(after_one.iter().all(|v| (v - 0.1).abs() < 1e-6), "{after_one:?}");
            for _ in 0..500 {
                adam.minimize(&quadratic(&x)).unwrap();
            }
            let end: Vec<f32> = x.as_tensor().to_vec1().unwrap();
            assert!(end.iter().all(|v| (v - 3.0).abs() < 1e-2), "clipped {clipped}: {end:?}");
        }
    }

    /// Clipping scales the gradient before the moments see it: after one step, the first moment is
    /// (1 - beta1) times the clipped gradient.
    #[test]
    fn the_gradient_is_clipped_to_the_global_norm() {
        let x = zeros(4);
        let mut adam = Adam::new(vec![x.clone()], 1e-9).with_max_grad_norm(0.5);
        adam.minimize(&quadratic(&x)).unwrap();
        // Clipped gradient: -6 * 0.5 / 12 = -0.25 per coordinate.
        assert!(adam.first_moments[0].iter().all(|m| (m + 0.025).abs() < 1e-7));
        let mut unclipped = Adam::new(vec![x.clone()], 1e-9).with_max_grad_norm(100.0);
        unclipped.minimize(&quadratic(&x)).unwrap();
        assert!(unclipped.first_moments[0].iter().all(|m| (m + 0.6).abs() < 1e-6));
    }

    /// Gradients from two stores (two halves of a loss) give the same step as one store of the whole loss.
    #[test]
    fn a_step_on_split_stores_equals_one_on_the_whole_loss() {
        let (a, b) = (zeros(3), zeros(2));
        let (a2, b2) = (zeros(3), zeros(2));
        let mut split = Adam::new(vec![a.clone(), b.clone()], 0.01);
        let mut whole = Adam::new(vec![a2.clone(), b2.clone()], 0.01);
        let n1 = split
            .step(&[quadratic(&a).backward().unwrap(), quadratic(&b).backward().unwrap()])
            .unwrap();
        let n2 = whole.minimize(&(quadratic(&a2) + quadratic(&b2)).unwrap()).unwrap();
        assert_eq!(n1, n2);
        assert_eq!(
            a.as_tensor().to_vec1::<f32>().unwrap(),
            a2.as_tensor().to_vec1::<f32>().unwrap()
        );
        let error = Adam::new(vec![zeros(1)], 0.1).minimize(&quadratic(&a)).unwrap_err();
        assert!(error.to_string().contains("no gradient"), "{error}");
    }

    #[test]
    fn polyak_moves_targets_by_tau_and_copies_are_exact() {
        let target =
            Var::from_tensor(&Tensor::new(&[0.0f32, 10.0], &Device::Cpu).unwrap()).unwrap();
        let source = Var::from_tensor(&Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap()).unwrap();
        polyak_update(std::slice::from_ref(&target), std::slice::from_ref(&source), 0.25).unwrap();
        assert_eq!(target.as_tensor().to_vec1::<f32>().unwrap(), [0.25, 7.5]);
        copy_vars(std::slice::from_ref(&target), &[source]).unwrap();
        assert_eq!(target.as_tensor().to_vec1::<f32>().unwrap(), [1.0, 0.0]);
    }
}
