//! The two fused LayerNorm blocks, each one candle custom op with a hand-written backward pass:
//!
//! - [`LayerNormTanh`]: `tanh(layer_norm(x))`, the input block of MPO's (Acme's) torso. MPO runs its critic
//!   on 20 sampled actions per state, so this block sees (5120-10240, units) activations in every update;
//!   in candle's own ops it is about ten graph nodes, most of them broadcasts on candle's slow strided
//!   path. Haiku's epsilon (Acme's networks are Haiku modules).
//! - [`DropoutLayerNorm`]: `relu(layer_norm(dropout(h)))`, DroQ's hidden-layer tail, for every member of a
//!   critic ensemble at once: h is (members, batch, units), scale and shift (members, units); about fifteen
//!   nodes in candle's ops. Flax's epsilon (RL-X's critics are Flax modules). The dropout mask is drawn by
//!   the caller from the run's seeded generator, never from candle's (unseedable) one.
//!
//! Each is one pass forward and two backward; the backward recomputes the normalised rows from the input
//! (and the mask) rather than storing them.

use crate::nn::{f32_slice, with_f32};
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rand::Rng;

/// Haiku's LayerNorm epsilon, for [`LayerNormTanh`].
const HAIKU_EPSILON: f32 = 1e-5;
/// Flax's LayerNorm epsilon, for [`DropoutLayerNorm`].
const FLAX_EPSILON: f32 = 1e-6;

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

/// Normalises `row` in place to mean 0 and variance 1 (variance + `epsilon` under the root); returns
/// 1 / its standard deviation.
fn normalise(row: &mut [f32], epsilon: f32) -> f32 {
    let n = row.len() as f32;
    let mean = dot(row, |_| 1.0) / n;
    for v in row.iter_mut() {
        *v -= mean;
    }
    let variance = dot(row, |i| row[i]) / n;
    let inv_std = 1.0 / (variance + epsilon).sqrt();
    for v in row.iter_mut() {
        *v *= inv_std;
    }
    inv_std
}

/// `Some(gradient)` shaped like `like` when it tracks one.
fn gradient(data: Vec<f32>, like: &Tensor) -> candle_core::Result<Option<Tensor>> {
    Ok(match like.track_op() {
        true => Some(Tensor::from_vec(data, like.shape(), like.device())?),
        false => None,
    })
}

pub struct LayerNormTanh;

fn units_of(x: &[usize], scale: &[usize], shift: &[usize]) -> candle_core::Result<usize> {
    match x.last() {
        Some(&units) if scale == [units] && shift == [units] => Ok(units),
        _ => candle_core::bail!(
            "layer-norm-tanh: x {x:?}, scale {scale:?}, shift {shift:?} do not fit"
        ),
    }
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
        let op = self.name();
        let (x, scale, shift) =
            (f32_slice(op, x, xl)?, f32_slice(op, scale, sl)?, f32_slice(op, shift, bl)?);
        let mut y = x.to_vec();
        for out in y.chunks_exact_mut(units) {
            normalise(out, HAIKU_EPSILON);
            for ((v, g), b) in out.iter_mut().zip(scale).zip(shift) {
                *v = *v * g + b;
            }
        }
        let y = super::tanh_slice(&y);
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
        let op = self.name();
        with_f32(op, x, |x_data| {
            with_f32(op, scale, |scale_data| {
                with_f32(op, y, |y_data| {
                    with_f32(op, dy, |dy_data| {
                        let (mut normalised, mut dn) = (vec![0.0f32; units], vec![0.0f32; units]);
                        for (r, dx_row) in dx.chunks_exact_mut(units).enumerate() {
                            let span = r * units..(r + 1) * units;
                            normalised.copy_from_slice(&x_data[span.clone()]);
                            let inv_std = normalise(&mut normalised, HAIKU_EPSILON);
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
        Ok((gradient(dx, x)?, gradient(dscale, scale)?, gradient(dshift, shift)?))
    }
}

pub struct DropoutLayerNorm {
    /// Flat indices into h of the units dropout zeroes, ascending.
    pub dropped: Vec<usize>,
    /// 1 / (1 - dropout rate): the kept units' scale, so the expected activation is unchanged.
    pub keep_scale: f32,
}

impl DropoutLayerNorm {
    /// A fresh mask for `len` units, each dropped with probability `rate`. The gaps between dropped units
    /// of a Bernoulli sequence are geometric, so at rate 0.01 this draws ~100x fewer numbers than one per
    /// unit, with exactly the same distribution: gap = floor(ln U / ln(1 - rate)), U uniform on (0, 1],
    /// has P(gap >= k) = (1 - rate)^k.
    pub fn sample(len: usize, rate: f64, rng: &mut impl Rng) -> DropoutLayerNorm {
        let mut dropped = Vec::new();
        if rate > 0.0 {
            let log_keep = (1.0 - rate).ln();
            let mut next = 0.0f64;
            loop {
                let uniform = 1.0 - rng.random::<f64>();
                next += (uniform.ln() / log_keep).floor();
                if next >= len as f64 {
                    break;
                }
                dropped.push(next as usize);
                next += 1.0;
            }
        }
        DropoutLayerNorm { dropped, keep_scale: (1.0 / (1.0 - rate)) as f32 }
    }

    /// h after dropout, one member-row at a time in `row` (the dropped ones among `offset..offset+units`).
    fn dropped_row(&self, h: &[f32], offset: usize, cursor: &mut usize, row: &mut [f32]) {
        let len = row.len();
        for (r, &v) in row.iter_mut().zip(&h[offset..offset + len]) {
            *r = v * self.keep_scale;
        }
        while *cursor < self.dropped.len() && self.dropped[*cursor] < offset + len {
            row[self.dropped[*cursor] - offset] = 0.0;
            *cursor += 1;
        }
    }
}

/// (members, batch, units), checked against the parameters' shapes.
fn dimensions(h: &[usize], scale: &[usize], shift: &[usize]) -> candle_core::Result<[usize; 3]> {
    match *h {
        [members, batch, units] if scale == [members, units] && shift == [members, units] => {
            Ok([members, batch, units])
        }
        _ => candle_core::bail!(
            "dropout-layer-norm: h {h:?}, scale {scale:?}, shift {shift:?} do not fit"
        ),
    }
}

impl CustomOp3 for DropoutLayerNorm {
    fn name(&self) -> &'static str {
        "dropout-layer-norm"
    }

    fn cpu_fwd(
        &self,
        h: &CpuStorage,
        hl: &Layout,
        scale: &CpuStorage,
        sl: &Layout,
        shift: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let [members, batch, units] = dimensions(hl.dims(), sl.dims(), bl.dims())?;
        let op = self.name();
        let (h, scale, shift) =
            (f32_slice(op, h, hl)?, f32_slice(op, scale, sl)?, f32_slice(op, shift, bl)?);
        let mut y = vec![0.0f32; members * batch * units];
        let mut cursor = 0;
        for (r, row) in y.chunks_exact_mut(units).enumerate() {
            let e = r / batch;
            self.dropped_row(h, r * units, &mut cursor, row);
            normalise(row, FLAX_EPSILON);
            let (g, b) = (&scale[e * units..(e + 1) * units], &shift[e * units..(e + 1) * units]);
            for ((v, g), b) in row.iter_mut().zip(g).zip(b) {
                *v = (*v * g + b).max(0.0);
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((members, batch, units))))
    }

    fn bwd(
        &self,
        h: &Tensor,
        scale: &Tensor,
        shift: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [members, batch, units] = dimensions(h.dims(), scale.dims(), shift.dims())?;
        let mut dh = vec![0.0f32; members * batch * units];
        let mut dscale = vec![0.0f32; members * units];
        let mut dshift = vec![0.0f32; members * units];
        let op = self.name();
        with_f32(op, h, |h_data| {
            with_f32(op, scale, |scale_data| {
                with_f32(op, y, |y_data| {
                    with_f32(op, dy, |dy_data| {
                        let (mut normalised, mut dz) = (vec![0.0f32; units], vec![0.0f32; units]);
                        let mut cursor = 0;
                        for r in 0..members * batch {
                            let (e, span) = (r / batch, r * units..(r + 1) * units);
                            let params = e * units..(e + 1) * units;
                            // Recompute the normalised row, then go back through ReLU and the affine map.
                            let mut row_cursor = cursor;
                            self.dropped_row(h_data, r * units, &mut row_cursor, &mut normalised);
                            let inv_std = normalise(&mut normalised, FLAX_EPSILON);
                            let rows = (&y_data[span.clone()], &dy_data[span.clone()]);
                            for (i, ((((&y, &g), dscale), dshift), dz)) in rows
                                .0
                                .iter()
                                .zip(rows.1)
                                .zip(&mut dscale[params.clone()])
                                .zip(&mut dshift[params.clone()])
                                .zip(dz.iter_mut())
                                .enumerate()
                            {
                                let g = if y > 0.0 { g } else { 0.0 };
                                *dscale += g * normalised[i];
                                *dshift += g;
                                *dz = g * scale_data[params.start + i];
                            }
                            // Through the normalisation: d = (dz - mean(dz) - n * mean(dz n)) / std.
                            let n = units as f32;
                            let mean_dz = dot(&dz, |_| 1.0) / n;
                            let mean_dz_n = dot(&dz, |i| normalised[i]) / n;
                            let factor = inv_std * self.keep_scale;
                            let dh_row = &mut dh[span.clone()];
                            for ((d, &dz), &v) in dh_row.iter_mut().zip(&dz).zip(&normalised) {
                                *d = (dz - mean_dz - v * mean_dz_n) * factor;
                            }
                            // Through dropout: no gradient where a unit was dropped.
                            while cursor < self.dropped.len() && self.dropped[cursor] < span.end {
                                dh_row[self.dropped[cursor] - span.start] = 0.0;
                                cursor += 1;
                            }
                        }
                        Ok(())
                    })
                })
            })
        })?;
        Ok((gradient(dh, h)?, gradient(dscale, scale)?, gradient(dshift, shift)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn var(values: Vec<f32>, shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::from_vec(values, shape, &Device::Cpu).unwrap()).unwrap()
    }

    /// Forward and every gradient agree with candle's own ops.
    #[test]
    fn layer_norm_tanh_matches_candles_own_ops() {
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
                .broadcast_div(&(variance + HAIKU_EPSILON as f64).unwrap().sqrt().unwrap())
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

    fn values(n: usize, scale: f32, offset: f32) -> Vec<f32> {
        (0..n).map(|i| ((i * 37 % 17) as f32 - 8.0) * scale + offset).collect()
    }

    fn close(a: &Tensor, b: &Tensor) -> bool {
        let (a, b) = (
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-4)
    }

    /// Forward and every gradient agree with the same computation in candle's own ops (mask, mean,
    /// variance, affine, ReLU), with some units dropped.
    #[test]
    fn dropout_layer_norm_matches_candles_own_ops() {
        let device = Device::Cpu;
        let (members, batch, units) = (2, 3, 8);
        let h = Var::from_tensor(
            &Tensor::from_vec(
                values(members * batch * units, 0.3, 0.1),
                (members, batch, units),
                &device,
            )
            .unwrap(),
        )
        .unwrap();
        let scale = Var::from_tensor(
            &Tensor::from_vec(values(members * units, 0.05, 1.0), (members, units), &device)
                .unwrap(),
        )
        .unwrap();
        let shift = Var::from_tensor(
            &Tensor::from_vec(values(members * units, 0.1, 0.0), (members, units), &device)
                .unwrap(),
        )
        .unwrap();
        let op = DropoutLayerNorm { dropped: vec![1, 9, 10, 30, 47], keep_scale: 1.0 / 0.9 };
        let mut mask = vec![op.keep_scale; members * batch * units];
        for &i in &op.dropped {
            mask[i] = 0.0;
        }
        let mask = Tensor::from_vec(mask, (members, batch, units), &device).unwrap();
        let weights = Tensor::from_vec(
            values(members * batch * units, 0.2, 0.05),
            (members, batch, units),
            &device,
        )
        .unwrap();

        let reference = {
            let x = (h.as_tensor() * &mask).unwrap();
            let mean = x.mean_keepdim(D::Minus1).unwrap();
            let centred = x.broadcast_sub(&mean).unwrap();
            let variance = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
            let normalised = centred
                .broadcast_div(&(variance + FLAX_EPSILON as f64).unwrap().sqrt().unwrap())
                .unwrap();
            normalised
                .broadcast_mul(&scale.as_tensor().unsqueeze(1).unwrap())
                .unwrap()
                .broadcast_add(&shift.as_tensor().unsqueeze(1).unwrap())
                .unwrap()
                .relu()
                .unwrap()
        };
        let ours = h.as_tensor().apply_op3(scale.as_tensor(), shift.as_tensor(), op).unwrap();
        assert!(close(&ours, &reference));
        let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
        let (ours_grads, reference_grads) =
            (loss(ours).backward().unwrap(), loss(reference).backward().unwrap());
        for v in [&h, &scale, &shift] {
            assert!(
                close(ours_grads.get(v).unwrap(), reference_grads.get(v).unwrap()),
                "gradient of {:?}",
                v.dims()
            );
        }
    }

    /// The geometric-gap mask drops each unit with the given probability.
    #[test]
    fn masks_drop_at_the_given_rate() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let len = 1_000_000;
        let mask = DropoutLayerNorm::sample(len, 0.01, &mut rng);
        let rate = mask.dropped.len() as f64 / len as f64;
        assert!((rate - 0.01).abs() < 0.0005, "dropped {rate}");
        assert!(mask.dropped.windows(2).all(|w| w[0] < w[1]));
        assert!(*mask.dropped.last().unwrap() < len);
        assert!(DropoutLayerNorm::sample(len, 0.0, &mut rng).dropped.is_empty());
    }
}
