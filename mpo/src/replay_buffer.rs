//! MPO's replay: n-step transitions, collected per env copy as episodes unfold, in the shared uniform
//! replay ring of `envs` with each transition's bootstrap discount kept beside it.

use envs::replay_buffer::{Batch, ReplayBuffer};
use rand_chacha::ChaCha8Rng;

/// The replay ring of n-step transitions (s_t, a_t, discounted reward sum, s_t+k) and, beside it, each
/// one's discount: gamma^k where s_t+k's value is bootstrapped, 0 where the episode terminated.
pub struct NStepReplayBuffer {
    pub ring: ReplayBuffer,
    /// Indexed like the ring's rows.
    pub discounts: Vec<f32>,
}

impl NStepReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, action_dim: usize) -> NStepReplayBuffer {
        NStepReplayBuffer {
            ring: ReplayBuffer::new(capacity, obs_dim, action_dim),
            discounts: vec![0.0; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.ring.len()
    }

    /// Stores one n-step transition (its termination is a discount of 0).
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward_sum: f32,
        next_obs: &[f32],
        discount: f32,
    ) {
        self.discounts[self.ring.write_position()] = discount;
        self.ring.push(obs, action, reward_sum, next_obs, discount == 0.0);
    }

    /// Fills `batch` and `discounts` with `size` transitions drawn uniformly (with replacement).
    pub fn sample(
        &self,
        size: usize,
        rng: &mut ChaCha8Rng,
        (batch, discounts): (&mut Batch, &mut Vec<f32>),
    ) {
        self.ring.sample(size, rng, batch);
        discounts.clear();
        discounts.extend(batch.indices.iter().map(|&i| self.discounts[i]));
    }

    /// The discounts of the stored transitions (what a checkpoint saves beside the ring).
    pub fn stored_discounts(&self) -> &[f32] {
        &self.discounts[..self.ring.len()]
    }

    /// Restores the discounts a checkpoint saved beside the ring's rows.
    pub fn restore_discounts(&mut self, saved: &[f32]) -> anyhow::Result<()> {
        if saved.len() != self.ring.len() {
            anyhow::bail!(
                "the saved replay buffer has {} discounts for {} transitions",
                saved.len(),
                self.ring.len()
            );
        }
        self.discounts[..saved.len()].copy_from_slice(saved);
        Ok(())
    }
}

/// One env copy's last steps, turned into n-step transitions: (s_t, a_t, r_t + gamma r_t+1 + ... +
/// gamma^(k-1) r_t+k-1, s_t+k, discount), k = n, or fewer where the episode ended. The discount is gamma^k
/// when the value of s_t+k is to be bootstrapped and 0 when the episode terminated (a truncated episode
/// bootstraps from its true final observation).
pub struct NStepCollector {
    n: usize,
    gamma: f32,
    obs_dim: usize,
    /// (observation, action, reward) of the pending steps, oldest first.
    pending: std::collections::VecDeque<(Vec<f32>, Vec<f32>, f32)>,
    /// Observation and action vectors of stored steps, reused so a step allocates nothing.
    spare: Vec<(Vec<f32>, Vec<f32>)>,
}

impl NStepCollector {
    pub fn new(n: usize, gamma: f64, obs_dim: usize) -> NStepCollector {
        NStepCollector {
            n,
            gamma: gamma as f32,
            obs_dim,
            pending: std::collections::VecDeque::with_capacity(n),
            spare: Vec::with_capacity(n),
        }
    }

    /// Records a step from `obs` with `action`, and stores in `buffer` every transition it completes:
    /// the oldest pending one once n steps are pending, all of them when the episode ends.
    pub fn push(
        &mut self,
        buffer: &mut NStepReplayBuffer,
        (obs, action, reward): (&[f32], &[f32], f32),
        next_obs: &[f32],
        terminated: bool,
        episode_ended: bool,
    ) {
        debug_assert_eq!(next_obs.len(), self.obs_dim);
        let (mut o, mut a) = self.spare.pop().unwrap_or_default();
        o.clear();
        o.extend_from_slice(obs);
        a.clear();
        a.extend_from_slice(action);
        self.pending.push_back((o, a, reward));
        if episode_ended {
            self.store_all_pending(buffer, next_obs, terminated);
        } else if self.pending.len() == self.n {
            let (sum, discount) = self.discounted_sum(terminated);
            let (o, a, _) = self.pending.pop_front().expect("n pending");
            buffer.push(&o, &a, sum, next_obs, discount);
            self.spare.push((o, a));
        }
    }

    /// The episode ended in a step that never happened (a socket client disconnected mid-step): the
    /// pending transitions end, truncated, at `obs`, the last observation that was real, and the
    /// interrupted step itself is not stored.
    pub fn end_before_interrupted_step(&mut self, buffer: &mut NStepReplayBuffer, obs: &[f32]) {
        self.store_all_pending(buffer, obs, false);
    }

    /// The pending rewards' discounted sum and the bootstrap discount (0 when the episode terminated).
    fn discounted_sum(&self, terminated: bool) -> (f32, f32) {
        let mut sum = 0.0f32;
        let mut discount = 1.0f32;
        for (_, _, r) in &self.pending {
            sum += discount * r;
            discount *= self.gamma;
        }
        (sum, if terminated { 0.0 } else { discount })
    }

    fn store_all_pending(
        &mut self,
        buffer: &mut NStepReplayBuffer,
        next_obs: &[f32],
        terminated: bool,
    ) {
        while !self.pending.is_empty() {
            let (sum, discount) = self.discounted_sum(terminated);
            let (o, a, _) = self.pending.pop_front().expect("not empty");
            buffer.push(&o, &a, sum, next_obs, discount);
            self.spare.push((o, a));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ring_overwrites_the_oldest_and_samples_only_stored_transitions() {
        let mut buffer = NStepReplayBuffer::new(3, 1, 1);
        for t in 0..5 {
            let value = t as f32;
            buffer.push(&[value], &[value], value, &[value + 0.5], if t == 4 { 0.0 } else { 0.99 });
        }
        assert_eq!(buffer.len(), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (mut batch, mut discounts) = (Batch::default(), Vec::new());
        buffer.sample(200, &mut rng, (&mut batch, &mut discounts));
        // Transitions 0 and 1 were overwritten by 3 and 4.
        assert!(batch.rewards.iter().all(|&r| (2.0..=4.0).contains(&r)));
        assert!(batch.rewards.contains(&2.0) && batch.rewards.contains(&4.0));
        for (i, &r) in batch.rewards.iter().enumerate() {
            assert_eq!(
                batch.next_observations[i],
                r + 0.5,
                "fields of one transition stay together"
            );
            assert_eq!(discounts[i], if r == 4.0 { 0.0 } else { 0.99 });
            assert_eq!(batch.terminations[i], if r == 4.0 { 1.0 } else { 0.0 });
        }
    }

    /// 3-step returns: full windows while the episode runs, every partial one at its end, discount 0 only
    /// for termination.
    #[test]
    fn n_step_transitions_sum_discounted_rewards_and_flush_at_episode_ends() {
        let mut buffer = NStepReplayBuffer::new(100, 1, 1);
        let mut collector = NStepCollector::new(3, 0.5, 1);
        // Episode 1: rewards 1, 2, 4, 8, truncated after the fourth step.
        for (t, r) in [1.0, 2.0, 4.0, 8.0].into_iter().enumerate() {
            let next = [t as f32 + 1.0];
            collector.push(&mut buffer, (&[t as f32], &[0.0], r), &next, false, t == 3);
        }
        // Episode 2: one step that terminates.
        collector.push(&mut buffer, (&[10.0], &[0.0], 16.0), &[11.0], true, true);
        let arrays = buffer.ring.to_arrays();
        let get = |name: &str| arrays.iter().find(|a| a.name == name).unwrap().values.to_f32();
        assert_eq!(get("observations"), [0.0, 1.0, 2.0, 3.0, 10.0]);
        assert_eq!(get("rewards"), [1.0 + 1.0 + 1.0, 2.0 + 2.0 + 2.0, 4.0 + 4.0, 8.0, 16.0]);
        assert_eq!(get("next_observations"), [3.0, 4.0, 4.0, 4.0, 11.0]);
        assert_eq!(buffer.stored_discounts(), [0.125, 0.125, 0.25, 0.5, 0.0]);
    }

    /// A disconnect mid-step: the two pending steps end, truncated, at the last real observation, and the
    /// interrupted step leaves nothing behind.
    #[test]
    fn an_interrupted_step_ends_the_pending_transitions_without_itself() {
        let mut buffer = NStepReplayBuffer::new(100, 1, 1);
        let mut collector = NStepCollector::new(3, 0.5, 1);
        collector.push(&mut buffer, (&[0.0], &[0.0], 1.0), &[1.0], false, false);
        collector.push(&mut buffer, (&[1.0], &[0.0], 2.0), &[2.0], false, false);
        collector.end_before_interrupted_step(&mut buffer, &[2.0]);
        let arrays = buffer.ring.to_arrays();
        let get = |name: &str| arrays.iter().find(|a| a.name == name).unwrap().values.to_f32();
        assert_eq!(get("observations"), [0.0, 1.0]);
        assert_eq!(get("rewards"), [1.0 + 1.0, 2.0]);
        assert_eq!(get("next_observations"), [2.0, 2.0]);
        assert_eq!(buffer.stored_discounts(), [0.25, 0.5]);
        // The next episode starts clean.
        collector.push(&mut buffer, (&[5.0], &[0.0], 4.0), &[6.0], true, true);
        assert_eq!(buffer.len(), 3);
    }
}
