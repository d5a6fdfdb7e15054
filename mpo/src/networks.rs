//! The policy and the critic, Acme's MPO networks: construction (from a seeded generator) and forward
//! passes. Weights are candle `Var`s; a network is a list of them in a fixed order, which is also the
//! order the optimiser and the checkpoint use.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var, D};
use envs::nn::{duplicate_vars, Elu, Exp, InputColumns, LayerNormTanh, Linear};
use rand_chacha::ChaCha8Rng;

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

/// RL-X's torso init: weights ~ U(+-0.333 sqrt(3 / fan_in)) (variance scaling 0.333^2, uniform), zero
/// biases.
const TORSO_INIT_SCALE: f64 = 0.333 * 0.333;

impl Torso {
    fn new(inputs: usize, units: usize, rng: &mut ChaCha8Rng, device: &Device) -> Result<Torso> {
        let dense = |inputs: usize, rng: &mut ChaCha8Rng| {
            Linear::variance_scaling_uniform(inputs, units, TORSO_INIT_SCALE, rng)
        };
        Ok(Torso {
            input: dense(inputs, rng)?,
            norm: LayerNorm::new(units, device)?,
            hidden: (0..2).map(|_| Ok(dense(units, rng)?)).collect::<Result<_>>()?,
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
            input: Linear::from_vars(&vars[0..2]),
            norm: LayerNorm { scale: vars[2].clone(), shift: vars[3].clone() },
            hidden: vec![Linear::from_vars(&vars[4..6]), Linear::from_vars(&vars[6..8])],
        }
    }

    fn vars(&self) -> Vec<Var> {
        let mut vars = self.input.vars();
        vars.extend([self.norm.scale.clone(), self.norm.shift.clone()]);
        for layer in &self.hidden {
            vars.extend(layer.vars());
        }
        vars
    }
}

/// A Gaussian policy with a diagonal covariance: mean and standard deviation heads on the torso, std =
/// min_scale + softplus(x) * init_scale / softplus(0), so a zero pre-activation gives `init_scale`.
pub struct Policy {
    pub torso: Torso,
    pub mean: Linear,
    pub scale: Linear,
    init_scale: f64,
    min_scale: f64,
    /// The observation values the policy takes (all by default).
    pub input: InputColumns,
}

impl Policy {
    /// `input` selects `obs_dim` values of each observation.
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        action_dim: usize,
        hidden: usize,
        (init_scale, min_scale): (f64, f64),
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Policy> {
        let torso = Torso::new(obs_dim, hidden, rng, device)?;
        // RL-X's (Acme's) heads start near zero (variance scaling 1e-4, truncated normal): mean ~0 and std
        // ~init_scale everywhere.
        let small = |rng: &mut ChaCha8Rng| {
            Linear::variance_scaling_truncated_normal(hidden, action_dim, 1e-4, rng)
        };
        Ok(Policy { torso, mean: small(rng)?, scale: small(rng)?, init_scale, min_scale, input })
    }

    /// Mean and standard deviation, each (batch, action_dim).
    pub fn forward(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let h = self.torso.forward(&self.input.select(obs)?)?;
        let mean = self.mean.forward(&h)?;
        let softplus_zero = std::f64::consts::LN_2;
        let std = softplus(&self.scale.forward(&h)?)?
            .affine(self.init_scale / softplus_zero, self.min_scale)?;
        Ok((mean, std))
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.torso.vars();
        vars.extend(self.mean.vars());
        vars.extend(self.scale.vars());
        vars
    }

    /// A copy whose weights are separate variables (target and acting policies).
    pub fn duplicate(&self) -> Result<Policy> {
        let vars = duplicate_vars(&self.vars())?;
        Ok(Policy {
            torso: Torso::from_vars(&vars[..8]),
            mean: Linear::from_vars(&vars[8..10]),
            scale: Linear::from_vars(&vars[10..12]),
            init_scale: self.init_scale,
            min_scale: self.min_scale,
            input: self.input.clone(),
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
    /// The observation values the critic takes (all by default).
    pub input: InputColumns,
}

impl Critic {
    /// `input` selects `obs_dim` values of each observation.
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        action_dim: usize,
        (hidden, nr_atoms): (usize, usize),
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Critic> {
        Ok(Critic {
            torso: Torso::new(obs_dim + action_dim, hidden, rng, device)?,
            // Variance scaling 1e-5: near-zero logits, a near-uniform initial return distribution.
            head: Linear::variance_scaling_truncated_normal(hidden, nr_atoms, 1e-5, rng)?,
            input,
        })
    }

    /// Logits, (batch, nr_atoms).
    pub fn logits(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let input = Tensor::cat(&[&self.input.select(obs)?, action], D::Minus1)?;
        Ok(self.head.forward(&self.torso.forward(&input)?)?)
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.torso.vars();
        vars.extend(self.head.vars());
        vars
    }

    /// A copy whose weights are separate variables (the target critic).
    pub fn duplicate(&self) -> Result<Critic> {
        let vars = duplicate_vars(&self.vars())?;
        Ok(Critic {
            torso: Torso::from_vars(&vars[..8]),
            head: Linear::from_vars(&vars[8..10]),
            input: self.input.clone(),
        })
    }
}
