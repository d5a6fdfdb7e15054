//! ELU and exp as candle custom ops, and tanh for `layer_norm_tanh`, with vectorisable approximations.
//!
//! candle's `tanh`, `elu` and `exp` call the C library's scalar `tanhf`, `expm1f` and `expf` per element.
//! MPO's E-step and critic target run the critic on 20 sampled actions per state, so these were 46% of a
//! Pendulum run in a profile. Here each is a plain loop the compiler turns into AVX-512 code: tanh is the
//! clamped odd rational function Eigen uses for float (within 1e-6 of `f32::tanh`), exp is Cephes' range
//! reduction with a degree-6 polynomial (within 2e-7 relative of `f32::exp`), ELU is built on that exp.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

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

/// e^x for f32: x = n ln 2 + r with |r| <= ln 2 / 2, e^r by a degree-6 polynomial, 2^n from the exponent
/// bits. Inputs are clamped to [-87, 88], where the result stays a normal float.
#[inline(always)]
#[allow(clippy::excessive_precision)]
fn exp_approx(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split in two, so n * LN2_HIGH is exact.
    const LN2_HIGH: f32 = 0.693_359_375;
    const LN2_LOW: f32 = -2.121_944_4e-4;
    const P: [f32; 6] = [
        1.987_569_2e-4,
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        5.000_000_1e-1,
    ];
    let x = x.clamp(-87.0, 88.0);
    // floor(y + 0.5) rounds like round() but vectorises (round() rounds halves away from zero, a libm call).
    let n = (x * LOG2_E + 0.5).floor();
    let r = x - n * LN2_HIGH - n * LN2_LOW;
    let mut p = P[0];
    for c in &P[1..] {
        p = p * r + c;
    }
    let e_r = p * r * r + r + 1.0;
    // 2^n from the exponent bits. Adding 1.5 * 2^23 puts the integer n in the low mantissa bits, read by
    // reinterpreting (a float-to-int cast would not vectorise as well).
    let n_bits = (n + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000);
    e_r * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

#[inline(always)]
fn elu_approx(x: f32) -> f32 {
    if x > 0.0 {
        x
    } else {
        exp_approx(x) - 1.0
    }
}

/// Maps `f` over `input`, compiled a second time with AVX-512 enabled and picked at run time.
macro_rules! vectorised_map {
    ($name:ident, $name_avx512:ident, $f:ident) => {
        fn $name(input: &[f32]) -> Vec<f32> {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F, checked just above.
                return unsafe { $name_avx512(input) };
            }
            input.iter().map(|&x| $f(x)).collect()
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn $name_avx512(input: &[f32]) -> Vec<f32> {
            input.iter().map(|&x| $f(x)).collect()
        }
    };
}
vectorised_map!(tanh_all, tanh_all_avx512, tanh_approx);

/// tanh of every value (for ops that end in a tanh).
pub fn tanh_slice(input: &[f32]) -> Vec<f32> {
    tanh_all(input)
}
vectorised_map!(exp_all, exp_all_avx512, exp_approx);
vectorised_map!(elu_all, elu_all_avx512, elu_approx);

fn map_storage(
    name: &str,
    storage: &CpuStorage,
    layout: &Layout,
    f: fn(&[f32]) -> Vec<f32>,
) -> candle_core::Result<(CpuStorage, Shape)> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(values), Some((start, end))) => {
            Ok((CpuStorage::F32(f(&values[start..end])), layout.shape().clone()))
        }
        _ => candle_core::bail!("{name}: needs a contiguous f32 tensor"),
    }
}

pub struct Exp;

impl CustomOp1 for Exp {
    fn name(&self) -> &'static str {
        "exp-approx"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map_storage(self.name(), s, l, exp_all)
    }

    /// d e^x / dx = e^x, the forward's result.
    fn bwd(&self, _x: &Tensor, y: &Tensor, dy: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(dy.mul(y)?))
    }
}

/// ELU with alpha 1: x for x > 0, e^x - 1 below.
pub struct Elu;

impl CustomOp1 for Elu {
    fn name(&self) -> &'static str {
        "elu-approx"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map_storage(self.name(), s, l, elu_all)
    }

    /// 1 for x > 0, e^x = elu(x) + 1 below.
    fn bwd(&self, x: &Tensor, y: &Tensor, dy: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let slope = x.gt(0.0)?.where_cond(&y.ones_like()?, &(y + 1.0)?)?;
        Ok(Some(dy.mul(&slope)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn tanh_and_exp_match_the_library_functions() {
        for x in (-20_000..=20_000).map(|i| i as f32 * 0.001) {
            assert!((tanh_approx(x) - x.tanh()).abs() < 1e-6, "tanh({x})");
        }
        for x in (-8_700..=8_800).map(|i| i as f32 * 0.01) {
            let (approx, exact) = (exp_approx(x), x.exp());
            assert!(((approx - exact) / exact).abs() < 2e-7, "exp({x}): {approx} vs {exact}");
        }
        assert!((elu_approx(-1.0) - (-1.0f32).exp_m1()).abs() < 1e-7 && elu_approx(2.5) == 2.5);
    }

    /// The ops and their gradients agree with candle's own.
    #[test]
    fn ops_and_gradients_match_candles() {
        let values = [-3.0f32, -0.7, -0.01, 0.0, 0.4, 2.0];
        let x = Var::from_tensor(&Tensor::new(&values, &Device::Cpu).unwrap()).unwrap();
        let t = x.as_tensor();
        let cases: [(Tensor, Tensor); 2] = [
            (t.apply_op1(Exp).unwrap(), t.exp().unwrap()),
            (t.apply_op1(Elu).unwrap(), t.elu(1.0).unwrap()),
        ];
        for (ours, reference) in cases {
            let a: Vec<f32> = ours.to_vec1().unwrap();
            let b: Vec<f32> = reference.to_vec1().unwrap();
            assert!(a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-6), "{a:?} {b:?}");
            let ga: Vec<f32> =
                ours.sum_all().unwrap().backward().unwrap().get(&x).unwrap().to_vec1().unwrap();
            let gb: Vec<f32> = reference
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
                .get(&x)
                .unwrap()
                .to_vec1()
                .unwrap();
            assert!(ga.iter().zip(&gb).all(|(p, q)| (p - q).abs() < 1e-6), "{ga:?} {gb:?}");
        }
    }
}
