//! The torso's input block, `tanh(layer_norm(x))`, as one candle custom op (forward and backward by hand).
//!
//! MPO runs its critic on 20 sampled actions per state, so this block sees (5120-10240, units) activations
//! in every update. In candle's own ops it is about ten graph nodes (mean, centre, square, mean, root,
//! divide, scale, shift, tanh), most of them broadcasts on candle's slow strided path, each a pass over the
//! activations forward and more backward. Here it is one pass forward and two backward; the backward
//! recomputes the normalised rows from `x` rather than storing them.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Storage, Tensor};

/// Haiku's LayerNorm epsilon (Acme's networks are Haiku modules).
const EPSILON: f32 = 1e-5;

pub struct LayerNormTanh;

fn f32_data<'a>(storage: &'a CpuStorage, layout: &Layout) -> candle_core::Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&data[start..end]),
        _ => candle_core::bail!("layer-norm-tanh: needs contiguous f32 tensors"),
    }
}

fn with_data<R>(
    t: &Tensor,
    f: impl FnOnce(&[f32]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(f32_data(cpu, layout)?),
        _ => candle_core::bail!("layer-norm-tanh runs on the CPU only"),
    }
}

fn units_of(x: &[usize], scale: &[usize], shift: &[usize]) -> candle_core::Result<usize> {
    match x.last() {
        Some(&units) if scale == [units] && shift == [units] => Ok(units),
        _ => candle_core::bail!(
            "layer-norm-tanh: x {x:?}, scale {scale:?}, shift {shift:?} do not fit"
        ),
    }
}

/// Sum of `a_i * b(i)` in eight lanes, which the compiler turns into SIMD (a plain float sum is sequential).
fn dot(a: &[f32], b: impl Fn(usize) -> f32) -> f32 {
    let mut lanes = [0.0f32; 8];
    let chunks = a.len() / 8;
    for c in 0..chunks {
        for (l, lane) in lanes.iter_mut().enumerate() {
            *lane += a[c * 8 + l] * b(c * 8 + l);
        }
    }
    let tail: f32 = (chunks * 8..a.len()).map(|i| a[i] * b(i)).sum();
    lanes.iter().sum::<f32>() + tail
}

/// Writes `row` normalised to mean 0 and variance 1 into `out`; returns 1 / its standard deviation.
fn normalise(row: &[f32], out: &mut [f32]) -> f32 {
    let n = row.len() as f32;
    let mean = dot(row, |_| 1.0) / n;
    for (o, v) in out.iter_mut().zip(row) {
        *o = v - mean;
    }
    let variance = dot(out, |i| out[i]) / n;
    let inv_std = 1.0 / (variance + EPSILON).sqrt();
    for o in out.iter_mut() {
        *o *= inv_std;
    }
    inv_std
}

impl CustomOp3 for LayerNormTanh {
    fn name(&self) -> &'static str {
        "layer-norm-tanh"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        scale: &CpuStorage,
        sl: &Layout,
        shift: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let units = units_of(xl.dims(), sl.dims(), bl.dims())?;
        let (x, scale, shift) = (f32_data(x, xl)?, f32_data(scale, sl)?, f32_data(shift, bl)?);
        let mut y = vec![0.0f32; x.len()];
        for (row, out) in x.chunks_exact(units).zip(y.chunks_exact_mut(units)) {
            normalise(row, out);
            for ((v, g), b) in out.iter_mut().zip(scale).zip(shift) {
                *v = *v * g + b;
            }
        }
        let y = crate::activations::tanh_slice(&y);
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        shift: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let units = units_of(x.dims(), scale.dims(), shift.dims())?;
        let mut dx = vec![0.0f32; x.elem_count()];
        let (mut dscale, mut dshift) = (vec![0.0f32; units], vec![0.0f32; units]);
        with_data(x, |x_data| {
            with_data(scale, |scale_data| {
                with_data(y, |y_data| {
                    with_data(dy, |dy_data| {
                        let (mut normalised, mut dn) = (vec![0.0f32; units], vec![0.0f32; units]);
                        for (r, dx_row) in dx.chunks_exact_mut(units).enumerate() {
                            let span = r * units..(r + 1) * units;
                            let inv_std = normalise(&x_data[span.clone()], &mut normalised);
                            // Back through tanh (1 - y^2), then the affine map.
                            for i in 0..units {
                                let y = y_data[span.start + i];
                                let dz = dy_data[span.start + i] * (1.0 - y * y);
                                dscale[i] += dz * normalised[i];
                                dshift[i] += dz;
                                dn[i] = dz * scale_data[i];
                            }
                            // Through the normalisation: dx = (dn - mean(dn) - n mean(dn n)) / std.
                            let n = units as f32;
                            let mean_dn = dot(&dn, |_| 1.0) / n;
                            let mean_dn_n = dot(&dn, |i| normalised[i]) / n;
                            for ((d, &g), &v) in dx_row.iter_mut().zip(&dn).zip(&normalised) {
                                *d = (g - mean_dn - v * mean_dn_n) * inv_std;
                            }
                        }
                        Ok(())
                    })
                })
            })
        })?;
        let grad = |data: Vec<f32>, like: &Tensor| -> candle_core::Result<Option<Tensor>> {
            Ok(if like.track_op() {
                Some(Tensor::from_vec(data, like.shape(), like.device())?)
            } else {
                None
            })
        };
        Ok((grad(dx, x)?, grad(dscale, scale)?, grad(dshift, shift)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn var(values: Vec<f32>, shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::from_vec(values, shape, &Device::Cpu).unwrap()).unwrap()
    }

    /// Forward and every gradient agree with candle's own ops.
    #[test]
    fn matches_candles_own_ops() {
        let (rows, units) = (4, 10);
        let values = |n: usize, s: f32, o: f32| -> Vec<f32> {
            (0..n).map(|i| ((i * 37 % 17) as f32 - 8.0) * s + o).collect()
        };
        let x = var(values(rows * units, 0.3, 0.2), &[rows, units]);
        let scale = var(values(units, 0.05, 1.0), &[units]);
        let shift = var(values(units, 0.1, 0.0), &[units]);
        let weights =
            Tensor::from_vec(values(rows * units, 0.2, 0.1), (rows, units), &Device::Cpu).unwrap();
        let reference = {
            let x = x.as_tensor();
            let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1).unwrap()).unwrap();
            let variance = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
            centred
                .broadcast_div(&(variance + EPSILON as f64).unwrap().sqrt().unwrap())
                .unwrap()
                .broadcast_mul(scale.as_tensor())
                .unwrap()
                .broadcast_add(shift.as_tensor())
                .unwrap()
                .tanh()
                .unwrap()
        };
        let ours =
            x.as_tensor().apply_op3(scale.as_tensor(), shift.as_tensor(), LayerNormTanh).unwrap();
        let close = |a: &Tensor, b: &Tensor| {
            let (a, b) = (
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-5)
        };
        assert!(close(&ours, &reference));
        let loss = |y: &Tensor| (y * &weights).unwrap().sum_all().unwrap();
        let (g1, g2) = (loss(&ours).backward().unwrap(), loss(&reference).backward().unwrap());
        for v in [&x, &scale, &shift] {
            assert!(close(g1.get(v).unwrap(), g2.get(v).unwrap()), "gradient of {:?}", v.dims());
        }
    }
}
