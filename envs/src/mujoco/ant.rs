//! Ant: a four-legged robot rewarded for forward speed while its torso stays between 0.2 and 1.0 high.

use super::{
    control_cost, planar_motion, Meta, MujocoEnv, ObservationWriter, Simulation, Task, Version,
};
use crate::env::Env;
use anyhow::Result;

pub struct Ant {
    version: Version,
    torso: usize,
}

/// Contact forces enter cost and (v5) observation clipped to [-1, 1].
const CONTACT_FORCE_LIMIT: f64 = 1.0;

impl Ant {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "Ant",
            version,
            xml_file: "ant.xml",
            frame_skip: 5,
            max_episode_steps: 1000,
            reward_threshold: Some(6000.0),
        };
        let env = MujocoEnv::new(meta, |sim| Ok(Ant { version, torso: sim.body_id("torso")? }))?;
        Ok(Box::new(env))
    }

    fn is_healthy(sim: &Simulation) -> bool {
        let (qpos, qvel) = (sim.data.qpos(), sim.data.qvel());
        let finite = qpos.iter().chain(qvel).all(|v| v.is_finite());
        finite && (0.2..=1.0).contains(&qpos[2])
    }
}

impl Task for Ant {
    fn observation_size(&self, sim: &Simulation) -> usize {
        let positions_and_velocities = sim.nq() - 2 + sim.nv();
        match self.version {
            // v5 adds the clipped contact forces of every body but the world (cfrc_ext[1:]).
            Version::V5 => positions_and_velocities + (sim.data.cfrc_ext().len() - 1) * 6,
            Version::V4 => positions_and_velocities,
        }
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
                "reward_contact",
                "reward_survive",
            ],
            Version::V4 => &[
                "reward_forward",
                "reward_ctrl",
                "reward_survive",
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
        let qvel = sim.qvel_with_normal_noise(0.1);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(&sim.data.qpos()[2..]);
        obs.extend(sim.data.qvel());
        if self.version == Version::V5 {
            obs.extend_clipped(sim.data.cfrc_ext()[1..].iter().flatten(), CONTACT_FORCE_LIMIT);
        }
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        let before = sim.body_xpos(self.torso);
        sim.do_simulation(action);
        let after = sim.body_xpos(self.torso);
        let dt = sim.dt();
        let (x_velocity, y_velocity) = ((after[0] - before[0]) / dt, (after[1] - before[1]) / dt);
        let healthy = Self::is_healthy(sim);
        let forward_reward = x_velocity * 1.0;
        let ctrl_cost = control_cost(0.5, action);
        let qpos = sim.data.qpos();
        match self.version {
            Version::V5 => {
                let healthy_reward = f64::from(u8::from(healthy));
                let contact_cost = 5e-4
                    * sim
                        .data
                        .cfrc_ext()
                        .iter()
                        .flatten()
                        .map(|f| f.clamp(-CONTACT_FORCE_LIMIT, CONTACT_FORCE_LIMIT).powi(2))
                        .sum::<f64>();
                let motion = planar_motion([qpos[0], qpos[1]], [x_velocity, y_velocity]);
                info[..5].copy_from_slice(&motion);
                info[5..].copy_from_slice(&[
                    forward_reward,
                    -ctrl_cost,
                    -contact_cost,
                    healthy_reward,
                ]);
                let reward = forward_reward + healthy_reward - (ctrl_cost + contact_cost);
                (reward, !healthy)
            }
            Version::V4 => {
                // v4 pays the healthy reward on the terminal step too, and has no contact cost by default.
                let healthy_reward = 1.0;
                info[..3].copy_from_slice(&[forward_reward, -ctrl_cost, healthy_reward]);
                info[3..8].copy_from_slice(&planar_motion(
                    [after[0], after[1]],
                    [x_velocity, y_velocity],
                ));
                info[8] = forward_reward;
                (forward_reward + healthy_reward - ctrl_cost, !healthy)
            }
        }
    }
}
