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

#[cfg(feature = "atari")]
pub mod atari;
pub mod classic;
pub mod dmc;
pub mod env;
pub mod logging;
pub mod mujoco;
pub mod registry;
pub mod socket;
pub mod spaces;
pub mod vector;

pub use env::{Env, EnvSpec, PhysicalState, Step, TimeLimit};
pub use registry::{lookup, make, registered, require_action_space, require_vector_observations};
pub use spaces::{Space, SpaceKind};
pub use vector::{EnvArgs, EpisodeEnd, VecEnv, VecStep};
