//! The suite's domains: what each observes, how it starts an episode and what it rewards (dm_control's
//! `suite/<domain>.py`, research/ecosystem.md §5).

use super::{gaussian_tolerance, tolerance, DmcEnv, Meta, Physics, Sigmoid, Task};
use crate::env::Env;
use crate::mujoco::ObservationWriter;
use anyhow::{bail, Result};
use mujoco_rs::prelude::*;
use rand::Rng;
use rand_distr::StandardNormal;
use std::f64::consts::PI;

const BODY: MjtObjBase = MjtObjBase::mjOBJ_BODY;
const GEOM: MjtObjBase = MjtObjBase::mjOBJ_GEOM;
const SITE: MjtObjBase = MjtObjBase::mjOBJ_SITE;
const JOINT: MjtObjBase = MjtObjBase::mjOBJ_JOINT;
const SENSOR: MjtObjBase = MjtObjBase::mjOBJ_SENSOR;

/// Row-major indices into a body's `xmat`.
const XX: usize = 0;
const XZ: usize = 2;
const ZZ: usize = 8;

fn normal(physics: &mut Physics) -> f64 {
    physics.rng.sample(StandardNormal)
}

/// dm_control's `physics.control()` penalty shared by cartpole and hopper-stand: 1 at zero control,
/// falling quadratically to 0 at |u| = 1.
fn small_control(u: f64) -> f64 {
    tolerance(u, (0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0)
}

/// Cartpole: swing a pole up (or keep it up) by pushing its cart. Observation (5): cart position, the
/// pole's `xmat` zz and xz (cosine and sine of its angle), cart and pole velocity.
pub struct Cartpole {
    swing_up: bool,
    sparse: bool,
    pole: usize,
}

impl Cartpole {
    pub fn make(task: &'static str, swing_up: bool, sparse: bool) -> Result<Box<dyn Env>> {
        let meta = Meta { name: task, xml_file: "cartpole.xml", control_timestep: None };
        Ok(Box::new(DmcEnv::new(meta, |physics| {
            Ok(Cartpole { swing_up, sparse, pole: physics.id(BODY, "pole_1")? })
        })?))
    }
}

impl Task for Cartpole {
    fn observation_size(&self) -> usize {
        5
    }

    fn initialize_episode(&mut self, physics: &mut Physics) {
        let nv = physics.data.qvel().len();
        if self.swing_up {
            let slider = 0.01 * normal(physics);
            let hinge = PI + 0.01 * normal(physics);
            physics.data.qpos_mut()[..2].copy_from_slice(&[slider, hinge]);
        } else {
            let slider = physics.rng.random_range(-0.1..0.1);
            let hinge = physics.rng.random_range(-0.034..0.034);
            physics.data.qpos_mut()[..2].copy_from_slice(&[slider, hinge]);
        }
        for i in 0..nv {
            physics.data.qvel_mut()[i] = 0.01 * normal(physics);
        }
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let pole = physics.xmat(self.pole);
        let mut obs = ObservationWriter::new(out);
        obs.push(physics.data.qpos()[0]);
        obs.extend(&[pole[ZZ], pole[XZ]]);
        obs.extend(physics.data.qvel());
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let cart_position = physics.data.qpos()[0];
        let pole_cosine = physics.xmat(self.pole)[ZZ];
        if self.sparse {
            let centered = tolerance(cart_position, (-0.25, 0.25), 0.0, Sigmoid::Gaussian, 0.1);
            let upright = tolerance(pole_cosine, (0.995, 1.0), 0.0, Sigmoid::Gaussian, 0.1);
            return centered * upright;
        }
        let upright = (pole_cosine + 1.0) / 2.0;
        let centered = (1.0 + gaussian_tolerance(cart_position, (0.0, 0.0), 2.0)) / 2.0;
        let control = (4.0 + small_control(physics.data.ctrl()[0])) / 5.0;
        let angular_velocity = physics.data.qvel()[1];
        let slow = (1.0 + gaussian_tolerance(angular_velocity, (0.0, 0.0), 5.0)) / 2.0;
        upright * control * slow * centered
    }
}

/// Cheetah-run: a planar cheetah paid min(v / 10, 1) for forward speed v. Observation (17): qpos without
/// the x position, qvel.
pub struct Cheetah {
    speed_sensor: usize,
}

impl Cheetah {
    pub fn make() -> Result<Box<dyn Env>> {
        let meta = Meta { name: "cheetah-run", xml_file: "cheetah.xml", control_timestep: None };
        Ok(Box::new(DmcEnv::new(meta, |physics| {
            Ok(Cheetah { speed_sensor: physics.id(SENSOR, "torso_subtreelinvel")? })
        })?))
    }
}

impl Task for Cheetah {
    fn observation_size(&self) -> usize {
        17
    }

    /// Limited joints uniform in their range, then 200 physics steps to settle on the ground, clock reset.
    fn initialize_episode(&mut self, physics: &mut Physics) {
        let model = physics.model();
        let limited: Vec<(usize, [f64; 2])> = (0..model.ffi().njnt as usize)
            .filter(|&j| model.jnt_limited()[j])
            .map(|j| (model.jnt_qposadr()[j] as usize, model.jnt_range()[j]))
            .collect();
        for (adr, [low, high]) in limited {
            physics.data.qpos_mut()[adr] = physics.rng.random_range(low..high);
        }
        physics.step(200);
        physics.set_time(0.0);
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(&physics.data.qpos()[1..]);
        obs.extend(physics.data.qvel());
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let speed = physics.sensor(self.speed_sensor)[0];
        tolerance(speed, (10.0, f64::INFINITY), 10.0, Sigmoid::Linear, 0.0)
    }
}

/// Walker: a planar biped paid for standing tall and upright, and (walk, run) for moving at 1 or 8 m/s.
/// Observation (24): every body's `xmat` xx and xz, the torso's height, qvel.
pub struct Walker {
    move_speed: f64,
    torso: usize,
    speed_sensor: usize,
}

impl Walker {
    pub fn make(task: &'static str, move_speed: f64) -> Result<Box<dyn Env>> {
        let meta = Meta { name: task, xml_file: "walker.xml", control_timestep: Some(0.025) };
        Ok(Box::new(DmcEnv::new(meta, |physics| {
            Ok(Walker {
                move_speed,
                torso: physics.id(BODY, "torso")?,
                speed_sensor: physics.id(SENSOR, "torso_subtreelinvel")?,
            })
        })?))
    }
}

impl Task for Walker {
    fn observation_size(&self) -> usize {
        24
    }

    fn initialize_episode(&mut self, physics: &mut Physics) {
        physics.randomize_limited_and_rotational_joints();
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        for body in &physics.data.xmat()[1..] {
            obs.extend(&[body[XX], body[XZ]]);
        }
        obs.push(physics.data.xpos()[self.torso][2]);
        obs.extend(physics.data.qvel());
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let height = physics.data.xpos()[self.torso][2];
        let standing = gaussian_tolerance(height, (1.2, f64::INFINITY), 0.6);
        let upright = (1.0 + physics.xmat(self.torso)[ZZ]) / 2.0;
        let stand = (3.0 * standing + upright) / 4.0;
        if self.move_speed == 0.0 {
            return stand;
        }
        let speed = physics.sensor(self.speed_sensor)[0];
        let moving = tolerance(
            speed,
            (self.move_speed, f64::INFINITY),
            self.move_speed / 2.0,
            Sigmoid::Linear,
            0.5,
        );
        stand * (5.0 * moving + 1.0) / 6.0
    }
}

/// Hopper: a one-legged planar hopper paid for its torso standing 0.6-2 above its foot, times (hop) forward
/// speed or (stand) small control. Observation (15): qpos without x, qvel, log(1 + toe/heel touch).
pub struct Hopper {
    hopping: bool,
    torso: usize,
    foot: usize,
    speed_sensor: usize,
    touch_sensors: [usize; 2],
}

impl Hopper {
    pub fn make(task: &'static str, hopping: bool) -> Result<Box<dyn Env>> {
        let meta = Meta { name: task, xml_file: "hopper.xml", control_timestep: Some(0.02) };
        Ok(Box::new(DmcEnv::new(meta, |physics| {
            Ok(Hopper {
                hopping,
                torso: physics.id(BODY, "torso")?,
                foot: physics.id(BODY, "foot")?,
                speed_sensor: physics.id(SENSOR, "torso_subtreelinvel")?,
                touch_sensors: [
                    physics.id(SENSOR, "touch_toe")?,
                    physics.id(SENSOR, "touch_heel")?,
                ],
            })
        })?))
    }
}

impl Task for Hopper {
    fn observation_size(&self) -> usize {
        15
    }

    fn initialize_episode(&mut self, physics: &mut Physics) {
        physics.randomize_limited_and_rotational_joints();
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(&physics.data.qpos()[1..]);
        obs.extend(physics.data.qvel());
        for &sensor in &self.touch_sensors {
            obs.push(physics.sensor(sensor)[0].ln_1p());
        }
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let height = physics.data.xipos()[self.torso][2] - physics.data.xipos()[self.foot][2];
        let standing = gaussian_tolerance(height, (0.6, 2.0), 0.0);
        if self.hopping {
            let speed = physics.sensor(self.speed_sensor)[0];
            let hopping = tolerance(speed, (2.0, f64::INFINITY), 1.0, Sigmoid::Linear, 0.5);
            return standing * hopping;
        }
        let ctrl = physics.data.ctrl();
        let control = ctrl.iter().map(|&u| small_control(u)).sum::<f64>() / ctrl.len() as f64;
        standing * (control + 4.0) / 5.0
    }
}

/// Reacher: a two-link planar arm paid 1 while its fingertip touches a randomly placed target (radius
/// 0.05 easy, 0.015 hard). Observation (6): qpos, fingertip-to-target vector (x, y), qvel. The target's
/// position is the task state.
pub struct Reacher {
    target_size: f64,
    target: usize,
    finger: usize,
}

impl Reacher {
    pub fn make(task: &'static str, target_size: f64) -> Result<Box<dyn Env>> {
        let meta = Meta { name: task, xml_file: "reacher.xml", control_timestep: None };
        Ok(Box::new(DmcEnv::new(meta, |physics| {
            let target = physics.id(GEOM, "target")?;
            physics.model_mut().geom_size_mut()[target][0] = target_size;
            Ok(Reacher { target_size, target, finger: physics.id(GEOM, "finger")? })
        })?))
    }
}

impl Task for Reacher {
    fn observation_size(&self) -> usize {
        6
    }

    fn initialize_episode(&mut self, physics: &mut Physics) {
        physics.randomize_limited_and_rotational_joints();
        let angle = physics.rng.random_range(0.0..2.0 * PI);
        let radius = physics.rng.random_range(0.05..0.20);
        let target = &mut physics.model_mut().geom_pos_mut()[self.target];
        target[0] = radius * angle.sin();
        target[1] = radius * angle.cos();
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let geoms = physics.data.geom_xpos();
        let (target, finger) = (geoms[self.target], geoms[self.finger]);
        let mut obs = ObservationWriter::new(out);
        obs.extend(physics.data.qpos());
        obs.extend(&[target[0] - finger[0], target[1] - finger[1]]);
        obs.extend(physics.data.qvel());
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let geoms = physics.data.geom_xpos();
        let (target, finger) = (geoms[self.target], geoms[self.finger]);
        let distance = (target[0] - finger[0]).hypot(target[1] - finger[1]);
        let sizes = physics.model().geom_size();
        let radii = sizes[self.target][0] + sizes[self.finger][0];
        gaussian_tolerance(distance, (0.0, radii), 0.0)
    }

    fn task_state(&self, physics: &Physics) -> Vec<f64> {
        physics.model().geom_pos()[self.target][..2].to_vec()
    }

    fn set_task_state(&mut self, physics: &mut Physics, state: &[f64]) -> Result<()> {
        let &[x, y] = state else {
            bail!("the reacher's task state is the target's [x, y], got {state:?}");
        };
        let model = physics.model_mut();
        model.geom_size_mut()[self.target][0] = self.target_size;
        let target = &mut model.geom_pos_mut()[self.target];
        (target[0], target[1]) = (x, y);
        Ok(())
    }
}

/// Finger-spin: a two-link finger paid 1 while it spins a free hinged body faster than 15 rad/s.
/// Observation (9): both finger joint angles, the spinner's tip position relative to its hinge (x, z),
/// the three joint velocities, log(1 + touch) of the fingertip's two touch sensors.
pub struct Finger {
    joint_sensors: [usize; 2],
    tip: usize,
    spinner: usize,
    velocity_sensors: [usize; 3],
    touch_sensors: [usize; 2],
}

impl Finger {
    pub fn make() -> Result<Box<dyn Env>> {
        let meta =
            Meta { name: "finger-spin", xml_file: "finger.xml", control_timestep: Some(0.02) };
        Ok(Box::new(DmcEnv::new(meta, |physics| {
            // The spin task lowers the hinge's damping from the model's 0.5 to 0.03.
            let hinge = physics.id(JOINT, "hinge")?;
            let dof = physics.model().jnt_dofadr()[hinge] as usize;
            physics.model_mut().dof_damping_mut()[dof] = 0.03;
            let sensor = |name| physics.id(SENSOR, name);
            Ok(Finger {
                joint_sensors: [sensor("proximal")?, sensor("distal")?],
                tip: sensor("tip")?,
                spinner: sensor("spinner")?,
                velocity_sensors: [
                    sensor("proximal_velocity")?,
                    sensor("distal_velocity")?,
                    sensor("hinge_velocity")?,
                ],
                touch_sensors: [sensor("touchtop")?, sensor("touchbottom")?],
            })
        })?))
    }
}

impl Task for Finger {
    fn observation_size(&self) -> usize {
        9
    }

    /// Random joint angles until the finger and spinner do not touch (at most 1000 draws, as dm_control).
    fn initialize_episode(&mut self, physics: &mut Physics) {
        for _ in 0..1000 {
            physics.randomize_limited_and_rotational_joints();
            physics.forward_without_actuation();
            if physics.data.ncon() == 0 {
                break;
            }
        }
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let (tip, spinner) = (physics.sensor(self.tip), physics.sensor(self.spinner));
        let mut obs = ObservationWriter::new(out);
        for &sensor in &self.joint_sensors {
            obs.push(physics.sensor(sensor)[0]);
        }
        obs.extend(&[tip[0] - spinner[0], tip[2] - spinner[2]]);
        for &sensor in &self.velocity_sensors {
            obs.push(physics.sensor(sensor)[0]);
        }
        for &sensor in &self.touch_sensors {
            obs.push(physics.sensor(sensor)[0].ln_1p());
        }
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let hinge_velocity = physics.sensor(self.velocity_sensors[2])[0];
        f64::from(u8::from(hinge_velocity <= -15.0))
    }
}

/// Ball-in-cup catch: swing a ball on a string into the cup it hangs from; paid 1 while it is inside.
/// Observation (8): qpos (cup x, z, ball x, z), qvel.
pub struct BallInCup {
    target: usize,
    ball_body: usize,
    ball_geom: usize,
    ball_x: usize,
    ball_z: usize,
}

impl BallInCup {
    pub fn make() -> Result<Box<dyn Env>> {
        let meta = Meta {
            name: "ball_in_cup-catch",
            xml_file: "ball_in_cup.xml",
            control_timestep: Some(0.02),
        };
        Ok(Box::new(DmcEnv::new(meta, |physics| {
            let qpos_of = |physics: &Physics, joint| -> Result<usize> {
                let id = physics.id(JOINT, joint)?;
                Ok(physics.model().jnt_qposadr()[id] as usize)
            };
            Ok(BallInCup {
                target: physics.id(SITE, "target")?,
                ball_body: physics.id(BODY, "ball")?,
                ball_geom: physics.id(GEOM, "ball")?,
                ball_x: qpos_of(physics, "ball_x")?,
                ball_z: qpos_of(physics, "ball_z")?,
            })
        })?))
    }
}

impl Task for BallInCup {
    fn observation_size(&self) -> usize {
        8
    }

    /// The ball at a random spot (x in +-0.2, z in 0.2-0.5), redrawn until it touches nothing.
    fn initialize_episode(&mut self, physics: &mut Physics) {
        loop {
            let x = physics.rng.random_range(-0.2..0.2);
            let z = physics.rng.random_range(0.2..0.5);
            physics.data.qpos_mut()[self.ball_x] = x;
            physics.data.qpos_mut()[self.ball_z] = z;
            physics.forward_without_actuation();
            if physics.data.ncon() == 0 {
                break;
            }
        }
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let mut obs = ObservationWriter::new(out);
        obs.extend(physics.data.qpos());
        obs.extend(physics.data.qvel());
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let target = physics.data.site_xpos()[self.target];
        let ball = physics.data.xpos()[self.ball_body];
        let target_size = physics.model().site_size()[self.target];
        let ball_size = physics.model().geom_size()[self.ball_geom][0];
        let inside = [(0, 0), (2, 2)]
            .iter()
            .all(|&(axis, size)| (target[axis] - ball[axis]).abs() < target_size[size] - ball_size);
        f64::from(u8::from(inside))
    }
}

/// Pendulum-swingup: swing a torque-limited pendulum up and hold it within 8 degrees of upright (paid 1
/// there). Observation (3): the pole's `xmat` zz and xz, its angular velocity.
pub struct Pendulum {
    pole: usize,
}

impl Pendulum {
    pub fn make() -> Result<Box<dyn Env>> {
        let meta =
            Meta { name: "pendulum-swingup", xml_file: "pendulum.xml", control_timestep: None };
        Ok(Box::new(DmcEnv::new(meta, |physics| Ok(Pendulum { pole: physics.id(BODY, "pole")? }))?))
    }
}

impl Task for Pendulum {
    fn observation_size(&self) -> usize {
        3
    }

    fn initialize_episode(&mut self, physics: &mut Physics) {
        physics.data.qpos_mut()[0] = physics.rng.random_range(-PI..PI);
    }

    fn observe(&self, physics: &Physics, out: &mut [f32]) {
        let pole = physics.xmat(self.pole);
        let mut obs = ObservationWriter::new(out);
        obs.extend(&[pole[ZZ], pole[XZ]]);
        obs.push(physics.data.qvel()[0]);
        obs.finish();
    }

    fn reward(&self, physics: &Physics) -> f64 {
        let upright = 8f64.to_radians().cos();
        gaussian_tolerance(physics.xmat(self.pole)[ZZ], (upright, 1.0), 0.0)
    }
}
