//! PPO's update: the clipped-surrogate and critic losses over a rollout's minibatches (Schulman et al.
//! 2017, "Proximal Policy Optimization Algorithms"), as RL-X does it. Acting is the agent's own
//! (`networks::Agent`).

use crate::config::Hyperparameters;
use crate::networks::Agent;
use anyhow::Result;
use candle_core::Tensor;
use envs::nn::{batch, Evaluation};
use envs::rollout_buffer::{explained_variance, Minibatch, RolloutBuffer};
use envs::ObservationIndices;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// What one iteration's update logs, under RL-X's names: means over its minibatch steps, how well the
/// critic explained the rollout's returns and (Gaussian policies) the mean standard deviation after it.
pub type Metrics = Vec<(&'static str, f64)>;

/// The clipped surrogate objective, as a loss: -mean(min(ratio A, clip(ratio, 1 - eps, 1 + eps) A)).
pub fn clipped_surrogate_loss(
    ratio: &Tensor,
    advantages: &Tensor,
    clip_range: f32,
) -> Result<Tensor> {
    let unclipped = (ratio * advantages)?;
    let clipped = (ratio.clamp(1.0 - clip_range, 1.0 + clip_range)? * advantages)?;
    Ok(unclipped.minimum(&clipped)?.mean_all()?.neg()?)
}

/// The critic's loss: critic_coef * 0.5 mean (V - R)^2.
pub fn critic_loss(values: &Tensor, returns: &Tensor, critic_coef: f64) -> Result<Tensor> {
    Ok(((values - returns)?.sqr()?.mean_all()? * (0.5 * critic_coef))?)
}

/// From the pre-step ratios r: the KL estimate mean((r - 1) - log r), and the fraction clipped.
pub fn ratio_diagnostics(ratios: &[f32], log_ratios: &[f32], clip_range: f32) -> (f64, f64) {
    let n = ratios.len() as f64;
    let approx_kl =
        ratios.iter().zip(log_ratios).map(|(r, l)| f64::from(r - 1.0 - l)).sum::<f64>() / n;
    let clip_fraction = ratios.iter().filter(|r| (*r - 1.0).abs() > clip_range).count() as f64 / n;
    (approx_kl, clip_fraction)
}

/// A new agent: RL-X's networks (or, with `--shared-torso`, one CNN for both) and Adam for this
/// algorithm's hyperparameters.
pub fn new_agent(
    hp: &Hyperparameters,
    observations: (usize, Option<[usize; 3]>, &ObservationIndices),
    actions: (usize, bool),
    rng: &mut ChaCha8Rng,
) -> Result<Agent> {
    let networks = (hp.nr_hidden_units as usize, hp.std_dev, hp.shared_torso);
    Agent::new(observations, actions, networks, (hp.learning_rate, hp.max_grad_norm), rng)
}

/// The policy's side of a minibatch step: the clipped surrogate, the entropy, and the ratios for the
/// diagnostics.
struct PolicyTerms {
    policy_gradient_loss: Tensor,
    /// RL-X logs the entropy itself as `loss/entropy_loss`; the loss term is its negative.
    entropy: Tensor,
    /// policy_gradient_loss - entropy_coef * entropy: what the policy minimises.
    policy_loss: Tensor,
    ratio: Tensor,
    log_ratio: Tensor,
}

fn policy_terms(
    evaluation: Evaluation,
    old_log_probs: &Tensor,
    advantages: &Tensor,
    hp: &Hyperparameters,
) -> Result<PolicyTerms> {
    // Maximise min(ratio A, clip(ratio) A), plus the entropy bonus.
    let log_ratio = (&evaluation.log_prob - old_log_probs)?;
    let ratio = log_ratio.exp()?;
    let policy_gradient_loss = clipped_surrogate_loss(&ratio, advantages, hp.clip_range as f32)?;
    let entropy = evaluation.entropy.mean_all()?;
    let policy_loss = (&policy_gradient_loss - (&entropy * hp.entropy_coef)?)?;
    Ok(PolicyTerms { policy_gradient_loss, entropy, policy_loss, ratio, log_ratio })
}

/// `nr_epochs` passes over the rollout in shuffled minibatches; each minibatch takes one clipped
/// gradient step of the policy and one of the critic (with a shared torso: one step of their summed loss).
pub fn update(
    agent: &mut Agent,
    buffer: &RolloutBuffer,
    hp: &Hyperparameters,
    rng: &mut ChaCha8Rng,
) -> Result<(Metrics, u64)> {
    let one_hot = agent.discrete_actions();
    let clip = hp.clip_range as f32;
    let obs_dim = agent.obs_dim();
    let (mut sums, mut steps) = ([0.0f64; 7], 0u64);
    let mut order: Vec<usize> = (0..buffer.len * buffer.nr_envs).collect();
    let mut minibatch = Minibatch::default();
    for _ in 0..hp.nr_epochs {
        order.shuffle(rng);
        for indices in order.chunks_exact(hp.minibatch_size as usize) {
            buffer.gather(indices.iter().copied(), one_hot, &mut minibatch);
            let n = minibatch.len();
            let obs = minibatch.observation_batch(obs_dim)?;
            let actions = batch(&minibatch.actions, minibatch.actions.len() / n)?;
            let old_log_probs = Tensor::from_slice(&minibatch.old_log_probs, n, obs.device())?;
            let advantages = Tensor::from_slice(&minibatch.advantages, n, obs.device())?;
            let returns = Tensor::from_slice(&minibatch.returns, n, obs.device())?;

            let (terms, critic_loss, grad_norms) = match agent {
                Agent::Separate(agent) => {
                    // The policy's and the critic's steps share nothing: with two update threads they
                    // run side by side.
                    let (policy, policy_optimizer) = (&agent.policy, &mut agent.policy_optimizer);
                    let (critic, critic_optimizer) = (&agent.critic, &mut agent.critic_optimizer);
                    let (policy_step, critic_step) = envs::nn::side_by_side(
                        || -> Result<_> {
                            let evaluation = policy.evaluate(&obs, &actions)?;
                            let terms = policy_terms(evaluation, &old_log_probs, &advantages, hp)?;
                            let grad_norm = policy_optimizer.minimize(&terms.policy_loss)?;
                            Ok((terms, grad_norm))
                        },
                        || -> Result<_> {
                            let values = critic.forward(&obs)?;
                            let critic_loss = critic_loss(&values, &returns, hp.critic_coef)?;
                            let grad_norm = critic_optimizer.minimize(&critic_loss)?;
                            Ok((critic_loss, grad_norm))
                        },
                    );
                    let ((terms, policy_grad_norm), (critic_loss, critic_grad_norm)) =
                        (policy_step?, critic_step?);
                    (terms, critic_loss, [policy_grad_norm, critic_grad_norm])
                }
                Agent::Shared(agent) => {
                    // One loss through one torso (SB3's and CleanRL's): its gradient is clipped as a whole.
                    let (evaluation, values) = agent.evaluate(&obs, &actions)?;
                    let terms = policy_terms(evaluation, &old_log_probs, &advantages, hp)?;
                    let critic_loss = critic_loss(&values, &returns, hp.critic_coef)?;
                    let grad_norm =
                        agent.optimizer.minimize(&(&terms.policy_loss + &critic_loss)?)?;
                    (terms, critic_loss, [grad_norm, 0.0])
                }
            };

            let (approx_kl, clip_fraction) =
                ratio_diagnostics(&terms.ratio.to_vec1()?, &terms.log_ratio.to_vec1()?, clip);
            let scalar = |t: &Tensor| -> Result<f64> { Ok(f64::from(t.to_scalar::<f32>()?)) };
            let step = [
                scalar(&terms.policy_gradient_loss)?,
                scalar(&critic_loss)?,
                scalar(&terms.entropy)?,
                approx_kl,
                clip_fraction,
                grad_norms[0],
                grad_norms[1],
            ];
            sums.iter_mut().zip(step).for_each(|(sum, value)| *sum += value);
            steps += 1;
        }
    }
    let mean = |i: usize| sums[i] / steps.max(1) as f64;
    let mut metrics = vec![
        ("loss/policy_gradient_loss", mean(0)),
        ("loss/critic_loss", mean(1)),
        ("loss/entropy_loss", mean(2)),
        ("policy_ratio/approx_kl", mean(3)),
        ("policy_ratio/clip_fraction", mean(4)),
    ];
    match agent {
        Agent::Separate(_) => metrics.extend([
            ("gradients/policy_grad_norm", mean(5)),
            ("gradients/critic_grad_norm", mean(6)),
        ]),
        Agent::Shared(_) => metrics.push(("gradients/grad_norm", mean(5))),
    }
    metrics
        .push(("v_value/explained_variance", explained_variance(&buffer.values, &buffer.returns)));
    if let Some(std_dev) = agent.mean_std_dev()? {
        metrics.push(("policy/std_dev", std_dev));
    }
    Ok((metrics, steps))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// With A = [1, -1, 2] and ratios [1.5, 0.5, 1.1], clip 0.2: min(r A, clip(r) A) = [1.2, -0.8, 2.2]
    /// (the positive advantage's gain is capped at 1.2, the negative one keeps the worse 0.5 -> -0.8 after
    /// clipping to 0.8), so the loss is -(1.2 - 0.8 + 2.2) / 3.
    #[test]
    fn the_clipped_surrogate_by_hand() {
        let device = Device::Cpu;
        let ratio = Tensor::new(&[1.5f32, 0.5, 1.1], &device).unwrap();
        let advantages = Tensor::new(&[1.0f32, -1.0, 2.0], &device).unwrap();
        let loss =
            clipped_surrogate_loss(&ratio, &advantages, 0.2).unwrap().to_scalar::<f32>().unwrap();
        assert!((loss + (1.2 - 0.8 + 2.2) / 3.0).abs() < 1e-6, "{loss}");
        let critic = critic_loss(
            &Tensor::new(&[1.0f32, 2.0], &device).unwrap(),
            &Tensor::new(&[0.0f32, 0.0], &device).unwrap(),
            0.5,
        );
        assert!((critic.unwrap().to_scalar::<f32>().unwrap() - 0.25 * 2.5).abs() < 1e-6);
        let (kl, clipped) =
            ratio_diagnostics(&[1.5, 0.5, 1.1], &[1.5f32.ln(), 0.5f32.ln(), 1.1f32.ln()], 0.2);
        assert!((clipped - 2.0 / 3.0).abs() < 1e-12);
        let expected_kl = [1.5f64, 0.5, 1.1].iter().map(|r| r - 1.0 - r.ln()).sum::<f64>() / 3.0;
        assert!((kl - expected_kl).abs() < 1e-6, "{kl} vs {expected_kl}");
    }
}
