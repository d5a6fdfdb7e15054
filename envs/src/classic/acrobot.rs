//! Acrobot-v1: swing the tip of a two-link pendulum, actuated at the elbow only, above a line.

use crate::env::{Env, EnvSpec, PhysicalState, Step};
use crate::spaces::Space;
use anyhow::Result;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Integration step (seconds): one fourth-order Runge-Kutta step per env step.
const DT: f64 = 0.2;
const LINK_LENGTH_1: f64 = 1.0;
const LINK_MASS_1: f64 = 1.0;
const LINK_MASS_2: f64 = 1.0;
/// Positions of the links' centres of mass.
const LINK_COM_1: f64 = 0.5;
const LINK_COM_2: f64 = 0.5;
/// Moment of inertia of each link.
const LINK_MOI: f64 = 1.0;
const MAX_VEL_1: f64 = 4.0 * PI;
const MAX_VEL_2: f64 = 9.0 * PI;
const TORQUES: [f64; 3] = [-1.0, 0.0, 1.0];

pub struct Acrobot {
    spec: EnvSpec,
    /// theta1, theta2, theta1_dot, theta2_dot.
    state: [f64; 4],
    rng: ChaCha8Rng,
}

impl Default for Acrobot {
    fn default() -> Self {
        Self::new()
    }
}

/// Time derivative of (theta1, theta2, theta1_dot, theta2_dot) under `torque`: the equations of Sutton &
/// Barto's book (not the NIPS paper's, which miss a term), as Gymnasium's `book` default.
fn derivatives(s: [f64; 4], torque: f64) -> [f64; 4] {
    let (m1, m2, l1, lc1, lc2) = (LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1, LINK_COM_1, LINK_COM_2);
    let (i1, i2) = (LINK_MOI, LINK_MOI);
    let g = 9.8;
    let [theta1, theta2, dtheta1, dtheta2] = s;
    let d1 =
        m1 * (lc1 * lc1) + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * theta2.cos()) + i1 + i2;
    let d2 = m2 * (lc2 * lc2 + l1 * lc2 * theta2.cos()) + i2;
    let phi2 = m2 * lc2 * g * (theta1 + theta2 - PI / 2.0).cos();
    let phi1 = -m2 * l1 * lc2 * (dtheta2 * dtheta2) * theta2.sin()
        - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * theta2.sin()
        + (m1 * lc1 + m2 * l1) * g * (theta1 - PI / 2.0).cos()
        + phi2;
    let ddtheta2 =
        (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * (dtheta1 * dtheta1) * theta2.sin() - phi2)
            / (m2 * (lc2 * lc2) + i2 - (d2 * d2) / d1);
    let ddtheta1 = -(d2 * ddtheta2 + phi1) / d1;
    [dtheta1, dtheta2, ddtheta1, ddtheta2]
}

/// One classical Runge-Kutta step of length `DT`.
fn rk4(s: [f64; 4], torque: f64) -> [f64; 4] {
    let offset = |k: [f64; 4], h: f64| std::array::from_fn(|i| s[i] + h * k[i]);
    let k1 = derivatives(s, torque);
    let k2 = derivatives(offset(k1, DT / 2.0), torque);
    let k3 = derivatives(offset(k2, DT / 2.0), torque);
    let k4 = derivatives(offset(k3, DT), torque);
    std::array::from_fn(|i| s[i] + DT / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

/// Wraps an angle into [-pi, pi] by whole turns.
fn wrap(mut x: f64) -> f64 {
    while x > PI {
        x -= 2.0 * PI;
    }
    while x < -PI {
        x += 2.0 * PI;
    }
    x
}

impl Acrobot {
    pub fn new() -> Self {
        let high = [1.0, 1.0, 1.0, 1.0, MAX_VEL_1 as f32, MAX_VEL_2 as f32];
        Acrobot {
            spec: EnvSpec {
                id: "Acrobot-v1".into(),
                observation_space: Space::new_box(high.map(|h| -h).to_vec(), high.to_vec()),
                action_space: Space::Discrete { n: 3 },
                max_episode_steps: Some(500),
                reward_threshold: Some(-100.0),
                info_names: vec![],
                observation_indices: Default::default(),
            },
            state: [0.0; 4],
            rng: super::unseeded_rng(),
        }
    }

    fn observe(&self, observation: &mut [f32]) {
        let [theta1, theta2, dtheta1, dtheta2] = self.state;
        observation.copy_from_slice(&[
            theta1.cos() as f32,
            theta1.sin() as f32,
            theta2.cos() as f32,
            theta2.sin() as f32,
            dtheta1 as f32,
            dtheta2 as f32,
        ]);
    }
}

impl Env for Acrobot {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        super::reseed(&mut self.rng, seed);
        // Gymnasium draws the start state as float32.
        self.state = std::array::from_fn(|_| f64::from(self.rng.random_range(-0.1_f32..0.1)));
        self.observe(observation);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], _info: &mut [f64]) -> Result<Step> {
        let torque = TORQUES[action[0] as usize];
        let [theta1, theta2, dtheta1, dtheta2] = rk4(self.state, torque);
        self.state = [
            wrap(theta1),
            wrap(theta2),
            dtheta1.clamp(-MAX_VEL_1, MAX_VEL_1),
            dtheta2.clamp(-MAX_VEL_2, MAX_VEL_2),
        ];
        let [theta1, theta2, ..] = self.state;
        // The episode ends once the tip is higher than one link length above the pivot.
        let terminated = -theta1.cos() - (theta2 + theta1).cos() > 1.0;
        self.observe(observation);
        Ok(Step { reward: if terminated { 0.0 } else { -1.0 }, terminated, truncated: false })
    }

    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        self.state = super::state_vector(&self.spec.id, state)?;
        self.observe(observation);
        Ok(())
    }
}
