//! `y = x W + b` as one candle custom op, forward and backward written against gemm directly, and the
//! layer and MLP made of it.
//!
//! candle's own ops for a linear layer (matmul, broadcast add) cost, in the backward pass, an input
//! gradient nobody needs for the first layer, a slow bias reduction and temporaries for every broadcast.
//! Here the backward computes only the gradients that some tensor tracks: `dx = dy W^T` when `x` needs one,
//! `dW = x^T dy` and `db = column sums of dy` when the weights are trained (not frozen by `detach`).

use super::{f32_slice, init, matmul, with_f32, Tanh};
use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Tensor, Var};
use rand_chacha::ChaCha8Rng;

#[cfg(target_arch = "x86_64")]
mod few_rows;

pub struct FusedLinear;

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
        let op = self.name();
        let (x, w, b) = (f32_slice(op, x, xl)?, f32_slice(op, w, wl)?, f32_slice(op, b, bl)?);
        // Start every row at the bias, then accumulate x W on top. Row by row, as whole-slice copies: an
        // iterator cycling over the bias goes element by element (it was a sixth of an MPO update).
        let mut y: Vec<f32> = Vec::with_capacity(rows * outputs);
        for _ in 0..rows {
            y.extend_from_slice(b);
        }
        #[cfg(target_arch = "x86_64")]
        if few_rows::applies(rows, inputs, outputs) {
            few_rows::add_product(x, w, &mut y, (rows, inputs, outputs));
            return Ok((CpuStorage::F32(y), Shape::from((rows, outputs))));
        }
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
        let op = self.name();
        let (rows, inputs) = x.dims2()?;
        let outputs = w.dim(1)?;
        with_f32(op, dy, |dy_data| {
            let dx = if x.track_op() {
                let mut dx = vec![0.0f32; rows * inputs];
                let dy_strides = (outputs as isize, 1);
                with_f32(op, w, |w_data| {
                    if inputs >= 4 * rows {
                        // Weights far larger than the gradient (the CNN's 3136 x 512 hidden layer on a
                        // minibatch of 256): gemm packs the weights read across their rows slowly, so
                        // dx^T (inputs x rows) = W (inputs x outputs) dy^T (outputs x rows) reads them
                        // along, then transposed: 1.3x faster at 256 rows, 3.5x at DQN's 32.
                        let mut dx_t = vec![0.0f32; rows * inputs];
                        let dy_t = (1, outputs as isize);
                        let w_strides = (outputs as isize, 1);
                        matmul(
                            (inputs, rows, outputs),
                            &mut dx_t,
                            false,
                            w_data,
                            w_strides,
                            dy_data,
                            dy_t,
                        );
                        super::transpose_into(&dx_t, (inputs, rows), &mut dx);
                    } else {
                        // dx (rows x inputs) = dy (rows x outputs) W^T (outputs x inputs)
                        let w_t = (1, outputs as isize);
                        matmul(
                            (rows, inputs, outputs),
                            &mut dx,
                            false,
                            dy_data,
                            dy_strides,
                            w_data,
                            w_t,
                        );
                    }
                    Ok(())
                })?;
                Some(Tensor::from_vec(dx, (rows, inputs), x.device())?)
            } else {
                None
            };
            let (dw, db) = if w.track_op() {
                // dW (inputs x outputs) = x^T (inputs x rows) dy (rows x outputs)
                let mut dw = vec![0.0f32; inputs * outputs];
                with_f32(op, x, |x_data| {
                    let x_t = (1, inputs as isize);
                    let dy_strides = (outputs as isize, 1);
                    matmul(
                        (inputs, outputs, rows),
                        &mut dw,
                        false,
                        x_data,
                        x_t,
                        dy_data,
                        dy_strides,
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

/// A fully connected layer `y = x W + b`, W stored (in, out) so the forward needs no transpose.
pub struct Linear {
    pub weight: Var,
    pub bias: Var,
}

/// Refuses a layer whose weights, with their gradient and Adam's two moments, do not fit in memory (an
/// env with a million observations and a wide first layer), before its initialisation allocates them.
pub(crate) fn check_layer_fits(inputs: usize, outputs: usize) -> candle_core::Result<()> {
    let bytes = 4 * 4 * (inputs as u64 + 1) * outputs as u64;
    crate::memory::check(
        &format!(
            "a network layer of {inputs} x {outputs} weights (with its gradient and Adam moments)"
        ),
        bytes,
        "lower --nr-hidden-units, or give the env fewer observations",
    )
    .map_err(|e| candle_core::Error::Msg(e.to_string()))
}

impl Linear {
    /// PyTorch's `nn.Linear` default: weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)), weights drawn
    /// first, so returns are comparable with SB3 (candle-nn's Kaiming-normal weights are 2.45x larger).
    pub fn pytorch_default(
        inputs: usize,
        outputs: usize,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Linear> {
        check_layer_fits(inputs, outputs)?;
        let weight = init::pytorch_uniform(inputs, inputs * outputs, rng);
        let bias = init::pytorch_uniform(inputs, outputs, rng);
        Linear::from_values(weight, bias, inputs, outputs)
    }

    /// Orthogonal weights scaled by `gain` and zero biases, as RL-X (and SB3's PPO) initialise: this keeps
    /// activations from growing or shrinking through the layers at the start of training.
    pub fn orthogonal(
        inputs: usize,
        outputs: usize,
        gain: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Linear> {
        check_layer_fits(inputs, outputs)?;
        let weight = init::orthogonal_matrix(inputs, outputs, gain, rng);
        Linear::from_values(weight, vec![0.0; outputs], inputs, outputs)
    }

    /// Weights ~ U(-limit, limit) with limit = sqrt(3 scale / fan_in) (Flax's and Haiku's variance scaling
    /// with a uniform distribution), zero biases.
    pub fn variance_scaling_uniform(
        inputs: usize,
        outputs: usize,
        scale: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Linear> {
        check_layer_fits(inputs, outputs)?;
        let weight = init::variance_scaling_uniform(inputs, inputs * outputs, scale, rng);
        Linear::from_values(weight, vec![0.0; outputs], inputs, outputs)
    }

    /// Weights of Flax's `variance_scaling(scale, "fan_in", "truncated_normal")` (variance scale / fan_in,
    /// see [`init::variance_scaling_truncated_normal`]), zero biases.
    pub fn variance_scaling_truncated_normal(
        inputs: usize,
        outputs: usize,
        scale: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Linear> {
        check_layer_fits(inputs, outputs)?;
        let weight = init::variance_scaling_truncated_normal(inputs, inputs * outputs, scale, rng);
        Linear::from_values(weight, vec![0.0; outputs], inputs, outputs)
    }

    fn from_values(
        weight: Vec<f32>,
        bias: Vec<f32>,
        inputs: usize,
        outputs: usize,
    ) -> candle_core::Result<Linear> {
        let device = Device::Cpu;
        Ok(Linear {
            weight: Var::from_tensor(&Tensor::from_vec(weight, (inputs, outputs), &device)?)?,
            bias: Var::from_tensor(&Tensor::from_vec(bias, outputs, &device)?)?,
        })
    }

    /// The layer in the autograd graph: gradients reach `x` (if it tracks one), W and b.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.apply_op3(self.weight.as_tensor(), self.bias.as_tensor(), FusedLinear)
    }

    /// The layer with its weights cut from the graph: gradients flow to `x` only (a policy loss through
    /// a critic), and when `x` tracks nothing either no graph is built at all (acting, evaluation).
    pub fn forward_frozen(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (weight, bias) = (self.weight.as_tensor().detach(), self.bias.as_tensor().detach());
        x.apply_op3(&weight, &bias, FusedLinear)
    }

    /// `forward`, or `forward_frozen` when `frozen`.
    pub fn apply(&self, x: &Tensor, frozen: bool) -> candle_core::Result<Tensor> {
        match frozen {
            true => self.forward_frozen(x),
            false => self.forward(x),
        }
    }

    /// Weight, then bias: the order optimisers and checkpoints use.
    pub fn vars(&self) -> Vec<Var> {
        vec![self.weight.clone(), self.bias.clone()]
    }

    /// A layer of the first two of `vars` (weight, bias), sharing their storage.
    pub fn from_vars(vars: &[Var]) -> Linear {
        Linear { weight: vars[0].clone(), bias: vars[1].clone() }
    }
}

/// The nonlinearity between an MLP's layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
    /// The vectorised rational tanh of [`Tanh`].
    Tanh,
}

/// Linear layers with `activation` between them (none after the last).
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub activation: Activation,
}

impl Mlp {
    /// Layers of the given widths (inputs first), each with PyTorch's default init, in order.
    pub fn pytorch_default(
        sizes: &[usize],
        activation: Activation,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Mlp> {
        let layers = sizes
            .windows(2)
            .map(|pair| Linear::pytorch_default(pair[0], pair[1], rng))
            .collect::<candle_core::Result<_>>()?;
        Ok(Mlp { layers, activation })
    }

    /// The MLP in the graph, or with its weights frozen (see [`Linear::forward_frozen`]).
    pub fn apply(&self, x: &Tensor, frozen: bool) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.apply(&h, frozen)?;
            if i + 1 < self.layers.len() {
                h = match self.activation {
                    Activation::Relu => h.relu()?,
                    Activation::Tanh => h.apply_op1(Tanh)?,
                };
            }
        }
        Ok(h)
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.apply(x, false)
    }

    pub fn forward_frozen(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.apply(x, true)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.layers.iter().flat_map(Linear::vars).collect()
    }

    /// A copy whose weights are separate variables (a target network).
    pub fn duplicate(&self) -> candle_core::Result<Mlp> {
        let vars = super::duplicate_vars(&self.vars())?;
        Ok(Mlp {
            layers: vars.chunks_exact(2).map(Linear::from_vars).collect(),
            activation: self.activation,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testing::{close, values};
    use candle_core::Device;

    /// Forward and every gradient agree with candle's own matmul + broadcast add, and frozen weights get
    /// no gradient while the input still does. Two shapes: the input gradient as `dy W^T`, and for many
    /// more inputs than rows as the transpose of `W dy^T`.
    #[test]
    fn fused_linear_matches_candles_own_ops() {
        let device = Device::Cpu;
        for (rows, inputs, outputs) in [(5, 3, 4), (3, 37, 5)] {
            let tensor = |n: usize, scale: f32, shape: &[usize]| {
                Tensor::from_vec(values(n, scale), shape, &device).unwrap()
            };
            let x = Var::from_tensor(&tensor(rows * inputs, 0.1, &[rows, inputs])).unwrap();
            let w = Var::from_tensor(&tensor(inputs * outputs, 0.05, &[inputs, outputs])).unwrap();
            let b = Var::from_tensor(&tensor(outputs, 0.3, &[outputs])).unwrap();
            let weights = tensor(rows * outputs, 0.2, &[rows, outputs]);
            let fused = x.as_tensor().apply_op3(w.as_tensor(), b.as_tensor(), FusedLinear).unwrap();
            let reference =
                x.as_tensor().matmul(w.as_tensor()).unwrap().broadcast_add(b.as_tensor()).unwrap();
            assert!(close(&fused, &reference, 1e-5));
            let fused_grads = (fused * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let reference_grads =
                (reference * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            for var in [&x, &w, &b] {
                let (ours, theirs) =
                    (fused_grads.get(var).unwrap(), reference_grads.get(var).unwrap());
                assert!(close(ours, theirs, 1e-5), "gradient of {:?}", var.dims());
            }
            let layer = Linear { weight: w.clone(), bias: b.clone() };
            let grads =
                layer.forward_frozen(x.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(grads.get(&w).is_none() && grads.get(&b).is_none() && grads.get(&x).is_some());
        }
    }

    /// A few rows through a layer large enough for the few-rows kernel (an acting pass through the Nature
    /// CNN's hidden layer) give candle's matmul + broadcast add too, for every row count it takes.
    #[test]
    fn a_few_rows_through_a_large_layer_match_candles_own_ops() {
        let device = Device::Cpu;
        let (inputs, outputs) = (1100, 960);
        let w =
            Tensor::from_vec(values(inputs * outputs, 0.03), (inputs, outputs), &device).unwrap();
        let b = Tensor::from_vec(values(outputs, 0.3), outputs, &device).unwrap();
        for rows in [1, 3, 8, 9] {
            let x = Tensor::from_vec(values(rows * inputs, 0.1), (rows, inputs), &device).unwrap();
            let fused = x.apply_op3(&w, &b, FusedLinear).unwrap();
            let reference = x.matmul(&w).unwrap().broadcast_add(&b).unwrap();
            assert!(close(&fused, &reference, 1e-4), "{rows} rows");
        }
    }

    /// PyTorch's default bounds: every weight and bias within 1/sqrt(fan_in), and not all tiny.
    #[test]
    fn pytorch_default_init_stays_within_its_bound() {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let layer = Linear::pytorch_default(16, 8, &mut rng).unwrap();
        for var in layer.vars() {
            let v: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| x.abs() <= 0.25), "{v:?}");
            assert!(v.iter().any(|x| x.abs() > 0.15), "{v:?}");
        }
    }

    /// A duplicate starts equal and then is independent of the original.
    #[test]
    fn duplicated_mlps_are_independent_copies() {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mlp = Mlp::pytorch_default(&[3, 4, 2], Activation::Relu, &mut rng).unwrap();
        let copy = mlp.duplicate().unwrap();
        let x = Tensor::from_vec(values(6, 0.1), (2, 3), &Device::Cpu).unwrap();
        assert!(close(&mlp.forward(&x).unwrap(), &copy.forward(&x).unwrap(), 0.0 + f32::EPSILON));
        copy.layers[0]
            .bias
            .set(&Tensor::ones(4, candle_core::DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        assert!(!close(&mlp.forward(&x).unwrap(), &copy.forward(&x).unwrap(), 1e-6));
    }
}
