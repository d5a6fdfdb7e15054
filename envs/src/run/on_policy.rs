//! [`OnPolicyEnv`]: the env side of an on-policy training loop, and what its checkpoints keep.

use super::{ActionSpace, OnPolicyActions, Training};
use crate::checkpoint::{Checkpointed, ModelInfo, Restored};
use crate::normalization::{ObservationNormalizer, RewardNormalizer};
use crate::rollout_buffer::RolloutBuffer;
use crate::{EnvArgs, EnvSpec, Space, VecEnv};
use anyhow::{bail, Result};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::Path;
use std::time::Instant;

/// What an on-policy model keeps besides its weights (in its config.json).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct OnPolicyModel {
    /// A categorical policy (else a Gaussian one).
    pub discrete: bool,
    /// With `--normalize-observations`: the statistics the policy's inputs were normalised with.
    pub observation_normalizer: Option<ObservationNormalizer>,
}

/// What an on-policy checkpoint keeps besides the counters every run has (in its training state).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct OnPolicyState {
    pub nr_iterations: u64,
    /// With `--normalize-rewards`: the running return statistics.
    pub reward_normalizer: Option<RewardNormalizer>,
}

/// The env side of an on-policy loop: the vector env with its spec and action space, the observations
/// the policy acts on (normalised with `--normalize-observations`), and the running statistics.
pub struct OnPolicyEnv {
    pub vec_env: VecEnv,
    pub spec: EnvSpec,
    pub action_space: ActionSpace,
    /// The copies' current observations as the networks see them, one row each.
    pub observations: Vec<f32>,
    pub observation_normalizer: Option<ObservationNormalizer>,
    pub reward_normalizer: Option<RewardNormalizer>,
    env_actions: Vec<f32>,
    rewards: Vec<f32>,
    /// The copies truncated in the last step and their true final observations, for the bootstrap.
    truncated_rows: Vec<usize>,
    final_observations: Vec<f32>,
    seed: u64,
}

impl OnPolicyEnv {
    /// RL-X's `action_clipping_and_rescaling` (see [`ActionSpace::with_clipping_and_rescaling`]).
    pub fn with_action_clipping_and_rescaling(mut self, on: bool) -> OnPolicyEnv {
        self.action_space = self.action_space.with_clipping_and_rescaling(on);
        self
    }

    /// `--nr-envs` copies of `--env`, with the running statistics `normalize` = (observations, rewards,
    /// gamma) asks for.
    pub fn new(
        env: &EnvArgs,
        seed: u64,
        algorithm: &str,
        normalize: (bool, bool, f64),
    ) -> Result<OnPolicyEnv> {
        let vec_env = env.make_vec(seed)?;
        let spec = vec_env.spec().clone();
        let action_space = ActionSpace::of(&spec, algorithm)?;
        let (obs_dim, nr_envs) = (spec.observation_space.flat_dim(), vec_env.nr_envs());
        if normalize.0 && matches!(spec.observation_space, Space::Image { .. }) {
            bail!("env `{}` has image observations: the CNN scales pixels by 1/255 itself, drop --normalize-observations", spec.id);
        }
        Ok(OnPolicyEnv {
            observations: vec![0.0; nr_envs * obs_dim],
            observation_normalizer: normalize.0.then(|| ObservationNormalizer::new(obs_dim)),
            reward_normalizer: normalize.1.then(|| RewardNormalizer::new(nr_envs, normalize.2)),
            env_actions: vec![0.0; nr_envs * action_space.width()],
            rewards: vec![0.0; nr_envs],
            truncated_rows: Vec::new(),
            final_observations: Vec::new(),
            vec_env,
            spec,
            action_space,
            seed,
        })
    }

    /// `--resume RUN_DIR` (see [`crate::checkpoint::resume`]): the agent, `rng` and the running statistics as
    /// the run's latest checkpoint left them; `None` without `--resume`.
    pub fn resume(
        &mut self,
        run_dir: Option<&Path>,
        agent: &mut impl Checkpointed,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<Restored<OnPolicyState>>> {
        let resuming = (rng, &mut self.vec_env, self.seed);
        let restored: Option<Restored<OnPolicyState>> =
            crate::checkpoint::resume(run_dir, agent, None, resuming)?;
        if let (Some(restored), Some(run_dir)) = (&restored, run_dir) {
            let info: ModelInfo<Value, OnPolicyModel> =
                crate::checkpoint::read_info(&run_dir.join("models/latest"), "")?;
            self.observation_normalizer = info.extras.observation_normalizer;
            self.reward_normalizer.clone_from(&restored.state.extras.reward_normalizer);
        }
        Ok(restored)
    }

    /// Resets every copy (after a resume reseeded them) for the first observations.
    pub fn reset(&mut self) -> Result<()> {
        self.observations.copy_from_slice(self.vec_env.reset()?);
        if let Some(normalizer) = &mut self.observation_normalizer {
            normalizer.stats.update(&self.observations);
            normalizer.normalize(&mut self.observations);
        }
        Ok(())
    }

    /// What a model saved now keeps besides its weights.
    pub fn model_extras(&self) -> OnPolicyModel {
        OnPolicyModel {
            discrete: self.action_space.is_discrete(),
            observation_normalizer: self.observation_normalizer.clone(),
        }
    }

    /// What `models/latest` keeps besides the weights: the model's extras and the training state's.
    pub fn latest_extras(&self, nr_iterations: u64) -> (OnPolicyModel, OnPolicyState) {
        (
            self.model_extras(),
            OnPolicyState { nr_iterations, reward_normalizer: self.reward_normalizer.clone() },
        )
    }

    /// A rollout of `nr_steps` vector steps of these copies.
    pub fn rollout_buffer(&self, nr_steps: u64) -> Result<RolloutBuffer> {
        let (obs_dim, nr_envs, width) = (
            self.spec.observation_space.flat_dim(),
            self.vec_env.nr_envs(),
            self.action_space.width(),
        );
        // Observations (a byte per pixel for images), actions and nine per-step columns (log-probs,
        // values, rewards, advantages, ...).
        let pixels = matches!(self.spec.observation_space, Space::Image { .. });
        let observation_bytes = if pixels { obs_dim } else { obs_dim * 4 };
        let bytes = nr_steps * nr_envs as u64 * (observation_bytes + (width + 9) * 4) as u64;
        crate::memory::reserve(
            &format!("the rollout buffer (--nr-steps {nr_steps} x --nr-envs {nr_envs} of {obs_dim} observations)"),
            bytes,
            "lower --nr-steps or --nr-envs",
        )?;
        Ok(match pixels {
            true => RolloutBuffer::for_pixels(nr_steps as usize, nr_envs, obs_dim, width),
            false => RolloutBuffer::new(nr_steps as usize, nr_envs, obs_dim, width),
        })
    }

    /// Fills `buffer` with a rollout: each vector step, `act` chooses for every copy's observation (one
    /// batched forward pass), the copies step, and the transitions are stored (rewards normalised with
    /// `--normalize-rewards`; a truncated episode bootstraps from `values` of its true final observation).
    /// Returns `false` when the env failed (recorded in `training`; the rollout is incomplete: end the
    /// loop).
    pub fn collect(
        &mut self,
        (buffer, training): (&mut RolloutBuffer, &mut Training),
        mut act: impl FnMut(&[f32]) -> Result<OnPolicyActions>,
        mut values: impl FnMut(&[f32]) -> Result<Vec<f32>>,
    ) -> Result<bool> {
        buffer.clear();
        while !buffer.is_full() {
            let (started, chosen) = (Instant::now(), act(&self.observations)?);
            if !self.step(chosen, (&mut *buffer, &mut *training), &mut values, started)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// An [`evaluate`] policy: `act`'s actions for an observation normalised with the run's statistics
    /// (not updated by evaluation), as env actions.
    pub fn policy<'a>(
        &'a self,
        act: impl Fn(&[f32]) -> Result<Vec<f32>> + 'a,
    ) -> impl FnMut(&[f32], &mut [f32]) -> Result<()> + 'a {
        let normalizer = self.observation_normalizer.as_ref();
        self.action_space.policy(move |observation| {
            act(&crate::normalization::normalized(normalizer, observation))
        })
    }

    /// One vector step of [`OnPolicyEnv::collect`]: stores `chosen` in the rollout, steps every copy with it, stores the outcome (rewards normalised
    /// with `--normalize-rewards`) and records the step begun at `started` in `training`. A truncated
    /// episode bootstraps from `values` of its true final observation. Returns `false` when the env failed
    /// (recorded in `training`: end the loop).
    fn step(
        &mut self,
        chosen: OnPolicyActions,
        (buffer, training): (&mut RolloutBuffer, &mut Training),
        values: &mut impl FnMut(&[f32]) -> Result<Vec<f32>>,
        started: Instant,
    ) -> Result<bool> {
        buffer.push_inputs(&self.observations, &chosen.actions, &chosen.log_probs, &chosen.values);
        self.action_space.to_env(&chosen.actions, &mut self.env_actions);
        let step = match self.vec_env.step(&self.env_actions) {
            Ok(step) => step,
            Err(error) => {
                training.record_env_failure(error);
                return Ok(false);
            }
        };
        self.rewards.copy_from_slice(&step.rewards);
        if let Some(normalizer) = &mut self.reward_normalizer {
            normalizer.normalize(&mut self.rewards, |i| step.terminated[i] || step.truncated[i]);
        }
        let (t, nr_envs, obs_dim) =
            (buffer.len, self.rewards.len(), self.spec.observation_space.flat_dim());
        buffer.push_outcome(&self.rewards, &step.terminated, &step.truncated);
        // A rollout has a slot per step, so an interrupted step (a socket client's disconnect: no
        // transition happened) stays, made neutral: its reward is its own value estimate and it bootstraps
        // from nothing, so its TD error, advantage and value loss are zero.
        for i in (0..nr_envs).filter(|&i| step.interrupted[i]) {
            buffer.rewards[t * nr_envs + i] = buffer.values[t * nr_envs + i];
        }
        self.truncated_rows.clear();
        self.final_observations.clear();
        for i in (0..nr_envs)
            .filter(|&i| step.truncated[i] && !step.terminated[i] && !step.interrupted[i])
        {
            self.truncated_rows.push(i);
            self.final_observations
                .extend_from_slice(&step.next_observations[i * obs_dim..(i + 1) * obs_dim]);
        }
        if !self.truncated_rows.is_empty() {
            if let Some(normalizer) = &self.observation_normalizer {
                normalizer.normalize(&mut self.final_observations);
            }
            for (&i, value) in self.truncated_rows.iter().zip(values(&self.final_observations)?) {
                buffer.truncation_values[t * nr_envs + i] = value;
            }
        }
        training.record_step(step, started);
        self.observations.copy_from_slice(&step.observations);
        if let Some(normalizer) = &mut self.observation_normalizer {
            normalizer.stats.update(&self.observations);
            normalizer.normalize(&mut self.observations);
        }
        Ok(true)
    }
}
