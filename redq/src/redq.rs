//! The REDQ agent: SAC with a large critic ensemble updated many times per env step, each target the
//! minimum over a random subset of target critics (Chen et al. 2021, "Randomized Ensembled Double
//! Q-Learning: Learning Fast Without a Model"), as RL-X implements it.

use crate::config::{Hyperparameters, PolicyQ};
use crate::networks::{CriticEnsemble, Policy};
use anyhow::{bail, Result};
use candle_core::{Tensor, Var};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, polyak_update, sac_metrics, Adam, CriticSteps, InputColumns, Temperature};
use envs::replay_buffer::Batch;
use envs::ObservationIndices;
use rand::seq::index::sample as sample_indices;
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
    in_target_minimization_size: usize,
    policy_q: PolicyQ,
    obs_dim: usize,
    action_dim: usize,
}

/// Draws the random subset of target critics one target minimises over (without replacement).
pub fn target_subset(members: usize, size: usize, rng: &mut ChaCha8Rng) -> Vec<u32> {
    sample_indices(rng, members, size).iter().map(|j| j as u32).collect()
}

/// REDQ's target: y = r + gamma (1 - terminated) (min over the subset of Q'_j(s', a') - alpha log pi(a'|s')),
/// from the subset's values `subset_q` (subset, batch). Outside the graph.
pub fn subset_min_target(
    subset_q: &Tensor,
    (rewards, not_terminated): (&Tensor, &Tensor),
    (next_log_prob, alpha): (&Tensor, f64),
    gamma: f64,
) -> Result<Tensor> {
    let soft_next_value = (subset_q.min(0)? - (next_log_prob * alpha)?)?;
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
        let nets = hp.ensemble_size as usize;
        if hp.in_target_minimization_size > hp.ensemble_size {
            bail!(
                "--in-target-minimization-size ({}) cannot exceed --ensemble-size ({nets})",
                hp.in_target_minimization_size
            );
        }
        let critics = CriticEnsemble::new(
            nets,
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
            in_target_minimization_size: hp.in_target_minimization_size as usize,
            policy_q: hp.policy_q,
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

            // The subset is drawn afresh for every critic step.
            let next = self.policy.sample_fresh(&next_obs, rng)?;
            let next_action = next.action.detach();
            let subset =
                target_subset(self.target_critics.members(), self.in_target_minimization_size, rng);
            let subset_q = self.target_critics.q_of(&next_obs, &next_action, &subset)?;
            let next_log_prob = next.log_prob.detach();
            let terminal = (&rewards, &not_terminated);
            let target_q =
                subset_min_target(&subset_q, terminal, (&next_log_prob, alpha), self.gamma)?;

            // Critic loss: the mean over the ensemble of each critic's squared error, (members, batch)
            // against the shared target.
            let q = self.critics.q(&obs, &actions, false)?;
            let critic_loss = q.broadcast_sub(&target_q)?.sqr()?.mean_all()?;
            let grad_norm = self.critic_optimizer.minimize(&critic_loss)?;
            critic_steps.add(&critic_loss, grad_norm)?;
            polyak_update(&self.target_critics.vars(), &self.critics.vars(), self.tau)?;
        }

        // Policy loss on the first batch: E[alpha log pi(a|s) - Q(s, a)], Q the ensemble's mean (the paper)
        // or minimum (RL-X), with the critics' weights frozen.
        let obs = batch(&batches[0].observations, self.obs_dim)?;
        let sample = self.policy.sample_fresh(&obs, rng)?;
        let q_all = self.critics.q(&obs, &sample.action, true)?;
        let q_pi = match self.policy_q {
            PolicyQ::Mean => q_all.mean(0)?,
            PolicyQ::Min => q_all.min(0)?,
        };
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
    use rand::SeedableRng;

    /// The target minimises over the subset's values only: with Q' = [[3, 10], [5, 2]] (two members, two
    /// transitions) the minima are 3 and 2; y = r + gamma (1 - d) (min - alpha log pi).
    #[test]
    fn the_subset_minimum_target_by_hand() {
        let device = Device::Cpu;
        let subset_q = Tensor::new(&[[3.0f32, 10.0], [5.0, 2.0]], &device).unwrap();
        let (rewards, not_terminated) = (
            Tensor::new(&[1.0f32, 1.0], &device).unwrap(),
            Tensor::new(&[1.0f32, 0.0], &device).unwrap(),
        );
        let log_prob = Tensor::new(&[-1.0f32, -1.0], &device).unwrap();
        let y = subset_min_target(&subset_q, (&rewards, &not_terminated), (&log_prob, 0.5), 0.5)
            .unwrap();
        // 1 + 0.5 (3 + 0.5) = 2.75; the terminated one keeps r = 1.
        assert_eq!(y.to_vec1::<f32>().unwrap(), [2.75, 1.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for _ in 0..50 {
            let subset = target_subset(10, 2, &mut rng);
            assert!(subset.len() == 2 && subset[0] != subset[1] && subset.iter().all(|&j| j < 10));
        }
    }
}
