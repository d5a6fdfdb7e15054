//! n-step transitions: collected per env copy as episodes unfold, then kept in a fixed-size ring of flat
//! `f32` arrays, sampled uniformly with replacement.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    action_dim: usize,
    observations: Vec<f32>,
    /// The true next observation of each transition (the final one where an episode ended).
    next_observations: Vec<f32>,
    /// Actions in the policy's [-1, 1] space, before rescaling to the env's bounds.
    actions: Vec<f32>,
    rewards: Vec<f32>,
    /// gamma^k for a transition of k rewards that bootstraps, 0 where the episode terminated within it.
    discounts: Vec<f32>,
    len: usize,
    next: usize,
}

/// One field of all stored transitions, `width` values per transition.
pub struct SavedArray<'a> {
    pub name: &'static str,
    pub values: &'a [f32],
    pub width: usize,
}

/// A sampled batch, reusing its buffers between samples.
#[derive(Default)]
pub struct Batch {
    pub observations: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub actions: Vec<f32>,
    /// The discounted reward sum of each n-step transition.
    pub rewards: Vec<f32>,
    pub discounts: Vec<f32>,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, action_dim: usize) -> ReplayBuffer {
        ReplayBuffer {
            capacity,
            obs_dim,
            action_dim,
            observations: vec![0.0; capacity * obs_dim],
            next_observations: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * action_dim],
            rewards: vec![0.0; capacity],
            discounts: vec![0.0; capacity],
            len: 0,
            next: 0,
        }
    }

    /// Stores one transition, overwriting the oldest once full.
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        discount: f32,
    ) {
        let i = self.next;
        let (o, a) = (self.obs_dim, self.action_dim);
        self.observations[i * o..(i + 1) * o].copy_from_slice(obs);
        self.next_observations[i * o..(i + 1) * o].copy_from_slice(next_obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(action);
        self.rewards[i] = reward;
        self.discounts[i] = discount;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    pub fn len(&self) -> usize {
        self.len
    }

    /// The stored transitions as named (rows, width) arrays, for checkpoints.
    pub fn to_arrays(&self) -> Vec<SavedArray<'_>> {
        let (o, a, n) = (self.obs_dim, self.action_dim, self.len);
        let array = |name, values, width| SavedArray { name, values, width };
        vec![
            array("observations", &self.observations[..n * o], o),
            array("next_observations", &self.next_observations[..n * o], o),
            array("actions", &self.actions[..n * a], a),
            array("rewards", &self.rewards[..n], 1),
            array("discounts", &self.discounts[..n], 1),
        ]
    }

    /// Where the next transition will be written.
    pub fn write_position(&self) -> usize {
        self.next
    }

    /// Refills the buffer from [`Self::to_arrays`]'s output.
    pub fn restore(&mut self, arrays: &[(&str, Vec<f32>)], next: usize) -> anyhow::Result<()> {
        let mut len = None;
        for (name, values) in arrays {
            let (target, width) = match *name {
                "observations" => (&mut self.observations, self.obs_dim),
                "next_observations" => (&mut self.next_observations, self.obs_dim),
                "actions" => (&mut self.actions, self.action_dim),
                "rewards" => (&mut self.rewards, 1),
                "discounts" => (&mut self.discounts, 1),
                other => anyhow::bail!("unknown replay buffer array `{other}`"),
            };
            let n = values.len() / width.max(1);
            if n > self.capacity || *len.get_or_insert(n) != n {
                anyhow::bail!("saved replay buffer does not fit --buffer-size {}", self.capacity);
            }
            target[..values.len()].copy_from_slice(values);
        }
        self.len = len.unwrap_or(0);
        self.next = next % self.capacity;
        Ok(())
    }

    /// Fills `batch` with `size` transitions drawn uniformly (with replacement).
    pub fn sample(&self, size: usize, rng: &mut ChaCha8Rng, batch: &mut Batch) {
        let (o, a) = (self.obs_dim, self.action_dim);
        batch.observations.clear();
        batch.next_observations.clear();
        batch.actions.clear();
        batch.rewards.clear();
        batch.discounts.clear();
        for _ in 0..size {
            let i = rng.random_range(0..self.len);
            batch.observations.extend_from_slice(&self.observations[i * o..(i + 1) * o]);
            batch.next_observations.extend_from_slice(&self.next_observations[i * o..(i + 1) * o]);
            batch.actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            batch.rewards.push(self.rewards[i]);
            batch.discounts.push(self.discounts[i]);
        }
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
        buffer: &mut ReplayBuffer,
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
        let complete = |pending: &std::collections::VecDeque<(Vec<f32>, Vec<f32>, f32)>| {
            let mut sum = 0.0f32;
            let mut discount = 1.0f32;
            for (_, _, r) in pending {
                sum += discount * r;
                discount *= self.gamma;
            }
            (sum, if terminated { 0.0 } else { discount })
        };
        if episode_ended {
            while !self.pending.is_empty() {
                let (sum, discount) = complete(&self.pending);
                let (o, a, _) = self.pending.pop_front().expect("not empty");
                buffer.push(&o, &a, sum, next_obs, discount);
                self.spare.push((o, a));
            }
        } else if self.pending.len() == self.n {
            let (sum, discount) = complete(&self.pending);
            let (o, a, _) = self.pending.pop_front().expect("n pending");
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
        let mut buffer = ReplayBuffer::new(3, 1, 1);
        for t in 0..5 {
            let value = t as f32;
            buffer.push(&[value], &[value], value, &[value + 0.5], if t == 4 { 0.0 } else { 0.99 });
        }
        assert_eq!(buffer.len(), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut batch = Batch::default();
        buffer.sample(200, &mut rng, &mut batch);
        // Transitions 0 and 1 were overwritten by 3 and 4.
        assert!(batch.rewards.iter().all(|&r| (2.0..=4.0).contains(&r)));
        assert!(batch.rewards.contains(&2.0) && batch.rewards.contains(&4.0));
        for (i, &r) in batch.rewards.iter().enumerate() {
            assert_eq!(
                batch.next_observations[i],
                r + 0.5,
                "fields of one transition stay together"
            );
            assert_eq!(batch.discounts[i], if r == 4.0 { 0.0 } else { 0.99 });
        }
    }

    /// 3-step returns: full windows while the episode runs, every partial one at its end, discount 0 only
    /// for termination.
    #[test]
    fn n_step_transitions_sum_discounted_rewards_and_flush_at_episode_ends() {
        let mut buffer = ReplayBuffer::new(100, 1, 1);
        let mut collector = NStepCollector::new(3, 0.5, 1);
        // Episode 1: rewards 1, 2, 4, 8, truncated after the fourth step.
        for (t, r) in [1.0, 2.0, 4.0, 8.0].into_iter().enumerate() {
            let next = [t as f32 + 1.0];
            collector.push(&mut buffer, (&[t as f32], &[0.0], r), &next, false, t == 3);
        }
        // Episode 2: one step that terminates.
        collector.push(&mut buffer, (&[10.0], &[0.0], 16.0), &[11.0], true, true);
        let arrays = buffer.to_arrays();
        let get = |name: &str| arrays.iter().find(|a| a.name == name).unwrap().values.to_vec();
        assert_eq!(get("observations"), [0.0, 1.0, 2.0, 3.0, 10.0]);
        assert_eq!(get("rewards"), [1.0 + 1.0 + 1.0, 2.0 + 2.0 + 2.0, 4.0 + 4.0, 8.0, 16.0]);
        assert_eq!(get("next_observations"), [3.0, 4.0, 4.0, 4.0, 11.0]);
        assert_eq!(get("discounts"), [0.125, 0.125, 0.25, 0.5, 0.0]);
    }
}
