//! ESPO's update: PPO's agent and rollout, with the clipped surrogate replaced by the plain one and an
//! early stop on how far the policy moved (Sun et al. 2022, "You May Not Need Ratio Clipping in PPO"), as
//! RL-X does it.

use crate::config::{DeltaCalcOperator, Hyperparameters};
use crate::networks::Agent;
use anyhow::Result;
use candle_core::Tensor;
use envs::nn::batch;
use envs::rollout_buffer::{explained_variance, Minibatch, RolloutBuffer};
use envs::ObservationIndices;
use rand_chacha::ChaCha8Rng;

/// What one iteration's update logs, under RL-X's names: the last step's losses, KL, stopping statistic and
/// gradient norms (RL-X's choice), the steps taken, how well the critic explained the rollout's returns and
/// (Gaussian policies) the mean standard deviation after the update.
pub type Metrics = Vec<(&'static str, f64)>;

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

/// A new agent: RL-X's networks and Adam for this algorithm's hyperparameters.
pub fn new_agent(
    hp: &Hyperparameters,
    observations: (usize, Option<[usize; 3]>, &ObservationIndices),
    actions: (usize, bool),
    rng: &mut ChaCha8Rng,
) -> Result<Agent> {
    let networks = (hp.nr_hidden_units as usize, hp.std_dev);
    Agent::new(observations, actions, networks, (hp.learning_rate, hp.max_grad_norm), rng)
}

/// Up to `max_epochs` gradient steps, each on a fresh minibatch drawn without replacement from the
/// rollout, with the unclipped surrogate -A ratio; stops after the step whose minibatch's |ratio - 1|
/// (mean or median, before the step) exceeds `max_ratio_delta`.
pub fn update(
    agent: &mut Agent,
    buffer: &RolloutBuffer,
    hp: &Hyperparameters,
    rng: &mut ChaCha8Rng,
) -> Result<(Metrics, u64)> {
    let one_hot = agent.policy.is_discrete().then_some(agent.policy.action_dim);
    let total = buffer.len * buffer.nr_envs;
    // main checks that a minibatch fits in the rollout.
    let minibatch_size = (hp.minibatch_size as usize).min(total);
    let (mut last, mut steps) = ([0.0f64; 7], 0u64);
    let mut minibatch = Minibatch::default();
    for _ in 0..hp.max_epochs {
        let indices = rand::seq::index::sample(rng, total, minibatch_size);
        buffer.gather(indices.iter(), one_hot, &mut minibatch);
        let n = minibatch.len();
        let obs = minibatch.observation_batch(agent.obs_dim())?;
        let actions = batch(&minibatch.actions, minibatch.actions.len() / n)?;
        let old_log_probs = Tensor::from_slice(&minibatch.old_log_probs, n, obs.device())?;
        let advantages = Tensor::from_slice(&minibatch.advantages, n, obs.device())?;
        let returns = Tensor::from_slice(&minibatch.returns, n, obs.device())?;

        // The policy's and the critic's steps share nothing: with two update threads they run side by
        // side (as in ppo).
        let (policy, policy_optimizer) = (&agent.policy, &mut agent.policy_optimizer);
        let (critic, critic_optimizer) = (&agent.critic, &mut agent.critic_optimizer);
        let (policy_step, critic_step) = envs::nn::side_by_side(
            || -> Result<_> {
                // Policy: maximise ratio A, plus the entropy bonus.
                let evaluation = policy.evaluate(&obs, &actions)?;
                let log_ratio = (&evaluation.log_prob - &old_log_probs)?;
                let ratio = log_ratio.exp()?;
                let policy_gradient_loss = surrogate_loss(&ratio, &advantages)?;
                // RL-X logs the entropy itself as `loss/entropy_loss`; the loss term is its negative.
                let entropy = evaluation.entropy.mean_all()?;
                let policy_loss = (&policy_gradient_loss - (&entropy * hp.entropy_coef)?)?;
                let policy_grad_norm = policy_optimizer.minimize(&policy_loss)?;
                Ok((policy_gradient_loss, entropy, ratio, log_ratio, policy_grad_norm))
            },
            || -> Result<_> {
                let critic_loss = critic_loss(&critic.forward(&obs)?, &returns, hp.critic_coef)?;
                let critic_grad_norm = critic_optimizer.minimize(&critic_loss)?;
                Ok((critic_loss, critic_grad_norm))
            },
        );
        let (policy_gradient_loss, entropy, ratio, log_ratio, policy_grad_norm) = policy_step?;
        let (critic_loss, critic_grad_norm) = critic_step?;

        // The stopping statistic and the KL estimate (r - 1) - log r, from the pre-step ratio.
        let (ratios, log_ratios): (Vec<f32>, Vec<f32>) = (ratio.to_vec1()?, log_ratio.to_vec1()?);
        let delta = ratio_delta(&ratios, hp.delta_calc_operator);
        let approx_kl =
            ratios.iter().zip(&log_ratios).map(|(r, l)| f64::from(r - 1.0 - l)).sum::<f64>()
                / ratios.len() as f64;
        let scalar = |t: &Tensor| -> Result<f64> { Ok(f64::from(t.to_scalar::<f32>()?)) };
        let losses = [scalar(&policy_gradient_loss)?, scalar(&critic_loss)?, scalar(&entropy)?];
        last =
            [losses[0], losses[1], losses[2], approx_kl, delta, policy_grad_norm, critic_grad_norm];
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
    if let Some(std_dev) = agent.mean_std_dev()? {
        metrics.push(("policy/std_dev", std_dev));
    }
    Ok((metrics, steps))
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
