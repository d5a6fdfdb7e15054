//! Pendulum-v1: swing a pendulum up and keep it upright with a limited torque.

use crate::env::{Env, EnvSpec, PhysicalState, Step};
use crate::spaces::Space;
use anyhow::Result;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;

pub struct Pendulum {
    spec: EnvSpec,
    /// theta (0 = upright), theta_dot.
    state: [f64; 2],
    rng: ChaCha8Rng,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

/// Maps an angle to [-pi, pi), with NumPy's `%` (the result takes the divisor's sign).
fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Pendulum {
    pub fn new() -> Self {
        let torque = MAX_TORQUE;
        Pendulum {
            spec: EnvSpec {
                id: "Pendulum-v1".into(),
                observation_space: Space::new_box(
                    vec![-1.0, -1.0, -MAX_SPEED as f32],
                    vec![1.0, 1.0, MAX_SPEED as f32],
                ),
                action_space: Space::uniform_box(1, -torque, torque),
                max_episode_steps: Some(200),
                reward_threshold: None,
                info_names: vec![],
                observation_indices: Default::default(),
            },
            state: [0.0; 2],
            rng: super::unseeded_rng(),
        }
    }

    fn observe(&self, observation: &mut [f32]) {
        let [theta, theta_dot] = self.state;
        observation.copy_from_slice(&[theta.cos() as f32, theta.sin() as f32, theta_dot as f32]);
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        super::reseed(&mut self.rng, seed);
        self.state = [self.rng.random_range(-PI..PI), self.rng.random_range(-1.0..1.0)];
        self.observe(observation);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], _info: &mut [f64]) -> Result<Step> {
        let [theta, theta_dot] = self.state;
        // The torque stays f32 as in Gymnasium, where NumPy keeps float32 * Python float in float32.
        let torque = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        // The cost is of the state before the step.
        let angle = angle_normalize(theta);
        let cost = angle * angle
            + 0.1 * (theta_dot * theta_dot)
            + f64::from(0.001_f32 * (torque * torque));
        let angular_acc =
            3.0 * G / (2.0 * L) * theta.sin() + f64::from((3.0 / (M * L * L)) as f32 * torque);
        // Semi-implicit Euler: the angle advances with the new, clipped velocity.
        let new_theta_dot = (theta_dot + angular_acc * DT).clamp(-MAX_SPEED, MAX_SPEED);
        self.state = [theta + new_theta_dot * DT, new_theta_dot];
        self.observe(observation);
        Ok(Step { reward: -cost, terminated: false, truncated: false })
    }

    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        self.state = super::state_vector(&self.spec.id, state)?;
        self.observe(observation);
        Ok(())
    }
}
