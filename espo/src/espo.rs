//! The ESPO agent: PPO's sampling and networks, with the clipped surrogate replaced by the plain one and an
//! early stop on how far the policy moved (Sun et al. 2022, "You May Not Need Ratio Clipping in PPO"), as
//! RL-X does it.

use crate::config::{DeltaCalcOperator, Hyperparameters};
use crate::networks::{batch, Critic, Policy, PolicyHead};
use crate::optimizer::Adam;
use crate::rollout_buffer::RolloutBuffer;
use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

pub struct Agent {
    pub policy: Policy,
    pub critic: Critic,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    device: Device,
}

/// Actions for one vector step, and what the rollout stores about them.
pub struct Acting {
    /// What the buffer stores: raw Gaussian samples (before clipping), or action indices.
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
}

/// What the update logs: the losses, KL and gradient norms of the last step (RL-X's choice), the steps
/// taken.
#[derive(Default)]
pub struct UpdateMetrics {
    pub policy_gradient_loss: f64,
    pub critic_loss: f64,
    pub entropy_loss: f64,
    pub approx_kl: f64,
    /// The stopping statistic of the last step: mean (or median) of |ratio - 1|.
    pub ratio_delta: f64,
    pub policy_grad_norm: f64,
    pub critic_grad_norm: f64,
    pub nr_updates: u64,
}

impl Agent {
    /// `discrete`: a categorical policy over `action_dim` actions; otherwise a Gaussian.
    pub fn new(
        hp: &Hyperparameters,
        obs_dim: usize,
        action_dim: usize,
        discrete: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let device = Device::Cpu;
        let hidden = hp.nr_hidden_units as usize;
        let policy = Policy::new(obs_dim, action_dim, discrete, hidden, hp.std_dev, rng, &device)?;
        let critic = Critic::new(obs_dim, hidden, rng, &device)?;
        Ok(Agent {
            policy_optimizer: Adam::new(policy.vars(), hp.learning_rate),
            critic_optimizer: Adam::new(critic.vars(), hp.learning_rate),
            policy,
            critic,
            device,
        })
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.policy_optimizer.learning_rate = learning_rate;
        self.critic_optimizer.learning_rate = learning_rate;
    }

    /// Samples one action per row of `observations` (one forward pass for all copies), with its
    /// log-probability and the critic's value.
    pub fn act(
        &self,
        observations: &[f32],
        obs_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Acting> {
        let obs = batch(observations, obs_dim, &self.device)?;
        let outputs = self.policy.outputs(&obs)?;
        let values = self.critic.values(&obs)?;
        let dim = self.policy.action_dim;
        let rows = observations.len() / obs_dim;
        let (actions, log_probs) = match &self.policy.head {
            PolicyHead::Gaussian { .. } => {
                let stds = self.policy.std_devs()?;
                let mut actions = Vec::with_capacity(rows * dim);
                let mut log_probs = Vec::with_capacity(rows);
                for means in outputs.chunks_exact(dim) {
                    let mut log_prob = 0.0f64;
                    for (mean, std) in means.iter().zip(&stds) {
                        let z: f64 = rng.sample(StandardNormal);
                        actions.push(mean + std * z as f32);
                        log_prob += -0.5 * z * z - f64::from(*std).ln() - 0.918_938_533_204_672_7;
                    }
                    log_probs.push(log_prob as f32);
                }
                (actions, log_probs)
            }
            PolicyHead::Categorical => {
                let mut actions = Vec::with_capacity(rows);
                let mut log_probs = Vec::with_capacity(rows);
                for logits in outputs.chunks_exact(dim) {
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
                        .unwrap_or(dim - 1);
                    actions.push(index as f32);
                    log_probs.push(probs[index].ln() as f32);
                }
                (actions, log_probs)
            }
        };
        Ok(Acting { actions, log_probs, values })
    }

    /// The deterministic action for each row: the Gaussian's mean, or the most likely discrete action.
    pub fn act_deterministic(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        let obs = batch(observations, obs_dim, &self.device)?;
        let outputs = self.policy.outputs(&obs)?;
        Ok(match &self.policy.head {
            PolicyHead::Gaussian { .. } => outputs,
            PolicyHead::Categorical => outputs
                .chunks_exact(self.policy.action_dim)
                .map(|logits| argmax(logits) as f32)
                .collect(),
        })
    }

    pub fn values(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        self.critic.values(&batch(observations, obs_dim, &self.device)?)
    }

    /// Up to `max_epochs` gradient steps, each on a fresh minibatch drawn without replacement from the
    /// rollout, with the unclipped surrogate -A ratio; stops after the step whose minibatch's |ratio - 1|
    /// (mean or median, before the step) exceeds `max_ratio_delta`.
    pub fn update(
        &mut self,
        buffer: &RolloutBuffer,
        hp: &Hyperparameters,
        rng: &mut ChaCha8Rng,
    ) -> Result<UpdateMetrics> {
        let total = buffer.len * buffer.nr_envs;
        // main checks that a minibatch fits in the rollout.
        let minibatch = (hp.minibatch_size as usize).min(total);
        let (obs_dim, width) = (buffer.obs_dim, buffer.action_width);
        let discrete = matches!(self.policy.head, PolicyHead::Categorical);
        let action_cols = if discrete { self.policy.action_dim } else { width };
        let mut metrics = UpdateMetrics::default();
        let (mut obs, mut actions, mut old_log_probs, mut advantages, mut returns) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..hp.max_epochs {
            let indices = rand::seq::index::sample(rng, total, minibatch);
            obs.clear();
            actions.clear();
            old_log_probs.clear();
            advantages.clear();
            returns.clear();
            for k in indices.iter() {
                obs.extend_from_slice(&buffer.observations[k * obs_dim..(k + 1) * obs_dim]);
                if discrete {
                    // The chosen action's one-hot row, written in place.
                    let row = actions.len();
                    actions.resize(row + action_cols, 0.0);
                    actions[row + buffer.actions[k] as usize] = 1.0;
                } else {
                    actions.extend_from_slice(&buffer.actions[k * width..(k + 1) * width]);
                }
                old_log_probs.push(buffer.log_probs[k]);
                advantages.push(buffer.advantages[k]);
                returns.push(buffer.returns[k]);
            }
            normalize(&mut advantages);
            let obs_t = batch(&obs, obs_dim, &self.device)?;
            let actions_t = batch(&actions, action_cols, &self.device)?;
            let old_log_probs_t = Tensor::from_slice(&old_log_probs, minibatch, &self.device)?;
            let advantages_t = Tensor::from_slice(&advantages, minibatch, &self.device)?;
            let returns_t = Tensor::from_slice(&returns, minibatch, &self.device)?;

            // Policy: maximise ratio A (no clipping: the early stop bounds the policy's move), plus the
            // entropy bonus.
            let evaluation = self.policy.evaluate(&obs_t, &actions_t)?;
            let log_ratio = (&evaluation.log_prob - &old_log_probs_t)?;
            let ratio = log_ratio.exp()?;
            let policy_gradient_loss = (&ratio * &advantages_t)?.mean_all()?.neg()?;
            let entropy_loss = evaluation.entropy.mean_all()?.neg()?;
            let policy_loss = (&policy_gradient_loss + (&entropy_loss * hp.entropy_coef)?)?;
            let policy_grad_norm =
                self.policy_optimizer.minimize(&policy_loss, hp.max_grad_norm)?;

            // Critic: critic_coef * 0.5 (V - R)^2.
            let values = self.critic.forward(&obs_t)?;
            let critic_loss = ((values - &returns_t)?.sqr()?.mean_all()? * (0.5 * hp.critic_coef))?;
            let critic_grad_norm =
                self.critic_optimizer.minimize(&critic_loss, hp.max_grad_norm)?;

            // The stopping statistic and the KL estimate (r - 1) - log r, from the pre-step ratio.
            let ratios: Vec<f32> = ratio.to_vec1()?;
            let log_ratios: Vec<f32> = log_ratio.to_vec1()?;
            let mut deltas: Vec<f64> = ratios.iter().map(|r| f64::from((r - 1.0).abs())).collect();
            let ratio_delta = match hp.delta_calc_operator {
                DeltaCalcOperator::Mean => deltas.iter().sum::<f64>() / deltas.len() as f64,
                DeltaCalcOperator::Median => median(&mut deltas),
            };
            let approx_kl =
                ratios.iter().zip(&log_ratios).map(|(r, l)| f64::from(r - 1.0 - l)).sum::<f64>()
                    / ratios.len() as f64;
            let scalar = |t: &Tensor| -> Result<f64> { Ok(f64::from(t.to_scalar::<f32>()?)) };
            metrics = UpdateMetrics {
                policy_gradient_loss: scalar(&policy_gradient_loss)?,
                critic_loss: scalar(&critic_loss)?,
                entropy_loss: scalar(&entropy_loss)?,
                approx_kl,
                ratio_delta,
                policy_grad_norm,
                critic_grad_norm,
                nr_updates: metrics.nr_updates + 1,
            };
            for (name, value) in [
                ("loss/policy_gradient_loss", metrics.policy_gradient_loss),
                ("loss/critic_loss", metrics.critic_loss),
                ("loss/entropy_loss", metrics.entropy_loss),
            ] {
                if !value.is_finite() {
                    bail!("{name} is {value}");
                }
            }
            if ratio_delta > hp.max_ratio_delta {
                break;
            }
        }
        Ok(metrics)
    }
}

/// The middle value (the mean of the two middle ones for an even count), reordering `values`.
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

/// Shifts and scales `values` to mean 0 and standard deviation 1 (per minibatch, as RL-X and SB3 do).
fn normalize(values: &mut [f32]) {
    let n = values.len() as f64;
    let mean = values.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = values.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
    let std = var.sqrt() + 1e-8;
    for v in values.iter_mut() {
        *v = ((f64::from(*v) - mean) / std) as f32;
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

/// Fraction of the returns' variance the values explain: 1 - Var(R - V) / Var(R) (1 is perfect, 0 is no
/// better than a constant).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let as_f64: Vec<f64> = returns.iter().map(|&r| f64::from(r)).collect();
    let residuals: Vec<f64> = returns.iter().zip(values).map(|(&r, &v)| f64::from(r - v)).collect();
    let var_returns = variance(&as_f64);
    if var_returns == 0.0 {
        return f64::NAN;
    }
    1.0 - variance(&residuals) / var_returns
}

fn variance(xs: &[f64]) -> f64 {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n
}
