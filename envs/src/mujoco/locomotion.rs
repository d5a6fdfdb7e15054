//! The planar runners: Hopper, Walker2d (rewarded for forward speed while healthy), HalfCheetah and Swimmer
//! (forward speed only, never terminate).

use super::{
    control_cost, planar_motion, Meta, MujocoEnv, ObservationWriter, Simulation, Task, Version,
};
use crate::env::Env;
use anyhow::Result;

/// What Hopper and Walker2d share: obs = qpos[1:] + clip(qvel, ±10), reward = v_x + healthy - 1e-3 |a|².
struct PlanarWalker {
    version: Version,
    /// Whether the current state is healthy; unhealthy terminates.
    is_healthy: fn(&Simulation) -> bool,
}

const WALKER_INFO_V5: &[&str] = &[
    "x_position",
    "z_distance_from_origin",
    "x_velocity",
    "reward_forward",
    "reward_ctrl",
    "reward_survive",
];
const WALKER_INFO_V4: &[&str] = &["x_position", "x_velocity"];

impl Task for PlanarWalker {
    fn observation_size(&self, sim: &Simulation) -> usize {
        sim.nq() - 1 + sim.nv()
    }

    fn info_names(&self) -> &'static [&'static str] {
        match self.version {
            Version::V5 => WALKER_INFO_V5,
            Version::V4 => WALKER_INFO_V4,
        }
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        let qpos = sim.qpos_with_uniform_noise(5e-3);
        let qvel = sim.qvel_with_uniform_noise(5e-3);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(&sim.data.qpos()[1..]);
        obs.extend_clipped(sim.data.qvel(), 10.0);
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        let x_before = sim.data.qpos()[0];
        sim.do_simulation(action);
        let x_after = sim.data.qpos()[0];
        let x_velocity = (x_after - x_before) / sim.dt();
        let healthy = (self.is_healthy)(sim);
        let forward_reward = 1.0 * x_velocity;
        // v4 pays the healthy reward on every step, the terminal one included; v5 only while healthy.
        let healthy_reward = match self.version {
            Version::V4 => 1.0,
            Version::V5 => f64::from(u8::from(healthy)),
        };
        let ctrl_cost = control_cost(1e-3, action);
        let reward = forward_reward + healthy_reward - ctrl_cost;
        match self.version {
            Version::V5 => info.copy_from_slice(&[
                x_after,
                sim.data.qpos()[1] - sim.init_qpos[1],
                x_velocity,
                forward_reward,
                -ctrl_cost,
                healthy_reward,
            ]),
            Version::V4 => info.copy_from_slice(&[x_after, x_velocity]),
        }
        (reward, !healthy)
    }
}

/// Hopper: healthy while every state entry but x and z is in (-100, 100), z > 0.7 and |angle| < 0.2.
fn hopper_is_healthy(sim: &Simulation) -> bool {
    let (qpos, qvel) = (sim.data.qpos(), sim.data.qvel());
    let (z, angle) = (qpos[1], qpos[2]);
    let state_ok = qpos[2..].iter().chain(qvel).all(|&s| -100.0 < s && s < 100.0);
    state_ok && 0.7 < z && -0.2 < angle && angle < 0.2
}

/// Walker2d: healthy while 0.8 < z < 2 and |angle| < 1.
fn walker_is_healthy(sim: &Simulation) -> bool {
    let (z, angle) = (sim.data.qpos()[1], sim.data.qpos()[2]);
    0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0
}

pub struct Hopper;

impl Hopper {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "Hopper",
            version,
            xml_file: "hopper.xml",
            frame_skip: 4,
            max_episode_steps: 1000,
            reward_threshold: Some(3800.0),
        };
        let task = PlanarWalker { version, is_healthy: hopper_is_healthy };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(task))?))
    }
}

pub struct Walker2d;

impl Walker2d {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "Walker2d",
            version,
            // v5 gives both feet friction 1.9 (v4's right foot has 0.9).
            xml_file: match version {
                Version::V4 => "walker2d.xml",
                Version::V5 => "walker2d_v5.xml",
            },
            frame_skip: 4,
            max_episode_steps: 1000,
            reward_threshold: None,
        };
        let task = PlanarWalker { version, is_healthy: walker_is_healthy };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(task))?))
    }
}

/// HalfCheetah: obs = qpos[1:] + qvel, reward = v_x - 0.1 |a|², never terminates.
pub struct HalfCheetah {
    version: Version,
}

impl HalfCheetah {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "HalfCheetah",
            version,
            xml_file: "half_cheetah.xml",
            frame_skip: 5,
            max_episode_steps: 1000,
            reward_threshold: Some(4800.0),
        };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(HalfCheetah { version }))?))
    }
}

impl Task for HalfCheetah {
    fn observation_size(&self, sim: &Simulation) -> usize {
        sim.nq() - 1 + sim.nv()
    }

    fn info_names(&self) -> &'static [&'static str] {
        match self.version {
            Version::V5 => &["x_position", "x_velocity", "reward_forward", "reward_ctrl"],
            Version::V4 => &["x_position", "x_velocity", "reward_run", "reward_ctrl"],
        }
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        let qpos = sim.qpos_with_uniform_noise(0.1);
        let qvel = sim.qvel_with_normal_noise(0.1);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(&sim.data.qpos()[1..]);
        obs.extend(sim.data.qvel());
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        let x_before = sim.data.qpos()[0];
        sim.do_simulation(action);
        let x_after = sim.data.qpos()[0];
        let x_velocity = (x_after - x_before) / sim.dt();
        let forward_reward = 1.0 * x_velocity;
        let ctrl_cost = control_cost(0.1, action);
        info.copy_from_slice(&[x_after, x_velocity, forward_reward, -ctrl_cost]);
        (forward_reward - ctrl_cost, false)
    }
}

/// Swimmer: obs = qpos[2:] + qvel, reward = v_x - 1e-4 |a|², never terminates.
pub struct Swimmer {
    version: Version,
}

impl Swimmer {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "Swimmer",
            version,
            xml_file: "swimmer.xml",
            frame_skip: 4,
            max_episode_steps: 1000,
            reward_threshold: Some(360.0),
        };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(Swimmer { version }))?))
    }
}

impl Task for Swimmer {
    fn observation_size(&self, sim: &Simulation) -> usize {
        sim.nq() - 2 + sim.nv()
    }

    fn info_names(&self) -> &'static [&'static str] {
        match self.version {
            Version::V5 => &[
                "x_position",
                "y_position",
                "distance_from_origin",
                "x_velocity",
                "y_velocity",
                "reward_forward",
                "reward_ctrl",
            ],
            Version::V4 => &[
                "reward_fwd",
                "reward_ctrl",
                "x_position",
                "y_position",
                "distance_from_origin",
                "x_velocity",
                "y_velocity",
                "forward_reward",
            ],
        }
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        let qpos = sim.qpos_with_uniform_noise(0.1);
        let qvel = sim.qvel_with_uniform_noise(0.1);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(&sim.data.qpos()[2..]);
        obs.extend(sim.data.qvel());
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        let before = [sim.data.qpos()[0], sim.data.qpos()[1]];
        sim.do_simulation(action);
        let (x, y) = (sim.data.qpos()[0], sim.data.qpos()[1]);
        let dt = sim.dt();
        let (x_velocity, y_velocity) = ((x - before[0]) / dt, (y - before[1]) / dt);
        let forward_reward = 1.0 * x_velocity;
        let ctrl_cost = control_cost(1e-4, action);
        let motion = planar_motion([x, y], [x_velocity, y_velocity]);
        match self.version {
            Version::V5 => {
                info[..5].copy_from_slice(&motion);
                info[5..].copy_from_slice(&[forward_reward, -ctrl_cost]);
            }
            Version::V4 => {
                info[..2].copy_from_slice(&[forward_reward, -ctrl_cost]);
                info[2..7].copy_from_slice(&motion);
                info[7] = forward_reward;
            }
        }
        (forward_reward - ctrl_cost, false)
    }
}
