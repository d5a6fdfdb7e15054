//! The CrossQ agent (Bhatt et al. 2024, "CrossQ: Batch Normalization in Deep Reinforcement Learning for
//! Greater Sample Efficiency and Simplicity"): SAC without target networks. The critics normalise their
//! inputs and hidden layers with Batch Renormalization and see (s, a) and (s', a') in one training-mode
//! batch, so both halves of the TD error are normalised with the same statistics; that joint pass is
//! what makes a target network unnecessary.

use crate::config::Hyperparameters;
use crate::networks::{Critics, Policy};
use anyhow::Result;
use candle_core::{Tensor, Var};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, squashed_gaussian_sample, standard_normal, Adam, InputColumns};
use envs::nn::{SquashedSample, Temperature};
use envs::replay_buffer::Batch;
use envs::ObservationIndices;
use rand_chacha::ChaCha8Rng;

pub struct Agent {
    pub policy: Policy,
    pub critics: Critics,
    pub temperature: Temperature,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    gamma: f64,
    obs_dim: usize,
    action_dim: usize,
}

/// y = r + gamma (1 - terminated) (min_j Q_j(s', a') - alpha log pi(a'|s')), with Q(s', a') from the
/// joint pass (no target network). Outside the graph.
pub fn soft_target(
    (rewards, not_terminated): (&Tensor, &Tensor),
    (next_q, next_log_prob): (&Tensor, &Tensor),
    alpha: f64,
    gamma: f64,
) -> Result<Tensor> {
    let soft_next_value = (next_q.min(0)? - (next_log_prob * alpha)?)?;
    Ok((rewards + (not_terminated * soft_next_value)?.affine(gamma, 0.0)?)?.detach())
}

/// The critic loss, RL-X's: the mean over critics and batch of (Q_j(s, a) - y)^2; `q` is (critics, batch).
pub fn critic_loss(q: &Tensor, target_q: &Tensor) -> Result<Tensor> {
    Ok(q.broadcast_sub(target_q)?.sqr()?.mean_all()?)
}

/// Checkpoint names: `policy.i` and `critics.i` (dense weights and biases, normalisation scales and shifts,
/// then every normalisation layer's running mean, variance and step count), `log_alpha`.
impl Checkpointed for Agent {
    fn variables(&self) -> Vec<(String, Var)> {
        let mut vars = numbered("policy", self.policy.checkpointed());
        vars.extend(numbered("critics", self.critics.checkpointed()));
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
    pub fn new(
        hp: &Hyperparameters,
        (obs_dim, indices): (usize, &ObservationIndices),
        action_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let renorm = (hp.batch_renorm_momentum, hp.batch_renorm_warmup_steps);
        let policy = Policy::new(
            InputColumns::policy(obs_dim, indices)?,
            action_dim,
            hp.policy_nr_hidden_units as usize,
            (hp.log_std_min, hp.log_std_max),
            renorm,
            rng,
        )?;
        let critic_sizes = (hp.ensemble_size as usize, hp.critic_nr_hidden_units as usize);
        let critics = Critics::new(
            InputColumns::critic(obs_dim, indices)?,
            action_dim,
            critic_sizes,
            renorm,
            rng,
        )?;
        Ok(Agent {
            policy_optimizer: Adam::new(policy.params(), hp.learning_rate)
                .with_beta1(hp.policy_adam_b1),
            critic_optimizer: Adam::new(critics.params(), hp.learning_rate)
                .with_beta1(hp.critic_adam_b1),
            temperature: Temperature::new(hp.target_entropy.resolve(action_dim), hp.learning_rate)?,
            policy,
            critics,
            gamma: hp.gamma,
            obs_dim,
            action_dim,
        })
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.optimizers().into_iter().for_each(|(_, o)| o.learning_rate = learning_rate);
    }

    /// A sample for each row of `obs` with the policy's normalisation in evaluation mode (acting, targets)
    /// or training mode (the policy loss).
    fn sample(&self, obs: &Tensor, train: bool, rng: &mut ChaCha8Rng) -> Result<SquashedSample> {
        let (mean, log_std) = self.policy.gaussian(obs, train)?;
        let noise = standard_normal(obs.dim(0)?, self.action_dim, rng)?;
        Ok(squashed_gaussian_sample(&mean, &log_std, &noise)?)
    }

    /// Exploration: actions in [-1, 1] sampled from the policy (running statistics).
    pub fn act(&self, observations: &[f32], rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        let obs = batch(observations, self.obs_dim)?;
        Ok(self.sample(&obs, false, rng)?.action.flatten_all()?.to_vec1()?)
    }

    /// Evaluation: tanh(mean).
    pub fn act_deterministic(&self, observations: &[f32]) -> Result<Vec<f32>> {
        let obs = batch(observations, self.obs_dim)?;
        Ok(self.policy.gaussian(&obs, false)?.0.tanh()?.flatten_all()?.to_vec1()?)
    }

    /// One critic step on `data`; with `delayed_step` (every `policy_delay`-th) also one policy and one
    /// temperature step. Returns the metrics this update produced.
    pub fn update(
        &mut self,
        data: &Batch,
        delayed_step: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<(&'static str, f64)>> {
        let obs = batch(&data.observations, self.obs_dim)?;
        let next_obs = batch(&data.next_observations, self.obs_dim)?;
        let actions = batch(&data.actions, self.action_dim)?;
        let rows = data.rewards.len();
        let rewards = Tensor::from_slice(&data.rewards, rows, obs.device())?;
        // 1 - terminated: truncated transitions still bootstrap.
        let not_terminated =
            Tensor::from_slice(&data.terminations, rows, obs.device())?.affine(-1.0, 1.0)?;
        let alpha = self.temperature.alpha()?;

        // a' ~ pi(.|s') with the policy's running statistics, outside the graph.
        let next = self.sample(&next_obs, false, rng)?;
        let (next_action, next_log_prob) = (next.action.detach(), next.log_prob.detach());
        // The joint pass: one training-mode batch of [s; s'] and [a; a'] through every critic.
        let joint = self.critics.q(
            &Tensor::cat(&[&obs, &next_obs], 0)?,
            &Tensor::cat(&[&actions, &next_action], 0)?,
            true,
            false,
        )?;
        let (q, next_q) = (joint.narrow(1, 0, rows)?, joint.narrow(1, rows, rows)?.detach());
        let target_q =
            soft_target((&rewards, &not_terminated), (&next_q, &next_log_prob), alpha, self.gamma)?;
        let q_loss = critic_loss(&q, &target_q)?;
        let critic_grad_norm = self.critic_optimizer.minimize(&q_loss)?;
        let mut metrics = vec![
            ("loss/q_loss", f64::from(q_loss.to_scalar::<f32>()?)),
            ("gradients/critic_grad_norm", critic_grad_norm),
        ];
        if !delayed_step {
            return Ok(metrics);
        }

        // The policy in training mode; the critics (just updated) in evaluation mode, weights frozen.
        let sample = self.sample(&obs, true, rng)?;
        let q_pi = self.critics.q(&obs, &sample.action, false, true)?.min(0)?;
        let policy_loss = ((&sample.log_prob * alpha)? - &q_pi)?.mean_all()?;
        let policy_grad_norm = self.policy_optimizer.minimize(&policy_loss)?;
        let entropy = self.temperature.update(&sample.log_prob)?;
        metrics.extend([
            ("loss/policy_loss", f64::from(policy_loss.to_scalar::<f32>()?)),
            ("loss/entropy_loss", entropy.loss),
            ("entropy/entropy", entropy.entropy),
            ("entropy/alpha", alpha),
            ("q_value/q_value", f64::from(q_pi.mean_all()?.to_scalar::<f32>()?)),
            ("gradients/policy_grad_norm", policy_grad_norm),
            ("gradients/entropy_grad_norm", entropy.grad_norm),
        ]);
        Ok(metrics)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use clap::Parser;
    use rand::SeedableRng;

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    /// y = r + gamma (1 - d) (min_j Q_j(s', a') - alpha log pi): a terminated transition keeps only r.
    #[test]
    fn the_soft_target_by_hand() {
        let rewards = Tensor::new(&[1.0f32, -0.5], &Device::Cpu).unwrap();
        let not_terminated = Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap();
        let next_q = Tensor::new(&[[10.0f32, 4.0], [12.0, 3.0]], &Device::Cpu).unwrap();
        let log_prob = Tensor::new(&[-2.0f32, 3.0], &Device::Cpu).unwrap();
        let y = soft_target((&rewards, &not_terminated), (&next_q, &log_prob), 0.5, 0.9).unwrap();
        // 1 + 0.9 (min(10, 12) - 0.5 * -2) = 10.9
        let y = values(&y);
        assert!((y[0] - 10.9).abs() < 1e-5 && y[1] == -0.5, "{y:?}");
    }

    fn agent() -> Agent {
        let args = ["crossq", "--critic-nr-hidden-units", "16", "--policy-nr-hidden-units", "8"];
        let hp = crate::config::Config::parse_from(args).hp;
        let indices = ObservationIndices { policy: None, critic: None };
        Agent::new(&hp, (2, &indices), 1, &mut ChaCha8Rng::seed_from_u64(0)).unwrap()
    }

    fn data() -> Batch {
        Batch {
            observations: vec![1.0, 0.0, 3.0, 0.5, 5.0, -1.0, 7.0, 0.0],
            next_observations: vec![-1.0, 2.0, -3.0, 0.0, -5.0, 1.0, -7.0, 4.0],
            actions: vec![0.1, -0.2, 0.3, 0.9],
            rewards: vec![1.0, 0.0, -1.0, 0.5],
            terminations: vec![0.0, 0.0, 1.0, 0.0],
            indices: vec![],
        }
    }

    /// The critics' first normalisation sees s and s' in one batch: after one update its running mean of
    /// the first observation value is 0.01 times the mean over all eight rows (0 here: +-1, +-3, +-5, +-7),
    /// of the second 0.01 * (0 + 0.5 - 1 + 0 + 2 + 0 + 1 + 4) / 8. The policy's statistics move only on
    /// a delayed (policy) step.
    #[test]
    fn the_critics_normalise_s_and_next_s_as_one_batch() {
        let mut agent = agent();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let metrics = agent.update(&data(), false, &mut rng).unwrap();
        assert_eq!(metrics.len(), 2);
        for critic in &agent.critics.members {
            let mean = values(critic.norms[0].running_mean.as_tensor());
            assert!(mean[0].abs() < 1e-7, "{mean:?}");
            assert!((mean[1] - 0.01 * 6.5 / 8.0).abs() < 1e-7, "{mean:?}");
            assert_eq!(values(critic.norms[0].steps.as_tensor()), [1.0]);
        }
        let policy_steps = |a: &Agent| values(a.policy.net.norms[0].steps.as_tensor());
        assert_eq!(policy_steps(&agent), [0.0], "acting and targets use the running statistics");
        let metrics = agent.update(&data(), true, &mut rng).unwrap();
        assert_eq!(metrics.len(), 9);
        assert_eq!(policy_steps(&agent), [1.0]);
        assert_eq!(
            values(agent.critics.members[0].norms[0].steps.as_tensor()),
            [2.0],
            "the policy loss's critic pass does not train them"
        );
    }

    /// Checkpoints hold the running statistics: 3 normalisation layers per network, 3 values each, beside
    /// the 2 parameters of each normalisation and dense layer.
    #[test]
    fn checkpoints_hold_the_normalisation_statistics() {
        let agent = agent();
        let names: Vec<String> = agent.variables().into_iter().map(|(n, _)| n).collect();
        let per_network = 3 * (2 + 2) + 3 * 3;
        assert_eq!(names.len(), per_network * 3 + 1, "policy, two critics, log_alpha");
        assert_eq!(
            agent.policy_optimizer.params().len(),
            3 * 4,
            "no optimiser trains the statistics"
        );
    }
}
