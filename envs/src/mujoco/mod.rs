//! Gymnasium's MuJoCo environments (v5 and v4), natively on `mujoco-rs` and the same MuJoCo 3.17.0 binary
//! Gymnasium's `mujoco` package ships, so physics agrees step for step.
//!
//! Every env is a [`Task`] (observation, reset noise, reward and termination, as the Gymnasium source of that
//! version defines them) run by [`MujocoEnv`], which does what Gymnasium's `MujocoEnv` does: `ctrl = action`
//! (MuJoCo clamps to the actuator ranges), `frame_skip` calls of `mj_step`, then `mj_rnePostConstraint` so
//! `cfrc_ext` holds the contact forces; reset is `mj_resetData`, then the task's noise and `mj_forward`.
//!
//! Model XMLs come from the `gymnasium` wheel and the library from the `mujoco` wheel: `scripts/setup`.

mod ant;
mod humanoid;
mod locomotion;
mod manipulation;
mod pendulums;

pub use ant::Ant;
pub use humanoid::{Humanoid, HumanoidStandup};
pub use locomotion::{HalfCheetah, Hopper, Swimmer, Walker2d};
pub use manipulation::{Pusher, Reacher};
pub use pendulums::{InvertedDoublePendulum, InvertedPendulum};

use crate::env::{Env, EnvSpec, PhysicalState, Step};
use crate::spaces::Space;
use anyhow::{bail, Context, Result};
use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, Once};

/// Which Gymnasium version of an env: they differ in observations, rewards and `info` (ecosystem.md §3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    V4,
    V5,
}

impl Version {
    fn suffix(self) -> &'static str {
        match self {
            Version::V4 => "v4",
            Version::V5 => "v5",
        }
    }
}

/// The folder holding Gymnasium's model XMLs: `$RLX_MUJOCO_ASSETS`, else `third_party/mujoco/assets` of this
/// repository (where `scripts/setup` puts them).
pub fn assets_dir() -> PathBuf {
    match std::env::var_os("RLX_MUJOCO_ASSETS") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../third_party/mujoco/assets"),
    }
}

/// A MuJoCo model and its data, with Gymnasium's stepping and reset conventions.
pub struct Simulation {
    pub model: Arc<MjModel>,
    pub data: MjData<Arc<MjModel>>,
    pub frame_skip: usize,
    /// The model's default pose and velocity, which reset noise is added to.
    pub init_qpos: Vec<f64>,
    pub init_qvel: Vec<f64>,
    pub rng: ChaCha8Rng,
}

impl Simulation {
    pub fn load(xml_file: &str, frame_skip: usize) -> Result<Simulation> {
        let model = Arc::new(load_model(&assets_dir().join(xml_file), "Gymnasium's XMLs")?);
        let data = MjData::new(model.clone());
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        Ok(Simulation {
            model,
            data,
            frame_skip,
            init_qpos,
            init_qvel,
            rng: ChaCha8Rng::from_os_rng(),
        })
    }

    /// Seconds of simulated time per env step.
    pub fn dt(&self) -> f64 {
        self.model.ffi().opt.timestep * self.frame_skip as f64
    }

    pub fn nq(&self) -> usize {
        self.init_qpos.len()
    }

    pub fn nv(&self) -> usize {
        self.init_qvel.len()
    }

    /// Gymnasium's action space: the actuators' control ranges, as float32.
    pub fn action_space(&self) -> Space {
        let ranges = self.model.actuator_ctrlrange();
        Space::new_box(
            ranges.iter().map(|r| r[0] as f32).collect(),
            ranges.iter().map(|r| r[1] as f32).collect(),
        )
    }

    /// `do_simulation`: controls, `frame_skip` physics steps, then the contact forces of the result.
    pub fn do_simulation(&mut self, action: &[f32]) {
        for (ctrl, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *ctrl = f64::from(a);
        }
        for _ in 0..self.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
    }

    /// Gymnasium's `set_state`: positions and velocities, then `mj_forward` for everything derived.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// Gymnasium's Humanoid reset (Hopper's and Walker2d's with their own scale) on a bare simulation:
    /// `mj_resetData`, the default pose and velocity plus U(-scale, scale) noise, `mj_forward`. The
    /// raw-stepping examples reset with it, so they visit the kind of states the envs do.
    pub fn reset_with_uniform_noise(&mut self, scale: f64) {
        self.data.reset();
        let qpos = self.qpos_with_uniform_noise(scale);
        let qvel = self.qvel_with_uniform_noise(scale);
        self.set_state(&qpos, &qvel);
    }

    /// The default pose plus U(-scale, scale) noise per coordinate.
    pub fn qpos_with_uniform_noise(&mut self, scale: f64) -> Vec<f64> {
        let rng = &mut self.rng;
        self.init_qpos.iter().map(|x| x + rng.random_range(-scale..scale)).collect()
    }

    /// The default velocity plus U(-scale, scale) noise per coordinate.
    pub fn qvel_with_uniform_noise(&mut self, scale: f64) -> Vec<f64> {
        let rng = &mut self.rng;
        self.init_qvel.iter().map(|x| x + rng.random_range(-scale..scale)).collect()
    }

    /// The default velocity plus scale * N(0, 1) noise per coordinate.
    pub fn qvel_with_normal_noise(&mut self, scale: f64) -> Vec<f64> {
        let rng = &mut self.rng;
        self.init_qvel.iter().map(|x| x + scale * rng.sample::<f64, _>(StandardNormal)).collect()
    }

    pub fn body_id(&self, name: &str) -> Result<usize> {
        self.model
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .with_context(|| format!("the model has no body `{name}`"))
    }

    /// A body's frame origin in world coordinates (Gymnasium's `get_body_com`).
    pub fn body_xpos(&self, body: usize) -> [f64; 3] {
        self.data.xpos()[body]
    }
}

/// Loads the model XML at `path` (fetched by `scripts/setup`, which fetches `what`), with the library's
/// version checked and its messages routed first.
pub(crate) fn load_model(path: &std::path::Path, what: &str) -> Result<MjModel> {
    if !path.is_file() {
        bail!("MuJoCo model {} not found: run scripts/setup (it fetches {what})", path.display());
    }
    check_library_version()?;
    route_mujoco_messages();
    MjModel::from_xml(path)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("loading MuJoCo model {}", path.display()))
}

/// mujoco-rs panics on a library of another version; say what to do instead.
fn check_library_version() -> Result<()> {
    let linked = unsafe { mujoco_rs::mujoco_c::mj_version() } as u32;
    let expected = mujoco_rs::mujoco_c::mjVERSION_HEADER;
    if linked != expected {
        bail!(
            "the MuJoCo library loaded is version {linked}, mujoco-rs needs {expected}; \
             run scripts/setup and rebuild (the library lives in third_party/mujoco/lib)"
        );
    }
    Ok(())
}

/// Sends MuJoCo's warnings and errors to stderr, each distinct one once, instead of MuJoCo's default: stdout (where it
/// would corrupt `envs trace` output) and a `MUJOCO_LOG.TXT` in the working directory.
fn route_mujoco_messages() {
    static ROUTED: Once = Once::new();
    fn print_once(message: &MjLogMessage) {
        static SEEN: Mutex<BTreeSet<String>> = Mutex::new(BTreeSet::new());
        let subject = message.subject().to_string();
        let important =
            matches!(message.level(), MjtLogLevel::mjLOG_WARNING | MjtLogLevel::mjLOG_ERROR);
        // Gymnasium's own XMLs use this deprecated attribute; the warning says nothing about the user's run.
        if !important || subject.contains("'settotalmass' is deprecated") {
            return;
        }
        let first = SEEN.lock().map(|mut seen| seen.insert(subject.clone())).unwrap_or(true);
        if first {
            eprintln!("MuJoCo {:?}: {subject}", message.level());
        }
    }
    // SAFETY: every model load passes through here first, and `call_once` holds back any other thread's
    // load until the handler is set, so no thread uses MuJoCo while it is set.
    ROUTED.call_once(|| unsafe { mujoco_rs::logging::set_log_handler(print_once) });
}

/// `weight * sum(action^2)` in float32, as NumPy computes it for Gymnasium's float32 actions.
pub fn control_cost(weight: f64, action: &[f32]) -> f64 {
    f64::from(weight as f32 * action.iter().map(|a| a * a).sum::<f32>())
}

/// Gymnasium's `x_position`, `y_position`, `distance_from_origin`, `x_velocity`, `y_velocity`, in that order.
pub fn planar_motion([x, y]: [f64; 2], [x_velocity, y_velocity]: [f64; 2]) -> [f64; 5] {
    [x, y, (x * x + y * y).sqrt(), x_velocity, y_velocity]
}

pub fn sum_of_squares<'a>(values: impl IntoIterator<Item = &'a f64>) -> f64 {
    values.into_iter().map(|v| v * v).sum()
}

/// Fills an observation buffer front to back.
pub struct ObservationWriter<'a> {
    out: &'a mut [f32],
    len: usize,
}

impl<'a> ObservationWriter<'a> {
    pub fn new(out: &'a mut [f32]) -> Self {
        ObservationWriter { out, len: 0 }
    }

    pub fn push(&mut self, value: f64) {
        self.out[self.len] = value as f32;
        self.len += 1;
    }

    pub fn extend<'v>(&mut self, values: impl IntoIterator<Item = &'v f64>) {
        for &v in values {
            self.push(v);
        }
    }

    /// Values clipped to [-limit, limit] (Gymnasium clips velocities and contact forces).
    pub fn extend_clipped<'v>(&mut self, values: impl IntoIterator<Item = &'v f64>, limit: f64) {
        for &v in values {
            self.push(v.clamp(-limit, limit));
        }
    }

    /// Checks that exactly the whole buffer was written.
    pub fn finish(self) {
        debug_assert_eq!(self.len, self.out.len(), "observation size");
    }
}

/// What distinguishes one MuJoCo env from another.
pub trait Task: Send + 'static {
    /// Observation size, for the spec.
    fn observation_size(&self, sim: &Simulation) -> usize;
    fn info_names(&self) -> &'static [&'static str];
    /// Draws the episode's start state and applies it with [`Simulation::set_state`].
    fn reset_model(&mut self, sim: &mut Simulation);
    fn observe(&self, sim: &Simulation, out: &mut [f32]);
    /// Steps the simulation, writes `info` and returns (reward, terminated).
    fn step(&mut self, sim: &mut Simulation, action: &[f32], info: &mut [f64]) -> (f64, bool);
}

/// A Gymnasium MuJoCo env: a [`Simulation`] driven by a [`Task`].
pub struct MujocoEnv<T: Task> {
    spec: EnvSpec,
    sim: Simulation,
    task: T,
}

/// Registration data of one env besides its task.
pub struct Meta {
    pub name: &'static str,
    pub version: Version,
    pub xml_file: &'static str,
    pub frame_skip: usize,
    pub max_episode_steps: usize,
    pub reward_threshold: Option<f64>,
}

impl<T: Task> MujocoEnv<T> {
    pub fn new(meta: Meta, make_task: impl FnOnce(&Simulation) -> Result<T>) -> Result<Self> {
        let sim = Simulation::load(meta.xml_file, meta.frame_skip)?;
        let task = make_task(&sim)?;
        let obs_dim = task.observation_size(&sim);
        let spec = EnvSpec {
            id: format!("{}-{}", meta.name, meta.version.suffix()),
            observation_space: Space::uniform_box(obs_dim, f32::NEG_INFINITY, f32::INFINITY),
            action_space: sim.action_space(),
            max_episode_steps: Some(meta.max_episode_steps),
            reward_threshold: meta.reward_threshold,
            info_names: task.info_names().iter().map(|n| n.to_string()).collect(),
            observation_indices: Default::default(),
        };
        Ok(MujocoEnv { spec, sim, task })
    }
}

impl<T: Task> Env for MujocoEnv<T> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        if let Some(seed) = seed {
            self.sim.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.sim.data.reset();
        self.task.reset_model(&mut self.sim);
        self.task.observe(&self.sim, observation);
        Ok(())
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], info: &mut [f64]) -> Result<Step> {
        let (reward, terminated) = self.task.step(&mut self.sim, action, info);
        self.task.observe(&self.sim, observation);
        Ok(Step { reward, terminated, truncated: false })
    }

    fn set_state(&mut self, state: &PhysicalState, observation: &mut [f32]) -> Result<()> {
        let PhysicalState::QposQvel { qpos, qvel, task } = state else {
            bail!(
                "env `{}` is a MuJoCo env: give its state as {{\"qpos\": [...], \"qvel\": [...]}}",
                self.spec.id
            );
        };
        if !task.is_empty() {
            bail!(
                "env `{}` has no task state (only DeepMind Control tasks do); give qpos and qvel",
                self.spec.id
            );
        }
        let (nq, nv) = (self.sim.nq(), self.sim.nv());
        if qpos.len() != nq || qvel.len() != nv {
            bail!(
                "env `{}` has {nq} qpos and {nv} qvel values, got {} and {}",
                self.spec.id,
                qpos.len(),
                qvel.len()
            );
        }
        self.sim.set_state(qpos, qvel);
        self.task.observe(&self.sim, observation);
        Ok(())
    }
}
