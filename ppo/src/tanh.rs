//! tanh as a candle custom op with a vectorisable rational approximation.
//!
//! candle's `tanh` calls the C library's scalar `tanhf` (built on `expm1f`) for every element: profiled on
//! HalfCheetah, those two calls were half of a whole PPO iteration, collection included. This is the
//! clamped odd rational approximation x P(x^2) / Q(x^2) that Eigen uses for float, written as a plain loop
//! the compiler turns into AVX-512 code; it is within 1e-6 of `f32::tanh` everywhere (tested).

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

pub struct Tanh;

/// tanh(x) for f32: exact to float rounding for |x| >= 7.9 (where tanh is 1 to float precision), a
/// degree 13/6 rational function inside.
#[inline(always)]
// The coefficients are kept as published, a digit or two past what an f32 holds.
#[allow(clippy::excessive_precision)]
fn tanh_approx(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const ALPHA: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_671_5e-11,
        2.000_187_9e-13,
        -2.760_768_5e-16,
    ];
    const BETA: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = ALPHA[6];
    for a in ALPHA[..6].iter().rev() {
        p = p * x2 + a;
    }
    let mut q = BETA[3];
    for b in BETA[..3].iter().rev() {
        q = q * x2 + b;
    }
    x * p / q
}

fn tanh_all(input: &[f32]) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        return unsafe { tanh_all_avx512(input) };
    }
    input.iter().map(|&x| tanh_approx(x)).collect()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tanh_all_avx512(input: &[f32]) -> Vec<f32> {
    input.iter().map(|&x| tanh_approx(x)).collect()
}

impl CustomOp1 for Tanh {
    fn name(&self) -> &'static str {
        "tanh-approx"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        match (storage, layout.contiguous_offsets()) {
            (CpuStorage::F32(values), Some((start, end))) => {
                Ok((CpuStorage::F32(tanh_all(&values[start..end])), layout.shape().clone()))
            }
            _ => candle_core::bail!("tanh-approx: needs a contiguous f32 tensor"),
        }
    }

    /// d tanh(x) / dx = 1 - tanh(x)^2, from the forward's result.
    fn bwd(&self, _x: &Tensor, y: &Tensor, dy: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(dy.mul(&y.sqr()?.affine(-1.0, 1.0)?)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn within_1e6_of_tanh_and_its_gradient_is_1_minus_tanh_squared() {
        let inputs: Vec<f32> = (-20_000..=20_000).map(|i| i as f32 * 0.001).collect();
        for &x in &inputs {
            let (approx, exact) = (tanh_approx(x), x.tanh());
            assert!((approx - exact).abs() < 1e-6, "tanh({x}): {approx} vs {exact}");
        }
        let x =
            Var::from_tensor(&Tensor::new(&[-2.0f32, -0.5, 0.0, 0.3, 4.0], &Device::Cpu).unwrap())
                .unwrap();
        let y = x.as_tensor().apply_op1(Tanh).unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        let grad: Vec<f32> = grads.get(&x).unwrap().to_vec1().unwrap();
        for (g, v) in grad.iter().zip([-2.0f32, -0.5, 0.0, 0.3, 4.0]) {
            assert!((g - (1.0 - v.tanh().powi(2))).abs() < 1e-6, "{g} at {v}");
        }
    }
}
