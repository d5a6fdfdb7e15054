//! The REDQ agent: SAC with a large critic ensemble updated many times per env step, each target the
//! minimum over a random subset of target critics (Chen et al. 2021, "Randomized Ensembled Double
//! Q-Learning: Learning Fast Without a Model"), as RL-X implements it.

use crate::config::{Hyperparameters, PolicyQ};
use crate::networks::{batch, CriticEnsemble, Policy};
use crate::optimizer::{polyak_update, Adam};
use crate::replay_buffer::Batch;
use anyhow::Result;
use candle_core::{Device, Tensor, Var};
use rand::seq::index::sample as sample_indices;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Scalars of one update, for logging.
#[derive(Clone, Copy, Debug, Default)]
pub struct UpdateMetrics {
    pub q_loss: f64,
    pub policy_loss: f64,
    pub entropy_loss: f64,
    /// -log pi of the policy's actions: the entropy estimate the temperature steers.
    pub entropy: f64,
    pub alpha: f64,
    pub q_value: f64,
    pub policy_grad_norm: f64,
    pub critic_grad_norm: f64,
    pub entropy_grad_norm: f64,
}

pub struct Agent {
    pub policy: Policy,
    pub critics: CriticEnsemble,
    pub target_critics: CriticEnsemble,
    /// log(alpha), the temperature's logarithm (learned; alpha = exp(log_alpha) stays positive).
    pub log_alpha: Var,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    pub alpha_optimizer: Adam,
    pub target_entropy: f64,
    gamma: f64,
    tau: f64,
    in_target_minimization_size: usize,
    policy_q: PolicyQ,
    action_dim: usize,
    device: Device,
}

impl Agent {
    pub fn new(
        hp: &Hyperparameters,
        obs_dim: usize,
        action_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let device = Device::Cpu;
        let hidden = hp.nr_hidden_units as usize;
        let policy = Policy::new(
            obs_dim,
            action_dim,
            hidden,
            (hp.log_std_min, hp.log_std_max),
            rng,
            &device,
        )?;
        let nets = hp.ensemble_size as usize;
        if hp.in_target_minimization_size > hp.ensemble_size {
            anyhow::bail!(
                "--in-target-minimization-size ({}) cannot exceed --ensemble-size ({nets})",
                hp.in_target_minimization_size
            );
        }
        let critics = CriticEnsemble::new(nets, obs_dim, action_dim, hidden, rng, &device)?;
        let target_critics = critics.duplicate()?;
        // alpha starts at 1, as in RL-X.
        let log_alpha = Var::from_tensor(&Tensor::zeros(1, candle_core::DType::F32, &device)?)?;
        Ok(Agent {
            policy_optimizer: Adam::new(policy.vars(), hp.learning_rate),
            critic_optimizer: Adam::new(critics.vars(), hp.learning_rate),
            alpha_optimizer: Adam::new(vec![log_alpha.clone()], hp.learning_rate),
            policy,
            critics,
            target_critics,
            log_alpha,
            target_entropy: hp.target_entropy.resolve(action_dim),
            gamma: hp.gamma,
            tau: hp.tau,
            in_target_minimization_size: hp.in_target_minimization_size as usize,
            policy_q: hp.policy_q,
            action_dim,
            device,
        })
    }

    /// Standard normal noise for `rows` reparameterised samples, from the run's seeded generator.
    fn noise(&self, rows: usize, rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let values: Vec<f32> =
            (0..rows * self.action_dim).map(|_| rng.sample(StandardNormal)).collect();
        Ok(Tensor::from_vec(values, (rows, self.action_dim), &self.device)?)
    }

    /// Exploration: actions in [-1, 1] sampled from the policy for each of `obs`'s rows.
    pub fn act(&self, obs: &[f32], obs_dim: usize, rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        let obs = batch(obs, obs_dim, &self.device)?;
        let noise = self.noise(obs.dim(0)?, rng)?;
        Ok(self.policy.sample(&obs, &noise)?.action.flatten_all()?.to_vec1()?)
    }

    /// Evaluation: the deterministic action tanh(mean) for each row.
    pub fn act_deterministic(&self, obs: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        let obs = batch(obs, obs_dim, &self.device)?;
        Ok(self.policy.deterministic(&obs)?.flatten_all()?.to_vec1()?)
    }

    fn alpha(&self) -> Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.squeeze(0)?.to_scalar::<f32>()? as f64)
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        for optimizer in
            [&mut self.policy_optimizer, &mut self.critic_optimizer, &mut self.alpha_optimizer]
        {
            optimizer.learning_rate = learning_rate;
        }
    }

    /// One update round: a critic step (then a target update) on each of `batches`, then one policy and
    /// temperature step on the first batch.
    pub fn update(
        &mut self,
        batches: &[Batch],
        obs_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<UpdateMetrics> {
        let d = self.device.clone();
        let alpha = self.alpha()?;
        let (mut q_loss_sum, mut critic_grad_norm_sum, mut q_value) = (0.0, 0.0, 0.0);
        for data in batches {
            let obs = batch(&data.observations, obs_dim, &d)?;
            let next_obs = batch(&data.next_observations, obs_dim, &d)?;
            let actions = batch(&data.actions, self.action_dim, &d)?;
            let rewards = Tensor::from_slice(&data.rewards, data.rewards.len(), &d)?;
            let not_terminated =
                Tensor::from_slice(&data.terminations, data.terminations.len(), &d)?
                    .affine(-1.0, 1.0)?;

            // Target: y = r + gamma (1 - terminated) (min over a random subset of target critics of
            // Q'(s', a') - alpha log pi(a'|s')); the subset is drawn afresh for every critic step.
            let next = self.policy.sample(&next_obs, &self.noise(obs.dim(0)?, rng)?)?;
            let next_action = next.action.detach();
            let subset: Vec<u32> = sample_indices(
                rng,
                self.target_critics.members(),
                self.in_target_minimization_size,
            )
            .iter()
            .map(|j| j as u32)
            .collect();
            let next_q =
                self.target_critics.forward_members(&next_obs, &next_action, &subset)?.min(0)?;
            let soft_next_value = (next_q - (next.log_prob.detach() * alpha)?)?;
            let target_q =
                (rewards + (not_terminated * soft_next_value)?.affine(self.gamma, 0.0)?)?.detach();

            // Critic loss: the mean over the ensemble of each critic's squared error, (members, batch)
            // against the shared target.
            let q = self.critics.forward(&obs, &actions)?;
            let critic_loss = q.broadcast_sub(&target_q)?.sqr()?.mean_all()?;
            let grads = critic_loss.backward()?;
            q_loss_sum += f64::from(critic_loss.to_scalar::<f32>()?);
            q_value += f64::from(q.mean_all()?.to_scalar::<f32>()?);
            critic_grad_norm_sum += self.critic_optimizer.step(&[grads])?;
            self.update_targets()?;
        }
        let steps = batches.len() as f64;

        // Policy loss on the first batch: E[alpha log pi(a|s) - Q(s, a)], Q the ensemble's mean (the paper)
        // or minimum (RL-X), with the critics' weights frozen.
        let data = &batches[0];
        let obs = batch(&data.observations, obs_dim, &d)?;
        let sample = self.policy.sample(&obs, &self.noise(obs.dim(0)?, rng)?)?;
        let q_all = self.critics.forward_frozen(&obs, &sample.action)?;
        let q_pi = match self.policy_q {
            PolicyQ::Mean => q_all.mean(0)?,
            PolicyQ::Min => q_all.min(0)?,
        };
        let policy_loss = ((&sample.log_prob * alpha)? - &q_pi)?.mean_all()?;
        let policy_grad_norm = self.policy_optimizer.minimize(&policy_loss)?;

        // Temperature loss: alpha (-log pi - target entropy), raising alpha while entropy is below target.
        let log_prob = sample.log_prob.detach();
        let entropy_gap = log_prob.neg()?.affine(1.0, -self.target_entropy)?;
        let entropy_loss =
            self.log_alpha.as_tensor().exp()?.broadcast_mul(&entropy_gap)?.mean_all()?;
        let entropy_grad_norm = self.alpha_optimizer.minimize(&entropy_loss)?;

        Ok(UpdateMetrics {
            q_loss: q_loss_sum / steps,
            policy_loss: policy_loss.to_scalar::<f32>()? as f64,
            entropy_loss: entropy_loss.to_scalar::<f32>()? as f64,
            entropy: -(log_prob.mean_all()?.to_scalar::<f32>()? as f64),
            alpha,
            q_value: q_value / steps,
            policy_grad_norm,
            critic_grad_norm: critic_grad_norm_sum / steps,
            entropy_grad_norm,
        })
    }

    /// Polyak averaging: target <- (1 - tau) target + tau critic.
    fn update_targets(&mut self) -> Result<()> {
        polyak_update(&self.target_critics.vars(), &self.critics.vars(), self.tau)
    }
}
