//! Reacher (bring a two-joint arm's fingertip to a target) and Pusher (push an object to a goal).

use super::{control_cost, Meta, MujocoEnv, ObservationWriter, Simulation, Task, Version};
use crate::env::Env;
use anyhow::Result;
use rand::Rng;

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

pub struct Reacher {
    version: Version,
    fingertip: usize,
    target: usize,
}

impl Reacher {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "Reacher",
            version,
            xml_file: "reacher.xml",
            frame_skip: 2,
            max_episode_steps: 50,
            reward_threshold: Some(-3.75),
        };
        let env = MujocoEnv::new(meta, |sim| {
            Ok(Reacher {
                version,
                fingertip: sim.body_id("fingertip")?,
                target: sim.body_id("target")?,
            })
        })?;
        Ok(Box::new(env))
    }

    /// (reward, distance term, control term): -|fingertip - target| - |a|².
    fn reward(&self, sim: &Simulation, action: &[f32]) -> (f64, f64, f64) {
        let reward_dist = -distance(sim.body_xpos(self.fingertip), sim.body_xpos(self.target));
        let reward_ctrl = -control_cost(1.0, action);
        (reward_dist + reward_ctrl, reward_dist, reward_ctrl)
    }
}

impl Task for Reacher {
    fn observation_size(&self, _sim: &Simulation) -> usize {
        match self.version {
            Version::V5 => 10,
            Version::V4 => 11,
        }
    }

    fn info_names(&self) -> &'static [&'static str] {
        &["reward_dist", "reward_ctrl"]
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        let mut qpos = sim.qpos_with_uniform_noise(0.1);
        // The target is uniform in the disc of radius 0.2, by rejection from the square.
        let goal = loop {
            let goal: [f64; 2] = [sim.rng.random_range(-0.2..0.2), sim.rng.random_range(-0.2..0.2)];
            if (goal[0] * goal[0] + goal[1] * goal[1]).sqrt() < 0.2 {
                break goal;
            }
        };
        let nq = qpos.len();
        qpos[nq - 2..].copy_from_slice(&goal);
        let mut qvel = sim.qvel_with_uniform_noise(0.005);
        let nv = qvel.len();
        qvel[nv - 2..].fill(0.0);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let (qpos, qvel) = (sim.data.qpos(), sim.data.qvel());
        let (tip, target) = (sim.body_xpos(self.fingertip), sim.body_xpos(self.target));
        let mut obs = ObservationWriter::new(out);
        obs.push(qpos[0].cos());
        obs.push(qpos[1].cos());
        obs.push(qpos[0].sin());
        obs.push(qpos[1].sin());
        obs.extend(&qpos[2..]);
        obs.extend(&qvel[..2]);
        // v5 drops the z difference, which is always 0.
        let dims = match self.version {
            Version::V5 => 2,
            Version::V4 => 3,
        };
        for axis in 0..dims {
            obs.push(tip[axis] - target[axis]);
        }
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        // v4 rewards the state before the step, v5 the state after it.
        let before = (self.version == Version::V4).then(|| self.reward(sim, action));
        sim.do_simulation(action);
        let (reward, reward_dist, reward_ctrl) = before.unwrap_or_else(|| self.reward(sim, action));
        info.copy_from_slice(&[reward_dist, reward_ctrl]);
        (reward, false)
    }
}

/// Pusher-v5 (v4 needs mujoco-py era behaviour and does not load on MuJoCo 3).
pub struct Pusher {
    tips_arm: usize,
    object: usize,
    goal: usize,
}

impl Pusher {
    pub fn make(version: Version) -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "Pusher",
            version,
            xml_file: "pusher_v5.xml",
            frame_skip: 5,
            max_episode_steps: 100,
            reward_threshold: Some(0.0),
        };
        let env = MujocoEnv::new(meta, |sim| {
            Ok(Pusher {
                tips_arm: sim.body_id("tips_arm")?,
                object: sim.body_id("object")?,
                goal: sim.body_id("goal")?,
            })
        })?;
        Ok(Box::new(env))
    }
}

impl Task for Pusher {
    fn observation_size(&self, _sim: &Simulation) -> usize {
        23
    }

    fn info_names(&self) -> &'static [&'static str] {
        &["reward_dist", "reward_ctrl", "reward_near"]
    }

    fn reset_model(&mut self, sim: &mut Simulation) {
        let mut qpos = sim.init_qpos.clone();
        // The object starts at least 0.17 from the goal (at the origin).
        let object = loop {
            let object: [f64; 2] =
                [sim.rng.random_range(-0.3..0.0), sim.rng.random_range(-0.2..0.2)];
            if (object[0] * object[0] + object[1] * object[1]).sqrt() > 0.17 {
                break object;
            }
        };
        let nq = qpos.len();
        qpos[nq - 4..nq - 2].copy_from_slice(&object);
        qpos[nq - 2..].fill(0.0);
        let mut qvel = sim.qvel_with_uniform_noise(0.005);
        let nv = qvel.len();
        qvel[nv - 4..].fill(0.0);
        sim.set_state(&qpos, &qvel);
    }

    fn observe(&self, sim: &Simulation, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(&sim.data.qpos()[..7]);
        obs.extend(&sim.data.qvel()[..7]);
        for body in [self.tips_arm, self.object, self.goal] {
            obs.extend(&sim.body_xpos(body));
        }
        obs.finish();
    }

    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool) {
        sim.do_simulation(action);
        let object = sim.body_xpos(self.object);
        let reward_near = -distance(object, sim.body_xpos(self.tips_arm)) * 0.5;
        let reward_dist = -distance(object, sim.body_xpos(self.goal)) * 1.0;
        let reward_ctrl = -control_cost(0.1, action);
        info.copy_from_slice(&[reward_dist, reward_ctrl, reward_near]);
        (reward_dist + reward_ctrl + reward_near, false)
    }
}
