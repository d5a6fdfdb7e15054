//! [`OffPolicyEnv`]: the env side of an off-policy training loop.

use super::{check_batch_fits, ActionBounds, ActionSpace, Training};
use crate::checkpoint::{Checkpointed, NoExtras, Restored};
use crate::replay_buffer::ReplayBuffer;
use crate::{EnvArgs, EnvSpec, VecEnv};
use anyhow::Result;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Instant;

/// The env side of an off-policy loop: the vector env with its spec and how policy actions become env
/// actions, the observations the policy acts on, its actions, and the replay buffer every transition
/// goes to.
pub struct OffPolicyEnv {
    pub vec_env: VecEnv,
    pub spec: EnvSpec,
    /// Box actions: the bounds policy actions in [-1, 1] are rescaled to; discrete: indices as they are.
    pub action_space: ActionSpace,
    pub buffer: ReplayBuffer,
    /// The copies' current observations, one row each.
    pub observations: Vec<f32>,
    /// The policy's actions, one row per copy (stored in the buffer as they are): in [-1, 1] for box
    /// actions, the index for discrete ones.
    pub policy_actions: Vec<f32>,
    env_actions: Vec<f32>,
    seed: u64,
}

impl OffPolicyEnv {
    /// `--nr-envs` copies of `--env` with a replay buffer of `buffer_size` transitions; refuses image
    /// observations, discrete or unbounded actions and a buffer smaller than a batch.
    pub fn new(
        env: &EnvArgs,
        seed: u64,
        algorithm: &str,
        sizes: (u64, u64),
    ) -> Result<OffPolicyEnv> {
        let vec_env = env.make_vec(seed)?;
        let spec = vec_env.spec().clone();
        crate::require_vector_observations(&spec, algorithm)?;
        let action_space = ActionSpace::Continuous(ActionBounds::of(&spec, algorithm)?);
        OffPolicyEnv::with_actions(vec_env, spec, action_space, seed, sizes)
    }

    /// [`OffPolicyEnv::new`] for discrete actions (DQN): refuses box actions by name, takes image
    /// observations too (their buffer stores pixels as bytes).
    pub fn discrete(
        env: &EnvArgs,
        seed: u64,
        algorithm: &str,
        sizes: (u64, u64),
    ) -> Result<OffPolicyEnv> {
        let vec_env = env.make_vec(seed)?;
        let spec = vec_env.spec().clone();
        crate::require_action_space(&spec, crate::SpaceKind::Discrete, algorithm)?;
        let action_space = ActionSpace::of(&spec, algorithm)?;
        OffPolicyEnv::with_actions(vec_env, spec, action_space, seed, sizes)
    }

    fn with_actions(
        vec_env: VecEnv,
        spec: EnvSpec,
        action_space: ActionSpace,
        seed: u64,
        (buffer_size, batch_size): (u64, u64),
    ) -> Result<OffPolicyEnv> {
        check_batch_fits(batch_size, buffer_size)?;
        let (obs_dim, action_dim, nr_envs) =
            (spec.observation_space.flat_dim(), action_space.width(), vec_env.nr_envs());
        let pixels = matches!(spec.observation_space, crate::Space::Image { .. });
        let capacity = buffer_size as usize;
        crate::memory::reserve(
            &format!("the replay buffer (--buffer-size {buffer_size} of {obs_dim} observations and {action_dim} actions)"),
            ReplayBuffer::bytes_needed(capacity, obs_dim, action_dim, pixels),
            "lower --buffer-size",
        )?;
        Ok(OffPolicyEnv {
            buffer: match pixels {
                true => ReplayBuffer::for_pixels(capacity, obs_dim, action_dim),
                false => ReplayBuffer::new(capacity, obs_dim, action_dim),
            },
            observations: vec![0.0; nr_envs * obs_dim],
            policy_actions: vec![0.0; nr_envs * action_dim],
            env_actions: vec![0.0; nr_envs * action_dim],
            vec_env,
            spec,
            action_space,
            seed,
        })
    }

    /// `--resume RUN_DIR` (see [`crate::checkpoint::resume`]): the agent, the replay buffer and `rng` as
    /// the run's latest checkpoint left them; `None` without `--resume`.
    pub fn resume(
        &mut self,
        run_dir: Option<&Path>,
        agent: &mut impl Checkpointed,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<Restored<NoExtras>>> {
        let resuming = (rng, &mut self.vec_env, self.seed);
        crate::checkpoint::resume(run_dir, agent, Some(&mut self.buffer), resuming)
    }

    /// Resets every copy (after a resume reseeded them) for the first observations.
    pub fn reset(&mut self) -> Result<()> {
        self.observations.copy_from_slice(self.vec_env.reset()?);
        Ok(())
    }

    /// Steps every copy with its policy action as an env action (box actions mapped to the env's bounds), stores the transitions (each
    /// copy's true next observation, so a truncated episode bootstraps from where it ended) and records the
    /// step begun at `started` in `training`; returns whether an episode ended, or `None` when the env
    /// failed (recorded in `training`: end the loop).
    pub fn step(&mut self, training: &mut Training, started: Instant) -> Option<bool> {
        self.action_space.to_env(&self.policy_actions, &mut self.env_actions);
        match self.vec_env.step(&self.env_actions) {
            Ok(step) => {
                self.buffer.push_vector_step(&self.observations, &self.policy_actions, step);
                self.observations.copy_from_slice(&step.observations);
                Some(training.record_step(step, started))
            }
            Err(error) => {
                training.record_env_failure(error);
                None
            }
        }
    }
}
