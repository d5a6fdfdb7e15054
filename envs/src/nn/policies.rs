//! The policies several algorithms share, so each is written (and tested) once:
//!
//! - [`SquashedGaussianPolicy`] and [`Temperature`]: SAC's tanh-squashed Gaussian and its learned entropy
//!   coefficient, used as they are by SAC, TQC, REDQ, DroQ and AQE (the algorithms differ in their critics).
//! - [`StochasticPolicy`] and [`ValueCritic`]: the on-policy actor and critic of RL-X's PPO and ESPO, a
//!   Gaussian with a state-independent log standard deviation or a categorical policy, each with its own
//!   network (RL-X's PPO shares nothing between the two).

use super::{
    batch, standard_normal, Activation, Adam, Ensemble, Linear, Mlp, Torso, HALF_LOG_TWO_PI,
};
use crate::checkpoint::{numbered, Checkpointed};
use crate::ObservationIndices;
use anyhow::Result;
use candle_core::{Device, Tensor, Var, D};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// SAC's policy: a ReLU trunk, then a mean head and a log-std head; actions are tanh(mean + std noise).
/// The whole network is one op ([`Ensemble`] of one member): the trunk's two hidden layers, then one output
/// layer whose first `action_dim` columns are the mean head and the rest the log-std head (two heads on the
/// same features are one layer of twice the width).
pub struct SquashedGaussianPolicy {
    pub net: Ensemble,
    pub log_std_min: f64,
    pub log_std_max: f64,
    action_dim: usize,
    /// The observation values the policy takes (all by default).
    pub input: super::InputColumns,
}

/// A batch of actions drawn by a [`SquashedGaussianPolicy`].
pub struct SquashedSample {
    /// tanh-squashed actions in [-1, 1], (batch, action_dim).
    pub action: Tensor,
    /// log pi(action | obs) with the tanh correction, (batch,).
    pub log_prob: Tensor,
}

impl SquashedGaussianPolicy {
    /// Two hidden layers of `hidden` units, PyTorch's default init (trunk, then the mean and log-std heads),
    /// on the `obs_dim` observation values `input` selects (see [`super::InputColumns::policy`]).
    pub fn new(
        (obs_dim, input): (usize, super::InputColumns),
        action_dim: usize,
        hidden: usize,
        (log_std_min, log_std_max): (f64, f64),
        rng: &mut ChaCha8Rng,
    ) -> Result<SquashedGaussianPolicy> {
        if log_std_min >= log_std_max {
            anyhow::bail!(
                "--log-std-min ({log_std_min}) must be below --log-std-max ({log_std_max})"
            );
        }
        // PyTorch's default init of the trunk, then the mean head, then the log-std head (SB3's order).
        let trunk = Mlp::pytorch_default(&[obs_dim, hidden, hidden], Activation::Relu, rng)?;
        let mean = Linear::pytorch_default(hidden, action_dim, rng)?;
        let log_std = Linear::pytorch_default(hidden, action_dim, rng)?;
        let mut parts = Vec::new();
        for layer in &trunk.layers {
            parts.extend([layer.weight.flatten_all()?, layer.bias.flatten_all()?]);
        }
        // Weights are (in, out): the heads side by side are (hidden, 2 action_dim).
        let heads = Tensor::cat(&[mean.weight.as_tensor(), log_std.weight.as_tensor()], 1)?;
        let head_biases = Tensor::cat(&[mean.bias.as_tensor(), log_std.bias.as_tensor()], 0)?;
        parts.extend([heads.flatten_all()?, head_biases]);
        let sizes = [obs_dim, hidden, hidden, 2 * action_dim];
        Ok(SquashedGaussianPolicy {
            net: Ensemble::from_members(&sizes, &[Tensor::cat(&parts, 0)?])?,
            log_std_min,
            log_std_max,
            action_dim,
            input,
        })
    }

    /// Mean and clipped log standard deviation of the Gaussian before the squash.
    fn gaussian(&self, obs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let out = self.net.forward(&self.input.select(obs)?)?.squeeze(0)?;
        let mean = out.narrow(D::Minus1, 0, self.action_dim)?;
        let log_std = out.narrow(D::Minus1, self.action_dim, self.action_dim)?;
        Ok((mean, log_std.clamp(self.log_std_min, self.log_std_max)?))
    }

    /// Standard normal noise for `rows` reparameterised samples, from the run's seeded generator.
    pub fn noise(&self, rows: usize, rng: &mut ChaCha8Rng) -> candle_core::Result<Tensor> {
        standard_normal(rows, self.action_dim, rng)
    }

    /// Reparameterised sample u = mean + std * noise, action = tanh(u), with
    /// log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - a_i^2 + 1e-6)] (SAC paper, appendix C).
    pub fn sample(&self, obs: &Tensor, noise: &Tensor) -> candle_core::Result<SquashedSample> {
        let (mean, log_std) = self.gaussian(obs)?;
        squashed_gaussian_sample(&mean, &log_std, noise)
    }

    /// A fresh sample for each row of `obs` (rows, obs_dim): noise drawn here, from `rng`.
    pub fn sample_fresh(
        &self,
        obs: &Tensor,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<SquashedSample> {
        self.sample(obs, &self.noise(obs.dim(0)?, rng)?)
    }

    /// Exploration: actions in [-1, 1] sampled for each row of the flat `observations`.
    pub fn act(
        &self,
        observations: &[f32],
        obs_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f32>> {
        let obs = batch(observations, obs_dim)?;
        Ok(self.sample_fresh(&obs, rng)?.action.flatten_all()?.to_vec1()?)
    }

    /// Evaluation: the deterministic action tanh(mean) for each row.
    pub fn act_deterministic(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        let obs = batch(observations, obs_dim)?;
        Ok(self.gaussian(&obs)?.0.apply_op1(super::Tanh)?.flatten_all()?.to_vec1()?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.net.vars()
    }
}

/// The reparameterised tanh-squashed Gaussian sample of [`SquashedGaussianPolicy::sample`] for given
/// `mean`, (clipped) `log_std` and standard normal `noise`, each (batch, action_dim): u = mean + std * noise,
/// action = tanh(u), log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - a_i^2 + 1e-6)]. tanh is
/// [`super::Tanh`], the vectorised one within 1e-6 of libm's (PPO's hidden layers use it too): candle's
/// calls libm's scalar `tanhf` per value, 14% of SAC's whole update at 64 units (BENCHMARKS.md).
pub fn squashed_gaussian_sample(
    mean: &Tensor,
    log_std: &Tensor,
    noise: &Tensor,
) -> candle_core::Result<SquashedSample> {
    let u = (mean + log_std.exp()?.mul(noise)?)?;
    let action = u.apply_op1(super::Tanh)?;
    // log N(u; mean, std) = -noise^2 / 2 - log std - log(2 pi) / 2
    let gaussian_log_prob = ((noise.sqr()? * -0.5)? - log_std)?.affine(1.0, -HALF_LOG_TWO_PI)?;
    // log(1 - a^2 + 1e-6), the tanh's change of variables (1e-6 keeps it finite at |a| = 1)
    let squash_correction = action.sqr()?.affine(-1.0, 1.0 + 1e-6)?.log()?;
    let log_prob = (gaussian_log_prob - squash_correction)?.sum(D::Minus1)?;
    Ok(SquashedSample { action, log_prob })
}

/// The entropy SAC's temperature steers towards: `auto` (-|A|, as SAC's authors tune it) or a fixed value.
/// Written in config.json as the command line takes it (`"auto"` or a number); runs saved with the older
/// `"Auto"` / `{"Value": -1.0}` read back.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TargetEntropy {
    Auto,
    Value(f64),
}

impl serde::Serialize for TargetEntropy {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            TargetEntropy::Auto => serializer.serialize_str("auto"),
            TargetEntropy::Value(v) => serializer.serialize_f64(*v),
        }
    }
}

impl<'de> serde::Deserialize<'de> for TargetEntropy {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        match serde_json::Value::deserialize(deserializer)? {
            serde_json::Value::Number(n) => n
                .as_f64()
                .map(TargetEntropy::Value)
                .ok_or_else(|| D::Error::custom("a finite number")),
            serde_json::Value::String(text) if text.eq_ignore_ascii_case("auto") => {
                Ok(TargetEntropy::Auto)
            }
            serde_json::Value::Object(map) => match map.get("Value").and_then(|v| v.as_f64()) {
                Some(v) => Ok(TargetEntropy::Value(v)),
                None => Err(D::Error::custom("expected \"auto\" or a number")),
            },
            other => Err(D::Error::custom(format!("expected \"auto\" or a number, got {other}"))),
        }
    }
}

impl std::str::FromStr for TargetEntropy {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        match text {
            "auto" => Ok(TargetEntropy::Auto),
            number => match number.parse::<f64>() {
                Ok(value) if value.is_finite() => Ok(TargetEntropy::Value(value)),
                _ => Err(format!("expected `auto` or a number, got `{number}`")),
            },
        }
    }
}

impl std::fmt::Display for TargetEntropy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TargetEntropy::Auto => f.write_str("auto"),
            TargetEntropy::Value(v) => write!(f, "{v}"),
        }
    }
}

impl TargetEntropy {
    /// The target for `action_dim` action dimensions.
    pub fn resolve(self, action_dim: usize) -> f64 {
        match self {
            TargetEntropy::Auto => -(action_dim as f64),
            TargetEntropy::Value(v) => v,
        }
    }
}

/// SAC's learned temperature alpha (the entropy coefficient, section 5 of "Soft Actor-Critic Algorithms and
/// Applications"), tuned so the policy's entropy tracks `target_entropy`.
pub struct Temperature {
    /// log(alpha): learned in log space so alpha = exp(log_alpha) stays positive. Starts at 0 (alpha 1),
    /// as in RL-X.
    pub log_alpha: Var,
    pub optimizer: Adam,
    pub target_entropy: f64,
}

/// What one temperature step logs.
pub struct TemperatureStep {
    /// `loss/entropy_loss`
    pub loss: f64,
    /// `entropy/entropy`: -log pi of the policy's actions, the entropy estimate alpha steers.
    pub entropy: f64,
    /// `gradients/entropy_grad_norm`
    pub grad_norm: f64,
}

impl Temperature {
    pub fn new(target_entropy: f64, learning_rate: f64) -> candle_core::Result<Temperature> {
        let log_alpha =
            Var::from_tensor(&Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu)?)?;
        Ok(Temperature {
            optimizer: Adam::new(vec![log_alpha.clone()], learning_rate),
            log_alpha,
            target_entropy,
        })
    }

    /// alpha = exp(log_alpha).
    pub fn alpha(&self) -> candle_core::Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.squeeze(0)?.to_scalar::<f32>()? as f64)
    }

    /// One step on alpha (-log pi - target entropy) for the `log_prob` of fresh policy actions: the loss
    /// raises alpha while the entropy is below its target and lowers it above.
    pub fn update(&mut self, log_prob: &Tensor) -> Result<TemperatureStep> {
        let log_prob = log_prob.detach();
        let entropy_gap = log_prob.neg()?.affine(1.0, -self.target_entropy)?;
        let loss = self.log_alpha.as_tensor().exp()?.broadcast_mul(&entropy_gap)?.mean_all()?;
        let grad_norm = self.optimizer.minimize(&loss)?;
        Ok(TemperatureStep {
            loss: loss.to_scalar::<f32>()? as f64,
            entropy: -(log_prob.mean_all()?.to_scalar::<f32>()? as f64),
            grad_norm,
        })
    }
}

/// What one update of a SAC-family algorithm logs, under RL-X's names: the critic's loss and gradient norm
/// (means over the round's critic steps where there are several), the policy's loss, the Q value its loss
/// maximises (RL-X's `q_value/q_value`: the mean over the batch of the critics' minimum or mean, as the
/// algorithm's policy loss takes it, at fresh policy actions) and gradient norm, alpha before the step, and
/// the temperature step.
pub fn sac_metrics(
    (q_loss, critic_grad_norm): (f64, f64),
    (policy_loss, policy_q, policy_grad_norm): (f64, f64, f64),
    alpha: f64,
    entropy: &TemperatureStep,
) -> [(&'static str, f64); 9] {
    [
        ("loss/q_loss", q_loss),
        ("loss/policy_loss", policy_loss),
        ("loss/entropy_loss", entropy.loss),
        ("entropy/entropy", entropy.entropy),
        ("entropy/alpha", alpha),
        ("q_value/q_value", policy_q),
        ("gradients/policy_grad_norm", policy_grad_norm),
        ("gradients/critic_grad_norm", critic_grad_norm),
        ("gradients/entropy_grad_norm", entropy.grad_norm),
    ]
}

/// The sums over an update round's critic steps (REDQ, DroQ and AQE take several per policy step), for
/// their means in [`sac_metrics`].
#[derive(Clone, Copy, Debug, Default)]
pub struct CriticSteps {
    q_loss: f64,
    grad_norm: f64,
    steps: u64,
}

impl CriticSteps {
    /// Adds one critic step's loss and gradient norm.
    pub fn add(&mut self, q_loss: &Tensor, grad_norm: f64) -> candle_core::Result<()> {
        self.q_loss += f64::from(q_loss.to_scalar::<f32>()?);
        self.grad_norm += grad_norm;
        self.steps += 1;
        Ok(())
    }

    /// The means (loss, gradient norm).
    pub fn means(&self) -> (f64, f64) {
        let steps = self.steps.max(1) as f64;
        (self.q_loss / steps, self.grad_norm / steps)
    }
}

/// The action distribution a [`StochasticPolicy`]'s network parameterises.
pub enum PolicyHead {
    /// Diagonal Gaussian with a state-independent, learned log standard deviation.
    Gaussian { log_std: Var },
    /// Categorical over the network's outputs (logits).
    Categorical,
}

/// pi(a | s) of RL-X's PPO: a network whose outputs are the Gaussian's mean or the categorical logits.
pub struct StochasticPolicy {
    pub net: Torso,
    pub head: PolicyHead,
    pub action_dim: usize,
    /// The observation values the policy takes (all by default).
    pub input: super::InputColumns,
}

/// Log-probabilities and entropies of a batch of actions under the current policy, in the graph.
pub struct Evaluation {
    /// (batch,)
    pub log_prob: Tensor,
    /// (batch,) for categorical policies, (1,) for Gaussian ones (the entropy does not depend on the state).
    pub entropy: Tensor,
}

/// Actions for one vector step, as a rollout stores them.
pub struct ActingSample {
    /// Raw Gaussian samples (before clipping to the action space), or action indices.
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
}

impl PolicyHead {
    /// A categorical head if `discrete`, else a Gaussian over `action_dim` dimensions whose standard
    /// deviation starts at `std_dev`.
    pub fn new(action_dim: usize, discrete: bool, std_dev: f64) -> candle_core::Result<PolicyHead> {
        Ok(match discrete {
            true => PolicyHead::Categorical,
            false => {
                let log_std = vec![std_dev.ln() as f32; action_dim];
                let log_std = Tensor::from_vec(log_std, action_dim, &Device::Cpu)?;
                PolicyHead::Gaussian { log_std: Var::from_tensor(&log_std)? }
            }
        })
    }

    /// The current standard deviations (Gaussian), or an empty vector.
    pub fn std_devs(&self) -> candle_core::Result<Vec<f32>> {
        match self {
            PolicyHead::Gaussian { log_std } => log_std.as_tensor().exp()?.to_vec1(),
            PolicyHead::Categorical => Ok(Vec::new()),
        }
    }

    /// The mean of the Gaussian's standard deviations (`policy/std_dev`), or `None` for a categorical head.
    pub fn mean_std_dev(&self) -> candle_core::Result<Option<f64>> {
        let stds = self.std_devs()?;
        Ok((!stds.is_empty())
            .then(|| stds.iter().map(|&s| f64::from(s)).sum::<f64>() / stds.len() as f64))
    }

    /// Samples one action per row of a network's flat `outputs` (means or logits, `action_dim` a row), with
    /// its log-probability.
    pub fn sample(
        &self,
        outputs: &[f32],
        action_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<ActingSample> {
        let rows = outputs.len() / action_dim;
        let (mut actions, mut log_probs) =
            (Vec::with_capacity(rows * action_dim), Vec::with_capacity(rows));
        match self {
            PolicyHead::Gaussian { .. } => {
                let stds = self.std_devs()?;
                for means in outputs.chunks_exact(action_dim) {
                    let mut log_prob = 0.0f64;
                    for (mean, std) in means.iter().zip(&stds) {
                        let z: f64 = rng.sample(StandardNormal);
                        actions.push(mean + std * z as f32);
                        log_prob += -0.5 * z * z - f64::from(*std).ln() - HALF_LOG_TWO_PI;
                    }
                    log_probs.push(log_prob as f32);
                }
            }
            PolicyHead::Categorical => {
                for logits in outputs.chunks_exact(action_dim) {
                    let probs = softmax(logits);
                    let u: f64 = rng.random();
                    let mut cumulative = 0.0;
                    // The last index takes any rounding remainder.
                    let index = probs
                        .iter()
                        .position(|p| {
                            cumulative += p;
                            u < cumulative
                        })
                        .unwrap_or(action_dim - 1);
                    actions.push(index as f32);
                    log_probs.push(probs[index].ln() as f32);
                }
            }
        }
        Ok(ActingSample { actions, log_probs })
    }

    /// The deterministic action for each row of `outputs`: the Gaussian's mean, or the most likely action.
    pub fn deterministic(&self, outputs: Vec<f32>, action_dim: usize) -> Vec<f32> {
        match self {
            PolicyHead::Gaussian { .. } => outputs,
            PolicyHead::Categorical => {
                outputs.chunks_exact(action_dim).map(|l| argmax(l) as f32).collect()
            }
        }
    }

    /// log pi(a|s) and the entropy, in the graph, of stored `actions` (raw Gaussian samples, or one-hot
    /// rows of the chosen discrete actions) under the network's `outputs` for their observations.
    pub fn evaluate(&self, outputs: &Tensor, actions: &Tensor) -> candle_core::Result<Evaluation> {
        match self {
            PolicyHead::Gaussian { log_std } => {
                let log_std = log_std.as_tensor();
                let z = actions.sub(outputs)?.broadcast_div(&log_std.exp()?)?;
                // log N(a; mean, std) = -z^2 / 2 - log std - log(2 pi) / 2, summed over dimensions.
                let log_prob = ((z.sqr()? * -0.5)?.broadcast_sub(log_std)? - HALF_LOG_TWO_PI)?
                    .sum(D::Minus1)?;
                let entropy = (log_std + (0.5 + HALF_LOG_TWO_PI))?.sum_keepdim(0)?;
                Ok(Evaluation { log_prob, entropy })
            }
            PolicyHead::Categorical => {
                // log-softmax with the maximum subtracted (outside the graph) for stability.
                let max = outputs.max_keepdim(D::Minus1)?.detach();
                let shifted = outputs.broadcast_sub(&max)?;
                let log_sum = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
                let log_probs = shifted.broadcast_sub(&log_sum)?;
                let log_prob = (&log_probs * actions)?.sum(D::Minus1)?;
                let entropy = (log_probs.exp()? * &log_probs)?.sum(D::Minus1)?.neg()?;
                Ok(Evaluation { log_prob, entropy })
            }
        }
    }

    /// The learned log standard deviation (Gaussian), the head's only variable.
    pub fn vars(&self) -> Vec<Var> {
        match self {
            PolicyHead::Gaussian { log_std } => vec![log_std.clone()],
            PolicyHead::Categorical => Vec::new(),
        }
    }
}

impl StochasticPolicy {
    /// A categorical policy over `action_dim` actions if `discrete`, else a Gaussian over `action_dim`
    /// dimensions with standard deviation `std_dev` at the start. `image`: (channels, height, width) of image
    /// observations, which get the Nature CNN.
    pub fn new(
        (obs_dim, image): (usize, Option<[usize; 3]>),
        (action_dim, discrete): (usize, bool),
        hidden: usize,
        std_dev: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<StochasticPolicy> {
        // Output gain 0.01: the first actions are near the mean (or uniform), whatever the observation.
        let net = Torso::orthogonal(obs_dim, image, hidden, action_dim, 0.01, rng)?;
        let head = PolicyHead::new(action_dim, discrete, std_dev)?;
        Ok(StochasticPolicy { net, head, action_dim, input: super::InputColumns::default() })
    }

    pub fn is_discrete(&self) -> bool {
        matches!(self.head, PolicyHead::Categorical)
    }

    /// The network's outputs (means or logits) outside the graph, as a flat row-major vector.
    pub fn outputs(&self, obs: &Tensor) -> candle_core::Result<Vec<f32>> {
        self.net.apply(&self.input.select(obs)?, true)?.flatten_all()?.to_vec1()
    }

    /// The current standard deviations (Gaussian), or an empty vector.
    pub fn std_devs(&self) -> candle_core::Result<Vec<f32>> {
        self.head.std_devs()
    }

    /// Samples one action per row of the flat `observations`, with its log-probability.
    pub fn act(
        &self,
        observations: &[f32],
        obs_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<ActingSample> {
        self.act_on(&batch(observations, obs_dim)?, rng)
    }

    /// [`Self::act`] for observations already in a (rows, obs_dim) tensor.
    pub fn act_on(&self, obs: &Tensor, rng: &mut ChaCha8Rng) -> Result<ActingSample> {
        let outputs = self.outputs(obs)?;
        self.head.sample(&outputs, self.action_dim, rng)
    }

    /// The deterministic action for each row: the Gaussian's mean, or the most likely discrete action.
    pub fn act_deterministic(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        let outputs = self.outputs(&batch(observations, obs_dim)?)?;
        Ok(self.head.deterministic(outputs, self.action_dim))
    }

    /// log pi(a|s) and the entropy for stored `actions` (raw Gaussian samples, or one-hot rows of the
    /// chosen discrete actions), in the graph.
    pub fn evaluate(&self, obs: &Tensor, actions: &Tensor) -> candle_core::Result<Evaluation> {
        let outputs = self.net.apply(&self.input.select(obs)?, false)?;
        self.head.evaluate(&outputs, actions)
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.net.vars();
        vars.extend(self.head.vars());
        vars
    }
}

fn softmax(logits: &[f32]) -> Vec<f64> {
    let max = logits.iter().fold(f32::NEG_INFINITY, |m, &l| m.max(l));
    let exps: Vec<f64> = logits.iter().map(|&l| f64::from(l - max).exp()).collect();
    let sum: f64 = exps.iter().sum();
    exps.into_iter().map(|e| e / sum).collect()
}

fn argmax(values: &[f32]) -> usize {
    values
        .iter()
        .enumerate()
        .fold(
            (0, f32::NEG_INFINITY),
            |(best, max), (i, &v)| {
                if v > max {
                    (i, v)
                } else {
                    (best, max)
                }
            },
        )
        .0
}

/// V(s): a network with one output, with its own torso.
pub struct ValueCritic {
    pub net: Torso,
    /// The observation values the critic takes (all by default).
    pub input: super::InputColumns,
}

impl ValueCritic {
    pub fn new(
        obs_dim: usize,
        image: Option<[usize; 3]>,
        hidden: usize,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<ValueCritic> {
        Ok(ValueCritic {
            net: Torso::orthogonal(obs_dim, image, hidden, 1, 1.0, rng)?,
            input: super::InputColumns::default(),
        })
    }

    /// Values in the graph, (batch,).
    pub fn forward(&self, obs: &Tensor) -> candle_core::Result<Tensor> {
        self.net.apply(&self.input.select(obs)?, false)?.squeeze(D::Minus1)
    }

    /// Values outside the graph, one per row of the flat `observations`.
    pub fn values(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        self.values_of(&batch(observations, obs_dim)?)
    }

    /// [`Self::values`] for observations already in a (rows, obs_dim) tensor.
    pub fn values_of(&self, obs: &Tensor) -> Result<Vec<f32>> {
        Ok(self.net.apply(&self.input.select(obs)?, true)?.flatten_all()?.to_vec1()?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.net.vars()
    }
}

/// One vector step of an on-policy rollout, as the policy and the critic chose it.
pub struct OnPolicyActions {
    /// Raw Gaussian samples (before clipping to the action space) or action indices, one row per copy.
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    /// The critic's values of the observations acted on.
    pub values: Vec<f32>,
}

/// The agent of RL-X's PPO and ESPO (their updates differ, their agents do not): a [`StochasticPolicy`] and
/// a [`ValueCritic`], each with its own Adam behind global-norm gradient clipping. Checkpoint names:
/// `policy.i`, `critic.i`; `policy_optimizer`, `critic_optimizer`.
pub struct ActorCritic {
    pub policy: StochasticPolicy,
    pub critic: ValueCritic,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    obs_dim: usize,
}

impl ActorCritic {
    /// `discrete`: a categorical policy over `action_dim` actions, else a Gaussian (starting at `std_dev`).
    /// `image`: (channels, height, width) of image observations, which get the Nature CNN. `indices`: the
    /// values of flat observations the policy and the critic see (all by default).
    pub fn new(
        (obs_dim, image, indices): (usize, Option<[usize; 3]>, &ObservationIndices),
        (action_dim, discrete): (usize, bool),
        (hidden, std_dev): (usize, f64),
        (learning_rate, max_grad_norm): (f64, f64),
        rng: &mut ChaCha8Rng,
    ) -> Result<ActorCritic> {
        if image.is_some() && indices.any() {
            anyhow::bail!(
                "observation indices select values of flat observations; this env's are images"
            );
        }
        let policy_input = (indices.policy_dim(obs_dim), image);
        let policy =
            StochasticPolicy::new(policy_input, (action_dim, discrete), hidden, std_dev, rng)?;
        let policy = StochasticPolicy {
            input: super::InputColumns::new(indices.policy.as_deref())?,
            ..policy
        };
        let critic = ValueCritic::new(indices.critic_dim(obs_dim), image, hidden, rng)?;
        let critic =
            ValueCritic { input: super::InputColumns::new(indices.critic.as_deref())?, ..critic };
        Ok(ActorCritic {
            policy_optimizer: Adam::new(policy.vars(), learning_rate)
                .with_max_grad_norm(max_grad_norm),
            critic_optimizer: Adam::new(critic.vars(), learning_rate)
                .with_max_grad_norm(max_grad_norm),
            policy,
            critic,
            obs_dim,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.policy_optimizer.learning_rate = learning_rate;
        self.critic_optimizer.learning_rate = learning_rate;
    }

    /// Samples one action per row of `observations` (one forward pass for all copies), with its
    /// log-probability and the critic's value.
    pub fn act(&self, observations: &[f32], rng: &mut ChaCha8Rng) -> Result<OnPolicyActions> {
        // One copy of the observations for both networks (8 Atari frames are 0.9 MB). Two CNN passes (tens
        // of millions of multiply-adds each) run side by side on the update's two threads; an MLP's pass is
        // shorter than handing it to another thread.
        let obs = batch(observations, self.obs_dim)?;
        let (sample, values) = match &self.policy.net {
            Torso::Cnn(_) => super::side_by_side(
                || self.policy.act_on(&obs, rng),
                || self.critic.values_of(&obs),
            ),
            Torso::Mlp(_) => (self.policy.act_on(&obs, rng), self.critic.values_of(&obs)),
        };
        let (sample, values) = (sample?, values?);
        Ok(OnPolicyActions { actions: sample.actions, log_probs: sample.log_probs, values })
    }

    /// The deterministic action for each row: the Gaussian's mean, or the most likely discrete action.
    pub fn act_deterministic(&self, observations: &[f32]) -> Result<Vec<f32>> {
        self.policy.act_deterministic(observations, self.obs_dim)
    }

    pub fn values(&self, observations: &[f32]) -> Result<Vec<f32>> {
        self.critic.values(observations, self.obs_dim)
    }

    /// The policy's mean standard deviation (Gaussian policies), for `policy/std_dev`.
    pub fn mean_std_dev(&self) -> candle_core::Result<Option<f64>> {
        self.policy.head.mean_std_dev()
    }
}

impl Checkpointed for ActorCritic {
    fn variables(&self) -> Vec<(String, Var)> {
        let mut vars = numbered("policy", self.policy.vars());
        vars.extend(numbered("critic", self.critic.vars()));
        vars
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            ("policy_optimizer", &mut self.policy_optimizer),
            ("critic_optimizer", &mut self.critic_optimizer),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The one-op SAC policy is the network it stands for: a PyTorch-default trunk, mean head and log-std
    /// head drawn in that order from the same generator give the same mean, clipped log-std and gradients
    /// (checked against candle's own ops on separate layers).
    #[test]
    fn the_squashed_gaussian_network_is_trunk_then_two_heads() {
        let (obs_dim, action_dim, hidden, rows) = (5, 3, 8, 4);
        let policy = SquashedGaussianPolicy::new(
            (obs_dim, crate::nn::InputColumns::new(None).unwrap()),
            action_dim,
            hidden,
            (-5.0, 2.0),
            &mut ChaCha8Rng::seed_from_u64(7),
        )
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let trunk =
            Mlp::pytorch_default(&[obs_dim, hidden, hidden], Activation::Relu, &mut rng).unwrap();
        let mean_head = Linear::pytorch_default(hidden, action_dim, &mut rng).unwrap();
        let log_std_head = Linear::pytorch_default(hidden, action_dim, &mut rng).unwrap();
        let obs = batch(&crate::nn::testing::values(rows * obs_dim, 2.0), obs_dim).unwrap();
        let features = trunk.forward(&obs).unwrap().relu().unwrap();
        let expected_mean = features.matmul(mean_head.weight.as_tensor()).unwrap();
        let expected_mean = expected_mean.broadcast_add(mean_head.bias.as_tensor()).unwrap();
        let expected_log_std = features.matmul(log_std_head.weight.as_tensor()).unwrap();
        let expected_log_std = expected_log_std
            .broadcast_add(log_std_head.bias.as_tensor())
            .unwrap()
            .clamp(-5.0, 2.0)
            .unwrap();
        let (mean, log_std) = policy.gaussian(&obs).unwrap();
        let close = |a: &Tensor, b: &Tensor| crate::nn::testing::close(a, b, 1e-5);
        assert!(close(&mean, &expected_mean), "mean");
        assert!(close(&log_std, &expected_log_std), "log std");
        // A loss on both heads: the first layer's weight gradient agrees.
        let loss = |m: &Tensor, l: &Tensor| {
            (m.sum_all().unwrap() + (l * 0.5).unwrap().sum_all().unwrap()).unwrap()
        };
        let grads = loss(&mean, &log_std).backward().unwrap();
        let expected = loss(&expected_mean, &expected_log_std).backward().unwrap();
        let first_layer = trunk.layers[0].weight.as_tensor();
        let expected_dw = expected.get(first_layer).unwrap().flatten_all().unwrap();
        let dw = grads.get(policy.net.params.as_tensor()).unwrap();
        let dw = dw.flatten_all().unwrap().narrow(0, 0, obs_dim * hidden).unwrap();
        assert!(close(&dw, &expected_dw), "first layer's weight gradient");
    }

    /// The Gaussian log-probability and entropy match the closed forms at a hand-checked point.
    #[test]
    fn gaussian_log_prob_and_entropy() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let policy = StochasticPolicy::new((2, None), (1, false), 4, 0.5, &mut rng).unwrap();
        let obs = batch(&[0.3, -0.2], 2).unwrap();
        let mean = policy.outputs(&obs).unwrap()[0] as f64;
        let action = mean + 0.5; // one standard deviation away
        let eval = policy.evaluate(&obs, &batch(&[action as f32], 1).unwrap()).unwrap();
        let log_prob = eval.log_prob.to_vec1::<f32>().unwrap()[0] as f64;
        let expected = -0.5 - 0.5f64.ln() - HALF_LOG_TWO_PI;
        assert!((log_prob - expected).abs() < 1e-5, "{log_prob} vs {expected}");
        let entropy = eval.entropy.to_vec1::<f32>().unwrap()[0] as f64;
        assert!((entropy - (0.5 + HALF_LOG_TWO_PI + 0.5f64.ln())).abs() < 1e-5);
    }

    /// The categorical log-probabilities are normalised and the entropy of the near-uniform initial policy
    /// is close to log(n); sampled actions are valid indices with their log-probability.
    #[test]
    fn categorical_log_probs_sum_to_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let policy = StochasticPolicy::new((3, None), (4, true), 8, 1.0, &mut rng).unwrap();
        let obs = batch(&[0.1, 0.2, -0.3], 3).unwrap();
        let mut total = 0.0;
        for a in 0..4 {
            let mut one_hot = [0.0f32; 4];
            one_hot[a] = 1.0;
            let eval = policy.evaluate(&obs, &batch(&one_hot, 4).unwrap()).unwrap();
            total += (eval.log_prob.to_vec1::<f32>().unwrap()[0] as f64).exp();
            let entropy = eval.entropy.to_vec1::<f32>().unwrap()[0] as f64;
            assert!((entropy - 4f64.ln()).abs() < 1e-3, "{entropy}");
        }
        assert!((total - 1.0).abs() < 1e-5, "{total}");
        let sample = policy.act(&[0.1, 0.2, -0.3], 3, &mut rng).unwrap();
        assert!(
            sample.actions[0] >= 0.0 && sample.actions[0] < 4.0 && sample.actions[0].fract() == 0.0
        );
        assert!((f64::from(sample.log_probs[0]).exp() - 0.25).abs() < 0.01);
    }

    /// SAC's log-probability: for noise 0 and a known mean and std, log pi(tanh(mean)) equals
    /// log N(mean; mean, std) - log(1 - tanh(mean)^2 + 1e-6) computed by hand.
    #[test]
    fn squashed_gaussian_log_prob_by_hand() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let policy =
            SquashedGaussianPolicy::new((3, Default::default()), 2, 8, (-20.0, 2.0), &mut rng)
                .unwrap();
        let obs = batch(&[0.5, -0.1, 0.2], 3).unwrap();
        let (mean, log_std) = policy.gaussian(&obs).unwrap();
        let (mean, log_std): (Vec<f32>, Vec<f32>) = (
            mean.flatten_all().unwrap().to_vec1().unwrap(),
            log_std.flatten_all().unwrap().to_vec1().unwrap(),
        );
        let sample = policy
            .sample(&obs, &Tensor::zeros((1, 2), candle_core::DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let expected: f64 = (0..2)
            .map(|i| {
                let a = f64::from(mean[i]).tanh();
                -f64::from(log_std[i]) - HALF_LOG_TWO_PI - (1.0 - a * a + 1e-6).ln()
            })
            .sum();
        let log_prob = f64::from(sample.log_prob.to_vec1::<f32>().unwrap()[0]);
        assert!((log_prob - expected).abs() < 1e-5, "{log_prob} vs {expected}");
        let actions: Vec<f32> = sample.action.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(actions, policy.act_deterministic(&[0.5, -0.1, 0.2], 3).unwrap());
    }

    /// config.json writes the target entropy as the command line takes it, and reads the older forms too.
    #[test]
    fn target_entropy_reads_and_writes_as_typed() {
        assert_eq!(serde_json::to_value(TargetEntropy::Auto).unwrap(), serde_json::json!("auto"));
        assert_eq!(
            serde_json::to_value(TargetEntropy::Value(-1.0)).unwrap(),
            serde_json::json!(-1.0)
        );
        for (text, expected) in [
            ("\"auto\"", TargetEntropy::Auto),
            ("\"Auto\"", TargetEntropy::Auto),
            ("-1.5", TargetEntropy::Value(-1.5)),
            ("{\"Value\": -1.0}", TargetEntropy::Value(-1.0)),
        ] {
            assert_eq!(serde_json::from_str::<TargetEntropy>(text).unwrap(), expected, "{text}");
        }
        assert!(
            "inf".parse::<TargetEntropy>().is_err() && "lots".parse::<TargetEntropy>().is_err()
        );
    }

    /// The temperature's loss is alpha (-log pi - target): at alpha 1 with entropy below the target, a step
    /// raises alpha.
    #[test]
    fn temperature_rises_while_entropy_is_below_target() {
        let mut temperature = Temperature::new(-1.0, 0.1).unwrap();
        let log_prob = Tensor::new(&[2.0f32, 4.0], &Device::Cpu).unwrap(); // entropy -3 < -1
        let step = temperature.update(&log_prob).unwrap();
        assert!(
            (step.entropy + 3.0).abs() < 1e-6 && (step.loss + 2.0).abs() < 1e-6,
            "{}",
            step.loss
        );
        assert!(temperature.alpha().unwrap() > 1.0);
    }
}
