//! `y = x W + b` as one candle custom op, forward and backward written against gemm directly.
//!
//! candle's own ops for a linear layer (matmul, broadcast add) cost, in the backward pass, an input
//! gradient nobody needs for the first layer, a slow bias reduction and temporaries for every broadcast.
//! Here the backward computes only the gradients that some tensor tracks: `dx = dy W^T` when `x` needs one,
//! `dW = x^T dy` and `db = column sums of dy` when the weights are trained (not frozen by `detach`).

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Storage, Tensor};
use gemm::Parallelism;

pub struct FusedLinear;

fn f32_data<'a>(storage: &'a CpuStorage, layout: &Layout) -> candle_core::Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&data[start..end]),
        _ => candle_core::bail!("fused-linear: needs contiguous f32 tensors"),
    }
}

/// `dst (m x n) = [dst +] lhs (m x k) * rhs (k x n)`, each matrix given by its row and column strides.
#[allow(clippy::too_many_arguments)]
fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (isize, isize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (isize, isize),
) {
    assert!(dst.len() >= m * n);
    // SAFETY: the strides describe matrices inside the given slices (checked by the callers' shapes).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs,
            lhs_rs,
            rhs.as_ptr(),
            rhs_cs,
            rhs_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// Runs `f` on a tensor's contiguous f32 data, borrowed in place (copied only if not contiguous).
fn with_data<R>(
    t: &Tensor,
    f: impl FnOnce(&[f32]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(f32_data(cpu, layout)?),
        _ => candle_core::bail!("fused-linear runs on the CPU only"),
    }
}

impl CustomOp3 for FusedLinear {
    fn name(&self) -> &'static str {
        "fused-linear"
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
        let (rows, inputs) = xl.shape().dims2()?;
        let (w_inputs, outputs) = wl.shape().dims2()?;
        if inputs != w_inputs || bl.shape().elem_count() != outputs {
            candle_core::bail!(
                "fused-linear: x {:?}, W {:?}, b {:?} do not fit",
                xl.dims(),
                wl.dims(),
                bl.dims()
            );
        }
        let (x, w, b) = (f32_data(x, xl)?, f32_data(w, wl)?, f32_data(b, bl)?);
        // Start every row at the bias, then accumulate x W on top.
        let mut y: Vec<f32> = b.iter().copied().cycle().take(rows * outputs).collect();
        matmul(
            (rows, outputs, inputs),
            &mut y,
            true,
            x,
            (inputs as isize, 1),
            w,
            (outputs as isize, 1),
        );
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, inputs) = x.dims2()?;
        let outputs = w.dim(1)?;
        with_data(dy, |dy_data| {
            let dx = if x.track_op() {
                // dx (rows x inputs) = dy (rows x outputs) W^T (outputs x inputs)
                let mut dx = vec![0.0f32; rows * inputs];
                with_data(w, |w_data| {
                    let w_t = (1, outputs as isize);
                    matmul(
                        (rows, inputs, outputs),
                        &mut dx,
                        false,
                        dy_data,
                        (outputs as isize, 1),
                        w_data,
                        w_t,
                    );
                    Ok(())
                })?;
                Some(Tensor::from_vec(dx, (rows, inputs), x.device())?)
            } else {
                None
            };
            let (dw, db) = if w.track_op() {
                // dW (inputs x outputs) = x^T (inputs x rows) dy (rows x outputs)
                let mut dw = vec![0.0f32; inputs * outputs];
                with_data(x, |x_data| {
                    let x_t = (1, inputs as isize);
                    matmul(
                        (inputs, outputs, rows),
                        &mut dw,
                        false,
                        x_data,
                        x_t,
                        dy_data,
                        (outputs as isize, 1),
                    );
                    Ok(())
                })?;
                let mut db = vec![0.0f32; outputs];
                for row in dy_data.chunks_exact(outputs) {
                    for (sum, g) in db.iter_mut().zip(row) {
                        *sum += g;
                    }
                }
                (
                    Some(Tensor::from_vec(dw, (inputs, outputs), w.device())?),
                    Some(Tensor::from_vec(db, outputs, w.device())?),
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
    use candle_core::{Device, Var};

    /// Forward and every gradient agree with candle's own matmul + broadcast add.
    #[test]
    fn matches_candles_own_ops() {
        let device = Device::Cpu;
        let values = |n: usize, scale: f32| {
            (0..n).map(|i| ((i * 37 % 17) as f32 - 8.0) * scale).collect::<Vec<_>>()
        };
        let x = Var::from_tensor(&Tensor::from_vec(values(5 * 3, 0.1), (5, 3), &device).unwrap())
            .unwrap();
        let w = Var::from_tensor(&Tensor::from_vec(values(3 * 4, 0.05), (3, 4), &device).unwrap())
            .unwrap();
        let b = Var::from_tensor(&Tensor::from_vec(values(4, 0.3), 4, &device).unwrap()).unwrap();
        let weights = Tensor::from_vec(values(5 * 4, 0.2), (5, 4), &device).unwrap();

        let fused = x.as_tensor().apply_op3(w.as_tensor(), b.as_tensor(), FusedLinear).unwrap();
        let reference =
            x.as_tensor().matmul(w.as_tensor()).unwrap().broadcast_add(b.as_tensor()).unwrap();
        let close = |a: &Tensor, b: &Tensor| {
            let (a, b) = (
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5)
        };
        assert!(close(&fused, &reference));

        let fused_grads = (fused * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let reference_grads =
            (reference * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        for var in [&x, &w, &b] {
            assert!(
                close(fused_grads.get(var).unwrap(), reference_grads.get(var).unwrap()),
                "gradient of {:?}",
                var.dims()
            );
        }

        // Frozen weights: no weight gradients, input gradient still there.
        let frozen = x
            .as_tensor()
            .apply_op3(&w.as_tensor().detach(), &b.as_tensor().detach(), FusedLinear)
            .unwrap();
        let grads = frozen.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&w).is_none() && grads.get(&x).is_some());
    }
}
