//! Gymnasium's classic-control environments, re-implemented step for step (gymnasium 1.x,
//! `gymnasium/envs/classic_control`). Physics runs in `f64` as Gymnasium's NumPy code does; observations are
//! rounded to `f32` at the end, as Gymnasium returns them.
//!
//! Only the random stream differs: Gymnasium draws resets from NumPy's PCG64, we from ChaCha8. Conformance is
//! therefore checked from given states (`envs/tests/conformance.rs`).

mod acrobot;
mod cartpole;
mod mountain_car;
mod mountain_car_continuous;
mod pendulum;

pub use acrobot::Acrobot;
pub use cartpole::CartPole;
pub use mountain_car::MountainCar;
pub use mountain_car_continuous::MountainCarContinuous;
pub use pendulum::Pendulum;

use crate::env::PhysicalState;
use anyhow::{bail, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A generator seeded from the OS, used until the first `reset(Some(seed))`.
fn unseeded_rng() -> ChaCha8Rng {
    ChaCha8Rng::from_os_rng()
}

fn reseed(rng: &mut ChaCha8Rng, seed: Option<u64>) {
    if let Some(seed) = seed {
        *rng = ChaCha8Rng::seed_from_u64(seed);
    }
}

/// Reads a classic-control state vector of exactly `N` values.
fn state_vector<const N: usize>(id: &str, state: &PhysicalState) -> Result<[f64; N]> {
    match state {
        PhysicalState::Vector(values) if values.len() == N => {
            let mut out = [0.0; N];
            out.copy_from_slice(values);
            Ok(out)
        }
        PhysicalState::Vector(values) => {
            bail!("env `{id}` has a state of {N} values, got {}", values.len())
        }
        PhysicalState::QposQvel { .. } => {
            bail!("env `{id}` is classic control: give its state as {{\"state\": [...]}}, not qpos/qvel")
        }
    }
}
