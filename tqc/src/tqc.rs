//! The TQC agent: SAC with distributional critics whose pooled target quantiles are truncated at the top
//! (Kuznetsov et al. 2020, "Controlling Overestimation Bias with Truncated Mixture of Continuous
//! Distributional Quantile Critics"), as RL-X implements it.

use crate::config::Hyperparameters;
use crate::networks::{CriticEnsemble, Policy};
use crate::quantile_loss::QuantileHuberLoss;
use anyhow::{bail, Result};
use candle_core::{Tensor, Var, D};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, polyak_update, sac_metrics, Adam, InputColumns, Temperature};
use envs::replay_buffer::Batch;
use envs::ObservationIndices;
use rand_chacha::ChaCha8Rng;

/// What one update logs, under RL-X's names.
pub type Metrics = [(&'static str, f64); 9];

pub struct Agent {
    pub policy: Policy,
    pub critics: CriticEnsemble,
    pub target_critics: CriticEnsemble,
    pub temperature: Temperature,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    gamma: f64,
    tau: f64,
    /// Target atoms kept after sorting the ensemble's pooled atoms and dropping the top ones.
    kept_atoms: usize,
    kappa: f64,
    obs_dim: usize,
    action_dim: usize,
}

/// The truncated target distribution: every target critic's atoms at (s', a'), `pooled` (batch, nets x
/// atoms), sorted and cut to the lowest `kept` (the truncation that counters overestimation), then
/// y = r + gamma (1 - terminated) (z - alpha log pi(a'|s')) for each kept atom z. (batch, kept), outside
/// the graph.
pub fn truncated_targets(
    pooled: &Tensor,
    kept: usize,
    (rewards, not_terminated): (&Tensor, &Tensor),
    (next_log_prob, alpha): (&Tensor, f64),
    gamma: f64,
) -> Result<Tensor> {
    let lowest = pooled.sort_last_dim(true)?.0.narrow(D::Minus1, 0, kept)?.contiguous()?;
    let soft_next = lowest.broadcast_sub(&(next_log_prob * alpha)?.unsqueeze(1)?)?;
    let discounted = soft_next.broadcast_mul(&not_terminated.unsqueeze(1)?)?.affine(gamma, 0.0)?;
    Ok(discounted.broadcast_add(&rewards.unsqueeze(1)?)?.detach().contiguous()?)
}

/// Checkpoint names: `policy.i`, `critics.0`, `targets.0`, `log_alpha`.
impl Checkpointed for Agent {
    fn variables(&self) -> Vec<(String, Var)> {
        let mut vars = numbered("policy", self.policy.vars());
        vars.extend(numbered("critics", self.critics.vars()));
        vars.extend(numbered("targets", self.target_critics.vars()));
        vars.push(("log_alpha".into(), self.temperature.log_alpha.clone()));
        vars
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            ("policy_optimizer", &mut self.policy_optimizer),
            ("critic_optimizer", &mut self.critic_optimizer),
            ("alpha_optimizer", &mut self.temperature.optimizer),
        ]
    }
}

impl Agent {
    /// The agent for `obs_dim`-value observations, of which the policy and the critics see what `indices`
    /// selects (all of them by default).
    pub fn new(
        hp: &Hyperparameters,
        (obs_dim, indices): (usize, &ObservationIndices),
        action_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let hidden = hp.nr_hidden_units as usize;
        let policy = Policy::new(
            InputColumns::policy(obs_dim, indices)?,
            action_dim,
            hidden,
            (hp.log_std_min, hp.log_std_max),
            rng,
        )?;
        let (nets, atoms) = (hp.ensemble_size as usize, hp.nr_atoms_per_net as usize);
        let dropped = nets * hp.nr_dropped_atoms_per_net as usize;
        if dropped >= nets * atoms {
            bail!(
                "--nr-dropped-atoms-per-net ({}) must leave target atoms: each of the {nets} nets has {atoms}",
                hp.nr_dropped_atoms_per_net
            );
        }
        let critics = CriticEnsemble::new(
            (nets, atoms),
            (
                indices.critic_dim(obs_dim),
                InputColumns::new(indices.critic.as_deref())?,
                action_dim,
                hidden,
            ),
            rng,
        )?;
        Ok(Agent {
            policy_optimizer: Adam::new(policy.vars(), hp.learning_rate),
            critic_optimizer: Adam::new(critics.vars(), hp.learning_rate),
            temperature: Temperature::new(hp.target_entropy.resolve(action_dim), hp.learning_rate)?,
            target_critics: critics.duplicate()?,
            policy,
            critics,
            gamma: hp.gamma,
            tau: hp.tau,
            kept_atoms: nets * atoms - dropped,
            kappa: hp.huber_kappa,
            obs_dim,
            action_dim,
        })
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.optimizers().into_iter().for_each(|(_, o)| o.learning_rate = learning_rate);
    }

    /// Exploration: actions in [-1, 1] sampled from the policy for each row of `observations`.
    pub fn act(&self, observations: &[f32], rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        self.policy.act(observations, self.obs_dim, rng)
    }

    /// Evaluation: the deterministic action tanh(mean).
    pub fn act_deterministic(&self, observations: &[f32]) -> Result<Vec<f32>> {
        self.policy.act_deterministic(observations, self.obs_dim)
    }

    /// One gradient step of critics, policy and temperature on `data`, then the target update. The order
    /// is SB3's: the policy loss sees the critics just updated.
    pub fn update(&mut self, data: &Batch, rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let obs = batch(&data.observations, self.obs_dim)?;
        let next_obs = batch(&data.next_observations, self.obs_dim)?;
        let actions = batch(&data.actions, self.action_dim)?;
        let rewards = Tensor::from_slice(&data.rewards, data.rewards.len(), obs.device())?;
        // 1 - terminated: truncated transitions still bootstrap.
        let not_terminated =
            Tensor::from_slice(&data.terminations, data.terminations.len(), obs.device())?
                .affine(-1.0, 1.0)?;
        let alpha = self.temperature.alpha()?;

        let next = self.policy.sample_fresh(&next_obs, rng)?;
        let next_action = next.action.detach();
        let pooled = self
            .target_critics
            .quantiles(&next_obs, &next_action, true)? // (nets, batch, atoms)
            .transpose(0, 1)? // (batch, nets, atoms)
            .flatten_from(1)?
            .contiguous()?
            .detach();
        let next_log_prob = next.log_prob.detach();
        let terminal = (&rewards, &not_terminated);
        let target_atoms = truncated_targets(
            &pooled,
            self.kept_atoms,
            terminal,
            (&next_log_prob, alpha),
            self.gamma,
        )?;

        // Critic loss: the quantile Huber loss of each critic's atoms against the target atoms, averaged over
        // the critics.
        let (nets, kappa) = (self.critics.members(), self.kappa as f32);
        let all_atoms = self.critics.quantiles(&obs, &actions, false)?; // (nets, batch, atoms)
        let mut critic_loss: Option<Tensor> = None;
        for e in 0..nets {
            let loss = all_atoms.get(e)?.apply_op2(&target_atoms, QuantileHuberLoss { kappa })?;
            critic_loss = Some(match critic_loss {
                None => loss,
                Some(sum) => (sum + loss)?,
            });
        }
        let critic_loss = (critic_loss.expect("at least one critic") / nets as f64)?;
        let critic_grad_norm = self.critic_optimizer.minimize(&critic_loss)?;

        // Policy loss: E[alpha log pi(a|s) - Q(s, a)] with Q the mean of all critics' atoms (no truncation
        // here), a reparameterised so the gradient flows through the critics (their weights frozen).
        let sample = self.policy.sample_fresh(&obs, rng)?;
        let q_pi = self.critics.quantiles(&obs, &sample.action, true)?.mean(2)?.mean(0)?;
        let policy_loss = ((&sample.log_prob * alpha)? - &q_pi)?.mean_all()?;
        let policy_grad_norm = self.policy_optimizer.minimize(&policy_loss)?;

        let entropy = self.temperature.update(&sample.log_prob)?;
        polyak_update(&self.target_critics.vars(), &self.critics.vars(), self.tau)?;
        let critic = (f64::from(critic_loss.to_scalar::<f32>()?), critic_grad_norm);
        let policy_q = f64::from(q_pi.mean_all()?.to_scalar::<f32>()?);
        let policy = (policy_loss.to_scalar::<f32>()? as f64, policy_q, policy_grad_norm);
        Ok(sac_metrics(critic, policy, alpha, &entropy))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Two critics of three atoms pooled: [5, 1, 3] and [2, 6, 4]; dropping the top one atom of each
    /// (two in all) keeps the sorted lowest four, 1 2 3 4; then y = r + gamma (z - alpha log pi), and a
    /// terminated transition keeps only r.
    #[test]
    fn truncation_keeps_the_lowest_pooled_atoms() {
        let device = Device::Cpu;
        let pooled = Tensor::new(
            &[[5.0f32, 1.0, 3.0, 2.0, 6.0, 4.0], [0.0, 0.0, 0.0, 0.0, 0.0, 9.0]],
            &device,
        )
        .unwrap();
        let rewards = Tensor::new(&[1.0f32, 7.0], &device).unwrap();
        let not_terminated = Tensor::new(&[1.0f32, 0.0], &device).unwrap();
        let log_prob = Tensor::new(&[2.0f32, 2.0], &device).unwrap();
        let y = truncated_targets(&pooled, 4, (&rewards, &not_terminated), (&log_prob, 0.5), 0.5)
            .unwrap();
        let y: Vec<Vec<f32>> = y.to_vec2().unwrap();
        // z - 0.5 * 2 = z - 1: 0 1 2 3, times 0.5, plus 1.
        assert_eq!(y[0], [1.0, 1.5, 2.0, 2.5]);
        assert_eq!(y[1], [7.0; 4]);
    }
}
