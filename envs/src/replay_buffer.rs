//! The uniform replay buffer of the off-policy algorithms: a fixed-size ring of transitions in flat arrays,
//! sampled uniformly with replacement. `envs::checkpoint` saves and restores it with `models/latest`.
//! Observations are `f32`, or one byte per value for image frames (pixels 0-255, which a byte holds
//! exactly): a quarter of the memory, what lets 100k Atari transitions (two 4x84x84 stacks each) fit in
//! 5.6 GB rather than 22.6 GB.

use crate::vector::VecStep;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    action_dim: usize,
    observations: Observations,
    /// The true next observation of each transition (the final one where an episode ended).
    next_observations: Observations,
    /// Actions in the policy's [-1, 1] space, before rescaling to the env's bounds.
    actions: Vec<f32>,
    rewards: Vec<f32>,
    /// 1 where the transition terminated the episode (no bootstrap); truncation stays 0.
    terminations: Vec<f32>,
    len: usize,
    next: usize,
}

/// Stored observations: `f32` values, or bytes for image pixels (also the rollout buffer's).
pub(crate) enum Observations {
    Floats(Vec<f32>),
    Bytes(Vec<u8>),
}

impl Observations {
    pub(crate) fn write(&mut self, at: usize, values: &[f32]) {
        match self {
            Observations::Floats(stored) => stored[at..at + values.len()].copy_from_slice(values),
            // Pixels are whole numbers in 0..=255: the cast is exact.
            Observations::Bytes(stored) => stored[at..at + values.len()]
                .iter_mut()
                .zip(values)
                .for_each(|(byte, &value)| *byte = value as u8),
        }
    }

    pub(crate) fn append_to(&self, range: std::ops::Range<usize>, out: &mut Vec<f32>) {
        match self {
            Observations::Floats(stored) => out.extend_from_slice(&stored[range]),
            Observations::Bytes(stored) => out.extend(stored[range].iter().map(|&b| f32::from(b))),
        }
    }

    fn values(&self, len: usize) -> SavedValues<'_> {
        match self {
            Observations::Floats(stored) => SavedValues::F32(&stored[..len]),
            Observations::Bytes(stored) => SavedValues::U8(&stored[..len]),
        }
    }

    fn restore(&mut self, values: &ArrayValues) -> anyhow::Result<()> {
        match (self, values) {
            (Observations::Floats(stored), ArrayValues::F32(saved)) => {
                stored[..saved.len()].copy_from_slice(saved)
            }
            (Observations::Bytes(stored), ArrayValues::U8(saved)) => {
                stored[..saved.len()].copy_from_slice(saved)
            }
            _ => anyhow::bail!(
                "the saved replay buffer's observations are of another type than this env's (floats vs pixels)"
            ),
        }
        Ok(())
    }
}

/// The values of one saved array, in its stored type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SavedValues<'a> {
    F32(&'a [f32]),
    U8(&'a [u8]),
}

impl SavedValues<'_> {
    /// The values as `f32` (bytes converted).
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            SavedValues::F32(values) => values.to_vec(),
            SavedValues::U8(values) => values.iter().map(|&b| f32::from(b)).collect(),
        }
    }
}

/// The values of one array read back from a checkpoint.
#[derive(Clone, Debug)]
pub enum ArrayValues {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl ArrayValues {
    fn len(&self) -> usize {
        match self {
            ArrayValues::F32(values) => values.len(),
            ArrayValues::U8(values) => values.len(),
        }
    }

    fn floats(&self) -> anyhow::Result<&[f32]> {
        match self {
            ArrayValues::F32(values) => Ok(values),
            ArrayValues::U8(_) => {
                anyhow::bail!("a saved replay buffer column is bytes, not floats")
            }
        }
    }
}

/// One field of all stored transitions, `width` values per transition.
pub struct SavedArray<'a> {
    pub name: &'static str,
    pub values: SavedValues<'a>,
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
        let floats = || Observations::Floats(vec![0.0; capacity * obs_dim]);
        ReplayBuffer::with_observations(capacity, (obs_dim, floats(), floats()), action_dim)
    }

    /// A buffer whose observations are image pixels (whole numbers in 0..=255), stored as bytes.
    pub fn for_pixels(capacity: usize, obs_dim: usize, action_dim: usize) -> ReplayBuffer {
        let bytes = || Observations::Bytes(vec![0; capacity * obs_dim]);
        ReplayBuffer::with_observations(capacity, (obs_dim, bytes(), bytes()), action_dim)
    }

    fn with_observations(
        capacity: usize,
        (obs_dim, observations, next_observations): (usize, Observations, Observations),
        action_dim: usize,
    ) -> ReplayBuffer {
        ReplayBuffer {
            capacity,
            obs_dim,
            action_dim,
            observations,
            next_observations,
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
        self.observations.write(i * o, obs);
        self.next_observations.write(i * o, next_obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(action);
        self.rewards[i] = reward;
        self.terminations[i] = if terminated { 1.0 } else { 0.0 };
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The memory `capacity` transitions take (observation, next observation, action, reward, termination),
    /// with observations of `f32` values or, for `pixels`, of bytes.
    pub fn bytes_needed(capacity: usize, obs_dim: usize, action_dim: usize, pixels: bool) -> u64 {
        let observation_bytes = if pixels { 1 } else { 4 };
        capacity as u64 * (2 * obs_dim as u64 * observation_bytes + (action_dim as u64 + 2) * 4)
    }

    /// Stores every env copy's transition of one vector step: copy `i` went from `observations` row `i`
    /// with `actions` row `i` to `step.next_observations` row `i` (its true next observation, also where
    /// the episode ended and the copy was reset, so a truncated episode bootstraps from where it ended).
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
            array("observations", self.observations.values(n * o), o),
            array("next_observations", self.next_observations.values(n * o), o),
            array("actions", SavedValues::F32(&self.actions[..n * a]), a),
            array("rewards", SavedValues::F32(&self.rewards[..n]), 1),
            array("terminations", SavedValues::F32(&self.terminations[..n]), 1),
        ]
    }

    /// Where the next transition will be written.
    pub fn write_position(&self) -> usize {
        self.next
    }

    /// Refills the buffer from [`Self::to_arrays`]'s output.
    pub fn restore(&mut self, arrays: &[(String, ArrayValues)], next: usize) -> anyhow::Result<()> {
        let mut len = None;
        for (name, values) in arrays {
            let width = match name.as_str() {
                "observations" | "next_observations" => self.obs_dim,
                "actions" => self.action_dim,
                "rewards" | "terminations" => 1,
                other => anyhow::bail!("unknown replay buffer array `{other}`"),
            };
            let n = values.len() / width.max(1);
            if n > self.capacity || *len.get_or_insert(n) != n {
                anyhow::bail!("saved replay buffer does not fit --buffer-size {}", self.capacity);
            }
            match name.as_str() {
                "observations" => self.observations.restore(values)?,
                "next_observations" => self.next_observations.restore(values)?,
                column => {
                    let target = match column {
                        "actions" => &mut self.actions,
                        "rewards" => &mut self.rewards,
                        _ => &mut self.terminations,
                    };
                    let saved = values.floats()?;
                    target[..saved.len()].copy_from_slice(saved);
                }
            }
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
            self.observations.append_to(i * o..(i + 1) * o, &mut batch.observations);
            self.next_observations.append_to(i * o..(i + 1) * o, &mut batch.next_observations);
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
        assert!(matches!(rewards, SavedValues::F32([1.0, 3.0])), "{rewards:?}");
    }

    /// Pixel observations go in as bytes and come out as the same `f32` values, a quarter of the memory,
    /// and a saved buffer of bytes restores into a fresh one.
    #[test]
    fn pixel_observations_are_stored_as_bytes_exactly() {
        let mut buffer = ReplayBuffer::for_pixels(4, 3, 1);
        buffer.push(&[0.0, 17.0, 255.0], &[2.0], 1.0, &[254.0, 1.0, 128.0], false);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut batch = Batch::default();
        buffer.sample(2, &mut rng, &mut batch);
        assert_eq!(batch.observations, [0.0, 17.0, 255.0, 0.0, 17.0, 255.0]);
        assert_eq!(batch.next_observations[..3], [254.0, 1.0, 128.0]);
        assert_eq!(ReplayBuffer::bytes_needed(4, 3, 1, true), 4 * (2 * 3 + 3 * 4));
        assert_eq!(ReplayBuffer::bytes_needed(4, 3, 1, false), 4 * (2 * 3 * 4 + 3 * 4));

        let arrays: Vec<(String, ArrayValues)> = buffer
            .to_arrays()
            .into_iter()
            .map(|a| {
                let values = match a.values {
                    SavedValues::F32(v) => ArrayValues::F32(v.to_vec()),
                    SavedValues::U8(v) => ArrayValues::U8(v.to_vec()),
                };
                (a.name.to_string(), values)
            })
            .collect();
        assert!(matches!(arrays[0].1, ArrayValues::U8(_)), "observations are saved as bytes");
        let mut restored = ReplayBuffer::for_pixels(4, 3, 1);
        restored.restore(&arrays, buffer.write_position()).unwrap();
        restored.sample(1, &mut rng, &mut batch);
        assert_eq!(batch.next_observations, [254.0, 1.0, 128.0]);
        assert_eq!(batch.actions, [2.0]);
    }
}
