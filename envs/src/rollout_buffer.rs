//! The on-policy rollout of PPO and ESPO: `nr_steps` vector steps of `nr_envs` copies, the advantages and
//! returns computed from it by GAE, and minibatches gathered from it. Image observations are kept as bytes
//! (pixels are whole numbers in 0..=255) and gathered as bytes: a quarter of the memory, and the Nature CNN
//! reads a minibatch of them at a quarter of the memory traffic of `f32` values.

use crate::replay_buffer::Observations;

/// Transitions stored step-major: row `t * nr_envs + i` is copy `i` at step `t`.
pub struct RolloutBuffer {
    pub nr_steps: usize,
    pub nr_envs: usize,
    pub obs_dim: usize,
    /// Width of a stored action: the action's dimensions, or 1 (the index) for discrete actions.
    pub action_width: usize,
    observations: Observations,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub values: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// V(true final observation) where a copy's episode was truncated at that step, else 0.
    pub truncation_values: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
    /// Steps stored so far in this iteration.
    pub len: usize,
}

impl RolloutBuffer {
    pub fn new(nr_steps: usize, nr_envs: usize, obs_dim: usize, action_width: usize) -> Self {
        let floats = Observations::Floats(vec![0.0; nr_steps * nr_envs * obs_dim]);
        RolloutBuffer::with_observations((nr_steps, nr_envs), (obs_dim, floats), action_width)
    }

    /// A rollout whose observations are image pixels (whole numbers in 0..=255), stored as bytes.
    pub fn for_pixels(
        nr_steps: usize,
        nr_envs: usize,
        obs_dim: usize,
        action_width: usize,
    ) -> Self {
        let bytes = Observations::Bytes(vec![0; nr_steps * nr_envs * obs_dim]);
        RolloutBuffer::with_observations((nr_steps, nr_envs), (obs_dim, bytes), action_width)
    }

    fn with_observations(
        (nr_steps, nr_envs): (usize, usize),
        (obs_dim, observations): (usize, Observations),
        action_width: usize,
    ) -> Self {
        let n = nr_steps * nr_envs;
        RolloutBuffer {
            nr_steps,
            nr_envs,
            obs_dim,
            action_width,
            observations,
            actions: vec![0.0; n * action_width],
            log_probs: vec![0.0; n],
            rewards: vec![0.0; n],
            values: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            truncation_values: vec![0.0; n],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
            len: 0,
        }
    }

    pub fn is_full(&self) -> bool {
        self.len == self.nr_steps
    }

    /// Stores the inputs of one vector step (what the policy saw and did) at the next step index.
    pub fn push_inputs(
        &mut self,
        observations: &[f32],
        actions: &[f32],
        log_probs: &[f32],
        values: &[f32],
    ) {
        let (t, n) = (self.len, self.nr_envs);
        self.observations.write(t * n * self.obs_dim, observations);
        self.actions[t * n * self.action_width..(t + 1) * n * self.action_width]
            .copy_from_slice(actions);
        self.log_probs[t * n..(t + 1) * n].copy_from_slice(log_probs);
        self.values[t * n..(t + 1) * n].copy_from_slice(values);
    }

    /// Stores the outcome of that step and advances to the next one.
    pub fn push_outcome(&mut self, rewards: &[f32], terminated: &[bool], truncated: &[bool]) {
        let (t, n) = (self.len, self.nr_envs);
        self.rewards[t * n..(t + 1) * n].copy_from_slice(rewards);
        self.terminated[t * n..(t + 1) * n].copy_from_slice(terminated);
        self.truncated[t * n..(t + 1) * n].copy_from_slice(truncated);
        self.truncation_values[t * n..(t + 1) * n].fill(0.0);
        self.len += 1;
    }

    /// Generalised advantage estimation (Schulman et al. 2016) with `last_values` = V(observation after
    /// the last step). The TD error bootstraps from the next state's value unless the episode terminated,
    /// from the true final observation's value where it was truncated, and the recursion stops at every
    /// episode end (so no advantage leaks from one episode into the next one).
    pub fn compute_advantages(&mut self, last_values: &[f32], gamma: f32, gae_lambda: f32) {
        let n = self.nr_envs;
        let mut next_advantage = vec![0.0f32; n];
        for t in (0..self.len).rev() {
            for i in 0..n {
                let k = t * n + i;
                let next_value = if self.terminated[k] {
                    0.0
                } else if self.truncated[k] {
                    self.truncation_values[k]
                } else if t + 1 == self.len {
                    last_values[i]
                } else {
                    self.values[k + n]
                };
                let delta = self.rewards[k] + gamma * next_value - self.values[k];
                let continues = !(self.terminated[k] || self.truncated[k]);
                let advantage =
                    delta + if continues { gamma * gae_lambda * next_advantage[i] } else { 0.0 };
                self.advantages[k] = advantage;
                self.returns[k] = advantage + self.values[k];
                next_advantage[i] = advantage;
            }
        }
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Gathers the transitions at `indices` into `minibatch`: observations as stored (`f32` values, or
    /// bytes into `minibatch.pixels`), actions as stored, or (with `one_hot` = the
    /// number of discrete actions) as one-hot rows of the chosen ones; advantages normalised to mean 0 and
    /// standard deviation 1 over the minibatch, as RL-X and SB3 do.
    pub fn gather(
        &self,
        indices: impl IntoIterator<Item = usize>,
        one_hot: Option<usize>,
        minibatch: &mut Minibatch,
    ) {
        let (obs_dim, width) = (self.obs_dim, self.action_width);
        minibatch.clear();
        for k in indices {
            let row = k * obs_dim..(k + 1) * obs_dim;
            match &self.observations {
                Observations::Floats(stored) => {
                    minibatch.observations.extend_from_slice(&stored[row])
                }
                Observations::Bytes(stored) => minibatch.pixels.extend_from_slice(&stored[row]),
            }
            match one_hot {
                Some(n) => {
                    // The chosen action's one-hot row, written in place.
                    let row = minibatch.actions.len();
                    minibatch.actions.resize(row + n, 0.0);
                    minibatch.actions[row + self.actions[k] as usize] = 1.0;
                }
                None => {
                    minibatch.actions.extend_from_slice(&self.actions[k * width..(k + 1) * width])
                }
            }
            minibatch.old_log_probs.push(self.log_probs[k]);
            minibatch.advantages.push(self.advantages[k]);
            minibatch.returns.push(self.returns[k]);
        }
        standardize(&mut minibatch.advantages);
    }
}

/// One minibatch of a rollout, in flat arrays reused from one minibatch to the next.
#[derive(Default)]
pub struct Minibatch {
    /// Observations of vector envs (empty for image envs).
    pub observations: Vec<f32>,
    /// Observations of image envs, one byte per pixel (empty for vector envs).
    pub pixels: Vec<u8>,
    pub actions: Vec<f32>,
    pub old_log_probs: Vec<f32>,
    /// Normalised over the minibatch.
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
}

impl Minibatch {
    fn clear(&mut self) {
        self.observations.clear();
        self.pixels.clear();
        self.actions.clear();
        self.old_log_probs.clear();
        self.advantages.clear();
        self.returns.clear();
    }

    pub fn len(&self) -> usize {
        self.returns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.returns.is_empty()
    }

    /// The observations as one row each: a u8 tensor of pixels for image envs, else f32 values.
    #[cfg(feature = "nn")]
    pub fn observation_batch(&self, obs_dim: usize) -> candle_core::Result<candle_core::Tensor> {
        match self.pixels.is_empty() {
            true => crate::nn::batch(&self.observations, obs_dim),
            false => crate::nn::pixel_batch(&self.pixels, obs_dim),
        }
    }
}

/// Shifts and scales `values` to mean 0 and standard deviation 1 (1e-8 added to the deviation).
fn standardize(values: &mut [f32]) {
    let n = values.len() as f64;
    let mean = values.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = values.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
    let std = var.sqrt() + 1e-8;
    for v in values.iter_mut() {
        *v = ((f64::from(*v) - mean) / std) as f32;
    }
}

/// Fraction of the returns' variance the values explain: 1 - Var(R - V) / Var(R) (1 is perfect, 0 is no
/// better than a constant; NaN when the returns do not vary).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let as_f64: Vec<f64> = returns.iter().map(|&r| f64::from(r)).collect();
    let residuals: Vec<f64> = returns.iter().zip(values).map(|(&r, &v)| f64::from(r - v)).collect();
    let var_returns = variance(&as_f64);
    if var_returns == 0.0 {
        return f64::NAN;
    }
    1.0 - variance(&residuals) / var_returns
}

fn variance(xs: &[f64]) -> f64 {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One copy, three steps with hand-computed advantages: a truncation bootstraps from the final
    /// observation's value and cuts the recursion; a termination bootstraps from nothing.
    #[test]
    fn gae_by_hand() {
        let (gamma, lambda) = (0.5f32, 0.5f32);
        let mut buffer = RolloutBuffer::new(3, 1, 1, 1);
        for (value, reward, terminated, truncated) in
            [(1.0, 1.0, false, false), (2.0, 1.0, false, true), (3.0, 2.0, true, false)]
        {
            buffer.push_inputs(&[0.0], &[0.0], &[0.0], &[value]);
            buffer.push_outcome(&[reward], &[terminated], &[truncated]);
        }
        buffer.truncation_values[1] = 4.0;
        buffer.compute_advantages(&[100.0], gamma, lambda);
        // t=2: terminated: delta = 2 - 3 = -1.
        // t=1: truncated: delta = 1 + 0.5 * 4 - 2 = 1, no recursion.
        // t=0: delta = 1 + 0.5 * 2 - 1 = 1, plus 0.25 * 1.
        assert_eq!(buffer.advantages, [1.25, 1.0, -1.0]);
        assert_eq!(buffer.returns, [2.25, 3.0, 2.0]);
        // Without any episode end, the last step bootstraps from `last_values`.
        let mut open = RolloutBuffer::new(1, 1, 1, 1);
        open.push_inputs(&[0.0], &[0.0], &[0.0], &[1.0]);
        open.push_outcome(&[0.0], &[false], &[false]);
        open.compute_advantages(&[2.0], gamma, lambda);
        assert_eq!(open.advantages, [0.0]);
    }

    /// A gathered minibatch holds the chosen rows, one-hot discrete actions and standardised advantages.
    #[test]
    fn gathered_minibatches_standardise_advantages() {
        let mut buffer = RolloutBuffer::new(4, 1, 1, 1);
        for t in 0..4 {
            buffer.push_inputs(&[t as f32], &[(t % 3) as f32], &[-(t as f32)], &[0.0]);
            buffer.push_outcome(&[0.0], &[false], &[false]);
            buffer.advantages[t] = t as f32;
        }
        let mut minibatch = Minibatch::default();
        buffer.gather([3, 1], Some(3), &mut minibatch);
        assert_eq!(minibatch.observations, [3.0, 1.0]);
        assert_eq!(minibatch.actions, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(minibatch.old_log_probs, [-3.0, -1.0]);
        assert!(
            (minibatch.advantages[0] - 1.0).abs() < 1e-6
                && (minibatch.advantages[1] + 1.0).abs() < 1e-6
        );
        assert!((explained_variance(&[1.0, 2.0], &[1.0, 2.0]) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[0.0, 0.0], &[1.0, 1.0]).is_nan());
    }

    /// Image observations are stored and gathered as bytes, and batched as a u8 tensor of the same values;
    /// vector observations as f32 values.
    #[test]
    fn pixels_are_gathered_as_bytes() {
        let (nr_envs, obs_dim) = (2, 3);
        let mut buffer = RolloutBuffer::for_pixels(2, nr_envs, obs_dim, 1);
        for t in 0..2 {
            let frames: Vec<f32> =
                (0..nr_envs * obs_dim).map(|i| (t * 100 + i * 31) as f32).collect();
            buffer.push_inputs(&frames, &[0.0, 1.0], &[0.0, 0.0], &[0.0, 0.0]);
            buffer.push_outcome(&[0.0, 0.0], &[false, false], &[false, false]);
        }
        let mut minibatch = Minibatch::default();
        buffer.gather([3, 0], None, &mut minibatch);
        assert!(minibatch.observations.is_empty());
        assert_eq!(minibatch.pixels, [193, 224, 255, 0, 31, 62]);
        #[cfg(feature = "nn")]
        {
            let batch = minibatch.observation_batch(obs_dim).unwrap();
            assert_eq!(batch.dtype(), candle_core::DType::U8);
            assert_eq!(batch.to_vec2::<u8>().unwrap(), [[193, 224, 255], [0, 31, 62]]);
        }

        let mut vectors = RolloutBuffer::new(1, 1, 2, 1);
        vectors.push_inputs(&[0.5, 300.0], &[0.0], &[0.0], &[0.0]);
        vectors.push_outcome(&[0.0], &[false], &[false]);
        vectors.gather([0], None, &mut minibatch);
        assert!(minibatch.pixels.is_empty());
        assert_eq!(minibatch.observations, [0.5, 300.0]);
        #[cfg(feature = "nn")]
        {
            let batch = minibatch.observation_batch(2).unwrap();
            assert_eq!(batch.to_vec2::<f32>().unwrap(), [[0.5, 300.0]]);
        }
    }
}
