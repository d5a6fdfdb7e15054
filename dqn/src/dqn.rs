//! The DQN agent: a Q network and its periodically copied target, epsilon-greedy acting and one update
//! step (Mnih et al. 2015, "Human-level control through deep reinforcement learning", algorithm 1; Double
//! DQN's target from van Hasselt et al. 2016).

use crate::config::{Hyperparameters, QLoss};
use crate::networks::QNetwork;
use anyhow::Result;
use candle_core::{Tensor, Var, D};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, copy_vars, Adam, InputColumns};
use envs::replay_buffer::Batch;
use envs::ObservationIndices;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub struct Agent {
    pub q_network: QNetwork,
    pub target_network: QNetwork,
    pub optimizer: Adam,
    gamma: f64,
    double_q: bool,
    q_loss: QLoss,
    obs_dim: usize,
    nr_actions: usize,
}

/// What one update logs, under RL-X's names.
pub type Metrics = [(&'static str, f64); 3];

/// The linearly decaying exploration rate: `start` when learning starts, `end` after `decay_steps` more
/// env steps, constant after (RL-X's schedule).
pub fn epsilon(hp: &Hyperparameters, global_step: u64) -> f64 {
    let progress =
        global_step.saturating_sub(hp.learning_starts) as f64 / hp.epsilon_decay_steps as f64;
    hp.epsilon_start + (hp.epsilon_end - hp.epsilon_start) * progress.min(1.0)
}

/// y = r + gamma (1 - terminated) Q'(s', a*), a* = argmax_a Q'(s', a) (DQN) or argmax_a Q(s', a) (Double
/// DQN: the online network picks, the target network values, which curbs max's overestimation). Outside the
/// graph; `next_q_target` and `next_q_online` are (batch, actions).
pub fn td_target(
    (rewards, not_terminated): (&Tensor, &Tensor),
    next_q_target: &Tensor,
    next_q_online: Option<&Tensor>,
    gamma: f64,
) -> Result<Tensor> {
    let next_value = match next_q_online {
        None => next_q_target.max(D::Minus1)?,
        Some(online) => {
            let chosen = online.argmax_keepdim(D::Minus1)?;
            next_q_target.gather(&chosen, D::Minus1)?.squeeze(D::Minus1)?
        }
    };
    Ok((rewards + (not_terminated * next_value)?.affine(gamma, 0.0)?)?.detach())
}

/// The mean over the batch of the loss on the TD error e = Q(s, a) - y: Huber (0.5 e^2 for |e| <= 1,
/// |e| - 0.5 beyond, written as 0.5 min(|e|, 1)^2 + (|e| - min(|e|, 1))) or squared.
pub fn q_loss(q: &Tensor, target_q: &Tensor, loss: QLoss) -> Result<Tensor> {
    let error = (q - target_q)?;
    Ok(match loss {
        QLoss::Squared => error.sqr()?.mean_all()?,
        QLoss::Huber => {
            let size = error.abs()?;
            let quadratic = size.minimum(1.0)?;
            ((quadratic.sqr()? * 0.5)? + (size - quadratic)?)?.mean_all()?
        }
    })
}

/// Checkpoint names: `q_network.0`, `target_network.0`.
impl Checkpointed for Agent {
    fn variables(&self) -> Vec<(String, Var)> {
        let mut vars = numbered("q_network", self.q_network.vars());
        vars.extend(numbered("target_network", self.target_network.vars()));
        vars
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![("optimizer", &mut self.optimizer)]
    }
}

impl Agent {
    /// The agent for `obs_dim`-value observations, of which the network sees what `indices`' policy list
    /// selects (it acts, so it takes what a policy may see), or for `image` frames (the Nature CNN); the
    /// target starts as a copy.
    pub fn new(
        hp: &Hyperparameters,
        (obs_dim, image, indices): (usize, Option<[usize; 3]>, &ObservationIndices),
        nr_actions: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let q_network = match image {
            Some(_) if indices.any() => anyhow::bail!(
                "observation indices select values of flat observations; this env's are images"
            ),
            Some(image) => QNetwork::cnn(image, nr_actions, rng)?,
            None => {
                let input = InputColumns::policy(obs_dim, indices)?;
                QNetwork::new(input, nr_actions, hp.nr_hidden_units as usize, rng)?
            }
        };
        Ok(Agent {
            optimizer: Adam::new(q_network.vars(), hp.learning_rate),
            target_network: q_network.duplicate()?,
            q_network,
            gamma: hp.gamma,
            double_q: hp.double_q,
            q_loss: hp.q_loss,
            obs_dim,
            nr_actions,
        })
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.optimizer.learning_rate = learning_rate;
    }

    /// Epsilon-greedy: for each row of `observations`, a uniformly random action with probability
    /// `epsilon`, else the greedy one (indices as f32, the buffer's action column).
    pub fn act(
        &self,
        observations: &[f32],
        epsilon: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f32>> {
        let greedy = self.q_network.greedy_actions(observations, self.obs_dim)?;
        Ok(greedy
            .into_iter()
            .map(|a| match rng.random::<f64>() < epsilon {
                true => rng.random_range(0..self.nr_actions) as f32,
                false => a as f32,
            })
            .collect())
    }

    /// Uniformly random actions (before learning starts).
    pub fn random_actions(&self, actions: &mut [f32], rng: &mut ChaCha8Rng) {
        actions.iter_mut().for_each(|a| *a = rng.random_range(0..self.nr_actions) as f32);
    }

    /// Evaluation and test mode: the greedy action.
    pub fn act_greedy(&self, observations: &[f32]) -> Result<Vec<f32>> {
        let greedy = self.q_network.greedy_actions(observations, self.obs_dim)?;
        Ok(greedy.into_iter().map(|a| a as f32).collect())
    }

    /// The target network becomes a copy of the Q network.
    pub fn update_target(&self) -> Result<()> {
        copy_vars(&self.target_network.vars(), &self.q_network.vars())
    }

    /// One gradient step on `data`.
    pub fn update(&mut self, data: &Batch) -> Result<Metrics> {
        let obs = batch(&data.observations, self.obs_dim)?;
        let next_obs = batch(&data.next_observations, self.obs_dim)?;
        let rows = data.rewards.len();
        let rewards = Tensor::from_slice(&data.rewards, rows, obs.device())?;
        // 1 - terminated: truncated transitions still bootstrap.
        let not_terminated =
            Tensor::from_slice(&data.terminations, rows, obs.device())?.affine(-1.0, 1.0)?;
        let actions: Vec<u32> = data.actions.iter().map(|&a| a as u32).collect();
        let actions = Tensor::from_vec(actions, (rows, 1), obs.device())?;

        let next_q_target = self.target_network.forward_frozen(&next_obs)?;
        let next_q_online = match self.double_q {
            true => Some(self.q_network.forward_frozen(&next_obs)?),
            false => None,
        };
        let target_q = td_target(
            (&rewards, &not_terminated),
            &next_q_target,
            next_q_online.as_ref(),
            self.gamma,
        )?;
        // Q(s, a) of the replayed actions: the gradient reaches only the chosen action's output.
        let q = self.q_network.forward(&obs)?.gather(&actions, D::Minus1)?.squeeze(D::Minus1)?;
        let loss = q_loss(&q, &target_q, self.q_loss)?;
        let grad_norm = self.optimizer.minimize(&loss)?;
        Ok([
            ("loss/q_loss", f64::from(loss.to_scalar::<f32>()?)),
            ("q_value/q_value", f64::from(q.mean_all()?.to_scalar::<f32>()?)),
            ("gradients/critic_grad_norm", grad_norm),
        ])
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

    fn hp(args: &[&str]) -> Hyperparameters {
        crate::config::Config::parse_from([&["dqn"][..], args].concat()).hp
    }

    /// 1.0 at learning_starts, halfway after half the decay, the end value from then on.
    #[test]
    fn epsilon_decays_linearly_after_learning_starts() {
        let hp = hp(&["--learning-starts", "100", "--epsilon-decay-steps", "1000"]);
        assert_eq!(epsilon(&hp, 0), 1.0);
        assert_eq!(epsilon(&hp, 100), 1.0);
        assert!((epsilon(&hp, 600) - (1.0 + (0.01 - 1.0) * 0.5)).abs() < 1e-12);
        assert!((epsilon(&hp, 1100) - 0.01).abs() < 1e-12);
        assert_eq!(epsilon(&hp, 10_000), epsilon(&hp, 1100), "constant after the decay");
    }

    /// DQN takes the target network's max; Double DQN the target's value at the online network's argmax;
    /// a terminated transition keeps only its reward.
    #[test]
    fn dqn_and_double_dqn_targets_by_hand() {
        let (rewards, not_terminated) = (tensor(&[1.0, 2.0]), tensor(&[1.0, 0.0]));
        let target = Tensor::new(&[[3.0f32, 5.0], [7.0, 1.0]], &Device::Cpu).unwrap();
        let online = Tensor::new(&[[9.0f32, 0.0], [0.0, 9.0]], &Device::Cpu).unwrap();
        let y = td_target((&rewards, &not_terminated), &target, None, 0.5).unwrap();
        assert_eq!(values(&y), [1.0 + 0.5 * 5.0, 2.0]);
        let y = td_target((&rewards, &not_terminated), &target, Some(&online), 0.5).unwrap();
        assert_eq!(values(&y), [1.0 + 0.5 * 3.0, 2.0], "row 0: the online argmax is action 0");
    }

    /// Huber is quadratic within 1 and linear beyond, with gradient clip(e, -1, 1); squared is e^2.
    #[test]
    fn huber_and_squared_losses_by_hand() {
        let q = candle_core::Var::new(&[0.5f32, 3.0, -2.0], &Device::Cpu).unwrap();
        let y = tensor(&[0.0, 0.0, 0.0]);
        let loss = q_loss(q.as_tensor(), &y, QLoss::Huber).unwrap();
        let expected = (0.5 * 0.25 + (3.0 - 0.5) + (2.0 - 0.5)) / 3.0;
        assert!((loss.to_scalar::<f32>().unwrap() - expected).abs() < 1e-6);
        let grads = loss.backward().unwrap();
        let grad = values(grads.get(q.as_tensor()).unwrap());
        for (g, e) in grad.iter().zip([0.5 / 3.0, 1.0 / 3.0, -1.0 / 3.0]) {
            assert!((g - e).abs() < 1e-6, "{grad:?}");
        }
        let loss = q_loss(q.as_tensor(), &y, QLoss::Squared).unwrap();
        assert!((loss.to_scalar::<f32>().unwrap() - (0.25 + 9.0 + 4.0) / 3.0).abs() < 1e-5);
    }

    /// An update moves Q(s, a) of the replayed action towards its target and leaves the target network
    /// alone until it is copied.
    #[test]
    fn an_update_moves_the_replayed_actions_q_and_not_the_target() {
        let hp = hp(&["--nr-hidden-units", "16", "--learning-rate", "0.01"]);
        let indices = ObservationIndices { policy: None, critic: None };
        let mut agent =
            Agent::new(&hp, (3, None, &indices), 2, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
        let data = Batch {
            observations: vec![0.1, 0.2, 0.3, -0.4, 0.5, -0.6],
            next_observations: vec![0.0; 6],
            actions: vec![1.0, 0.0],
            rewards: vec![10.0, -10.0],
            terminations: vec![1.0, 1.0],
            indices: vec![],
        };
        let q_of = |agent: &Agent| {
            let q = agent.q_network.forward(&batch(&data.observations, 3).unwrap()).unwrap();
            q.to_vec2::<f32>().unwrap()
        };
        let (before, target_before) =
            (q_of(&agent), values(agent.target_network.vars()[0].as_tensor()));
        for _ in 0..20 {
            agent.update(&data).unwrap();
        }
        let after = q_of(&agent);
        assert!(after[0][1] > before[0][1] + 1.0, "row 0, action 1 rises towards 10: {after:?}");
        assert!(after[1][0] < before[1][0] - 1.0, "row 1, action 0 falls towards -10: {after:?}");
        assert_eq!(values(agent.target_network.vars()[0].as_tensor()), target_before);
        agent.update_target().unwrap();
        assert_eq!(
            values(agent.target_network.vars()[0].as_tensor()),
            values(agent.q_network.vars()[0].as_tensor())
        );
    }

    /// With epsilon 0 the action is the greedy one; with epsilon 1 each action comes up about equally.
    #[test]
    fn epsilon_greedy_acting() {
        let hp = hp(&["--nr-hidden-units", "8"]);
        let indices = ObservationIndices { policy: None, critic: None };
        let agent =
            Agent::new(&hp, (3, None, &indices), 3, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
        let obs = [0.3, -0.7, 0.1];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(agent.act(&obs, 0.0, &mut rng).unwrap(), agent.act_greedy(&obs).unwrap());
        let mut counts = [0; 3];
        for _ in 0..3000 {
            counts[agent.act(&obs, 1.0, &mut rng).unwrap()[0] as usize] += 1;
        }
        assert!(counts.iter().all(|&c| (900..1100).contains(&c)), "{counts:?}");
    }
}
