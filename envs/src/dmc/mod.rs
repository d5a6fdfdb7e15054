//! DeepMind Control Suite tasks (dm_control's `suite`), natively on `mujoco-rs` and the MuJoCo 3.17.0 binary
//! that dm_control 1.0.50 runs on, so physics agrees step for step.
//!
//! Each domain is a [`Task`] (episode initialisation, observation, reward, as dm_control defines them) run by
//! [`DmcEnv`], which does what dm_control's `control.Environment` does:
//! - an action sets `ctrl` (MuJoCo clamps it to the actuator ranges, [-1, 1] in every suite model, when
//!   it applies it; rewards that penalise control read `ctrl` unclamped, as dm_control's do);
//! - one env step is `control_timestep / physics_timestep` physics steps in dm_control's "legacy" order:
//!   Euler models run `mj_step2`, `mj_step` n-1 times, then `mj_step1`; RK4 models `mj_step` n times, then
//!   `mj_step1`; so positions, velocities and their sensors are current when the task reads them;
//! - reset is `mj_resetData` and a forward pass, the task's random initialisation, then a forward pass
//!   with actuation disabled (`after_reset`);
//! - episodes never terminate: after 1000 steps they are truncated (dm_control's discount stays 1).
//!
//! Observations are dm_control's observation dict flattened in its key order (what RL-X and Shimmy feed
//! an agent); rewards lie in [0, 1], so returns lie in [0, 1000]. Model XMLs come from the `dm-control`
//! wheel: `scripts/setup` puts them in `third_party/mujoco/dmc/`.

mod tasks;

pub use tasks::{BallInCup, Cartpole, Cheetah, Finger, Hopper, Pendulum, Reacher, Walker};

use crate::env::{Env, EnvSpec, PhysicalState, Step};
use crate::mujoco::load_model;
use crate::spaces::Space;
use anyhow::{bail, Context, Result};
use mujoco_rs::mujoco_c::{mjtDisableBit, mjtIntegrator, mjtJoint};
use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::path::PathBuf;

/// Every suite episode is 1000 control steps (the time limit divided by the control time step).
pub const EPISODE_STEPS: usize = 1000;

/// The folder holding dm_control's suite XMLs (with their `common/` includes): `$RLX_DMC_ASSETS`, else
/// `third_party/mujoco/dmc` of this repository (where `scripts/setup` puts them).
pub fn assets_dir() -> PathBuf {
    match std::env::var_os("RLX_DMC_ASSETS") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../third_party/mujoco/dmc"),
    }
}

/// A suite model and its data, stepped as dm_control's `Physics` steps it. The model is owned (not shared)
/// because tasks change it per episode: the reacher's target, the finger's hinge damping.
pub struct Physics {
    pub data: MjData<Box<MjModel>>,
    /// Physics steps per control step.
    pub n_sub_steps: usize,
    rk4: bool,
    pub rng: ChaCha8Rng,
}

impl Physics {
    /// Loads `xml_file`; `control_timestep` is the task's (None: one physics step per control step).
    pub fn load(xml_file: &str, control_timestep: Option<f64>) -> Result<Physics> {
        let model = load_model(&assets_dir().join(xml_file), "dm_control's XMLs")?;
        let timestep = model.opt().timestep;
        let rk4 = model.opt().integrator == mjtIntegrator::mjINT_RK4 as i32;
        let n_sub_steps = match control_timestep {
            None => 1,
            Some(control) => {
                let ratio = control / timestep;
                if ratio < 1.0 || (ratio - ratio.round()).abs() > 1e-8 {
                    bail!("control time step {control} is not a multiple of {xml_file}'s physics time step {timestep}");
                }
                ratio.round() as usize
            }
        };
        Ok(Physics {
            data: MjData::new(Box::new(model)),
            n_sub_steps,
            rk4,
            rng: ChaCha8Rng::from_os_rng(),
        })
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The model, to change per-episode parameters (positions, sizes, damping), never its dimensions.
    pub fn model_mut(&mut self) -> &mut MjModel {
        // SAFETY: callers only write values of existing entries; no size, index or address changes.
        unsafe { self.data.model_mut() }
    }

    pub fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize> {
        self.model()
            .name_to_id(kind, name)
            .with_context(|| format!("the model has no {kind:?} named `{name}`"))
    }

    /// The values of the sensor `id`.
    pub fn sensor(&self, id: usize) -> &[f64] {
        let model = self.model();
        let start = model.sensor_adr()[id] as usize;
        let len = model.sensor_dim()[id] as usize;
        &self.data.sensordata()[start..start + len]
    }

    /// A body's rotation matrix, row-major: `xx xy xz yx yy yz zx zy zz`.
    pub fn xmat(&self, body: usize) -> [f64; 9] {
        self.data.xmat()[body]
    }

    /// `mj_forward` with actuation disabled (dm_control's `reset` and `after_reset`: no meaningful control yet).
    pub fn forward_without_actuation(&mut self) {
        let flag = mjtDisableBit::mjDSBL_ACTUATION as i32;
        let flags = &mut self.model_mut().opt_mut().disableflags;
        let before = *flags;
        *flags |= flag;
        self.data.forward();
        self.model_mut().opt_mut().disableflags = before;
    }

    /// `mj_resetData`, then a forward pass: the start of dm_control's `reset_context`.
    pub fn reset(&mut self) {
        self.data.reset();
        self.forward_without_actuation();
    }

    /// Advances `nstep` physics steps in dm_control's legacy order (see the module docs).
    pub fn step(&mut self, nstep: usize) {
        if self.rk4 {
            for _ in 0..nstep {
                self.data.step();
            }
        } else {
            self.data.step2();
            for _ in 1..nstep {
                self.data.step();
            }
        }
        self.data.step1();
    }

    pub fn set_control(&mut self, action: &[f32]) {
        for (ctrl, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *ctrl = f64::from(a);
        }
    }

    pub fn set_time(&mut self, time: f64) {
        // SAFETY: a plain field write.
        unsafe { self.data.ffi_mut().time = time };
    }

    /// dm_control's `randomize_limited_and_rotational_joints`: limited hinges and slides uniform in their
    /// range, unlimited hinges uniform in [-pi, pi], ball joints and free joints' orientation uniform on the
    /// unit quaternion sphere (limited balls: a random axis, an angle uniform up to the limit).
    pub fn randomize_limited_and_rotational_joints(&mut self) {
        let model = self.data.model();
        let joints: Vec<(mjtJoint, bool, [f64; 2], usize)> = (0..model.ffi().njnt as usize)
            .map(|j| {
                (
                    model.jnt_type()[j],
                    model.jnt_limited()[j],
                    model.jnt_range()[j],
                    model.jnt_qposadr()[j] as usize,
                )
            })
            .collect();
        for (kind, limited, [low, high], adr) in joints {
            let rng = &mut self.rng;
            let qpos = self.data.qpos_mut();
            match (kind, limited) {
                (mjtJoint::mjJNT_HINGE | mjtJoint::mjJNT_SLIDE, true) => {
                    qpos[adr] = rng.random_range(low..high)
                }
                (mjtJoint::mjJNT_HINGE, false) => {
                    qpos[adr] = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI)
                }
                (mjtJoint::mjJNT_BALL, true) => {
                    let axis =
                        unit(std::array::from_fn::<f64, 3, _>(|_| rng.sample(StandardNormal)));
                    let half_angle = 0.5 * rng.random::<f64>() * high;
                    qpos[adr] = half_angle.cos();
                    for i in 0..3 {
                        qpos[adr + 1 + i] = axis[i] * half_angle.sin();
                    }
                }
                (mjtJoint::mjJNT_BALL, false) => {
                    let quat =
                        unit(std::array::from_fn::<f64, 4, _>(|_| rng.sample(StandardNormal)));
                    qpos[adr..adr + 4].copy_from_slice(&quat);
                }
                (mjtJoint::mjJNT_FREE, false) => {
                    let quat = unit(std::array::from_fn::<f64, 4, _>(|_| rng.random()));
                    qpos[adr + 3..adr + 7].copy_from_slice(&quat);
                }
                _ => {}
            }
        }
    }
}

fn unit<const N: usize>(v: [f64; N]) -> [f64; N] {
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.map(|x| x / norm)
}

/// The shape of [`tolerance`]'s fall-off outside the bounds.
#[derive(Clone, Copy, Debug)]
pub enum Sigmoid {
    Gaussian,
    Linear,
    Quadratic,
}

/// dm_control's reward primitive `rewards.tolerance`: 1 inside `[lower, upper]`; outside, a sigmoid of the
/// distance to the nearest bound in units of `margin` that equals `value_at_margin` one margin away (with
/// margin 0: 0 everywhere outside).
pub fn tolerance(
    x: f64,
    (lower, upper): (f64, f64),
    margin: f64,
    sigmoid: Sigmoid,
    value_at_margin: f64,
) -> f64 {
    if lower <= x && x <= upper {
        return 1.0;
    }
    if margin == 0.0 {
        return 0.0;
    }
    let d = if x < lower { lower - x } else { x - upper } / margin;
    match sigmoid {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * value_at_margin.ln()).sqrt();
            (-0.5 * (d * scale).powi(2)).exp()
        }
        Sigmoid::Linear => {
            let scaled = d * (1.0 - value_at_margin);
            if scaled.abs() < 1.0 {
                1.0 - scaled
            } else {
                0.0
            }
        }
        Sigmoid::Quadratic => {
            let scaled = d * (1.0 - value_at_margin).sqrt();
            if scaled.abs() < 1.0 {
                1.0 - scaled * scaled
            } else {
                0.0
            }
        }
    }
}

/// `tolerance` with dm_control's defaults: gaussian, value 0.1 at the margin.
pub fn gaussian_tolerance(x: f64, bounds: (f64, f64), margin: f64) -> f64 {
    tolerance(x, bounds, margin, Sigmoid::Gaussian, 0.1)
}

/// What distinguishes one suite task from another.
pub trait Task: Send + 'static {
    fn observation_size(&self) -> usize;
    /// Draws the episode's start state (dm_control's `initialize_episode`) into `physics`, which was just
    /// reset; [`DmcEnv`] runs `after_reset` afterwards.
    fn initialize_episode(&mut self, physics: &mut Physics);
    fn observe(&self, physics: &Physics, out: &mut [f32]);
    /// The reward of the state `physics` is in (its `ctrl` is the action as given, before MuJoCo's clamp).
    fn reward(&self, physics: &Physics) -> f64;
    /// Model parameters the initialisation randomises besides qpos/qvel (the reacher's target position):
    /// what a recorded start state must carry to be replayed. Empty for most tasks.
    fn task_state(&self, _physics: &Physics) -> Vec<f64> {
        Vec::new()
    }
    fn set_task_state(&mut self, physics: &mut Physics, state: &[f64]) -> Result<()> {
        if !state.is_empty() {
            bail!("this task has no task state, got {} values", state.len());
        }
        let _ = physics;
        Ok(())
    }
}

/// Registration data of one task besides its [`Task`].
pub struct Meta {
    /// `domain-task`, e.g. `cheetah-run`; the env id is `dmc/` + this.
    pub name: &'static str,
    pub xml_file: &'static str,
    pub control_timestep: Option<f64>,
}

/// A suite task as an [`Env`].
pub struct DmcEnv<T: Task> {
    spec: EnvSpec,
    physics: Physics,
    task: T,
}

impl<T: Task> DmcEnv<T> {
    pub fn new(meta: Meta, make_task: impl FnOnce(&mut Physics) -> Result<T>) -> Result<Self> {
        let mut physics = Physics::load(meta.xml_file, meta.control_timestep)?;
        let task = make_task(&mut physics)?;
        let ranges = physics.model().actuator_ctrlrange();
        let action_space = Space::new_box(
            ranges.iter().map(|r| r[0] as f32).collect(),
            ranges.iter().map(|r| r[1] as f32).collect(),
        );
        let spec = EnvSpec {
            id: format!("dmc/{}", meta.name),
            observation_space: Space::uniform_box(
                task.observation_size(),
                f32::NEG_INFINITY,
                f32::INFINITY,
            ),
            action_space,
            max_episode_steps: Some(EPISODE_STEPS),
            reward_threshold: None,
            info_names: Vec::new(),
            observation_indices: Default::default(),
        };
        Ok(DmcEnv { spec, physics, task })
    }
}

impl<T: Task> Env for DmcEnv<T> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        if let Some(seed) = seed {
            self.physics.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.physics.reset();
        self.task.initialize_episode(&mut self.physics);
        self.physics.forward_without_actuation();
        self.task.observe(&self.physics, observation);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], _info: &mut [f64]) -> Result<Step> {
        self.physics.set_control(action);
        self.physics.step(self.physics.n_sub_steps);
        let reward = self.task.reward(&self.physics);
        self.task.observe(&self.physics, observation);
        Ok(Step { reward, terminated: false, truncated: false })
    }

    /// Starts from `qpos`/`qvel` (plus the task state, if the task has one) as dm_control's
    /// `reset_context` would: reset, set, then a forward pass without actuation.
    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        let PhysicalState::QposQvel { qpos, qvel, task } = state else {
            bail!(
                "env `{}` is a MuJoCo env: give its state as {{\"qpos\": [...], \"qvel\": [...]}}",
                self.spec.id
            );
        };
        let (nq, nv) = (self.physics.data.qpos().len(), self.physics.data.qvel().len());
        if qpos.len() != nq || qvel.len() != nv {
            bail!(
                "env `{}` has {nq} qpos and {nv} qvel values, got {} and {}",
                self.spec.id,
                qpos.len(),
                qvel.len()
            );
        }
        self.physics.reset();
        self.task
            .set_task_state(&mut self.physics, task)
            .with_context(|| format!("env `{}`: `task` state", self.spec.id))?;
        self.physics.data.qpos_mut().copy_from_slice(qpos);
        self.physics.data.qvel_mut().copy_from_slice(qvel);
        self.physics.forward_without_actuation();
        self.task.observe(&self.physics, observation);
        Ok(())
    }
}

impl<T: Task> DmcEnv<T> {
    /// The task state [`Env::set_state`] accepts, for recording a start.
    pub fn task_state(&self) -> Vec<f64> {
        self.task.task_state(&self.physics)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_matches_dm_controls_definition() {
        // Inside the bounds: 1; one margin outside: value_at_margin, for every sigmoid.
        assert_eq!(tolerance(0.5, (0.0, 1.0), 1.0, Sigmoid::Gaussian, 0.1), 1.0);
        for sigmoid in [Sigmoid::Gaussian, Sigmoid::Linear, Sigmoid::Quadratic] {
            let at_margin = tolerance(3.0, (0.0, 1.0), 2.0, sigmoid, 0.1);
            assert!((at_margin - 0.1).abs() < 1e-12, "{sigmoid:?}: {at_margin}");
        }
        // Margin 0: a step.
        assert_eq!(tolerance(1.5, (0.0, 1.0), 0.0, Sigmoid::Gaussian, 0.1), 0.0);
        // Linear with value 0 at the margin: the cheetah's min(v / 10, 1) for v in [0, 10].
        let speed = |v| tolerance(v, (10.0, f64::INFINITY), 10.0, Sigmoid::Linear, 0.0);
        assert!((speed(4.0) - 0.4).abs() < 1e-12);
        assert_eq!(speed(-1.0), 0.0);
        assert_eq!(speed(12.0), 1.0);
        // Quadratic with value 0 at the margin: 1 - u^2 for the cartpole's control.
        let control = tolerance(0.5, (0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0);
        assert!((control - 0.75).abs() < 1e-12);
        // Gaussian below the lower bound, half a margin away: exp(-0.5 * 0.25 * -2 ln 0.1) = 0.1^0.25.
        let g = gaussian_tolerance(0.9, (1.2, f64::INFINITY), 0.6);
        assert!((g - 0.1f64.powf(0.25)).abs() < 1e-12, "{g}");
    }
}
