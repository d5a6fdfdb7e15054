//! The TD3 agent: a deterministic policy, twin critics and their targets, and one update step (Fujimoto et
//! al. 2018, "Addressing Function Approximation Error in Actor-Critic Methods", algorithm 1).

use crate::config::Hyperparameters;
use crate::networks::{Critics, Policy};
use anyhow::Result;
use candle_core::{Tensor, Var};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, polyak_update, standard_normal, Adam, InputColumns};
use envs::replay_buffer::Batch;
use envs::ObservationIndices;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

pub struct Agent {
    pub policy: Policy,
    pub target_policy: Policy,
    pub critics: Critics,
    pub target_critics: Critics,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    hp: Noise,
    gamma: f64,
    tau: f64,
    obs_dim: usize,
    action_dim: usize,
}

/// The three noise scales of TD3, in the policy's [-1, 1] action units.
#[derive(Clone, Copy)]
struct Noise {
    exploration: f64,
    smoothing: f64,
    smoothing_clip: f64,
}

/// Target policy smoothing: a' = clip(mu'(s') + clip(sigma N(0, 1), -c, c), -1, 1), so the target averages
/// Q' over a small neighbourhood of the target action instead of trusting one sharp peak.
pub fn smoothed_target_action(
    target_action: &Tensor,
    noise: &Tensor,
    (sigma, clip): (f64, f64),
) -> Result<Tensor> {
    let noise = noise.affine(sigma, 0.0)?.clamp(-clip, clip)?;
    Ok((target_action + noise)?.clamp(-1.0, 1.0)?)
}

/// y = r + gamma (1 - terminated) min_j Q'_j(s', a'). Outside the graph.
pub fn td_target(
    rewards: &Tensor,
    not_terminated: &Tensor,
    next_q: &Tensor,
    gamma: f64,
) -> Result<Tensor> {
    Ok((rewards + (not_terminated * next_q)?.affine(gamma, 0.0)?)?.detach())
}

/// The critic loss, RL-X's: the mean over both critics and the batch of (Q_j(s, a) - y)^2; `q` is
/// (critics, batch).
pub fn critic_loss(q: &Tensor, target_q: &Tensor) -> Result<Tensor> {
    Ok(q.broadcast_sub(target_q)?.sqr()?.mean_all()?)
}

/// Checkpoint names: `policy.0`, `target_policy.0`, `critics.0`, `target_critics.0` (each network's
/// weights in one variable, the two critics one row each).
impl Checkpointed for Agent {
    fn variables(&self) -> Vec<(String, Var)> {
        let mut vars = numbered("policy", self.policy.vars());
        vars.extend(numbered("target_policy", self.target_policy.vars()));
        vars.extend(numbered("critics", self.critics.vars()));
        vars.extend(numbered("target_critics", self.target_critics.vars()));
        vars
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            ("policy_optimizer", &mut self.policy_optimizer),
            ("critic_optimizer", &mut self.critic_optimizer),
        ]
    }
}

impl Agent {
    /// The agent for `obs_dim`-value observations, of which the policy and the critics see what `indices`
    /// selects (all of them by default). The targets start as copies of the online networks.
    pub fn new(
        hp: &Hyperparameters,
        (obs_dim, indices): (usize, &ObservationIndices),
        action_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let hidden = hp.nr_hidden_units as usize;
        let policy = Policy::new(InputColumns::policy(obs_dim, indices)?, action_dim, hidden, rng)?;
        let critics =
            Critics::new(InputColumns::critic(obs_dim, indices)?, action_dim, hidden, rng)?;
        Ok(Agent {
            policy_optimizer: Adam::new(policy.vars(), hp.learning_rate),
            critic_optimizer: Adam::new(critics.vars(), hp.learning_rate),
            target_policy: policy.duplicate()?,
            target_critics: critics.duplicate()?,
            policy,
            critics,
            hp: Noise {
                exploration: hp.epsilon,
                smoothing: hp.smoothing_epsilon,
                smoothing_clip: hp.smoothing_clip_value,
            },
            gamma: hp.gamma,
            tau: hp.tau,
            obs_dim,
            action_dim,
        })
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.optimizers().into_iter().for_each(|(_, o)| o.learning_rate = learning_rate);
    }

    /// Exploration: mu(s) + epsilon N(0, 1) for each row of `observations`, clipped to [-1, 1].
    pub fn act(&self, observations: &[f32], rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        let mut actions = self.policy.actions(observations, self.obs_dim)?;
        let sigma = self.hp.exploration as f32;
        for a in &mut actions {
            let noise: f32 = rng.sample(StandardNormal);
            *a = (*a + sigma * noise).clamp(-1.0, 1.0);
        }
        Ok(actions)
    }

    /// Evaluation: mu(s).
    pub fn act_deterministic(&self, observations: &[f32]) -> Result<Vec<f32>> {
        self.policy.actions(observations, self.obs_dim)
    }

    /// One critic step on `data`; with `delayed_step` (every `policy_delay`-th critic step) also one policy
    /// step and the Polyak update of both targets. Returns the metrics this update produced.
    pub fn update(
        &mut self,
        data: &Batch,
        delayed_step: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<(&'static str, f64)>> {
        let obs = batch(&data.observations, self.obs_dim)?;
        let next_obs = batch(&data.next_observations, self.obs_dim)?;
        let actions = batch(&data.actions, self.action_dim)?;
        let rewards = Tensor::from_slice(&data.rewards, data.rewards.len(), obs.device())?;
        // 1 - terminated: truncated transitions still bootstrap.
        let not_terminated =
            Tensor::from_slice(&data.terminations, data.terminations.len(), obs.device())?
                .affine(-1.0, 1.0)?;

        let noise = standard_normal(obs.dim(0)?, self.action_dim, rng)?;
        let next_action = smoothed_target_action(
            &self.target_policy.forward(&next_obs)?.detach(),
            &noise,
            (self.hp.smoothing, self.hp.smoothing_clip),
        )?;
        let next_q = self.target_critics.min_q(&next_obs, &next_action, true)?.detach();
        let target_q = td_target(&rewards, &not_terminated, &next_q, self.gamma)?;
        let q_loss = critic_loss(&self.critics.q(&obs, &actions, false)?, &target_q)?;
        let critic_grad_norm = self.critic_optimizer.minimize(&q_loss)?;
        let mut metrics = vec![
            ("loss/q_loss", f64::from(q_loss.to_scalar::<f32>()?)),
            ("gradients/critic_grad_norm", critic_grad_norm),
        ];
        if !delayed_step {
            return Ok(metrics);
        }

        // The policy ascends min_j Q_j(s, mu(s)) through frozen critics (just updated, as in the paper).
        let q_pi = self.critics.min_q(&obs, &self.policy.forward(&obs)?, true)?.mean_all()?;
        let policy_loss = q_pi.neg()?;
        let policy_grad_norm = self.policy_optimizer.minimize(&policy_loss)?;
        polyak_update(&self.target_critics.vars(), &self.critics.vars(), self.tau)?;
        polyak_update(&self.target_policy.vars(), &self.policy.vars(), self.tau)?;
        let q_pi = f64::from(q_pi.to_scalar::<f32>()?);
        metrics.extend([
            ("loss/policy_loss", -q_pi),
            ("q_value/q_value", q_pi),
            ("gradients/policy_grad_norm", policy_grad_norm),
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

    fn tensor(values: &[f32]) -> Tensor {
        Tensor::new(values, &Device::Cpu).unwrap()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn agent(hidden: &str) -> Agent {
        let config = crate::config::Config::parse_from(["td3", "--nr-hidden-units", hidden]);
        let indices = ObservationIndices { policy: None, critic: None };
        Agent::new(&config.hp, (3, &indices), 2, &mut ChaCha8Rng::seed_from_u64(0)).unwrap()
    }

    /// The smoothing noise is clipped before it is added, and the sum clipped to the action range.
    #[test]
    fn target_smoothing_by_hand() {
        let target = Tensor::new(&[[0.9f32, 0.0, -0.2]], &Device::Cpu).unwrap();
        let noise = Tensor::new(&[[1.0f32, -4.0, 0.5]], &Device::Cpu).unwrap();
        let a = smoothed_target_action(&target, &noise, (0.2, 0.5)).unwrap();
        // 0.9 + 0.2 = 1.1 -> 1; 0 + clip(-0.8) = -0.5; -0.2 + 0.1 = -0.1
        let a = values(&a);
        assert!(a[0] == 1.0 && a[1] == -0.5 && (a[2] + 0.1).abs() < 1e-6, "{a:?}");
    }

    /// y = r + gamma (1 - d) min Q': a terminated transition keeps only r; the loss is the mean squared
    /// error over both critics and the batch.
    #[test]
    fn target_and_critic_loss_by_hand() {
        let y = td_target(&tensor(&[1.0, -0.5]), &tensor(&[1.0, 0.0]), &tensor(&[10.0, 7.0]), 0.9);
        let y = values(&y.unwrap());
        assert!((y[0] - 10.0).abs() < 1e-5 && y[1] == -0.5, "{y:?}");
        let q = Tensor::new(&[[1.0f32, 3.0], [2.0, 2.0]], &Device::Cpu).unwrap();
        let loss = critic_loss(&q, &tensor(&[2.0, 0.0])).unwrap().to_scalar::<f32>().unwrap();
        assert!((loss - (1.0 + 9.0 + 0.0 + 4.0) / 4.0).abs() < 1e-6, "{loss}");
    }

    /// The targets start equal to the online networks; a critic-only step moves the critics and nothing
    /// else; a delayed step moves the policy and both targets by tau of the gap.
    #[test]
    fn only_delayed_steps_move_the_policy_and_the_targets() {
        let mut agent = agent("16");
        let snapshot = |v: &[Var]| values(v[0].as_tensor());
        assert_eq!(snapshot(&agent.policy.vars()), snapshot(&agent.target_policy.vars()));
        assert_eq!(snapshot(&agent.critics.vars()), snapshot(&agent.target_critics.vars()));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let rows = 8;
        let data = Batch {
            observations: (0..rows * 3).map(|i| (i as f32 * 0.37).sin()).collect(),
            next_observations: (0..rows * 3).map(|i| (i as f32 * 0.11).cos()).collect(),
            actions: (0..rows * 2).map(|i| (i as f32 * 0.5).sin() * 0.9).collect(),
            rewards: (0..rows).map(|i| i as f32 * 0.1).collect(),
            terminations: (0..rows).map(|i| (i % 3 == 0) as u8 as f32).collect(),
            indices: vec![],
        };
        let (policy, critics) = (snapshot(&agent.policy.vars()), snapshot(&agent.critics.vars()));
        let metrics = agent.update(&data, false, &mut rng).unwrap();
        assert_eq!(metrics.len(), 2, "a critic step logs its loss and gradient norm only");
        assert_eq!(snapshot(&agent.policy.vars()), policy);
        assert_ne!(snapshot(&agent.critics.vars()), critics);
        assert_eq!(
            snapshot(&agent.target_critics.vars()),
            critics,
            "targets wait for the delayed step"
        );

        let (target_policy, target_critics) =
            (snapshot(&agent.target_policy.vars()), snapshot(&agent.target_critics.vars()));
        let metrics = agent.update(&data, true, &mut rng).unwrap();
        assert_eq!(metrics.len(), 5);
        let policy_after = snapshot(&agent.policy.vars());
        assert_ne!(policy_after, policy);
        let moved = snapshot(&agent.target_policy.vars());
        for ((t, old), p) in moved.iter().zip(&target_policy).zip(&policy_after) {
            assert!((t - (0.995 * old + 0.005 * p)).abs() < 1e-6);
        }
        assert_ne!(snapshot(&agent.target_critics.vars()), target_critics);
        let (policy_loss, q) = (metrics[2].1, metrics[3].1);
        assert_eq!(policy_loss, -q, "the policy loss is -mean min Q");
    }

    /// Exploration adds Gaussian noise of scale epsilon around mu(s) and stays in [-1, 1].
    #[test]
    fn exploration_is_noise_around_the_deterministic_action() {
        let agent = agent("8");
        let obs = [0.3, -0.7, 0.1];
        let mean = agent.act_deterministic(&obs).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let draws: Vec<Vec<f32>> = (0..2000).map(|_| agent.act(&obs, &mut rng).unwrap()).collect();
        for (i, &m) in mean.iter().enumerate() {
            let deviations: Vec<f32> = draws.iter().map(|d| d[i] - m).collect();
            let average = deviations.iter().sum::<f32>() / deviations.len() as f32;
            let spread = (deviations.iter().map(|d| d * d).sum::<f32>() / 2000.0).sqrt();
            assert!(average.abs() < 0.01 && (spread - 0.1).abs() < 0.01, "{average} {spread}");
        }
        assert!(draws.iter().flatten().all(|a| (-1.0..=1.0).contains(a)));
    }
}
