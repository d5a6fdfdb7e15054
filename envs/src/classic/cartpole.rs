//! CartPole-v1: balance a pole on a cart by pushing the cart left or right.

use crate::env::{Env, EnvSpec, PhysicalState, Step};
use crate::spaces::Space;
use anyhow::Result;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const GRAVITY: f64 = 9.8;
const MASS_CART: f64 = 1.0;
const MASS_POLE: f64 = 0.1;
const TOTAL_MASS: f64 = MASS_POLE + MASS_CART;
/// Half the pole's length.
const HALF_LENGTH: f64 = 0.5;
const POLE_MASS_LENGTH: f64 = MASS_POLE * HALF_LENGTH;
const FORCE_MAG: f64 = 10.0;
/// Seconds between state updates.
const TAU: f64 = 0.02;
const X_THRESHOLD: f64 = 2.4;
/// 12 degrees, written as Gymnasium computes it so the threshold is bit-identical.
const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;

pub struct CartPole {
    spec: EnvSpec,
    /// x, x_dot, theta, theta_dot.
    state: [f64; 4],
    rng: ChaCha8Rng,
}

impl Default for CartPole {
    fn default() -> Self {
        Self::new()
    }
}

impl CartPole {
    pub fn new() -> Self {
        let high = [
            (X_THRESHOLD * 2.0) as f32,
            f32::INFINITY,
            (THETA_THRESHOLD * 2.0) as f32,
            f32::INFINITY,
        ];
        CartPole {
            spec: EnvSpec {
                id: "CartPole-v1".into(),
                observation_space: Space::new_box(high.map(|h| -h).to_vec(), high.to_vec()),
                action_space: Space::Discrete { n: 2 },
                max_episode_steps: Some(500),
                reward_threshold: Some(475.0),
                info_names: vec![],
                observation_indices: Default::default(),
            },
            state: [0.0; 4],
            rng: super::unseeded_rng(),
        }
    }

    fn observe(&self, observation: &mut [f32]) {
        for (o, s) in observation.iter_mut().zip(self.state) {
            *o = s as f32;
        }
    }
}

impl Env for CartPole {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        super::reseed(&mut self.rng, seed);
        self.state = std::array::from_fn(|_| self.rng.random_range(-0.05..0.05));
        self.observe(observation);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], _info: &mut [f64]) -> Result<Step> {
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if action[0] == 1.0 { FORCE_MAG } else { -FORCE_MAG };
        let (sin_theta, cos_theta) = (theta.sin(), theta.cos());
        // Barto, Sutton & Anderson (1983), with the pole's mass distributed along its length.
        let temp = (force + POLE_MASS_LENGTH * (theta_dot * theta_dot) * sin_theta) / TOTAL_MASS;
        let theta_acc = (GRAVITY * sin_theta - cos_theta * temp)
            / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * (cos_theta * cos_theta) / TOTAL_MASS));
        let x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos_theta / TOTAL_MASS;
        // Explicit Euler: positions advance with the old velocities.
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * x_acc,
            theta + TAU * theta_dot,
            theta_dot + TAU * theta_acc,
        ];
        let [x, _, theta, _] = self.state;
        let terminated = !(-X_THRESHOLD..=X_THRESHOLD).contains(&x)
            || !(-THETA_THRESHOLD..=THETA_THRESHOLD).contains(&theta);
        self.observe(observation);
        // Reward 1 on every step, the terminating one included (Gymnasium's default, not Sutton & Barto's).
        Ok(Step { reward: 1.0, terminated, truncated: false })
    }

    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        self.state = super::state_vector(&self.spec.id, state)?;
        self.observe(observation);
        Ok(())
    }
}
