//! InvertedPendulum and InvertedDoublePendulum: keep a pole (or two) upright on a cart.

use super::{Meta, MujocoEnv, ObservationWriter, Simulation, Task, Version};
use crate::env::Env;
use anyhow::Result;

/// InvertedPendulum: obs = qpos + qvel; ends when the pole leans more than 0.2 rad.
pub struct InvertedPendulum {
    version: Version,
}

impl InvertedPendulum {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "InvertedPendulum",
            version,
            xml_file: "inverted_pendulum.xml",
            frame_skip: 2,
            max_episode_steps: 1000,
            reward_threshold: Some(950.0),
        };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(InvertedPendulum { version }))?))
    }
}

impl Task for InvertedPendulum {
    fn observation_size(&self, sim: &Simulation) -> usize {
        sim.nq() + sim.nv()
    }

    fn info_names(&self) -> &'static [&'static str] {
        match self.version {
            Version::V5 => &["reward_survive"],
            Version::V4 => &[],
        }
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        let qpos = sim.qpos_with_uniform_noise(0.01);
        let qvel = sim.qvel_with_uniform_noise(0.01);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(sim.data.qpos());
        obs.extend(sim.data.qvel());
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        sim.do_simulation(action);
        let (qpos, qvel) = (sim.data.qpos(), sim.data.qvel());
        let finite = qpos.iter().chain(qvel).all(|v| v.is_finite());
        let terminated = !finite || qpos[1].abs() > 0.2;
        match self.version {
            // v5 pays nothing for the step that fell; v4 pays 1 for every step.
            Version::V5 => {
                let reward = f64::from(u8::from(!terminated));
                info.copy_from_slice(&[reward]);
                (reward, terminated)
            }
            Version::V4 => (1.0, terminated),
        }
    }
}

/// InvertedDoublePendulum: reward = alive bonus 10 - tip distance from upright - joint speed penalty; ends
/// when the tip drops to 1 m.
pub struct InvertedDoublePendulum {
    version: Version,
}

impl InvertedDoublePendulum {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "InvertedDoublePendulum",
            version,
            xml_file: "inverted_double_pendulum.xml",
            frame_skip: 5,
            max_episode_steps: 1000,
            reward_threshold: Some(9100.0),
        };
        Ok(Box::new(MujocoEnv::new(meta, |_| Ok(InvertedDoublePendulum { version }))?))
    }

    /// How many constraint forces the observation holds: v5 keeps the cart's only (the others are zero).
    fn constraint_forces(&self, sim: &Simulation) -> usize {
        match self.version {
            Version::V5 => 1,
            Version::V4 => sim.nv(),
        }
    }
}

impl Task for InvertedDoublePendulum {
    fn observation_size(&self, sim: &Simulation) -> usize {
        1 + 2 * (sim.nq() - 1) + sim.nv() + self.constraint_forces(sim)
    }

    fn info_names(&self) -> &'static [&'static str] {
        match self.version {
            Version::V5 => &["reward_survive", "distance_penalty", "velocity_penalty"],
            Version::V4 => &[],
        }
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        let qpos = sim.qpos_with_uniform_noise(0.1);
        let qvel = sim.qvel_with_normal_noise(0.1);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let qpos = sim.data.qpos();
        let mut obs = ObservationWriter::new(out);
        obs.push(qpos[0]);
        for angle in &qpos[1..] {
            obs.push(angle.sin());
        }
        for angle in &qpos[1..] {
            obs.push(angle.cos());
        }
        obs.extend_clipped(sim.data.qvel(), 10.0);
        obs.extend_clipped(&sim.data.qfrc_constraint()[..self.constraint_forces(sim)], 10.0);
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        sim.do_simulation(action);
        let [x, _, y] = sim.data.site_xpos()[0];
        let terminated = y <= 1.0;
        let (v1, v2) = (sim.data.qvel()[1], sim.data.qvel()[2]);
        let distance_penalty = 0.01 * (x * x) + (y - 2.0) * (y - 2.0);
        let velocity_penalty = 1e-3 * (v1 * v1) + 5e-3 * (v2 * v2);
        let alive_bonus = match self.version {
            Version::V5 => 10.0 * f64::from(u8::from(!terminated)),
            Version::V4 => 10.0,
        };
        if self.version == Version::V5 {
            info.copy_from_slice(&[alive_bonus, -distance_penalty, -velocity_penalty]);
        }
        (alive_bonus - distance_penalty - velocity_penalty, terminated)
    }
}
