//! `envs`: everything the rlx-rs algorithm crates share that is not algorithm logic.
//!
//! - [`spaces`]: `Box` and `Discrete` spaces; observations and actions are `f32` slices.
//! - [`env`]: the single-environment trait with Gymnasium's `terminated`/`truncated` semantics.
//! - [`vector`]: N copies with auto-reset, true final observations and episode statistics.
//! - [`registry`]: [`make`] by Gymnasium id or short name, and the algorithm/env compatibility check.
//! - [`classic`]: CartPole, Pendulum, MountainCar (both), Acrobot, exactly as Gymnasium 1.x.
//! - [`mujoco`]: Gymnasium's MuJoCo suite, v5 and v4, on mujoco-rs and the same MuJoCo binary.
//! - [`dmc`]: DeepMind Control Suite tasks (`dmc/cheetah-run`...), on the same MuJoCo binary as dm_control.
//! - `atari` (feature `atari`): Atari 2600 games on the Arcade Learning Environment, `ALE/<Game>-v5`.
//! - [`logging`]: the run folder, `progress.csv`, TensorBoard event files and console output.
//! - [`replay_buffer`], [`rollout_buffer`], [`normalization`]: the off-policy replay ring, the on-policy
//!   rollout with GAE, running observation and reward statistics.
//! - `nn` (feature `nn`, on by default): the candle kernels, layers, shared policies, Adam and Polyak.
//! - `checkpoint` (feature `nn`): `models/best` and `models/latest`, written atomically; resume state.
//! - `run` (feature `nn`): the command line with RL-X's `--load-model`/`--resume` rules, action bounds,
//!   periodic events, the loss guard, evaluation and test mode.
//!
//! An env-only project builds without candle: `envs = { ..., default-features = false }`.

#[cfg(feature = "atari")]
pub mod atari;
#[cfg(feature = "nn")]
pub mod checkpoint;
pub mod classic;
pub mod dmc;
pub mod env;
pub mod logging;
pub mod memory;
pub mod mujoco;
#[cfg(feature = "nn")]
pub mod nn;
pub mod normalization;
pub mod registry;
pub mod replay_buffer;
pub mod rollout_buffer;
#[cfg(feature = "nn")]
pub mod run;
pub mod socket;
pub mod spaces;
pub mod vector;

pub use env::{Env, EnvSpec, ObservationIndices, PhysicalState, Step, TimeLimit};
pub use registry::{lookup, make, registered, require_action_space, require_vector_observations};
pub use spaces::{Space, SpaceKind};
pub use vector::{EnvArgs, EpisodeEnd, VecEnv, VecStep};
