//! Running normalisation of observations and rewards, as SB3's `VecNormalize` does it (PPO's and ESPO's
//! `--normalize-observations` and `--normalize-rewards`), and RL-X's unclipped variant (MPO's
//! `--enable-observation-normalization`). The statistics are part of a saved model.

use serde::{Deserialize, Serialize};

/// Clip of normalised observations and rewards, in standard deviations.
const CLIP: f64 = 10.0;
const EPSILON: f64 = 1e-8;

/// Running mean and variance per dimension (Chan et al.'s parallel update, one batch at a time).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    pub fn new(dim: usize) -> RunningMeanStd {
        // A tiny prior count keeps the first update well defined (and equal to the batch's statistics).
        RunningMeanStd { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    /// No data yet: the first batch folded in sets the statistics to its own exactly.
    pub fn empty(dim: usize) -> RunningMeanStd {
        RunningMeanStd { mean: vec![0.0; dim], var: vec![1.0; dim], count: 0.0 }
    }

    /// Folds in a batch of rows (`values.len()` a multiple of the dimension).
    pub fn update(&mut self, values: &[f32]) {
        let dim = self.mean.len();
        let rows = values.len() / dim;
        if rows == 0 {
            return;
        }
        let n = rows as f64;
        for d in 0..dim {
            let column = values.iter().skip(d).step_by(dim).map(|&v| f64::from(v));
            let batch_mean = column.clone().sum::<f64>() / n;
            let batch_var = column.map(|v| (v - batch_mean).powi(2)).sum::<f64>() / n;
            let delta = batch_mean - self.mean[d];
            let total = self.count + n;
            self.mean[d] += delta * n / total;
            let m2 =
                self.var[d] * self.count + batch_var * n + delta * delta * self.count * n / total;
            self.var[d] = m2 / total;
        }
        self.count += n;
    }
}

/// Observations as (obs - mean) / std, clipped; the statistics update on every training step.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ObservationNormalizer {
    pub stats: RunningMeanStd,
}

impl ObservationNormalizer {
    pub fn new(dim: usize) -> ObservationNormalizer {
        ObservationNormalizer { stats: RunningMeanStd::new(dim) }
    }

    /// Normalises `obs` (rows of the statistics' dimension) in place with the current statistics.
    pub fn normalize(&self, obs: &mut [f32]) {
        let dim = self.stats.mean.len();
        for (i, value) in obs.iter_mut().enumerate() {
            let d = i % dim;
            let z = (f64::from(*value) - self.stats.mean[d]) / (self.stats.var[d] + EPSILON).sqrt();
            *value = z.clamp(-CLIP, CLIP) as f32;
        }
    }
}

/// RL-X's MPO normalisation: (obs - mean) / (std + 1e-8), unclipped, with statistics that the update folds
/// in from each batch it samples from the replay buffer (its observations and next observations together,
/// see `mpo`) rather than from every env observation; before the first batch, mean 0 and std 1.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct UnclippedNormalizer {
    pub stats: RunningMeanStd,
}

impl UnclippedNormalizer {
    pub fn new(dim: usize) -> UnclippedNormalizer {
        UnclippedNormalizer { stats: RunningMeanStd::empty(dim) }
    }

    /// Normalises `obs` (rows of the statistics' dimension) in place with the current statistics.
    pub fn normalize(&self, obs: &mut [f32]) {
        let dim = self.stats.mean.len();
        for (i, value) in obs.iter_mut().enumerate() {
            let d = i % dim;
            let std = self.stats.var[d].sqrt();
            *value = ((f64::from(*value) - self.stats.mean[d]) / (std + EPSILON)) as f32;
        }
    }
}

/// `observation` normalised with `normalizer`'s statistics, or as it is without one.
pub fn normalized(normalizer: Option<&ObservationNormalizer>, observation: &[f32]) -> Vec<f32> {
    let mut observation = observation.to_vec();
    if let Some(normalizer) = normalizer {
        normalizer.normalize(&mut observation);
    }
    observation
}

/// Rewards divided by the running standard deviation of each env copy's discounted return, clipped.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RewardNormalizer {
    pub stats: RunningMeanStd,
    gamma: f64,
    /// Each copy's discounted return so far in its current episode.
    returns: Vec<f64>,
}

impl RewardNormalizer {
    pub fn new(nr_envs: usize, gamma: f64) -> RewardNormalizer {
        RewardNormalizer { stats: RunningMeanStd::new(1), gamma, returns: vec![0.0; nr_envs] }
    }

    /// Updates the statistics with one vector step's rewards and scales them in place; `done` ends a copy's
    /// return.
    pub fn normalize(&mut self, rewards: &mut [f32], done: impl Fn(usize) -> bool) {
        if self.returns.len() != rewards.len() {
            self.returns = vec![0.0; rewards.len()];
        }
        let mut batch = Vec::with_capacity(rewards.len());
        for (ret, &r) in self.returns.iter_mut().zip(rewards.iter()) {
            *ret = *ret * self.gamma + f64::from(r);
            batch.push(*ret as f32);
        }
        self.stats.update(&batch);
        let std = (self.stats.var[0] + EPSILON).sqrt();
        for (i, r) in rewards.iter_mut().enumerate() {
            *r = (f64::from(*r) / std).clamp(-CLIP, CLIP) as f32;
            if done(i) {
                self.returns[i] = 0.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Batch-by-batch statistics equal those of all the data at once.
    #[test]
    fn running_statistics_match_the_whole_data() {
        let data: Vec<f32> = (0..60).map(|i| ((i * 7919) % 101) as f32 * 0.1 - 3.0).collect();
        let mut stats = RunningMeanStd::new(2);
        for chunk in data.chunks(10) {
            stats.update(chunk);
        }
        for d in 0..2 {
            let column: Vec<f64> = data.iter().skip(d).step_by(2).map(|&v| v as f64).collect();
            let mean = column.iter().sum::<f64>() / 30.0;
            let var = column.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 30.0;
            assert!((stats.mean[d] - mean).abs() < 1e-4, "{} {mean}", stats.mean[d]);
            assert!((stats.var[d] - var).abs() < 1e-3, "{} {var}", stats.var[d]);
        }
    }

    /// RL-X's MPO variant: the first batch's own statistics, epsilon outside the square root, no clip.
    #[test]
    fn unclipped_normalisation_starts_from_the_first_batch_and_does_not_clip() {
        let mut normalizer = UnclippedNormalizer::new(1);
        let mut untouched = [5.0];
        normalizer.normalize(&mut untouched);
        assert_eq!(untouched, [5.0], "before any batch: mean 0, std 1");
        normalizer.stats.update(&[1.0, 3.0]); // mean 2, std 1
        assert_eq!((normalizer.stats.mean[0], normalizer.stats.var[0]), (2.0, 1.0));
        let mut obs = [2.0, 3.0, 1000.0];
        normalizer.normalize(&mut obs);
        assert_eq!(obs[0], 0.0);
        assert!((obs[1] - 1.0).abs() < 1e-6);
        assert!((obs[2] - 998.0).abs() < 1e-3, "not clipped at 10: {}", obs[2]);
    }

    #[test]
    fn normalised_observations_are_standardised_and_clipped() {
        let mut normalizer = ObservationNormalizer::new(1);
        normalizer.stats.update(&[1.0, 3.0]); // mean 2, std 1
        let mut obs = [2.0, 3.0, 1000.0];
        normalizer.normalize(&mut obs);
        assert!((obs[0]).abs() < 1e-4 && (obs[1] - 1.0).abs() < 1e-3 && obs[2] == 10.0, "{obs:?}");
    }
}
