//! The TQC agent: SAC with distributional critics whose pooled target quantiles are truncated at the top
//! (Kuznetsov et al. 2020, "Controlling Overestimation Bias with Truncated Mixture of Continuous
//! Distributional Quantile Critics"), as RL-X implements it.

use crate::config::Hyperparameters;
use crate::networks::{batch, Critic, Policy};
use crate::optimizer::{polyak_update, Adam};
use crate::quantile_loss::QuantileHuberLoss;
use crate::replay_buffer::Batch;
use anyhow::Result;
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var, D};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Critics at least this wide compute their gradients on two threads (sac measured the threshold).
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
    pub critics: Vec<Critic>,
    pub target_critics: Vec<Critic>,
    /// log(alpha), the temperature's logarithm (learned; alpha = exp(log_alpha) stays positive).
    pub log_alpha: Var,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    pub alpha_optimizer: Adam,
    pub target_entropy: f64,
    gamma: f64,
    tau: f64,
    /// Target atoms kept after sorting the ensemble's pooled atoms and dropping the top ones.
    kept_atoms: usize,
    kappa: f64,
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
        let (nets, atoms) = (hp.ensemble_size as usize, hp.nr_atoms_per_net as usize);
        let dropped = nets * hp.nr_dropped_atoms_per_net as usize;
        if dropped >= nets * atoms {
            anyhow::bail!(
                "--nr-dropped-atoms-per-net ({}) must leave target atoms: each of the {nets} nets has {atoms}",
                hp.nr_dropped_atoms_per_net
            );
        }
        let critics = (0..nets)
            .map(|_| Critic::new(obs_dim, action_dim, hidden, atoms, rng, &device))
            .collect::<Result<Vec<_>>>()?;
        let target_critics = critics
            .iter()
            .map(Critic::duplicate)
            .collect::<Result<_>>()?;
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
            kept_atoms: nets * atoms - dropped,
            kappa: hp.huber_kappa,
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

        // Target distribution: all target critics' atoms at (s', a'), pooled and sorted, the top ones dropped
        // (the truncation that counters overestimation), then y = r + gamma (1 - terminated) (z - alpha log pi).
        let next = self
            .policy
            .sample(&next_obs, &self.noise(obs.dim(0)?, rng)?)?;
        let next_action = next.action.detach();
        let next_atoms = self
            .target_critics
            .iter()
            .map(|target| target.forward(&next_obs, &next_action))
            .collect::<Result<Vec<_>>>()?;
        let pooled = Tensor::cat(&next_atoms, D::Minus1)?.detach();
        let kept = pooled
            .sort_last_dim(true)?
            .0
            .narrow(D::Minus1, 0, self.kept_atoms)?
            .contiguous()?;
        let soft_next = kept.broadcast_sub(&(next.log_prob.detach() * alpha)?.unsqueeze(1)?)?;
        let target_atoms = (soft_next
            .broadcast_mul(&not_terminated.unsqueeze(1)?)?
            .affine(self.gamma, 0.0)?
            .broadcast_add(&rewards.unsqueeze(1)?))?
        .detach()
        .contiguous()?;

        // Critic loss: the quantile Huber loss of each critic's atoms against the target atoms, averaged over
        // the critics. They share no weights, so wide ones split their gradients over two threads.
        let (nets, kappa) = (self.critics.len() as f64, self.kappa as f32);
        let critic_loss = |critic: &Critic| -> Result<(Tensor, Tensor, GradStore)> {
            let atoms = critic.forward(&obs, &actions)?;
            let loss = (atoms.apply_op2(&target_atoms, QuantileHuberLoss { kappa })? / nets)?;
            let grads = loss.backward()?;
            Ok((atoms, loss, grads))
        };
        let results: Vec<Result<(Tensor, Tensor, GradStore)>> =
            if self.hidden_units >= PARALLEL_CRITICS_MIN_UNITS && self.critics.len() > 1 {
                let (first_half, second_half) = self.critics.split_at(self.critics.len() / 2);
                std::thread::scope(|scope| {
                    let second =
                        scope.spawn(|| second_half.iter().map(critic_loss).collect::<Vec<_>>());
                    let mut results: Vec<_> = first_half.iter().map(critic_loss).collect();
                    results.extend(second.join().expect("critic thread panicked"));
                    results
                })
            } else {
                self.critics.iter().map(critic_loss).collect()
            };
        let (mut all_atoms, mut q_loss, mut stores) = (Vec::new(), 0.0f64, Vec::new());
        for result in results {
            let (atoms, loss, grads) = result?;
            all_atoms.push(atoms);
            q_loss += f64::from(loss.to_scalar::<f32>()?);
            stores.push(grads);
        }
        let critic_grad_norm = self.critic_optimizer.step(&stores)?;

        // Policy loss: E[alpha log pi(a|s) - Q(s, a)] with Q the mean of all critics' atoms (no truncation
        // here), a reparameterised so the gradient flows through the critics (their weights frozen).
        let sample = self.policy.sample(&obs, &self.noise(obs.dim(0)?, rng)?)?;
        let atoms_pi = self
            .critics
            .iter()
            .map(|critic| critic.forward_frozen(&obs, &sample.action))
            .collect::<Result<Vec<_>>>()?;
        let q_pi = Tensor::cat(&atoms_pi, D::Minus1)?.mean(D::Minus1)?;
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
            q_loss,
            policy_loss: policy_loss.to_scalar::<f32>()? as f64,
            entropy_loss: entropy_loss.to_scalar::<f32>()? as f64,
            entropy: -(log_prob.mean_all()?.to_scalar::<f32>()? as f64),
            alpha,
            q_value: Tensor::cat(&all_atoms, D::Minus1)?
                .mean_all()?
                .to_scalar::<f32>()? as f64,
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
