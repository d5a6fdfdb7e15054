//! The DroQ agent: SAC with small critics made robust by dropout and LayerNorm, updated many times per env
//! step (Hiraoka et al. 2022, "Dropout Q-Functions for Doubly Efficient Reinforcement Learning"), as RL-X
//! implements it: REDQ's update round with two critics instead of ten. Dropout is on in every critic pass,
//! as in DroQ's and RL-X's code: targets and the policy loss see dropped-out critics too.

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
            hp.dropout_rate,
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
            let subset_q =
                self.target_critics.forward_members(&next_obs, &next_action, &subset, rng)?;
            let next_log_prob = next.log_prob.detach();
            let terminal = (&rewards, &not_terminated);
            let target_q =
                subset_min_target(&subset_q, terminal, (&next_log_prob, alpha), self.gamma)?;

            // Critic loss: the mean over the ensemble of each critic's squared error, (members, batch)
            // against the shared target.
            let q = self.critics.forward(&obs, &actions, rng)?;
            let critic_loss = q.broadcast_sub(&target_q)?.sqr()?.mean_all()?;
            let grad_norm = self.critic_optimizer.minimize(&critic_loss)?;
            critic_steps.add(&critic_loss, grad_norm)?;
            polyak_update(&self.target_critics.vars(), &self.critics.vars(), self.tau)?;
        }

        // Policy loss on the first batch: E[alpha log pi(a|s) - Q(s, a)], Q the ensemble's mean (the paper)
        // or minimum (RL-X), with the critics' weights frozen.
        let obs = batch(&batches[0].observations, self.obs_dim)?;
        let sample = self.policy.sample_fresh(&obs, rng)?;
        let q_all = self.critics.forward_frozen(&obs, &sample.action, rng)?;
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

/// Checkpoint names: `policy.i`, `critics.i` (each layer's stacked weight and bias, then each LayerNorm's
/// scale and shift), `targets.i`, `log_alpha`.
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
    use rand::SeedableRng;

    /// DroQ's critic is stochastic where REDQ's is not: with dropout the same input gives other Q values
    /// on another pass (a fresh mask each time), without it the same ones; and the mean over many passes
    /// stays near the dropout-free value (inverted dropout keeps the expected activation).
    #[test]
    fn dropout_makes_each_critic_pass_a_sample() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let obs = batch(&[0.3, -0.1, 0.5, 0.2, 0.0, -0.4], 3).unwrap();
        let actions = batch(&[0.1, -0.2], 1).unwrap();
        for (rate, stochastic) in [(0.0, false), (0.2, true)] {
            let critics = CriticEnsemble::new(
                2,
                (3, InputColumns::default(), 1, 16),
                rate,
                &mut ChaCha8Rng::seed_from_u64(9),
            )
            .unwrap();
            let q = |rng: &mut ChaCha8Rng| -> Vec<f32> {
                critics
                    .forward(&obs, &actions, rng)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            };
            let (first, second) = (q(&mut rng), q(&mut rng));
            assert_eq!(first != second, stochastic, "rate {rate}: {first:?} {second:?}");
        }
        let critics = CriticEnsemble::new(
            1,
            (3, InputColumns::default(), 1, 16),
            0.0,
            &mut ChaCha8Rng::seed_from_u64(9),
        )
        .unwrap();
        let exact = critics
            .forward(&obs, &actions, &mut rng)
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let noisy = CriticEnsemble::new(
            1,
            (3, InputColumns::default(), 1, 16),
            0.05,
            &mut ChaCha8Rng::seed_from_u64(9),
        )
        .unwrap();
        let passes = 400;
        let mean: f32 = (0..passes)
            .map(|_| {
                noisy
                    .forward(&obs, &actions, &mut rng)
                    .unwrap()
                    .mean_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .sum::<f32>()
            / passes as f32;
        assert!((mean - exact).abs() < 0.05 * exact.abs().max(0.2), "{mean} vs {exact}");
    }
}
