//! MountainCar-v0: drive an under-powered car up a hill by building momentum (discrete push).

use crate::env::{Env, EnvSpec, PhysicalState, Step};
use crate::spaces::Space;
use anyhow::Result;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const MIN_POSITION: f64 = -1.2;
const MAX_POSITION: f64 = 0.6;
const MAX_SPEED: f64 = 0.07;
const GOAL_POSITION: f64 = 0.5;
const GOAL_VELOCITY: f64 = 0.0;
const FORCE: f64 = 0.001;
const GRAVITY: f64 = 0.0025;

pub struct MountainCar {
    spec: EnvSpec,
    /// position, velocity.
    state: [f64; 2],
    rng: ChaCha8Rng,
}

impl Default for MountainCar {
    fn default() -> Self {
        Self::new()
    }
}

impl MountainCar {
    pub fn new() -> Self {
        MountainCar {
            spec: EnvSpec {
                id: "MountainCar-v0".into(),
                observation_space: Space::new_box(
                    vec![MIN_POSITION as f32, -MAX_SPEED as f32],
                    vec![MAX_POSITION as f32, MAX_SPEED as f32],
                ),
                action_space: Space::Discrete { n: 3 },
                max_episode_steps: Some(200),
                reward_threshold: Some(-110.0),
                info_names: vec![],
                observation_indices: Default::default(),
            },
            state: [0.0; 2],
            rng: super::unseeded_rng(),
        }
    }

    fn observe(&self, observation: &mut [f32]) {
        observation.copy_from_slice(&self.state.map(|s| s as f32));
    }
}

impl Env for MountainCar {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        super::reseed(&mut self.rng, seed);
        self.state = [self.rng.random_range(-0.6..-0.4), 0.0];
        self.observe(observation);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], _info: &mut [f64]) -> Result<Step> {
        let [mut position, mut velocity] = self.state;
        // Action 0 pushes left, 1 does nothing, 2 pushes right; gravity pulls along the slope of sin(3x).
        let push = f64::from(action[0]) - 1.0;
        velocity += push * FORCE + (3.0 * position).cos() * (-GRAVITY);
        velocity = velocity.clamp(-MAX_SPEED, MAX_SPEED);
        position = (position + velocity).clamp(MIN_POSITION, MAX_POSITION);
        // The left wall is inelastic.
        if position == MIN_POSITION && velocity < 0.0 {
            velocity = 0.0;
        }
        self.state = [position, velocity];
        self.observe(observation);
        Ok(Step {
            reward: -1.0,
            terminated: position >= GOAL_POSITION && velocity >= GOAL_VELOCITY,
            truncated: false,
        })
    }

    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        self.state = super::state_vector(&self.spec.id, state)?;
        self.observe(observation);
        Ok(())
    }
}
