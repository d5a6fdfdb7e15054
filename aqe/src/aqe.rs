//! The AQE agent: SAC with an ensemble of multi-head critics updated several times per env step, each
//! target the mean of the pooled target values after the highest are dropped (Wu et al. 2021, "Aggressive
//! Q-Learning with Ensembles: Achieving Both High Sample Efficiency and High Asymptotic Performance"), as
//! RL-X implements it.

use crate::config::Hyperparameters;
use crate::networks::{CriticEnsemble, Policy};
use anyhow::{bail, Result};
use candle_core::{Tensor, Var, D};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, polyak_update, sac_metrics, Adam, CriticSteps, InputColumns, Temperature};
use envs::replay_buffer::Batch;
use envs::ObservationIndices;
use rand_chacha::ChaCha8Rng;

/// What one update round logs, under RL-X's names.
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
    /// Target values averaged: all heads of all target nets, less the dropped highest ones.
    kept_q_values: usize,
    obs_dim: usize,
    action_dim: usize,
}

/// AQE's target: y = r + gamma (1 - terminated) (mean of the lowest `kept` of the pooled target values
/// Q'(s', a') - alpha log pi(a'|s')), from `pooled` (batch, nets x heads): dropping the highest values
/// curbs overestimation. Outside the graph.
pub fn truncated_mean_target(
    pooled: &Tensor,
    kept: usize,
    (rewards, not_terminated): (&Tensor, &Tensor),
    (next_log_prob, alpha): (&Tensor, f64),
    gamma: f64,
) -> Result<Tensor> {
    let next_q = pooled.sort_last_dim(true)?.0.narrow(D::Minus1, 0, kept)?.mean(D::Minus1)?;
    let soft_next_value = (next_q - (next_log_prob * alpha)?)?;
    Ok((rewards + (not_terminated * soft_next_value)?.affine(gamma, 0.0)?)?.detach())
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
        let (nets, heads) = (hp.ensemble_size as usize, hp.nr_heads_per_net as usize);
        let pooled = nets * heads;
        if hp.nr_dropped_q_values as usize >= pooled {
            bail!(
                "--nr-dropped-q-values ({}) must leave at least one of the {pooled} target values (--ensemble-size {nets} x --nr-heads-per-net {heads})",
                hp.nr_dropped_q_values
            );
        }
        let critics = CriticEnsemble::new(
            (nets, heads),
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
            kept_q_values: pooled - hp.nr_dropped_q_values as usize,
            obs_dim,
            action_dim,
        })
    }

    /// One update round: a critic step (then a target update) on each of `batches`, then one policy and
    /// temperature step on the first batch.
    pub fn update(&mut self, batches: &[Batch], rng: &mut ChaCha8Rng) -> Result<Metrics> {
        let alpha = self.temperature.alpha()?;
        let mut critic_steps = CriticSteps::default();
        for data in batches {
            let obs = batch(&data.observations, self.obs_dim)?;
            let next_obs = batch(&data.next_observations, self.obs_dim)?;
            let actions = batch(&data.actions, self.action_dim)?;
            let rewards = Tensor::from_slice(&data.rewards, data.rewards.len(), obs.device())?;
            // 1 - terminated: truncated transitions still bootstrap.
            let not_terminated =
                Tensor::from_slice(&data.terminations, data.terminations.len(), obs.device())?
                    .affine(-1.0, 1.0)?;

            let next = self.policy.sample_fresh(&next_obs, rng)?;
            let next_action = next.action.detach();
            let pooled = self
                .target_critics
                .q(&next_obs, &next_action, true)? // (nets, batch, heads)
                .transpose(0, 1)? // (batch, nets, heads)
                .flatten_from(1)?
                .contiguous()?;
            let next_log_prob = next.log_prob.detach();
            let terminal = (&rewards, &not_terminated);
            let target_q = truncated_mean_target(
                &pooled,
                self.kept_q_values,
                terminal,
                (&next_log_prob, alpha),
                self.gamma,
            )?;

            // Critic loss: the mean over every head of every net of its squared error against the shared
            // target.
            let q = self.critics.q(&obs, &actions, false)?; // (nets, batch, heads)
            let critic_loss = q.broadcast_sub(&target_q.unsqueeze(1)?)?.sqr()?.mean_all()?;
            let grad_norm = self.critic_optimizer.minimize(&critic_loss)?;
            critic_steps.add(&critic_loss, grad_norm)?;
            polyak_update(&self.target_critics.vars(), &self.critics.vars(), self.tau)?;
        }

        // Policy loss on the first batch: E[alpha log pi(a|s) - Q(s, a)], Q the mean of every head of every
        // net, with the critics' weights frozen.
        let obs = batch(&batches[0].observations, self.obs_dim)?;
        let sample = self.policy.sample_fresh(&obs, rng)?;
        let q_pi = self.critics.q(&obs, &sample.action, true)?.mean(2)?.mean(0)?;
        let policy_loss = ((&sample.log_prob * alpha)? - &q_pi)?.mean_all()?;
        let policy_grad_norm = self.policy_optimizer.minimize(&policy_loss)?;

        let entropy = self.temperature.update(&sample.log_prob)?;
        let policy_q = f64::from(q_pi.mean_all()?.to_scalar::<f32>()?);
        let policy = (policy_loss.to_scalar::<f32>()? as f64, policy_q, policy_grad_norm);
        Ok(sac_metrics(critic_steps.means(), policy, alpha, &entropy))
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Pooled target values [9, 1, 4, 2, 8, 3] with the two highest dropped: the mean of 1 2 3 4 is 2.5;
    /// y = r + gamma (1 - d) (2.5 - alpha log pi).
    #[test]
    fn the_truncated_mean_target_by_hand() {
        let device = Device::Cpu;
        let pooled = Tensor::new(&[[9.0f32, 1.0, 4.0, 2.0, 8.0, 3.0]], &device).unwrap();
        let (rewards, not_terminated) =
            (Tensor::new(&[1.0f32], &device).unwrap(), Tensor::new(&[1.0f32], &device).unwrap());
        let log_prob = Tensor::new(&[1.0f32], &device).unwrap();
        let y =
            truncated_mean_target(&pooled, 4, (&rewards, &not_terminated), (&log_prob, 0.5), 0.5)
                .unwrap();
        // 1 + 0.5 (2.5 - 0.5) = 2
        assert_eq!(y.to_vec1::<f32>().unwrap(), [2.0]);
    }
}
