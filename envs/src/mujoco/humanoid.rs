//! Humanoid (walk forward) and HumanoidStandup (get up from lying), on the same 17-actuator body.

use super::{
    planar_motion, sum_of_squares, Meta, MujocoEnv, ObservationWriter, Simulation, Task, Version,
};
use crate::env::Env;
use anyhow::Result;

/// Both envs observe qpos[2:], qvel, the bodies' inertias and velocities, actuator forces and contact forces.
/// v5 drops what is constant or zero: the world body's rows and the free joint's actuator forces.
fn observe_body(sim: &Simulation, version: Version, out: &mut [f32]) {
    let data = &sim.data;
    let (first_body, first_dof) = match version {
        Version::V5 => (1, 6),
        Version::V4 => (0, 0),
    };
    let mut obs = ObservationWriter::new(out);
    obs.extend(&data.qpos()[2..]);
    obs.extend(data.qvel());
    obs.extend(data.cinert()[first_body..].iter().flatten());
    obs.extend(data.cvel()[first_body..].iter().flatten());
    obs.extend(&data.qfrc_actuator()[first_dof..]);
    obs.extend(data.cfrc_ext()[first_body..].iter().flatten());
    obs.finish();
}

fn body_observation_size(sim: &Simulation, version: Version) -> usize {
    let nbody = sim.data.cinert().len();
    let (bodies, dofs) = match version {
        Version::V5 => (nbody - 1, sim.nv() - 6),
        Version::V4 => (nbody, sim.nv()),
    };
    sim.nq() - 2 + sim.nv() + bodies * (10 + 6 + 6) + dofs
}

fn reset_body(sim: &mut Simulation) {
    let qpos = sim.qpos_with_uniform_noise(1e-2);
    let qvel = sim.qvel_with_uniform_noise(1e-2);
    sim.set_state(&qpos, &qvel);
}

/// Mass-weighted mean of the bodies' centres of mass, x and y.
fn mass_center(sim: &Simulation) -> [f64; 2] {
    let masses = sim.model.body_mass();
    let positions = sim.data.xipos();
    let total: f64 = masses.iter().sum();
    let weighted =
        |axis: usize| masses.iter().zip(positions).map(|(m, p)| m * p[axis]).sum::<f64>();
    [weighted(0) / total, weighted(1) / total]
}

/// `weight * sum(ctrl²)`: the humanoids price the applied controls (float64), not the float32 action.
fn humanoid_control_cost(sim: &Simulation, weight: f64) -> f64 {
    weight * sum_of_squares(sim.data.ctrl())
}

fn contact_cost(sim: &Simulation, weight: f64) -> f64 {
    (weight * sum_of_squares(sim.data.cfrc_ext().iter().flatten())).min(10.0)
}

pub struct Humanoid {
    version: Version,
}

impl Humanoid {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "Humanoid",
            version,
            xml_file: "humanoid.xml",
            frame_skip: 5,
            max_episode_steps: 1000,
            reward_threshold: None,
        };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(Humanoid { version }))?))
    }
}

impl Task for Humanoid {
    fn observation_size(&self, sim: &Simulation) -> usize {
        body_observation_size(sim, self.version)
    }

    fn info_names(&self) -> &'static [&'static str] {
        match self.version {
            Version::V5 => &[
                "x_position",
                "y_position",
                "distance_from_origin",
                "x_velocity",
                "y_velocity",
                "reward_survive",
                "reward_forward",
                "reward_ctrl",
                "reward_contact",
            ],
            Version::V4 => &[
                "reward_linvel",
                "reward_quadctrl",
                "reward_alive",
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
        reset_body(sim);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        observe_body(sim, self.version, out);
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        let before = mass_center(sim);
        sim.do_simulation(action);
        let after = mass_center(sim);
        let dt = sim.dt();
        let (x_velocity, y_velocity) = ((after[0] - before[0]) / dt, (after[1] - before[1]) / dt);
        let z = sim.data.qpos()[2];
        let healthy = 1.0 < z && z < 2.0;
        let forward_reward = 1.25 * x_velocity;
        let ctrl_cost = humanoid_control_cost(sim, 0.1);
        match self.version {
            Version::V5 => {
                let healthy_reward = 5.0 * f64::from(u8::from(healthy));
                let contact_cost = contact_cost(sim, 5e-7);
                let position = [sim.data.qpos()[0], sim.data.qpos()[1]];
                info[..5].copy_from_slice(&planar_motion(position, [x_velocity, y_velocity]));
                info[5..].copy_from_slice(&[
                    healthy_reward,
                    forward_reward,
                    -ctrl_cost,
                    -contact_cost,
                ]);
                (forward_reward + healthy_reward - (ctrl_cost + contact_cost), !healthy)
            }
            Version::V4 => {
                let healthy_reward = 5.0;
                info[..3].copy_from_slice(&[forward_reward, -ctrl_cost, healthy_reward]);
                info[3..8].copy_from_slice(&planar_motion(after, [x_velocity, y_velocity]));
                info[8] = forward_reward;
                (forward_reward + healthy_reward - ctrl_cost, !healthy)
            }
        }
    }
}

pub struct HumanoidStandup {
    version: Version,
}

impl HumanoidStandup {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "HumanoidStandup",
            version,
            xml_file: "humanoidstandup.xml",
            frame_skip: 5,
            max_episode_steps: 1000,
            reward_threshold: None,
        };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(HumanoidStandup { version }))?))
    }
}

impl Task for HumanoidStandup {
    fn observation_size(&self, sim: &Simulation) -> usize {
        body_observation_size(sim, self.version)
    }

    fn info_names(&self) -> &'static [&'static str] {
        match self.version {
            Version::V5 => &[
                "x_position",
                "y_position",
                "z_distance_from_origin",
                "reward_linup",
                "reward_quadctrl",
                "reward_impact",
            ],
            Version::V4 => &["reward_linup", "reward_quadctrl", "reward_impact"],
        }
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        reset_body(sim);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        observe_body(sim, self.version, out);
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        sim.do_simulation(action);
        let qpos = sim.data.qpos();
        // Height over one physics timestep (not the env's dt), as Gymnasium defines it.
        let uph_cost = (qpos[2] - 0.0) / sim.model.ffi().opt.timestep;
        let quad_ctrl_cost = humanoid_control_cost(sim, 0.1);
        let quad_impact_cost = contact_cost(sim, 0.5e-6);
        let reward = uph_cost - quad_ctrl_cost - quad_impact_cost + 1.0;
        match self.version {
            Version::V5 => info.copy_from_slice(&[
                qpos[0],
                qpos[1],
                qpos[2] - sim.init_qpos[2],
                uph_cost,
                -quad_ctrl_cost,
                -quad_impact_cost,
            ]),
            Version::V4 => info.copy_from_slice(&[uph_cost, -quad_ctrl_cost, -quad_impact_cost]),
        }
        (reward, false)
    }
}
