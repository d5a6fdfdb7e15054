//! The policy and the critic, Acme's MPO networks: construction (from a seeded generator) and forward
//! passes. Weights are candle `Var`s; a network is a list of them in a fixed order, which is also the
//! order the optimiser and the checkpoint use.

use crate::activations::{Elu, Exp};
use crate::fused_linear::FusedLinear;
use crate::layer_norm_tanh::LayerNormTanh;
use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var, D};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// A fully connected layer `y = x W + b`, W stored (in, out) so the forward needs no transpose.
pub struct Linear {
    pub weight: Var,
    pub bias: Var,
}

impl Linear {
    /// PyTorch's `nn.Linear` default: weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)), so returns are
    /// comparable with SB3 (candle-nn's Kaiming-normal weights are 2.45x larger).
    pub fn new(
        inputs: usize,
        outputs: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Linear> {
        let bound = 1.0 / (inputs as f32).sqrt();
        let mut uniform =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-bound..bound)).collect() };
        let weight = Tensor::from_vec(uniform(inputs * outputs), (inputs, outputs), device)?;
        let bias = Tensor::from_vec(uniform(outputs), outputs, device)?;
        Ok(Linear { weight: Var::from_tensor(&weight)?, bias: Var::from_tensor(&bias)? })
    }

    /// Weights ~ U(-limit, limit) with limit = sqrt(3 scale / fan_in) (Haiku's VarianceScaling(scale)),
    /// zero biases.
    pub fn scaled(
        inputs: usize,
        outputs: usize,
        scale: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Linear> {
        let limit = (3.0 * scale / inputs as f64).sqrt() as f32;
        let weights: Vec<f32> =
            (0..inputs * outputs).map(|_| rng.random_range(-limit..limit)).collect();
        Ok(Linear {
            weight: Var::from_tensor(&Tensor::from_vec(weights, (inputs, outputs), device)?)?,
            bias: Var::zeros(outputs, DType::F32, device)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.apply_op3(self.weight.as_tensor(), self.bias.as_tensor(), FusedLinear)?)
    }

    fn vars(&self) -> [&Var; 2] {
        [&self.weight, &self.bias]
    }
}

/// LayerNorm's learned scale (init 1) and shift (init 0); applied with the tanh after it by `layer_norm_tanh`.
pub struct LayerNorm {
    pub scale: Var,
    pub shift: Var,
}

impl LayerNorm {
    fn new(units: usize, device: &Device) -> Result<LayerNorm> {
        Ok(LayerNorm {
            scale: Var::ones(units, DType::F32, device)?,
            shift: Var::zeros(units, DType::F32, device)?,
        })
    }
}

/// Acme's MPO torso: Dense -> LayerNorm -> tanh, then [Dense -> ELU] x 2. The LayerNorm + tanh input
/// layer keeps the first features bounded whatever the observations' scale.
pub struct Torso {
    pub input: Linear,
    pub norm: LayerNorm,
    pub hidden: Vec<Linear>,
}

impl Torso {
    fn new(inputs: usize, units: usize, rng: &mut ChaCha8Rng, device: &Device) -> Result<Torso> {
        Ok(Torso {
            input: Linear::new(inputs, units, rng, device)?,
            norm: LayerNorm::new(units, device)?,
            hidden: (0..2)
                .map(|_| Linear::new(units, units, rng, device))
                .collect::<Result<_>>()?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.input.forward(x)?.apply_op3(
            self.norm.scale.as_tensor(),
            self.norm.shift.as_tensor(),
            LayerNormTanh,
        )?;
        for layer in &self.hidden {
            h = layer.forward(&h)?.apply_op1(Elu)?;
        }
        Ok(h)
    }

    /// The torso of [`Torso::vars`]'s eight variables, in that order.
    fn from_vars(vars: &[Var]) -> Torso {
        Torso {
            input: linear_from(&vars[0..2]),
            norm: LayerNorm { scale: vars[2].clone(), shift: vars[3].clone() },
            hidden: vec![linear_from(&vars[4..6]), linear_from(&vars[6..8])],
        }
    }

    fn vars(&self) -> Vec<Var> {
        let mut vars: Vec<Var> = self.input.vars().into_iter().cloned().collect();
        vars.extend([self.norm.scale.clone(), self.norm.shift.clone()]);
        for layer in &self.hidden {
            vars.extend(layer.vars().into_iter().cloned());
        }
        vars
    }
}

/// Copies every value of `source`'s variables into `target`'s (same order and shapes).
pub fn copy_vars(target: &[Var], source: &[Var]) -> Result<()> {
    for (t, s) in target.iter().zip(source) {
        t.set(s.as_tensor())?;
    }
    Ok(())
}

/// Fresh variables holding copies of `vars`' values.
fn duplicate_vars(vars: &[Var]) -> Result<Vec<Var>> {
    vars.iter().map(|v| Ok(Var::from_tensor(&v.as_tensor().copy()?)?)).collect()
}

/// A Gaussian policy with a diagonal covariance: mean and standard deviation heads on the torso, std =
/// min_scale + softplus(x) * init_scale / softplus(0), so a zero pre-activation gives `init_scale`.
pub struct Policy {
    pub torso: Torso,
    pub mean: Linear,
    pub scale: Linear,
    init_scale: f64,
    min_scale: f64,
}

impl Policy {
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        hidden: usize,
        (init_scale, min_scale): (f64, f64),
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Policy> {
        let torso = Torso::new(obs_dim, hidden, rng, device)?;
        // Acme's heads start near zero (variance scaling 1e-4): mean ~0 and std ~init_scale everywhere.
        let small = |rng: &mut ChaCha8Rng| Linear::scaled(hidden, action_dim, 1e-4, rng, device);
        Ok(Policy { torso, mean: small(rng)?, scale: small(rng)?, init_scale, min_scale })
    }

    /// Mean and standard deviation, each (batch, action_dim).
    pub fn forward(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let h = self.torso.forward(obs)?;
        let mean = self.mean.forward(&h)?;
        let softplus_zero = std::f64::consts::LN_2;
        let std = softplus(&self.scale.forward(&h)?)?
            .affine(self.init_scale / softplus_zero, self.min_scale)?;
        Ok((mean, std))
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.torso.vars();
        vars.extend(self.mean.vars().into_iter().cloned());
        vars.extend(self.scale.vars().into_iter().cloned());
        vars
    }

    /// A copy whose weights are separate variables (target and acting policies).
    pub fn duplicate(&self) -> Result<Policy> {
        let vars = duplicate_vars(&self.vars())?;
        Ok(Policy {
            torso: Torso::from_vars(&vars[..8]),
            mean: linear_from(&vars[8..10]),
            scale: linear_from(&vars[10..12]),
            init_scale: self.init_scale,
            min_scale: self.min_scale,
        })
    }
}

/// softplus(x) = log(1 + e^x), computed stably as max(x, 0) + log(1 + e^-|x|).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    Ok((x.relu()? + (x.abs()?.neg()?.apply_op1(Exp)? + 1.0)?.log()?)?)
}

/// log softmax over the last dimension: x - max - log sum exp(x - max).
pub fn log_softmax(x: &Tensor) -> Result<Tensor> {
    let shifted = x.broadcast_sub(&x.max_keepdim(D::Minus1)?.detach())?;
    let log_sum = shifted.apply_op1(Exp)?.sum_keepdim(D::Minus1)?.log()?;
    Ok(shifted.broadcast_sub(&log_sum)?)
}

/// The distributional critic: logits of Z(s, a) over `nr_atoms` fixed returns, on concat(obs, action).
pub struct Critic {
    pub torso: Torso,
    pub head: Linear,
}

impl Critic {
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        (hidden, nr_atoms): (usize, usize),
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Critic> {
        Ok(Critic {
            torso: Torso::new(obs_dim + action_dim, hidden, rng, device)?,
            head: Linear::new(hidden, nr_atoms, rng, device)?,
        })
    }

    /// Logits, (batch, nr_atoms).
    pub fn logits(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let input = Tensor::cat(&[obs, action], D::Minus1)?;
        self.head.forward(&self.torso.forward(&input)?)
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.torso.vars();
        vars.extend(self.head.vars().into_iter().cloned());
        vars
    }

    /// A copy whose weights are separate variables (the target critic).
    pub fn duplicate(&self) -> Result<Critic> {
        let vars = duplicate_vars(&self.vars())?;
        Ok(Critic { torso: Torso::from_vars(&vars[..8]), head: linear_from(&vars[8..10]) })
    }
}

/// A layer from its (weight, bias) variables.
fn linear_from(vars: &[Var]) -> Linear {
    Linear { weight: vars[0].clone(), bias: vars[1].clone() }
}

/// Makes an (rows, cols) f32 tensor from a flat slice.
pub fn batch(values: &[f32], cols: usize, device: &Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(values, (values.len() / cols, cols), device)?)
}
