//! The single-environment API: Gymnasium's `reset`/`step` with `terminated`/`truncated`.
//!
//! Environments write observations into caller-owned buffers, so stepping allocates nothing.

use crate::spaces::Space;
use anyhow::{bail, Result};
use serde::Serialize;

/// What an environment is: its id, spaces, time limit and the names of its `info` values.
#[derive(Clone, Debug, Serialize)]
pub struct EnvSpec {
    /// Gymnasium id, e.g. `CartPole-v1`.
    pub id: String,
    pub observation_space: Space,
    pub action_space: Space,
    /// Steps after which an episode is truncated (Gymnasium's `max_episode_steps`), if any.
    pub max_episode_steps: Option<usize>,
    /// Gymnasium's `reward_threshold`: the return at which the task counts as solved, if it has one.
    pub reward_threshold: Option<f64>,
    /// Names of the per-step `info` values (reward components and diagnostics), in the order `step` writes them.
    pub info_names: Vec<String>,
    /// Which observation values the policy and the critic see (RL-X's `policy_observation_indices` and
    /// `critic_observation_indices`, for asymmetric actor-critics); by default both see all of them.
    pub observation_indices: ObservationIndices,
}

/// The observation values a policy and a critic take, as indices into the flat observation (RL-X's
/// `policy_observation_indices` and `critic_observation_indices`). `None`: all of them, in order. Indices
/// may repeat or come in any order, as RL-X's `x[..., indices]` allows.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ObservationIndices {
    pub policy: Option<Vec<usize>>,
    pub critic: Option<Vec<usize>>,
}

impl ObservationIndices {
    /// An error naming the list and the index when a list is empty or points past `obs_dim` values.
    pub fn check(&self, obs_dim: usize) -> Result<()> {
        for (name, list) in [("policy", &self.policy), ("critic", &self.critic)] {
            let Some(list) = list else { continue };
            if list.is_empty() {
                bail!("{name}_observation_indices is empty: give at least one index, or none to use every value");
            }
            if let Some(bad) = list.iter().find(|&&i| i >= obs_dim) {
                bail!("{name}_observation_indices has {bad}, but observations have {obs_dim} values (0..{obs_dim})");
            }
        }
        Ok(())
    }

    /// Values the policy takes per observation.
    pub fn policy_dim(&self, obs_dim: usize) -> usize {
        self.policy.as_ref().map_or(obs_dim, Vec::len)
    }

    /// Values the critic takes per observation.
    pub fn critic_dim(&self, obs_dim: usize) -> usize {
        self.critic.as_ref().map_or(obs_dim, Vec::len)
    }

    /// Whether either list is given.
    pub fn any(&self) -> bool {
        self.policy.is_some() || self.critic.is_some()
    }
}

/// The outcome of one step, besides the observation and info the step wrote into its buffers.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Step {
    pub reward: f64,
    /// The episode reached a terminal state of the MDP: do not bootstrap.
    pub terminated: bool,
    /// The episode was cut short (time limit): bootstrap from the final observation.
    pub truncated: bool,
}

impl Step {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A physical state to start from, as `envs trace --init-state` and the conformance fixtures give it.
#[derive(Clone, Debug, PartialEq)]
pub enum PhysicalState {
    /// Gymnasium's `env.unwrapped.state` vector (classic control).
    Vector(Vec<f64>),
    /// MuJoCo generalised positions and velocities, plus (DeepMind Control tasks that randomise their model,
    /// such as the reacher's target) the task state; empty for every other env.
    QposQvel { qpos: Vec<f64>, qvel: Vec<f64>, task: Vec<f64> },
}

impl PhysicalState {
    /// Parses `{"state": [...]}` or `{"qpos": [...], "qvel": [...]}` (optionally with `"task": [...]`).
    pub fn from_json(value: &serde_json::Value) -> Result<PhysicalState> {
        let numbers = |key: &str| -> Result<Option<Vec<f64>>> {
            match value.get(key) {
                None => Ok(None),
                Some(v) => match serde_json::from_value::<Vec<f64>>(v.clone()) {
                    Ok(list) => Ok(Some(list)),
                    Err(_) => bail!("`{key}` must be an array of numbers, got {v}"),
                },
            }
        };
        match (numbers("state")?, numbers("qpos")?, numbers("qvel")?) {
            (Some(state), None, None) if value.get("task").is_none() => {
                Ok(PhysicalState::Vector(state))
            }
            (None, Some(qpos), Some(qvel)) => Ok(PhysicalState::QposQvel {
                qpos,
                qvel,
                task: numbers("task")?.unwrap_or_default(),
            }),
            _ => bail!(
                "an initial state is {{\"state\": [...]}} (classic control) or \
                 {{\"qpos\": [...], \"qvel\": [...]}} (MuJoCo; DeepMind Control tasks may add \"task\": [...]), \
                 got {value}"
            ),
        }
    }
}

/// One environment. Implementations model the MDP only; [`crate::make`] adds the time limit and action checks.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode and writes its first observation. With a seed, the env's random generator is
    /// re-seeded first (as Gymnasium's `reset(seed=...)`); without, it continues its stream.
    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()>;

    /// Applies `action`, writes the next observation and `spec().info_names.len()` info values.
    fn step(&mut self, action: &[f32], observation: &mut [f32], info: &mut [f64]) -> Result<Step>;

    /// Overwrites the physical state after a reset and writes the matching observation.
    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        let _ = (state, observation);
        bail!("env `{}` cannot be set to a given state", self.spec().id)
    }

    /// True for envs whose training episodes are not the episodes to report: an Atari training episode
    /// ends with each lost life and pays clipped rewards, while the score that matters is the whole game's.
    /// [`crate::VecEnv`] then reports [`Env::finished_episode`] instead of summing step rewards.
    fn reports_own_episodes(&self) -> bool {
        false
    }

    /// With [`Env::reports_own_episodes`]: the (return, length) of the episode that ended in the last step,
    /// if one did.
    fn finished_episode(&mut self) -> Option<(f64, usize)> {
        None
    }

    /// True when the last step never happened: the env's process went away mid-step (a socket client's
    /// disconnect), so its reward and observation are placeholders. The episode ends there (truncated),
    /// and a learner must store no transition from it.
    fn step_interrupted(&self) -> bool {
        false
    }
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        (**self).reset(seed, observation)
    }
    fn step(&mut self, action: &[f32], observation: &mut [f32], info: &mut [f64]) -> Result<Step> {
        (**self).step(action, observation, info)
    }
    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        (**self).set_state(state, observation)
    }
    fn reports_own_episodes(&self) -> bool {
        (**self).reports_own_episodes()
    }
    fn finished_episode(&mut self) -> Option<(f64, usize)> {
        (**self).finished_episode()
    }
    fn step_interrupted(&self) -> bool {
        (**self).step_interrupted()
    }
}

/// What Gymnasium's `make` wraps around every env: the time limit, and a check that each action belongs to
/// the action space (a NaN from a diverged policy is an error here, not a silent garbage step).
pub struct TimeLimit<E> {
    inner: E,
    elapsed_steps: usize,
}

impl<E: Env> TimeLimit<E> {
    pub fn new(inner: E) -> Self {
        TimeLimit { inner, elapsed_steps: 0 }
    }
}

impl<E: Env> Env for TimeLimit<E> {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        self.elapsed_steps = 0;
        self.inner.reset(seed, observation)
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], info: &mut [f64]) -> Result<Step> {
        if let Err(problem) = self.inner.spec().action_space.check(action) {
            bail!("invalid action for env `{}`: {problem}", self.spec().id);
        }
        let mut step = self.inner.step(action, observation, info)?;
        self.elapsed_steps += 1;
        if let Some(limit) = self.inner.spec().max_episode_steps {
            // Gymnasium reports truncated also when the limit coincides with termination.
            step.truncated |= self.elapsed_steps >= limit;
        }
        Ok(step)
    }

    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        self.inner.set_state(state, observation)
    }

    fn reports_own_episodes(&self) -> bool {
        self.inner.reports_own_episodes()
    }

    fn finished_episode(&mut self) -> Option<(f64, usize)> {
        self.inner.finished_episode()
    }

    fn step_interrupted(&self) -> bool {
        self.inner.step_interrupted()
    }
}
