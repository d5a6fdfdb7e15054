//! The SAC agent: its networks, the three losses and one update step (Haarnoja et al. 2018, "Soft
//! Actor-Critic Algorithms and Applications", with the learned temperature of its section 5).

use crate::config::Hyperparameters;
use crate::networks::{batch, Critic, Policy};
use crate::optimizer::{polyak_update, Adam};
use crate::replay_buffer::Batch;
use anyhow::Result;
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Critics at least this wide compute their gradients on two threads. Measured on Humanoid-v5 (2 cores):
/// 256 units 43-44 -> 48-49 steps/s with two threads; 64 units 171-190 -> 169-170, so small ones stay on one.
const PARALLEL_CRITICS_MIN_UNITS: usize = 128;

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
    pub critics: [Critic; 2],
    pub target_critics: [Critic; 2],
    /// log(alpha), the temperature's logarithm (learned; alpha = exp(log_alpha) stays positive).
    pub log_alpha: Var,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    pub alpha_optimizer: Adam,
    pub target_entropy: f64,
    gamma: f64,
    tau: f64,
    action_dim: usize,
    hidden_units: usize,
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
        let critics = [
            Critic::new(obs_dim, action_dim, hidden, rng, &device)?,
            Critic::new(obs_dim, action_dim, hidden, rng, &device)?,
        ];
        let target_critics = [critics[0].duplicate()?, critics[1].duplicate()?];
        // alpha starts at 1, as in RL-X.
        let log_alpha = Var::from_tensor(&Tensor::zeros(1, candle_core::DType::F32, &device)?)?;
        let critic_vars = critics.iter().flat_map(Critic::vars).collect();
        Ok(Agent {
            policy_optimizer: Adam::new(policy.vars(), hp.learning_rate),
            critic_optimizer: Adam::new(critic_vars, hp.learning_rate),
            alpha_optimizer: Adam::new(vec![log_alpha.clone()], hp.learning_rate),
            policy,
            critics,
            target_critics,
            log_alpha,
            target_entropy: hp.target_entropy.resolve(action_dim),
            gamma: hp.gamma,
            tau: hp.tau,
            action_dim,
            hidden_units: hidden,
            device,
        })
    }

    /// Standard normal noise for `rows` reparameterised samples, from the run's seeded generator.
    fn noise(&self, rows: usize, rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let values: Vec<f32> = (0..rows * self.action_dim)
            .map(|_| rng.sample(StandardNormal))
            .collect();
        Ok(Tensor::from_vec(
            values,
            (rows, self.action_dim),
            &self.device,
        )?)
    }

    /// Exploration: actions in [-1, 1] sampled from the policy for each of `obs`'s rows.
    pub fn act(&self, obs: &[f32], obs_dim: usize, rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        let obs = batch(obs, obs_dim, &self.device)?;
        let noise = self.noise(obs.dim(0)?, rng)?;
        Ok(self
            .policy
            .sample(&obs, &noise)?
            .action
            .flatten_all()?
            .to_vec1()?)
    }

    /// Evaluation: the deterministic action tanh(mean) for each row.
    pub fn act_deterministic(&self, obs: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        let obs = batch(obs, obs_dim, &self.device)?;
        Ok(self.policy.deterministic(&obs)?.flatten_all()?.to_vec1()?)
    }

    fn alpha(&self) -> Result<f64> {
        Ok(self
            .log_alpha
            .as_tensor()
            .exp()?
            .squeeze(0)?
            .to_scalar::<f32>()? as f64)
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        for optimizer in [
            &mut self.policy_optimizer,
            &mut self.critic_optimizer,
            &mut self.alpha_optimizer,
        ] {
            optimizer.learning_rate = learning_rate;
        }
    }

    /// One gradient step of critics, policy and temperature on `data`, then the target update. The order
    /// is SB3's: the policy loss sees the critics just updated.
    pub fn update(
        &mut self,
        data: &Batch,
        obs_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<UpdateMetrics> {
        let d = &self.device;
        let obs = batch(&data.observations, obs_dim, d)?;
        let next_obs = batch(&data.next_observations, obs_dim, d)?;
        let actions = batch(&data.actions, self.action_dim, d)?;
        let rewards = Tensor::from_slice(&data.rewards, data.rewards.len(), d)?;
        let not_terminated = Tensor::from_slice(&data.terminations, data.terminations.len(), d)?
            .affine(-1.0, 1.0)?;
        let alpha = self.alpha()?;

        // Soft Bellman target: y = r + gamma (1 - terminated) (min_j Q'_j(s', a') - alpha log pi(a'|s')).
        let next = self
            .policy
            .sample(&next_obs, &self.noise(obs.dim(0)?, rng)?)?;
        let next_action = next.action.detach();
        let next_q = self.target_critics[0]
            .forward(&next_obs, &next_action)?
            .minimum(&self.target_critics[1].forward(&next_obs, &next_action)?)?;
        let soft_next_value = (next_q - (next.log_prob.detach() * alpha)?)?;
        let target_q =
            (rewards + (not_terminated * soft_next_value)?.affine(self.gamma, 0.0)?)?.detach();

        // Critic loss: the mean of both critics' squared errors against the target. The two halves share no
        // weights, so for wide critics the second one's gradient is computed on the second core meanwhile.
        let half_loss = |critic: &Critic| -> Result<(Tensor, Tensor, GradStore)> {
            let q = critic.forward(&obs, &actions)?;
            let loss = (q.sub(&target_q)?.sqr()?.mean_all()? * 0.5)?;
            let grads = loss.backward()?;
            Ok((q, loss, grads))
        };
        let (first, second) = if self.hidden_units >= PARALLEL_CRITICS_MIN_UNITS {
            std::thread::scope(|scope| {
                let second = scope.spawn(|| half_loss(&self.critics[1]));
                let first = half_loss(&self.critics[0]);
                (first, second.join().expect("critic thread panicked"))
            })
        } else {
            (half_loss(&self.critics[0]), half_loss(&self.critics[1]))
        };
        let ((q1, loss1, grads1), (_, loss2, grads2)) = (first?, second?);
        let q_loss = (loss1 + loss2)?;
        let critic_grad_norm = self.critic_optimizer.step(&[grads1, grads2])?;

        // Policy loss: E[alpha log pi(a|s) - min_j Q_j(s, a)], a reparameterised so the gradient flows through
        // the critics into the policy (the critics' own weights are frozen here).
        let sample = self.policy.sample(&obs, &self.noise(obs.dim(0)?, rng)?)?;
        let q_pi = self.critics[0]
            .forward_frozen(&obs, &sample.action)?
            .minimum(&self.critics[1].forward_frozen(&obs, &sample.action)?)?;
        let policy_loss = ((&sample.log_prob * alpha)? - &q_pi)?.mean_all()?;
        let policy_grad_norm = self.policy_optimizer.minimize(&policy_loss)?;

        // Temperature loss: alpha (-log pi - target entropy), raising alpha while entropy is below target.
        let log_prob = sample.log_prob.detach();
        let entropy_gap = log_prob.neg()?.affine(1.0, -self.target_entropy)?;
        let entropy_loss = self
            .log_alpha
            .as_tensor()
            .exp()?
            .broadcast_mul(&entropy_gap)?
            .mean_all()?;
        let entropy_grad_norm = self.alpha_optimizer.minimize(&entropy_loss)?;

        self.update_targets()?;
        Ok(UpdateMetrics {
            q_loss: q_loss.to_scalar::<f32>()? as f64,
            policy_loss: policy_loss.to_scalar::<f32>()? as f64,
            entropy_loss: entropy_loss.to_scalar::<f32>()? as f64,
            entropy: -(log_prob.mean_all()?.to_scalar::<f32>()? as f64),
            alpha,
            q_value: q1.mean_all()?.to_scalar::<f32>()? as f64,
            policy_grad_norm,
            critic_grad_norm,
            entropy_grad_norm,
        })
    }

    /// Polyak averaging: target <- (1 - tau) target + tau critic.
    fn update_targets(&mut self) -> Result<()> {
        for (target, critic) in self.target_critics.iter().zip(&self.critics) {
            polyak_update(&target.vars(), &critic.vars(), self.tau)?;
        }
        Ok(())
    }
}
