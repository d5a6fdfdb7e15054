//! The uniform replay buffer of the off-policy algorithms: a fixed-size ring of transitions in flat `f32`
//! arrays, sampled uniformly with replacement. `envs::checkpoint` saves and restores it with `models/latest`.

use crate::vector::VecStep;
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
    /// 1 where the transition terminated the episode (no bootstrap); truncation stays 0.
    terminations: Vec<f32>,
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
    pub rewards: Vec<f32>,
    pub terminations: Vec<f32>,
    /// Where in the buffer each row came from (for columns an algorithm keeps beside the buffer).
    pub indices: Vec<usize>,
}

impl ReplayBuffer {
    /// The names of the arrays [`ReplayBuffer::to_arrays`] returns and [`ReplayBuffer::restore`] takes.
    pub const COLUMNS: [&'static str; 5] =
        ["observations", "next_observations", "actions", "rewards", "terminations"];

    pub fn new(capacity: usize, obs_dim: usize, action_dim: usize) -> ReplayBuffer {
        ReplayBuffer {
            capacity,
            obs_dim,
            action_dim,
            observations: vec![0.0; capacity * obs_dim],
            next_observations: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * action_dim],
            rewards: vec![0.0; capacity],
            terminations: vec![0.0; capacity],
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
        terminated: bool,
    ) {
        let i = self.next;
        let (o, a) = (self.obs_dim, self.action_dim);
        self.observations[i * o..(i + 1) * o].copy_from_slice(obs);
        self.next_observations[i * o..(i + 1) * o].copy_from_slice(next_obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(action);
        self.rewards[i] = reward;
        self.terminations[i] = if terminated { 1.0 } else { 0.0 };
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Stores every env copy's transition of one vector step: copy `i` went from `observations` row `i`
    /// with `actions` row `i` to `step.next_observations` row `i` (its true next observation, also where
    /// the episode ended and the copy was reset, so a truncated episode bootstraps from where it ended).
    /// The memory `capacity` transitions take (observation, next observation, action, reward, termination).
    pub fn bytes_needed(capacity: usize, obs_dim: usize, action_dim: usize) -> u64 {
        capacity as u64 * (2 * obs_dim as u64 + action_dim as u64 + 2) * 4
    }

    pub fn push_vector_step(&mut self, observations: &[f32], actions: &[f32], step: &VecStep) {
        let (o, a) = (self.obs_dim, self.action_dim);
        // An interrupted step (a socket client's disconnect) is no transition: nothing to store.
        for i in (0..step.rewards.len()).filter(|&i| !step.interrupted[i]) {
            self.push(
                &observations[i * o..(i + 1) * o],
                &actions[i * a..(i + 1) * a],
                step.rewards[i],
                &step.next_observations[i * o..(i + 1) * o],
                step.terminated[i],
            );
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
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
            array("terminations", &self.terminations[..n], 1),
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
                "terminations" => (&mut self.terminations, 1),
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
        batch.terminations.clear();
        batch.indices.clear();
        for _ in 0..size {
            let i = rng.random_range(0..self.len);
            batch.indices.push(i);
            batch.observations.extend_from_slice(&self.observations[i * o..(i + 1) * o]);
            batch.next_observations.extend_from_slice(&self.next_observations[i * o..(i + 1) * o]);
            batch.actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            batch.rewards.push(self.rewards[i]);
            batch.terminations.push(self.terminations[i]);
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
            buffer.push(&[value], &[value], value, &[value + 0.5], t == 4);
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
            assert_eq!(batch.terminations[i], if r == 4.0 { 1.0 } else { 0.0 });
        }
    }

    /// A vector step where copy 1's client disconnected: copies 0 and 2 are stored, copy 1 is not.
    #[test]
    fn an_interrupted_copy_stores_no_transition() {
        let mut buffer = ReplayBuffer::new(10, 1, 1);
        let step = VecStep {
            observations: vec![10.0, 11.0, 12.0],
            next_observations: vec![10.0, 1.0, 12.0],
            rewards: vec![1.0, 0.0, 3.0],
            terminated: vec![false; 3],
            truncated: vec![false, true, false],
            interrupted: vec![false, true, false],
            ..VecStep::default()
        };
        buffer.push_vector_step(&[0.0, 1.0, 2.0], &[5.0, 6.0, 7.0], &step);
        assert_eq!(buffer.len(), 2);
        let arrays = buffer.to_arrays();
        let rewards = arrays.iter().find(|a| a.name == "rewards").unwrap().values;
        assert_eq!(rewards, [1.0, 3.0]);
    }
}
