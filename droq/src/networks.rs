//! The policy and the critics: construction (PyTorch's default init, from a seeded generator) and forward
//! passes. Weights are candle `Var`s; a network is a list of them in a fixed order, which is also the
//! order the optimiser and the checkpoint use.

use crate::dropout_layer_norm::DropoutLayerNorm;
use crate::ensemble_linear::EnsembleLinear;
use crate::fused_linear::FusedLinear;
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

/// One linear layer for each member of an ensemble, stacked: W (members, in, out), b (members, out).
pub struct EnsembleLayer {
    pub weight: Var,
    pub bias: Var,
}

/// A LayerNorm's learned scale (init 1) and shift (init 0) for each member, (members, units).
pub struct EnsembleNorm {
    pub scale: Var,
    pub shift: Var,
}

/// Units from which an ensemble layer splits its members over two threads (measured: below it, handing
/// work to a thread costs more than it saves).
const PARALLEL_ENSEMBLE_MIN_UNITS: usize = 128;

/// The critic ensemble: `members` independent Q(obs, action) nets on the concatenation of their inputs,
/// each [Dense -> Dropout -> LayerNorm -> ReLU] x 2 -> Dense, computed together (one op per layer for all
/// members, see `ensemble_linear` and `dropout_layer_norm`). Dropout is on in every pass, as in DroQ's and
/// RL-X's code: targets and the policy loss see dropped-out critics too.
pub struct CriticEnsemble {
    pub layers: Vec<EnsembleLayer>,
    pub norms: Vec<EnsembleNorm>,
    dropout_rate: f64,
    parallel: bool,
}

/// A layer's weights as the forward pass uses them: tracked, or cut from the graph.
type LayerWeights = (Tensor, Tensor);

impl CriticEnsemble {
    /// Each member's linear layers initialised as its own PyTorch-default MLP, member after member.
    pub fn new(
        members: usize,
        (obs_dim, action_dim, hidden): (usize, usize, usize),
        dropout_rate: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<CriticEnsemble> {
        let sizes = [obs_dim + action_dim, hidden, hidden, 1];
        let nets =
            (0..members).map(|_| Mlp::new(&sizes, rng, device)).collect::<Result<Vec<_>>>()?;
        let stack = |pick: &dyn Fn(&Linear) -> &Var, l: usize| -> Result<Var> {
            let parts: Vec<&Tensor> = nets.iter().map(|n| pick(&n.layers[l]).as_tensor()).collect();
            Ok(Var::from_tensor(&Tensor::stack(&parts, 0)?)?)
        };
        let layers = (0..sizes.len() - 1)
            .map(|l| {
                Ok(EnsembleLayer {
                    weight: stack(&|layer| &layer.weight, l)?,
                    bias: stack(&|layer| &layer.bias, l)?,
                })
            })
            .collect::<Result<_>>()?;
        let norms = (0..2)
            .map(|_| {
                Ok(EnsembleNorm {
                    scale: Var::ones((members, hidden), DType::F32, device)?,
                    shift: Var::zeros((members, hidden), DType::F32, device)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(CriticEnsemble {
            layers,
            norms,
            dropout_rate,
            parallel: hidden >= PARALLEL_ENSEMBLE_MIN_UNITS,
        })
    }

    pub fn members(&self) -> usize {
        self.layers[0].weight.dim(0).expect("stacked weights")
    }

    fn run(
        &self,
        (layers, norms): (&[LayerWeights], &[LayerWeights]),
        obs: &Tensor,
        action: &Tensor,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor> {
        let mut h = Tensor::cat(&[obs, action], D::Minus1)?;
        for (i, (weight, bias)) in layers.iter().enumerate() {
            let linear = EnsembleLinear { parallel: self.parallel };
            h = h.apply_op3(weight, bias, linear)?;
            if let Some((scale, shift)) = norms.get(i) {
                let tail = DropoutLayerNorm::sample(h.elem_count(), self.dropout_rate, rng);
                h = h.apply_op3(scale, shift, tail)?;
            }
        }
        Ok(h.squeeze(D::Minus1)?)
    }

    fn weights(&self, frozen: bool) -> (Vec<LayerWeights>, Vec<LayerWeights>) {
        let pick = |w: &Var, b: &Var| {
            let (w, b) = (w.as_tensor(), b.as_tensor());
            if frozen {
                (w.detach(), b.detach())
            } else {
                (w.clone(), b.clone())
            }
        };
        (
            self.layers.iter().map(|l| pick(&l.weight, &l.bias)).collect(),
            self.norms.iter().map(|n| pick(&n.scale, &n.shift)).collect(),
        )
    }

    /// Every member's Q values, (members, batch), with fresh dropout masks.
    pub fn forward(&self, obs: &Tensor, action: &Tensor, rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let (layers, norms) = self.weights(false);
        self.run((&layers, &norms), obs, action, rng)
    }

    /// Q values whose gradient reaches the action but not the critics' weights (for the policy loss).
    pub fn forward_frozen(
        &self,
        obs: &Tensor,
        action: &Tensor,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor> {
        let (layers, norms) = self.weights(true);
        self.run((&layers, &norms), obs, action, rng)
    }

    /// The Q values of the chosen members only, (chosen, batch), without gradients (for targets).
    pub fn forward_members(
        &self,
        obs: &Tensor,
        action: &Tensor,
        chosen: &[u32],
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor> {
        let index = Tensor::from_slice(chosen, chosen.len(), obs.device())?;
        let select = |pairs: Vec<LayerWeights>| {
            pairs
                .into_iter()
                .map(|(a, b)| Ok((a.index_select(&index, 0)?, b.index_select(&index, 0)?)))
                .collect::<Result<Vec<_>>>()
        };
        let (layers, norms) = self.weights(true);
        let (layers, norms) = (select(layers)?, select(norms)?);
        self.run((&layers, &norms), obs, action, rng)
    }

    /// Linear layers' weight and bias in order, then each LayerNorm's scale and shift.
    pub fn vars(&self) -> Vec<Var> {
        let linear = self.layers.iter().flat_map(|l| [&l.weight, &l.bias]);
        let norms = self.norms.iter().flat_map(|n| [&n.scale, &n.shift]);
        linear.chain(norms).cloned().collect()
    }

    /// A copy whose weights are separate variables (the target critics).
    pub fn duplicate(&self) -> Result<CriticEnsemble> {
        let copy = |v: &Var| -> Result<Var> { Ok(Var::from_tensor(&v.as_tensor().copy()?)?) };
        Ok(CriticEnsemble {
            layers: self
                .layers
                .iter()
                .map(|l| Ok(EnsembleLayer { weight: copy(&l.weight)?, bias: copy(&l.bias)? }))
                .collect::<Result<_>>()?,
            norms: self
                .norms
                .iter()
                .map(|n| Ok(EnsembleNorm { scale: copy(&n.scale)?, shift: copy(&n.shift)? }))
                .collect::<Result<_>>()?,
            dropout_rate: self.dropout_rate,
            parallel: self.parallel,
        })
    }
}

/// Makes an (rows, cols) f32 tensor from a flat slice.
pub fn batch(values: &[f32], cols: usize, device: &Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(values, (values.len() / cols, cols), device)?)
}
