//! The MPO agent (Abdolmaleki et al. 2018, "Maximum a Posteriori Policy Optimisation") as RL-X's current
//! version implements it after Acme: a distributional (categorical) critic on n-step returns, an E-step that
//! reweights target-policy samples by exp(Q / eta), an M-step that fits the policy to those weights under
//! decoupled KL bounds on its mean and its standard deviation, and Lagrange multipliers (the dual variables)
//! that enforce the bounds.

use crate::config::Hyperparameters;
use crate::networks::{log_softmax, softplus, Critic, Policy};
use anyhow::Result;
use candle_core::{Device, Tensor, Var, D};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, copy_vars, standard_normal, Adam, Exp, InputColumns};
use envs::replay_buffer::Batch;
use envs::ObservationIndices;
use rand_chacha::ChaCha8Rng;

/// Scalars of one update, for logging (RL-X's names in `main`).
#[derive(Clone, Copy, Debug, Default)]
pub struct UpdateMetrics {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub dual_loss: f64,
    pub loss_eta: f64,
    pub loss_alpha: f64,
    pub current_q_mean: f64,
    pub eta: f64,
    pub penalty_temperature: f64,
    pub alpha_mean: f64,
    pub alpha_std: f64,
    pub mean_kl_mean: f64,
    pub mean_kl_std: f64,
    pub std_min_mean: f64,
    pub std_max_mean: f64,
    pub policy_grad_norm: f64,
    pub critic_grad_norm: f64,
    pub dual_grad_norm: f64,
}

/// The dual variables before their softplus: the E-step's temperature, the penalty's temperature and the
/// M-step's KL multipliers (one per action dimension for the mean and for the standard deviation).
impl UpdateMetrics {
    /// The metrics under RL-X's names.
    pub fn named(&self) -> [(&'static str, f64); 17] {
        [
            ("loss/critic_loss", self.critic_loss),
            ("loss/actor_loss", self.actor_loss),
            ("loss/dual_loss", self.dual_loss),
            ("loss/loss_eta", self.loss_eta),
            ("loss/loss_alpha", self.loss_alpha),
            ("q/current_q_mean", self.current_q_mean),
            ("dual/eta", self.eta),
            ("dual/penalty_temperature", self.penalty_temperature),
            ("dual/alpha_mean", self.alpha_mean),
            ("dual/alpha_std", self.alpha_std),
            ("kl/mean_kl_mean", self.mean_kl_mean),
            ("kl/mean_kl_std", self.mean_kl_std),
            ("policy/std_min_mean", self.std_min_mean),
            ("policy/std_max_mean", self.std_max_mean),
            ("gradients/policy_grad_norm", self.policy_grad_norm),
            ("gradients/critic_grad_norm", self.critic_grad_norm),
            ("gradients/dual_variables_grad_norm", self.dual_grad_norm),
        ]
    }
}

pub struct Duals {
    pub log_eta: Var,
    pub log_penalty_temperature: Var,
    pub log_alpha_mean: Var,
    pub log_alpha_stddev: Var,
}

impl Duals {
    pub fn vars(&self) -> Vec<Var> {
        vec![
            self.log_eta.clone(),
            self.log_penalty_temperature.clone(),
            self.log_alpha_mean.clone(),
            self.log_alpha_stddev.clone(),
        ]
    }
}

pub struct Agent {
    /// Online networks, trained by the optimisers.
    pub policy: Policy,
    pub critic: Critic,
    /// Hard copies of the online networks every `target_network_update_period` updates: the E-step's and
    /// the critic target's networks.
    pub target_policy: Policy,
    pub target_critic: Critic,
    /// The policy that acts in the env: the target policy, copied every `actor_update_period` steps.
    pub acting_policy: Policy,
    pub duals: Duals,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    pub dual_optimizer: Adam,
    /// The critic's atoms: returns evenly spaced on [v_min, v_max].
    support: Vec<f32>,
    support_tensor: Tensor,
    hp: Hyperparameters,
    action_dim: usize,
    device: Device,
}

/// softmax over dimension 0 (the action samples), without gradients.
fn softmax_over_samples(x: &Tensor) -> Result<Tensor> {
    let shifted = x.broadcast_sub(&x.max_keepdim(0)?)?.apply_op1(Exp)?;
    Ok(shifted.broadcast_div(&shifted.sum_keepdim(0)?)?.detach())
}

/// The temperature's E-step: normalised weights exp(values / t) over the samples of each state, and the
/// dual loss t (epsilon + mean over states of log mean_samples exp(values / t)), minimised by t so that the
/// reweighted distribution stays within KL epsilon of the sampling one.
fn weights_and_temperature_loss(
    values: &Tensor,
    temperature: &Tensor,
    epsilon: f64,
) -> Result<(Tensor, Tensor)> {
    let samples = values.dim(0)? as f64;
    let weights = softmax_over_samples(&values.broadcast_div(&temperature.detach())?)?;
    let log_mean_exp = values
        .broadcast_div(temperature)?
        .log_sum_exp(0)?
        .mean_all()?
        .affine(1.0, epsilon - samples.ln())?;
    let loss = temperature.broadcast_mul(&log_mean_exp)?.sum_all()?;
    Ok((weights, loss))
}

/// log N(x; mean, std) summed over the last (action) dimension.
fn gaussian_log_prob(x: &Tensor, mean: &Tensor, std: &Tensor) -> Result<Tensor> {
    let half_log_two_pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let z = x.broadcast_sub(mean)?.broadcast_div(std)?;
    let log_density = (z.sqr()? * -0.5)?.broadcast_sub(&std.log()?)?;
    Ok(log_density.affine(1.0, -half_log_two_pi)?.sum(D::Minus1)?)
}

impl Agent {
    /// The agent for `obs_dim`-value observations, of which the policy and the critic see what `indices`
    /// selects (all of them by default).
    pub fn new(
        hp: &Hyperparameters,
        (obs_dim, indices): (usize, &ObservationIndices),
        action_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let device = Device::Cpu;
        let hidden = hp.nr_hidden_units as usize;
        if hp.v_min >= hp.v_max {
            anyhow::bail!("--v-min ({}) must be below --v-max ({})", hp.v_min, hp.v_max);
        }
        let scales = (hp.policy_init_scale, hp.policy_min_scale);
        let policy_input = InputColumns::policy(obs_dim, indices)?;
        let policy = Policy::new(policy_input, action_dim, hidden, scales, rng, &device)?;
        let critic_input = InputColumns::critic(obs_dim, indices)?;
        let atoms = (hidden, hp.nr_atoms as usize);
        let critic = Critic::new(critic_input, action_dim, atoms, rng, &device)?;
        let constant = |value: f64, n: usize| -> Result<Var> {
            Ok(Var::from_tensor(&Tensor::full(value as f32, n, &device)?)?)
        };
        let duals = Duals {
            log_eta: constant(hp.init_log_eta, 1)?,
            log_penalty_temperature: constant(hp.init_log_penalty_temperature, 1)?,
            log_alpha_mean: constant(hp.init_log_alpha_mean, action_dim)?,
            log_alpha_stddev: constant(hp.init_log_alpha_stddev, action_dim)?,
        };
        let atoms = hp.nr_atoms as usize;
        let support: Vec<f32> = (0..atoms)
            .map(|i| (hp.v_min + (hp.v_max - hp.v_min) * i as f64 / (atoms - 1) as f64) as f32)
            .collect();
        Ok(Agent {
            policy_optimizer: Adam::new(policy.vars(), hp.agent_learning_rate)
                .with_max_grad_norm(hp.max_grad_norm),
            critic_optimizer: Adam::new(critic.vars(), hp.agent_learning_rate)
                .with_max_grad_norm(hp.max_grad_norm),
            dual_optimizer: Adam::new(duals.vars(), hp.dual_learning_rate)
                .with_max_grad_norm(hp.max_grad_norm),
            target_policy: policy.duplicate()?,
            acting_policy: policy.duplicate()?,
            target_critic: critic.duplicate()?,
            policy,
            critic,
            duals,
            support_tensor: Tensor::from_slice(&support, atoms, &device)?,
            support,
            hp: hp.clone(),
            action_dim,
            device,
        })
    }

    /// Standard normal noise of the given shape, from the run's seeded generator.
    fn noise(&self, shape: (usize, usize, usize), rng: &mut ChaCha8Rng) -> Result<Tensor> {
        Ok(standard_normal(shape.0 * shape.1, shape.2, rng)?.reshape(shape)?)
    }

    /// Exploration: one sample of the acting policy per row of (normalised) `obs`, unclipped.
    pub fn act(&self, obs: &[f32], obs_dim: usize, rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        let obs = batch(obs, obs_dim)?;
        let (mean, std) = self.acting_policy.forward(&obs)?;
        let noise = self.noise((1, obs.dim(0)?, self.action_dim), rng)?.squeeze(0)?;
        Ok((mean + (std * noise)?)?.flatten_all()?.to_vec1()?)
    }

    /// Evaluation and test mode: the online policy's mean, as RL-X (exploration uses the acting copy).
    pub fn act_deterministic(&self, obs: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        let obs = batch(obs, obs_dim)?;
        Ok(self.policy.forward(&obs)?.0.flatten_all()?.to_vec1()?)
    }

    pub fn set_learning_rates(&mut self, agent: f64, dual: f64) {
        self.policy_optimizer.learning_rate = agent;
        self.critic_optimizer.learning_rate = agent;
        self.dual_optimizer.learning_rate = dual;
    }

    /// The acting policy takes the target policy's weights.
    pub fn update_acting_policy(&self) -> Result<()> {
        copy_vars(&self.acting_policy.vars(), &self.target_policy.vars())
    }

    /// Actions as the critic sees them: clipped to [-1, 1] with `action_clipping`.
    fn critic_actions(&self, actions: &Tensor) -> Result<Tensor> {
        Ok(match self.hp.action_clipping {
            true => actions.clamp(-1.0, 1.0)?,
            false => actions.clone(),
        })
    }

    /// (samples, states, action_dim) actions from N(mean, std) with fresh noise, without gradients.
    fn sample_actions(
        &self,
        (mean, std): (&Tensor, &Tensor),
        samples: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor> {
        let states = mean.dim(0)?;
        let noise = self.noise((samples, states, self.action_dim), rng)?;
        Ok(noise.broadcast_mul(&std.unsqueeze(0)?)?.broadcast_add(&mean.unsqueeze(0)?)?.detach())
    }

    /// The target critic's expected return E[Z(s, a)] for (samples, states, A) actions at each state:
    /// (samples, states), without gradients.
    fn target_q(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let (samples, states, atoms) = (actions.dim(0)?, actions.dim(1)?, self.support.len());
        let probabilities =
            self.target_probabilities(obs, actions)?.reshape((samples * states, atoms))?;
        let expected = probabilities.matmul(&self.support_tensor.reshape((atoms, 1))?)?;
        Ok(expected.reshape((samples, states))?.detach())
    }

    /// The target critic's atom probabilities for (samples, states, A) actions: (samples, states, atoms).
    fn target_probabilities(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let (samples, states, _) = actions.dims3()?;
        let obs_dim = obs.dim(1)?;
        let repeated = obs
            .unsqueeze(0)?
            .broadcast_as((samples, states, obs_dim))?
            .reshape((samples * states, obs_dim))?;
        let flat_actions =
            self.critic_actions(&actions.reshape((samples * states, self.action_dim))?)?;
        let logits = self.target_critic.logits(&repeated, &flat_actions)?.detach();
        let probabilities = log_softmax(&logits)?.apply_op1(Exp)?;
        Ok(probabilities.reshape((samples, states, self.support.len()))?)
    }

    /// Projects the distributions `probabilities` (rows) of returns r + discount z onto the fixed support
    /// (the C51 projection): each shifted atom's mass goes to its two neighbouring atoms, by distance.
    fn project(&self, probabilities: &[f32], rewards: &[f32], discounts: &[f32]) -> Vec<f32> {
        let atoms = self.support.len();
        let (v_min, v_max) = (self.hp.v_min as f32, self.hp.v_max as f32);
        let spacing = (v_max - v_min) / (atoms - 1) as f32;
        let mut projected = vec![0.0f32; probabilities.len()];
        for (row, (out, p)) in
            projected.chunks_exact_mut(atoms).zip(probabilities.chunks_exact(atoms)).enumerate()
        {
            for (z, &mass) in self.support.iter().zip(p) {
                let target = (rewards[row] + discounts[row] * z).clamp(v_min, v_max);
                let position = (target - v_min) / spacing;
                let (lower, upper) = (position.floor() as usize, position.ceil() as usize);
                if lower == upper {
                    out[lower] += mass;
                } else {
                    out[lower] += mass * (upper as f32 - position);
                    out[upper.min(atoms - 1)] += mass * (position - lower as f32);
                }
            }
        }
        projected
    }

    /// One update on `data` (observations already normalised): critic, policy and dual variables.
    pub fn update(
        &mut self,
        (data, discounts): (&Batch, &[f32]),
        obs_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<UpdateMetrics> {
        let d = self.device.clone();
        let samples = self.hp.action_sampling_number as usize;
        let obs = batch(&data.observations, obs_dim)?;
        let next_obs = batch(&data.next_observations, obs_dim)?;
        let actions = batch(&data.actions, self.action_dim)?;
        let rows = obs.dim(0)?;

        // Critic: cross-entropy from the online critic's distribution at (s, a) to the target one, the
        // projection of r + discount Z'(s', a') averaged over target-policy actions a' at s'. The
        // projection is linear in the probabilities and shifts every sample of a row alike, so averaging
        // before projecting is the same as after.
        let (next_mean, next_std) = self.target_policy.forward(&next_obs)?;
        let next_actions =
            self.sample_actions((&next_mean.detach(), &next_std.detach()), samples, rng)?;
        let next_probabilities: Vec<f32> = self
            .target_probabilities(&next_obs, &next_actions)?
            .mean(0)?
            .flatten_all()?
            .to_vec1()?;
        let target = Tensor::from_vec(
            self.project(&next_probabilities, &data.rewards, discounts),
            (rows, self.support.len()),
            &d,
        )?;
        let logits = self.critic.logits(&obs, &self.critic_actions(&actions)?)?;
        let log_probabilities = log_softmax(&logits)?;
        let critic_loss = (target * &log_probabilities)?.sum(D::Minus1)?.mean_all()?.neg()?;
        let current_q_mean = log_probabilities
            .apply_op1(Exp)?
            .broadcast_mul(&self.support_tensor)?
            .sum(D::Minus1)?
            .mean_all()?
            .to_scalar::<f32>()?;
        let critic_grad_norm = self.critic_optimizer.minimize(&critic_loss)?;

        // E-step on s and s': weights of target-policy samples by exp(Q / eta); with action clipping,
        // plus Acme's out-of-bound penalty, whose own temperature weights samples by how far they leave
        // [-1, 1] (as RL-X: without clipping there is nothing out of bounds to penalise). `loss/loss_eta`
        // is both temperatures' loss, as RL-X logs it.
        let states = Tensor::cat(&[&obs, &next_obs], 0)?;
        let (mean, std) = self.policy.forward(&states)?;
        let (target_mean, target_std) = self.target_policy.forward(&states)?;
        let (target_mean, target_std) = (target_mean.detach(), target_std.detach());
        let sampled = self.sample_actions((&target_mean, &target_std), samples, rng)?;
        let q = self.target_q(&states, &sampled)?;
        let float_epsilon = self.hp.float_epsilon;
        let positive = |log: &Var| -> Result<Tensor> {
            Ok(softplus(log.as_tensor())?.affine(1.0, float_epsilon)?)
        };
        let eta = positive(&self.duals.log_eta)?;
        let (mut weights, mut loss_eta) =
            weights_and_temperature_loss(&q, &eta, self.hp.epsilon_non_parametric)?;
        let mut penalty_temperature = 0.0;
        if self.hp.action_clipping {
            let out_of_bound = (&sampled - sampled.clamp(-1.0, 1.0)?)?;
            let cost = out_of_bound.sqr()?.sum(D::Minus1)?.sqrt()?.neg()?;
            let temperature = positive(&self.duals.log_penalty_temperature)?;
            let (penalty_weights, loss_penalty) =
                weights_and_temperature_loss(&cost, &temperature, self.hp.epsilon_penalty)?;
            weights = (weights + penalty_weights)?;
            loss_eta = (loss_eta + loss_penalty)?;
            penalty_temperature = f64::from(temperature.mean_all()?.to_scalar::<f32>()?);
        }

        // M-step: the weighted log-likelihood of the samples, decoupled: the mean learns with the target's
        // std and the std with the target's mean, each under its own KL bound to the target policy.
        let log_prob_fixed_std = gaussian_log_prob(&sampled, &mean, &target_std)?;
        let log_prob_fixed_mean = gaussian_log_prob(&sampled, &target_mean, &std)?;
        let loss_policy_mean = (&weights * log_prob_fixed_std)?.sum(0)?.mean_all()?.neg()?;
        let loss_policy_std = (&weights * log_prob_fixed_mean)?.sum(0)?.mean_all()?.neg()?;
        // Per action dimension, averaged over states: KL(target || fixed-std) and KL(target || fixed-mean).
        let target_var = target_std.sqr()?;
        let kl_mean = ((&mean - &target_mean)?.sqr()? / (&target_var * 2.0)?)?.mean(0)?;
        let kl_std = ((std.log()? - target_std.log()?)? + (&target_var / (std.sqr()? * 2.0)?)?)?
            .affine(1.0, -0.5)?
            .mean(0)?;
        let alpha_mean = positive(&self.duals.log_alpha_mean)?;
        let alpha_std = positive(&self.duals.log_alpha_stddev)?;
        let loss_kl = ((alpha_mean.detach() * &kl_mean)?.sum_all()?
            + (alpha_std.detach() * &kl_std)?.sum_all()?)?;
        let loss_alpha = ((&alpha_mean
            * kl_mean.detach().affine(-1.0, self.hp.epsilon_parametric_mu)?)?
        .sum_all()?
            + (&alpha_std * kl_std.detach().affine(-1.0, self.hp.epsilon_parametric_sigma)?)?
                .sum_all()?)?;
        let actor_loss = ((loss_policy_mean + loss_policy_std)? + loss_kl)?;
        let mut dual_loss = (&loss_eta + &loss_alpha)?;
        if !self.hp.action_clipping {
            // The penalty's temperature is unused: a zero gradient for it (what optax gives RL-X), which
            // leaves it and its Adam moments where they are.
            let temperature = self.duals.log_penalty_temperature.as_tensor();
            let unused = (temperature * temperature.zeros_like()?)?.sum_all()?;
            dual_loss = (dual_loss + unused)?;
        }
        let policy_grad_norm = self.policy_optimizer.minimize(&actor_loss)?;
        let dual_grad_norm = self.dual_optimizer.minimize(&dual_loss)?;
        self.clamp_duals()?;

        let scalar = |t: &Tensor| -> Result<f64> { Ok(f64::from(t.to_scalar::<f32>()?)) };
        let mean_of = |t: &Tensor| -> Result<f64> { scalar(&t.mean_all()?) };
        let std = std.detach();
        Ok(UpdateMetrics {
            critic_loss: scalar(&critic_loss)?,
            actor_loss: scalar(&actor_loss)?,
            dual_loss: scalar(&dual_loss)?,
            loss_eta: scalar(&loss_eta)?,
            loss_alpha: scalar(&loss_alpha)?,
            current_q_mean: f64::from(current_q_mean),
            eta: mean_of(&eta)?,
            penalty_temperature,
            alpha_mean: mean_of(&alpha_mean)?,
            alpha_std: mean_of(&alpha_std)?,
            mean_kl_mean: mean_of(&kl_mean)?,
            mean_kl_std: mean_of(&kl_std)?,
            std_min_mean: mean_of(&std.min(D::Minus1)?)?,
            std_max_mean: mean_of(&std.max(D::Minus1)?)?,
            policy_grad_norm,
            critic_grad_norm,
            dual_grad_norm,
        })
    }

    /// Keeps the dual variables' pre-softplus values above their floors (Acme's clamps; as in RL-X, the
    /// penalty's temperature has none).
    fn clamp_duals(&self) -> Result<()> {
        let floors = [
            (&self.duals.log_eta, self.hp.min_log_temperature),
            (&self.duals.log_alpha_mean, self.hp.min_log_alpha),
            (&self.duals.log_alpha_stddev, self.hp.min_log_alpha),
        ];
        for (var, floor) in floors {
            let clamped = var.as_tensor().maximum(floor)?;
            var.set(&clamped)?;
        }
        Ok(())
    }

    /// The target networks take the online networks' weights.
    pub fn update_targets(&self) -> Result<()> {
        copy_vars(&self.target_policy.vars(), &self.policy.vars())?;
        copy_vars(&self.target_critic.vars(), &self.critic.vars())
    }
}

/// Checkpoint names: `policy.i`, `critic.i`, `target_policy.i`, `target_critic.i`, `acting_policy.i`,
/// `duals.i`.
impl Checkpointed for Agent {
    fn variables(&self) -> Vec<(String, Var)> {
        let mut vars = numbered("policy", self.policy.vars());
        vars.extend(numbered("critic", self.critic.vars()));
        vars.extend(numbered("target_policy", self.target_policy.vars()));
        vars.extend(numbered("target_critic", self.target_critic.vars()));
        vars.extend(numbered("acting_policy", self.acting_policy.vars()));
        vars.extend(numbered("duals", self.duals.vars()));
        vars
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            ("policy_optimizer", &mut self.policy_optimizer),
            ("critic_optimizer", &mut self.critic_optimizer),
            ("dual_optimizer", &mut self.dual_optimizer),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use rand::{Rng, SeedableRng};

    fn agent_with(flags: &[&str]) -> Agent {
        let args = ["mpo", "--nr-atoms", "5", "--v-min", "-2", "--v-max", "2"];
        let config = crate::config::Config::parse_from(args.iter().chain(flags));
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        Agent::new(&config.hp, (3, &ObservationIndices::default()), 2, &mut rng).unwrap()
    }

    fn agent() -> Agent {
        agent_with(&[])
    }

    fn values(var: &Var) -> Vec<f32> {
        var.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
    }

    /// A batch of 4 transitions of a 3-d observation, 2-d action env.
    fn some_batch() -> (Batch, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut draw =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.5..1.5)).collect() };
        let batch = Batch {
            observations: draw(12),
            next_observations: draw(12),
            actions: draw(8),
            rewards: draw(4),
            terminations: vec![0.0; 4],
            indices: vec![0, 1, 2, 3],
        };
        (batch, vec![0.99; 4])
    }

    /// RL-X's init: torso weights within 0.333 sqrt(3 / fan_in), zero biases everywhere; heads tiny (variance
    /// 1e-4 / fan_in and 1e-5 / fan_in, truncated at 2 standard deviations).
    #[test]
    fn networks_start_as_rlx_initialises_them() {
        let agent = agent_with(&["--nr-hidden-units", "64"]);
        let torso = &agent.policy.torso;
        let bound = |fan_in: f32| 0.333 * (3.0 / fan_in).sqrt() + 1e-6;
        assert!(values(&torso.input.weight).iter().all(|w| w.abs() <= bound(3.0)));
        for layer in &torso.hidden {
            let w = values(&layer.weight);
            assert!(w.iter().all(|w| w.abs() <= bound(64.0)));
            assert!(w.iter().any(|w| w.abs() > 0.5 * bound(64.0)), "uniform over the whole range");
        }
        let critic_head = values(&agent.critic.head.weight);
        let head_bound = 2.0 * (1e-5f32 / 64.0).sqrt() / 0.8796 + 1e-7;
        assert!(critic_head.iter().all(|w| w.abs() <= head_bound), "critic head");
        let mean_head = values(&agent.policy.mean.weight);
        assert!(mean_head.iter().all(|w| w.abs() <= 2.0 * (1e-4f32 / 64.0).sqrt() / 0.8796 + 1e-7));
        let biases = [&torso.input.bias, &agent.policy.mean.bias, &agent.critic.head.bias];
        assert!(biases.iter().all(|b| values(b).iter().all(|&x| x == 0.0)));
        assert!(agent
            .critic
            .torso
            .hidden
            .iter()
            .all(|l| values(&l.bias).iter().all(|&x| x == 0.0)));
    }

    /// Evaluation and test mode act with the online policy (RL-X's): after an update moves it, the
    /// deterministic action changes while the acting copy, not yet refreshed, still acts as before.
    #[test]
    fn evaluation_acts_with_the_online_policy() {
        let mut agent = agent();
        let obs = [0.3, -0.2, 0.9];
        let (before, acting_before) = (
            agent.act_deterministic(&obs, 3).unwrap(),
            agent
                .acting_policy
                .forward(&batch(&obs, 3).unwrap())
                .unwrap()
                .0
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        let (data, discounts) = some_batch();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..5 {
            agent.update((&data, &discounts), 3, &mut rng).unwrap();
        }
        let acting_after: Vec<f32> = agent
            .acting_policy
            .forward(&batch(&obs, 3).unwrap())
            .unwrap()
            .0
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(acting_before, acting_after, "the acting copy waits for actor_update_period");
        let online: Vec<f32> = agent
            .policy
            .forward(&batch(&obs, 3).unwrap())
            .unwrap()
            .0
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(agent.act_deterministic(&obs, 3).unwrap(), online);
        assert_ne!(online, before, "the updates moved the online policy");
    }

    /// Without action clipping there is no out-of-bound penalty (RL-X): its temperature stays at its initial
    /// value and logs 0; with clipping it learns.
    #[test]
    fn the_penalty_exists_only_with_action_clipping() {
        let (data, discounts) = some_batch();
        for (clipping, moves) in [("false", false), ("true", true)] {
            let mut agent = agent_with(&["--action-clipping", clipping]);
            let before = values(&agent.duals.log_penalty_temperature);
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            let metrics = agent.update((&data, &discounts), 3, &mut rng).unwrap();
            let after = values(&agent.duals.log_penalty_temperature);
            assert_eq!(before != after, moves, "clipping {clipping}: {before:?} -> {after:?}");
            assert_eq!(metrics.penalty_temperature > 0.0, moves, "clipping {clipping}");
        }
    }

    /// The C51 projection keeps each row's mass and its mean (inside the support), and clips outside it.
    #[test]
    fn projection_keeps_mass_and_mean_and_clips_at_the_support_ends() {
        let agent = agent();
        // Support -2, -1, 0, 1, 2. Row 0: all mass at 0, shifted by r = 0.25 (discount 0.5): between 0 and 1.
        // Row 1: uniform, r = 0, discount 1: unchanged. Row 2: r = 10: everything at the top atom.
        let probabilities = [
            0.0, 0.0, 1.0, 0.0, 0.0, //
            0.2, 0.2, 0.2, 0.2, 0.2, //
            0.2, 0.2, 0.2, 0.2, 0.2,
        ];
        let projected = agent.project(&probabilities, &[0.25, 0.0, 10.0], &[0.5, 1.0, 0.5]);
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        assert!(close(&projected[0..5], &[0.0, 0.0, 0.75, 0.25, 0.0]), "{projected:?}");
        assert!(close(&projected[5..10], &[0.2; 5]), "{projected:?}");
        assert!(close(&projected[10..15], &[0.0, 0.0, 0.0, 0.0, 1.0]), "{projected:?}");
    }

    /// The E-step's weights are a softmax over the samples of each state; with epsilon 0 the temperature's
    /// loss t log mean exp(v / t) falls from max v towards mean v as t grows (epsilon t is what stops it).
    #[test]
    fn e_step_weights_are_a_softmax_over_samples() {
        let device = Device::Cpu;
        let values = Tensor::new(&[[1.0f32, 0.0], [0.0, 0.0], [-1.0, 0.0]], &device).unwrap();
        let temperature = Tensor::new(&[1.0f32], &device).unwrap();
        let (weights, _) = weights_and_temperature_loss(&values, &temperature, 0.1).unwrap();
        let w: Vec<Vec<f32>> = weights.to_vec2().unwrap();
        let e = std::f32::consts::E;
        let total = e + 1.0 + 1.0 / e;
        assert!((w[0][0] - e / total).abs() < 1e-6 && (w[2][0] - 1.0 / e / total).abs() < 1e-6);
        assert!(w.iter().all(|row| (row[1] - 1.0 / 3.0).abs() < 1e-6));
        let loss_at = |t: f32| {
            let t = Tensor::new(&[t], &device).unwrap();
            let (_, loss) = weights_and_temperature_loss(&values, &t, 0.0).unwrap();
            loss.to_scalar::<f32>().unwrap()
        };
        assert!(loss_at(2.0) < loss_at(1.0) && loss_at(1.0) < loss_at(0.5));
        assert!(loss_at(0.01) <= 1.0 + 1e-4, "bounded by the largest value");
    }
}
