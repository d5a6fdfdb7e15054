//! One linear layer for every member of a critic ensemble, `y[e] = x[e] W[e] + b[e]`, as a single candle
//! custom op (forward and backward written against gemm).
//!
//! Ten critics as ten separate networks cost ten times candle's per-op overhead (graph nodes, gradient
//! bookkeeping, temporaries) for matrices that take microseconds each; here the whole ensemble is one node
//! per layer. `x` is either shared by all members, (batch, in), as the critics' input (s, a) is, or one
//! per member, (members, batch, in), as the hidden activations are. W is (members, in, out), b
//! (members, out), y (members, batch, out). The backward computes only the gradients some tensor tracks.
//! Wide layers split the members over two threads.

use crate::nn::{f32_slice, matmul, with_f32};
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

pub struct EnsembleLinear {
    /// Run half of the members on a second thread.
    pub parallel: bool,
}

/// Runs `work(member, chunk)` for each member's `chunk_len`-long slice of `out`, on one thread or two.
fn for_each_member(
    out: &mut [f32],
    chunk_len: usize,
    parallel: bool,
    work: impl Fn(usize, &mut [f32]) + Sync,
) {
    let members = out.len() / chunk_len;
    if !parallel || members < 2 {
        for (e, chunk) in out.chunks_exact_mut(chunk_len).enumerate() {
            work(e, chunk);
        }
        return;
    }
    let half = members / 2;
    let (first, second) = out.split_at_mut(half * chunk_len);
    let work = &work;
    crate::nn::on_two_threads(
        move || {
            for (e, chunk) in first.chunks_exact_mut(chunk_len).enumerate() {
                work(e, chunk);
            }
        },
        move || {
            for (i, chunk) in second.chunks_exact_mut(chunk_len).enumerate() {
                work(half + i, chunk);
            }
        },
    );
}

/// (members, batch, inputs, outputs, whether x is shared), checked against each other.
fn dimensions(
    x: &[usize],
    w: &[usize],
    b: &[usize],
) -> candle_core::Result<(usize, usize, usize, usize, bool)> {
    let fits = |ok: bool| {
        if ok {
            Ok(())
        } else {
            Err(candle_core::Error::Msg(format!(
                "ensemble-linear: x {x:?}, W {w:?}, b {b:?} do not fit"
            )))
        }
    };
    fits(w.len() == 3 && b.len() == 2)?;
    let (members, inputs, outputs) = (w[0], w[1], w[2]);
    fits(b == [members, outputs])?;
    match *x {
        [batch, x_inputs] => {
            fits(x_inputs == inputs).map(|_| (members, batch, inputs, outputs, true))
        }
        [x_members, batch, x_inputs] => fits(x_members == members && x_inputs == inputs)
            .map(|_| (members, batch, inputs, outputs, false)),
        _ => fits(false).map(|_| unreachable!()),
    }
}

impl CustomOp3 for EnsembleLinear {
    fn name(&self) -> &'static str {
        "ensemble-linear"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        w: &CpuStorage,
        wl: &Layout,
        b: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (members, batch, inputs, outputs, shared) =
            dimensions(xl.dims(), wl.dims(), bl.dims())?;
        let op = self.name();
        let (x, w, b) = (f32_slice(op, x, xl)?, f32_slice(op, w, wl)?, f32_slice(op, b, bl)?);
        let mut y = vec![0.0f32; members * batch * outputs];
        for_each_member(&mut y, batch * outputs, self.parallel, |e, y_e| {
            // Start every row at the member's bias, then accumulate x W on top.
            let bias = &b[e * outputs..(e + 1) * outputs];
            for row in y_e.chunks_exact_mut(outputs) {
                row.copy_from_slice(bias);
            }
            let x_e = if shared { x } else { &x[e * batch * inputs..(e + 1) * batch * inputs] };
            let w_e = &w[e * inputs * outputs..(e + 1) * inputs * outputs];
            matmul(
                (batch, outputs, inputs),
                y_e,
                true,
                x_e,
                (inputs as isize, 1),
                w_e,
                (outputs as isize, 1),
            );
        });
        Ok((CpuStorage::F32(y), Shape::from((members, batch, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (members, batch, inputs, outputs, shared) = dimensions(x.dims(), w.dims(), b.dims())?;
        let member_dy = |e: usize| e * batch * outputs..(e + 1) * batch * outputs;
        let op = self.name();
        with_f32(op, dy, |dy_data| {
            let dx = if x.track_op() {
                // dx[e] (batch x inputs) = dy[e] (batch x outputs) W[e]^T (outputs x inputs); a shared x
                // gets the sum over the members.
                let dx = with_f32(op, w, |w_data| {
                    let w_t = (1, outputs as isize);
                    let member = |e: usize, dx_e: &mut [f32], accumulate: bool| {
                        matmul(
                            (batch, inputs, outputs),
                            dx_e,
                            accumulate,
                            &dy_data[member_dy(e)],
                            (outputs as isize, 1),
                            &w_data[e * inputs * outputs..(e + 1) * inputs * outputs],
                            w_t,
                        )
                    };
                    if shared {
                        let mut dx = vec![0.0f32; batch * inputs];
                        for e in 0..members {
                            member(e, &mut dx, e > 0);
                        }
                        Ok(dx)
                    } else {
                        let mut dx = vec![0.0f32; members * batch * inputs];
                        for_each_member(&mut dx, batch * inputs, self.parallel, |e, dx_e| {
                            member(e, dx_e, false)
                        });
                        Ok(dx)
                    }
                })?;
                Some(Tensor::from_vec(dx, x.shape(), x.device())?)
            } else {
                None
            };
            let (dw, db) = if w.track_op() {
                // dW[e] (inputs x outputs) = x[e]^T (inputs x batch) dy[e] (batch x outputs)
                let mut dw = vec![0.0f32; members * inputs * outputs];
                with_f32(op, x, |x_data| {
                    for_each_member(&mut dw, inputs * outputs, self.parallel, |e, dw_e| {
                        let x_e = if shared {
                            x_data
                        } else {
                            &x_data[e * batch * inputs..(e + 1) * batch * inputs]
                        };
                        matmul(
                            (inputs, outputs, batch),
                            dw_e,
                            false,
                            x_e,
                            (1, inputs as isize),
                            &dy_data[member_dy(e)],
                            (outputs as isize, 1),
                        );
                    });
                    Ok(())
                })?;
                // db[e] = column sums of dy[e]
                let mut db = vec![0.0f32; members * outputs];
                for (e, db_e) in db.chunks_exact_mut(outputs).enumerate() {
                    for row in dy_data[member_dy(e)].chunks_exact(outputs) {
                        for (sum, g) in db_e.iter_mut().zip(row) {
                            *sum += g;
                        }
                    }
                }
                (
                    Some(Tensor::from_vec(dw, w.shape(), w.device())?),
                    Some(Tensor::from_vec(db, b.shape(), b.device())?),
                )
            } else {
                (None, None)
            };
            Ok((dx, dw, db))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testing::{close as close_within, values};
    use candle_core::{Device, Var, D};

    fn close(a: &Tensor, b: &Tensor) -> bool {
        close_within(a, b, 1e-4)
    }

    /// Forward and every gradient agree with candle's own batched matmul + broadcast add, for a shared and
    /// a per-member input, on one thread and on two.
    #[test]
    fn ensemble_linear_matches_candles_own_ops() {
        let device = Device::Cpu;
        let (members, batch, inputs, outputs) = (3, 5, 4, 6);
        let var = |n: usize, scale: f32, shape: &[usize]| {
            Var::from_tensor(&Tensor::from_vec(values(n, scale), shape, &device).unwrap()).unwrap()
        };
        let w = var(members * inputs * outputs, 0.05, &[members, inputs, outputs]);
        let b = var(members * outputs, 0.3, &[members, outputs]);
        let weights = Tensor::from_vec(
            values(members * batch * outputs, 0.2),
            (members, batch, outputs),
            &device,
        )
        .unwrap();
        let shared = var(batch * inputs, 0.1, &[batch, inputs]);
        let per_member = var(members * batch * inputs, 0.1, &[members, batch, inputs]);
        for parallel in [false, true] {
            for x in [&shared, &per_member] {
                let op = EnsembleLinear { parallel };
                let ours = x.as_tensor().apply_op3(w.as_tensor(), b.as_tensor(), op).unwrap();
                let x3 = if x.rank() == 2 {
                    x.as_tensor()
                        .unsqueeze(0)
                        .unwrap()
                        .broadcast_as((members, batch, inputs))
                        .unwrap()
                        .contiguous()
                        .unwrap()
                } else {
                    x.as_tensor().clone()
                };
                let reference = x3
                    .matmul(w.as_tensor())
                    .unwrap()
                    .broadcast_add(&b.as_tensor().unsqueeze(1).unwrap())
                    .unwrap();
                assert!(close(&ours, &reference), "forward, parallel {parallel}");
                let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
                let ours_grads = loss(ours).backward().unwrap();
                let reference_grads = loss(reference).backward().unwrap();
                for v in [x, &w, &b] {
                    assert!(
                        close(ours_grads.get(v).unwrap(), reference_grads.get(v).unwrap()),
                        "gradient of {:?}, parallel {parallel}",
                        v.dims()
                    );
                }
            }
        }
        // Frozen weights: no weight gradients, the input gradient still there.
        let frozen = shared
            .as_tensor()
            .apply_op3(
                &w.as_tensor().detach(),
                &b.as_tensor().detach(),
                EnsembleLinear { parallel: false },
            )
            .unwrap();
        let grads = frozen.sum(D::Minus1).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&w).is_none() && grads.get(&shared).is_some());
    }

    #[test]
    fn rejects_shapes_that_do_not_fit() {
        let device = Device::Cpu;
        let x = Tensor::zeros((5, 4), candle_core::DType::F32, &device).unwrap();
        let w = Tensor::zeros((3, 5, 6), candle_core::DType::F32, &device).unwrap();
        let b = Tensor::zeros((3, 6), candle_core::DType::F32, &device).unwrap();
        let error = x.apply_op3(&w, &b, EnsembleLinear { parallel: false }).unwrap_err();
        assert!(error.to_string().contains("do not fit"), "{error}");
    }
}
