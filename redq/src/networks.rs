//! The policy and the critics: construction (PyTorch's default init, from a seeded generator) and forward
//! passes. Weights are candle `Var`s; a network is a list of them in a fixed order, which is also the
//! order the optimiser and the checkpoint use.

use crate::ensemble_mlp::EnsembleMlp;
use crate::fused_linear::FusedLinear;
use anyhow::Result;
use candle_core::{Device, Tensor, Var, D};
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

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.apply_op3(self.weight.as_tensor(), self.bias.as_tensor(), FusedLinear)?)
    }

    fn vars(&self) -> [&Var; 2] {
        [&self.weight, &self.bias]
    }
}

/// Linear layers with ReLU between them (none after the last).
pub struct Mlp {
    pub layers: Vec<Linear>,
}

impl Mlp {
    pub fn new(sizes: &[usize], rng: &mut ChaCha8Rng, device: &Device) -> Result<Mlp> {
        let layers = sizes
            .windows(2)
            .map(|pair| Linear::new(pair[0], pair[1], rng, device))
            .collect::<Result<_>>()?;
        Ok(Mlp { layers })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.layers.iter().flat_map(|l| l.vars()).cloned().collect()
    }
}

/// Squashed Gaussian policy: a shared trunk, then a mean head and a log-std head.
pub struct Policy {
    pub trunk: Mlp,
    pub mean: Linear,
    pub log_std: Linear,
    pub log_std_min: f64,
    pub log_std_max: f64,
}

/// A batch of actions drawn by the policy.
pub struct PolicySample {
    /// tanh-squashed actions in [-1, 1], (batch, action_dim).
    pub action: Tensor,
    /// log pi(action | obs) with the tanh correction, (batch,).
    pub log_prob: Tensor,
}

impl Policy {
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        hidden: usize,
        (log_std_min, log_std_max): (f64, f64),
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Policy> {
        let trunk = Mlp::new(&[obs_dim, hidden, hidden], rng, device)?;
        Ok(Policy {
            trunk,
            mean: Linear::new(hidden, action_dim, rng, device)?,
            log_std: Linear::new(hidden, action_dim, rng, device)?,
            log_std_min,
            log_std_max,
        })
    }

    /// Mean and clipped log standard deviation of the Gaussian before the squash.
    fn gaussian(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let h = self.trunk.forward(obs)?.relu()?;
        let mean = self.mean.forward(&h)?;
        let log_std = self.log_std.forward(&h)?.clamp(self.log_std_min, self.log_std_max)?;
        Ok((mean, log_std))
    }

    /// Reparameterised sample u = mean + std * noise, action = tanh(u), with
    /// log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - a_i^2 + 1e-6)] (SAC paper, appendix C).
    /// `noise` is standard normal, drawn by the caller from the seeded generator.
    pub fn sample(&self, obs: &Tensor, noise: &Tensor) -> Result<PolicySample> {
        let (mean, log_std) = self.gaussian(obs)?;
        let u = (&mean + log_std.exp()?.mul(noise)?)?;
        let action = u.tanh()?;
        let half_log_two_pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let gaussian_log_prob =
            ((noise.sqr()? * -0.5)? - &log_std)?.affine(1.0, -half_log_two_pi)?;
        let squash_correction = (action.sqr()?.affine(-1.0, 1.0 + 1e-6))?.log()?;
        let log_prob = (gaussian_log_prob - squash_correction)?.sum(D::Minus1)?;
        Ok(PolicySample { action, log_prob })
    }

    /// The deterministic action tanh(mean), for evaluation and test mode.
    pub fn deterministic(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.gaussian(obs)?.0.tanh()?)
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.trunk.vars();
        vars.extend(self.mean.vars().into_iter().cloned());
        vars.extend(self.log_std.vars().into_iter().cloned());
        vars
    }
}

/// Units from which the ensemble splits its members over two threads (measured: below it, handing work to
/// a thread costs more than it saves).
const PARALLEL_ENSEMBLE_MIN_UNITS: usize = 128;

/// The critic ensemble: `members` independent Q(obs, action) MLPs on the concatenation of their inputs,
/// computed together by one op (see `ensemble_mlp`). All weights live in one (members, per-member)
/// variable, each row one member's layers.
pub struct CriticEnsemble {
    pub params: Var,
    sizes: Vec<usize>,
    parallel: bool,
}

impl CriticEnsemble {
    /// Each member initialised as its own PyTorch-default MLP, member after member.
    pub fn new(
        members: usize,
        obs_dim: usize,
        action_dim: usize,
        hidden: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<CriticEnsemble> {
        let sizes = vec![obs_dim + action_dim, hidden, hidden, 1];
        let mut rows = Vec::with_capacity(members);
        for _ in 0..members {
            let net = Mlp::new(&sizes, rng, device)?;
            let parts = net
                .layers
                .iter()
                .flat_map(|l| [l.weight.flatten_all(), l.bias.flatten_all()])
                .collect::<candle_core::Result<Vec<_>>>()?;
            rows.push(Tensor::cat(&parts, 0)?);
        }
        Ok(CriticEnsemble {
            params: Var::from_tensor(&Tensor::stack(&rows, 0)?)?,
            sizes,
            parallel: hidden >= PARALLEL_ENSEMBLE_MIN_UNITS,
        })
    }

    pub fn members(&self) -> usize {
        self.params.dim(0).expect("a (members, per-member) variable")
    }

    fn run(&self, params: &Tensor, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let input = Tensor::cat(&[obs, action], D::Minus1)?;
        let op = EnsembleMlp::new(&self.sizes, self.parallel);
        Ok(input.apply_op2(params, op)?.squeeze(D::Minus1)?)
    }

    /// Every member's Q values, (members, batch).
    pub fn forward(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.run(self.params.as_tensor(), obs, action)
    }

    /// Q values whose gradient reaches the action but not the critics' weights (for the policy loss).
    pub fn forward_frozen(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.run(&self.params.as_tensor().detach(), obs, action)
    }

    /// The Q values of the chosen members only, (chosen, batch), without gradients (for targets).
    pub fn forward_members(&self, obs: &Tensor, action: &Tensor, chosen: &[u32]) -> Result<Tensor> {
        let index = Tensor::from_slice(chosen, chosen.len(), obs.device())?;
        let params = self.params.as_tensor().detach().index_select(&index, 0)?;
        self.run(&params, obs, action)
    }

    pub fn vars(&self) -> Vec<Var> {
        vec![self.params.clone()]
    }

    /// A copy whose weights are separate variables (the target critics).
    pub fn duplicate(&self) -> Result<CriticEnsemble> {
        Ok(CriticEnsemble {
            params: Var::from_tensor(&self.params.as_tensor().copy()?)?,
            sizes: self.sizes.clone(),
            parallel: self.parallel,
        })
    }
}

/// Makes an (rows, cols) f32 tensor from a flat slice.
pub fn batch(values: &[f32], cols: usize, device: &Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(values, (values.len() / cols, cols), device)?)
}
