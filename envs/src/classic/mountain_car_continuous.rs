//! MountainCarContinuous-v0: MountainCar with a continuous, penalised force and a +100 goal reward.

use crate::env::{Env, EnvSpec, PhysicalState, Step};
use crate::spaces::Space;
use anyhow::Result;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const MIN_POSITION: f64 = -1.2;
const MAX_POSITION: f64 = 0.6;
const MAX_SPEED: f64 = 0.07;
/// 0.45, not MountainCar's 0.5 (the goal of the continuous version this env descends from).
const GOAL_POSITION: f64 = 0.45;
const POWER: f64 = 0.0015;

pub struct MountainCarContinuous {
    spec: EnvSpec,
    /// position, velocity.
    state: [f64; 2],
    /// Gymnasium stores this env's state as float32 after the first step, and NumPy then computes the
    /// acceleration in float32. Following it keeps 1000-step episodes within 3e-7 of Gymnasium's (4e-6 off
    /// otherwise).
    state_is_f32: bool,
    rng: ChaCha8Rng,
}

impl Default for MountainCarContinuous {
    fn default() -> Self {
        Self::new()
    }
}

impl MountainCarContinuous {
    pub fn new() -> Self {
        MountainCarContinuous {
            spec: EnvSpec {
                id: "MountainCarContinuous-v0".into(),
                observation_space: Space::new_box(
                    vec![MIN_POSITION as f32, -MAX_SPEED as f32],
                    vec![MAX_POSITION as f32, MAX_SPEED as f32],
                ),
                action_space: Space::uniform_box(1, -1.0, 1.0),
                max_episode_steps: Some(999),
                reward_threshold: Some(90.0),
                info_names: vec![],
                observation_indices: Default::default(),
            },
            state: [0.0; 2],
            state_is_f32: false,
            rng: super::unseeded_rng(),
        }
    }

    fn observe(&self, observation: &mut [f32]) {
        observation.copy_from_slice(&self.state.map(|s| s as f32));
    }

    /// The velocity change of one step: force minus gravity along the slope.
    fn acceleration(&self, action: f32, position: f64) -> f64 {
        let slope = if self.state_is_f32 {
            f64::from(3.0 * position as f32).cos()
        } else {
            (3.0 * position).cos()
        };
        if (-1.0..=1.0).contains(&action) {
            // An in-range action stays a NumPy float32, which pulls the whole expression into float32.
            f64::from(action * POWER as f32 - (0.0025 * slope) as f32)
        } else {
            action.clamp(-1.0, 1.0) as f64 * POWER - 0.0025 * slope
        }
    }
}

impl Env for MountainCarContinuous {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        super::reseed(&mut self.rng, seed);
        self.state = [self.rng.random_range(-0.6..-0.4), 0.0];
        self.state_is_f32 = false;
        self.observe(observation);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], _info: &mut [f64]) -> Result<Step> {
        let [mut position, mut velocity] = self.state;
        velocity = (velocity + self.acceleration(action[0], position)).clamp(-MAX_SPEED, MAX_SPEED);
        position = (position + velocity).clamp(MIN_POSITION, MAX_POSITION);
        if position == MIN_POSITION && velocity < 0.0 {
            velocity = 0.0;
        }
        let terminated = position >= GOAL_POSITION && velocity >= 0.0;
        self.state = [position, velocity].map(|s| f64::from(s as f32));
        self.state_is_f32 = true;
        self.observe(observation);
        // The energy penalty uses the unclipped action.
        let energy = f64::from(action[0]).powf(2.0) * 0.1;
        let goal_bonus = if terminated { 100.0 } else { 0.0 };
        Ok(Step { reward: goal_bonus - energy, terminated, truncated: false })
    }

    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        self.state = super::state_vector(&self.spec.id, state)?;
        self.state_is_f32 = false;
        self.observe(observation);
        Ok(())
    }
}
