//! The ESPO agent: PPO's sampling and networks, with the clipped surrogate replaced by the plain one and an
//! early stop on how far the policy moved (Sun et al. 2022, "You May Not Need Ratio Clipping in PPO"), as
//! RL-X does it.

use crate::config::{DeltaCalcOperator, Hyperparameters};
use crate::networks::{Critic, Policy};
use anyhow::Result;
use candle_core::{Tensor, Var};
use envs::checkpoint::{numbered, Checkpointed};
use envs::nn::{batch, Adam};
use envs::rollout_buffer::{explained_variance, Minibatch, RolloutBuffer};
use envs::run::OnPolicyActions;
use rand_chacha::ChaCha8Rng;

/// What one iteration's update logs, under RL-X's names: the last step's losses, KL, stopping statistic and
/// gradient norms (RL-X's choice), the steps taken, how well the critic explained the rollout's returns and
/// (Gaussian policies) the mean standard deviation after the update.
pub type Metrics = Vec<(&'static str, f64)>;

pub struct Agent {
    pub policy: Policy,
    pub critic: Critic,
    pub policy_optimizer: Adam,
    pub critic_optimizer: Adam,
    obs_dim: usize,
}

/// The plain surrogate objective, as a loss: -mean(ratio A). No clipping: the early stop bounds the policy's
/// move.
pub fn surrogate_loss(ratio: &Tensor, advantages: &Tensor) -> Result<Tensor> {
    Ok((ratio * advantages)?.mean_all()?.neg()?)
}

/// The critic's loss: critic_coef * 0.5 mean (V - R)^2.
pub fn critic_loss(values: &Tensor, returns: &Tensor, critic_coef: f64) -> Result<Tensor> {
    Ok(((values - returns)?.sqr()?.mean_all()? * (0.5 * critic_coef))?)
}

/// ESPO's stopping statistic: the mean (or median) over a minibatch of |ratio - 1|, before the step.
pub fn ratio_delta(ratios: &[f32], operator: DeltaCalcOperator) -> f64 {
    let mut deltas: Vec<f64> = ratios.iter().map(|r| f64::from((r - 1.0).abs())).collect();
    match operator {
        DeltaCalcOperator::Mean => deltas.iter().sum::<f64>() / deltas.len() as f64,
        DeltaCalcOperator::Median => median(&mut deltas),
    }
}

/// The middle value (the mean of the two middle ones for an even count), reordering `values`.
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

impl Agent {
    /// `discrete`: a categorical policy over `action_dim` actions; otherwise a Gaussian. `image`: the
    /// (channels, height, width) of image observations, which get the Nature CNN instead of the MLP.
    pub fn new(
        hp: &Hyperparameters,
        (obs_dim, image): (usize, Option<[usize; 3]>),
        (action_dim, discrete): (usize, bool),
        rng: &mut ChaCha8Rng,
    ) -> Result<Agent> {
        let hidden = hp.nr_hidden_units as usize;
        let policy =
            Policy::new((obs_dim, image), (action_dim, discrete), hidden, hp.std_dev, rng)?;
        let critic = Critic::new(obs_dim, image, hidden, rng)?;
        Ok(Agent {
            policy_optimizer: Adam::new(policy.vars(), hp.learning_rate)
                .with_max_grad_norm(hp.max_grad_norm),
            critic_optimizer: Adam::new(critic.vars(), hp.learning_rate)
                .with_max_grad_norm(hp.max_grad_norm),
            policy,
            critic,
            obs_dim,
        })
    }

    /// Up to `max_epochs` gradient steps, each on a fresh minibatch drawn without replacement from the
    /// rollout, with the unclipped surrogate -A ratio; stops after the step whose minibatch's |ratio - 1|
    /// (mean or median, before the step) exceeds `max_ratio_delta`.
    pub fn update(
        &mut self,
        buffer: &RolloutBuffer,
        hp: &Hyperparameters,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Metrics, u64)> {
        let one_hot = self.policy.is_discrete().then_some(self.policy.action_dim);
        let total = buffer.len * buffer.nr_envs;
        // main checks that a minibatch fits in the rollout.
        let minibatch_size = (hp.minibatch_size as usize).min(total);
        let (mut last, mut steps) = ([0.0f64; 7], 0u64);
        let mut minibatch = Minibatch::default();
        for _ in 0..hp.max_epochs {
            let indices = rand::seq::index::sample(rng, total, minibatch_size);
            buffer.gather(indices.iter(), one_hot, &mut minibatch);
            let n = minibatch.len();
            let obs = batch(&minibatch.observations, self.obs_dim)?;
            let actions = batch(&minibatch.actions, minibatch.actions.len() / n)?;
            let old_log_probs = Tensor::from_slice(&minibatch.old_log_probs, n, obs.device())?;
            let advantages = Tensor::from_slice(&minibatch.advantages, n, obs.device())?;
            let returns = Tensor::from_slice(&minibatch.returns, n, obs.device())?;

            // Policy: maximise ratio A, plus the entropy bonus.
            let evaluation = self.policy.evaluate(&obs, &actions)?;
            let log_ratio = (&evaluation.log_prob - &old_log_probs)?;
            let ratio = log_ratio.exp()?;
            let policy_gradient_loss = surrogate_loss(&ratio, &advantages)?;
            let entropy_loss = evaluation.entropy.mean_all()?.neg()?;
            let policy_loss = (&policy_gradient_loss + (&entropy_loss * hp.entropy_coef)?)?;
            let policy_grad_norm = self.policy_optimizer.minimize(&policy_loss)?;

            let critic_loss = critic_loss(&self.critic.forward(&obs)?, &returns, hp.critic_coef)?;
            let critic_grad_norm = self.critic_optimizer.minimize(&critic_loss)?;

            // The stopping statistic and the KL estimate (r - 1) - log r, from the pre-step ratio.
            let (ratios, log_ratios): (Vec<f32>, Vec<f32>) =
                (ratio.to_vec1()?, log_ratio.to_vec1()?);
            let delta = ratio_delta(&ratios, hp.delta_calc_operator);
            let approx_kl =
                ratios.iter().zip(&log_ratios).map(|(r, l)| f64::from(r - 1.0 - l)).sum::<f64>()
                    / ratios.len() as f64;
            let scalar = |t: &Tensor| -> Result<f64> { Ok(f64::from(t.to_scalar::<f32>()?)) };
            let losses =
                [scalar(&policy_gradient_loss)?, scalar(&critic_loss)?, scalar(&entropy_loss)?];
            last = [
                losses[0],
                losses[1],
                losses[2],
                approx_kl,
                delta,
                policy_grad_norm,
                critic_grad_norm,
            ];
            steps += 1;
            // A non-finite loss ends the update here; the run's loss guard stops training on it.
            if delta > hp.max_ratio_delta || !losses.iter().all(|l| l.is_finite()) {
                break;
            }
        }
        let mut metrics = vec![
            ("loss/policy_gradient_loss", last[0]),
            ("loss/critic_loss", last[1]),
            ("loss/entropy_loss", last[2]),
            ("policy_ratio/approx_kl", last[3]),
            ("policy_ratio/ratio_delta", last[4]),
            ("optim/nr_epochs", steps as f64),
            ("gradients/policy_grad_norm", last[5]),
            ("gradients/critic_grad_norm", last[6]),
            ("v_value/explained_variance", explained_variance(&buffer.values, &buffer.returns)),
        ];
        let stds = self.policy.std_devs()?;
        if !stds.is_empty() {
            metrics.push((
                "policy/std_dev",
                stds.iter().map(|&s| f64::from(s)).sum::<f64>() / stds.len() as f64,
            ));
        }
        Ok((metrics, steps))
    }

    pub fn set_learning_rate(&mut self, learning_rate: f64) {
        self.optimizers().into_iter().for_each(|(_, o)| o.learning_rate = learning_rate);
    }

    /// Samples one action per row of `observations` (one forward pass for all copies), with its
    /// log-probability and the critic's value.
    pub fn act(&self, observations: &[f32], rng: &mut ChaCha8Rng) -> Result<OnPolicyActions> {
        let sample = self.policy.act(observations, self.obs_dim, rng)?;
        let values = self.values(observations)?;
        Ok(OnPolicyActions { actions: sample.actions, log_probs: sample.log_probs, values })
    }

    /// The deterministic action for each row: the Gaussian's mean, or the most likely discrete action.
    pub fn act_deterministic(&self, observations: &[f32]) -> Result<Vec<f32>> {
        self.policy.act_deterministic(observations, self.obs_dim)
    }

    pub fn values(&self, observations: &[f32]) -> Result<Vec<f32>> {
        self.critic.values(observations, self.obs_dim)
    }
}

/// Checkpoint names: `policy.i`, `critic.i`.
impl Checkpointed for Agent {
    fn variables(&self) -> Vec<(String, Var)> {
        let mut vars = numbered("policy", self.policy.vars());
        vars.extend(numbered("critic", self.critic.vars()));
        vars
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            ("policy_optimizer", &mut self.policy_optimizer),
            ("critic_optimizer", &mut self.critic_optimizer),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The surrogate is -mean(r A) with no clipping; the stopping statistic is the mean (or median) of
    /// |r - 1|: for r = [1.5, 0.9, 1.0, 0.7] that is 0.225 (median 0.2), below the default 0.25, while
    /// [1.5, 0.5] (0.5) would stop the iteration.
    #[test]
    fn the_surrogate_and_the_stop_rule_by_hand() {
        let device = Device::Cpu;
        let ratio = Tensor::new(&[1.5f32, 0.5], &device).unwrap();
        let advantages = Tensor::new(&[1.0f32, -1.0], &device).unwrap();
        let loss = surrogate_loss(&ratio, &advantages).unwrap().to_scalar::<f32>().unwrap();
        assert!((loss + (1.5 - 0.5) / 2.0).abs() < 1e-6, "{loss}");
        let ratios = [1.5f32, 0.9, 1.0, 0.7];
        assert!((ratio_delta(&ratios, DeltaCalcOperator::Mean) - 0.225).abs() < 1e-6);
        assert!((ratio_delta(&ratios, DeltaCalcOperator::Median) - 0.2).abs() < 1e-6);
        assert!(ratio_delta(&[1.5, 0.5], DeltaCalcOperator::Mean) > 0.25);
    }
}
