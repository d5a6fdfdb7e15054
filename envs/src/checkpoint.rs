//! Saved models and checkpoints (feature `nn`): `models/best` (the weights and what they were trained on)
//! and `models/latest` (also Adam's moments, the counters, the random generator's position and, optionally,
//! the replay buffer), written so that a kill at any moment leaves a complete one behind.
//!
//! A model folder holds `weights.safetensors` (every network variable under its name, e.g. `policy.3`),
//! `config.json` ([`ModelInfo`]); a latest checkpoint adds `optimizer.safetensors` (`<optimizer>.m.<i>`,
//! `<optimizer>.v.<i>`), `training_state.json` ([`TrainingState`]) and `replay_buffer.safetensors`.
//!
//! Atomicity: each save writes a whole fresh folder beside the old one (`models/latest@<step>`), syncs it
//! to disk, then points the symlink `models/latest` at it with one `rename`, which replaces the old link
//! atomically; only then is the previous folder deleted. A reader (a resume, `--load-model`) sees the old
//! checkpoint or the new one, never a mix. Run folders written before this scheme, where `models/latest`
//! is a plain folder, keep loading; their first new save moves that folder aside.

use crate::nn::Adam;
use crate::replay_buffer::{ArrayValues, ReplayBuffer, SavedValues};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, Var};
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize};
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

pub const WEIGHTS: &str = "weights.safetensors";
pub const CONFIG: &str = "config.json";
pub const OPTIMIZER: &str = "optimizer.safetensors";
pub const STATE: &str = "training_state.json";
pub const REPLAY_BUFFER: &str = "replay_buffer.safetensors";

/// What a checkpoint holds of an agent: its variables and its optimisers, each under a name of its own, in
/// a fixed order (the algorithm's choice of names is what its saved models contain).
pub trait Checkpointed {
    /// Every variable of every network, e.g. `policy.3` (see [`numbered`]).
    fn variables(&self) -> Vec<(String, Var)>;
    /// Every optimiser, e.g. `policy_optimizer`.
    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)>;
}

/// No extra fields (for [`ModelInfo`] and [`TrainingState`] of algorithms that need none).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct NoExtras {}

/// What a model folder says about itself besides its weights (`config.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelInfo<H, X = NoExtras> {
    /// The crate that saved the model (empty in models saved before rlx-rs recorded it).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub algorithm: String,
    pub env_id: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub global_step: u64,
    pub hyperparameters: H,
    /// Whatever else the algorithm needs to use the model (observation statistics, say).
    #[serde(flatten)]
    pub extras: X,
}

impl<H, X> ModelInfo<H, X> {
    /// What a model trained on `spec` says about itself.
    pub fn new(
        algorithm: &str,
        spec: &crate::EnvSpec,
        global_step: u64,
        hyperparameters: H,
        extras: X,
    ) -> Self {
        ModelInfo {
            algorithm: algorithm.into(),
            env_id: spec.id.clone(),
            obs_dim: spec.observation_space.flat_dim(),
            action_dim: policy_outputs(spec),
            global_step,
            hyperparameters,
            extras,
        }
    }

    /// Refuses a model trained on an env of other dimensions, naming both envs.
    pub fn check_fits(
        &self,
        dir: &Path,
        env_id: &str,
        obs_dim: usize,
        action_dim: usize,
    ) -> Result<()> {
        if (self.obs_dim, self.action_dim) != (obs_dim, action_dim) {
            bail!(
                "the model in {} was trained on `{}` ({} observations, {} actions); `{env_id}` has {obs_dim} and {action_dim}",
                dir.display(),
                self.env_id,
                self.obs_dim,
                self.action_dim
            );
        }
        Ok(())
    }
}

/// The action dimensions a model is saved with: the action vector's, or the number of discrete actions
/// (a categorical policy's outputs).
fn policy_outputs(spec: &crate::EnvSpec) -> usize {
    match spec.action_space {
        crate::Space::Discrete { n } => n,
        _ => spec.action_space.flat_dim(),
    }
}

/// Reads a model folder's [`ModelInfo`], refusing one saved by another algorithm and saying what to pass
/// when `dir` is a run folder rather than a model folder.
pub fn read_info<H: DeserializeOwned, X: DeserializeOwned>(
    dir: &Path,
    algorithm: &str,
) -> Result<ModelInfo<H, X>> {
    let path = resolve(dir)?.join(CONFIG);
    let text = std::fs::read_to_string(&path).with_context(|| not_a_model(dir, algorithm))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
    if value.get("command_line").is_some() {
        bail!(
            "{} is a run folder, not a saved model: pass {} (or models/latest)",
            dir.display(),
            dir.join("models/best").display()
        );
    }
    // Models saved before config.json recorded the algorithm: tell it by the hyperparameters' names.
    let saved = match value.get("algorithm").and_then(|a| a.as_str()) {
        Some(saved) => Some(saved.to_string()),
        None => algorithm_of(&value["hyperparameters"]).map(String::from),
    };
    match saved {
        Some(saved) if saved != algorithm && !algorithm.is_empty() => {
            bail!(
                "{} holds a {saved} model; `{algorithm}` cannot load it (use `{saved}`)",
                dir.display()
            )
        }
        _ => {}
    }
    serde_json::from_value(value).with_context(|| {
        format!("{} is not a saved {algorithm} model: pass a models/best or models/latest folder of a {algorithm} run", path.display())
    })
}

/// The algorithm whose hyperparameters these are, by the flags only it has (for models saved before
/// config.json recorded it).
fn algorithm_of(hyperparameters: &serde_json::Value) -> Option<&'static str> {
    let has = |key: &str| hyperparameters.get(key).is_some();
    Some(match () {
        _ if has("agent_learning_rate") => "mpo",
        _ if has("max_ratio_delta") => "espo",
        _ if has("clip_range") => "ppo",
        _ if has("nr_atoms_per_net") => "tqc",
        _ if has("nr_heads_per_net") => "aqe",
        _ if has("dropout_rate") => "droq",
        _ if has("in_target_minimization_size") => "redq",
        _ if has("log_std_min") => "sac",
        _ => return None,
    })
}

fn not_a_model(dir: &Path, algorithm: &str) -> String {
    format!(
        "{} is not a saved {algorithm} model (no {CONFIG}); pass a run's models/best or models/latest folder",
        dir.display()
    )
}

/// `--load-model DIR`: reads the model's [`ModelInfo`], checks it fits `spec` and loads its weights into
/// `vars`.
pub fn load_model<H: DeserializeOwned, X: DeserializeOwned>(
    dir: &Path,
    algorithm: &str,
    spec: &crate::EnvSpec,
    agent: &impl Checkpointed,
) -> Result<ModelInfo<H, X>> {
    let vars = agent.variables();
    let info: ModelInfo<H, X> = read_info(dir, algorithm)?;
    info.check_fits(dir, &spec.id, spec.observation_space.flat_dim(), policy_outputs(spec))?;
    load_weights(dir, &vars)?;
    crate::logging::log_line(&format!(
        "loaded model {} (trained on {} for {} steps)",
        dir.display(),
        info.env_id,
        info.global_step
    ));
    Ok(info)
}

/// Names variables `prefix.0`, `prefix.1`, ... in the order given (the order the networks list them).
pub fn numbered(prefix: &str, vars: Vec<Var>) -> Vec<(String, Var)> {
    vars.into_iter().enumerate().map(|(i, v)| (format!("{prefix}.{i}"), v)).collect()
}

/// Overwrites `vars` with the saved tensors of the same names; the networks must have been built with the
/// saved shapes (the hyperparameters of the model's [`ModelInfo`]).
pub fn load_weights(dir: &Path, vars: &[(String, Var)]) -> Result<()> {
    let path = resolve(dir)?.join(WEIGHTS);
    let saved = candle_core::safetensors::load(&path, &Device::Cpu)
        .with_context(|| format!("reading {}", path.display()))?;
    for (name, var) in vars {
        let Some(tensor) = saved.get(name) else {
            bail!("{} has no tensor `{name}` (was it saved by another algorithm?)", path.display());
        };
        if tensor.dims() != var.dims() {
            bail!(
                "{}: `{name}` is {:?}, the network needs {:?} (saved with other network sizes, or by \
                 an older rlx-rs whose layers are laid out differently)",
                path.display(),
                tensor.dims(),
                var.dims()
            );
        }
        var.set(tensor)?;
    }
    Ok(())
}

/// Saves a model (`models/best`): the weights and `info`, swapped in atomically.
pub fn save_model<I: Serialize>(
    dir: &Path,
    vars: &[(String, Var)],
    info: &I,
    global_step: u64,
) -> Result<()> {
    commit_folder(dir, global_step, |fresh| {
        write_weights(fresh, vars)?;
        write_json(fresh, CONFIG, info)
    })
}

fn write_weights(dir: &Path, vars: &[(String, Var)]) -> Result<()> {
    let tensors: HashMap<String, Tensor> =
        vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
    let path = dir.join(WEIGHTS);
    candle_core::safetensors::save(&tensors, &path)
        .with_context(|| format!("writing {}", path.display()))
}

fn write_json(dir: &Path, name: &str, value: &impl Serialize) -> Result<()> {
    let path = dir.join(name);
    std::fs::write(&path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}

/// `-inf` is written as JSON `null` (JSON has no infinities): read it back as `-inf`.
fn f64_or_negative_infinity<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::NEG_INFINITY))
}

/// What `--resume` needs besides the weights and moments (`training_state.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainingState<X = NoExtras> {
    pub global_step: u64,
    pub nr_updates: u64,
    pub nr_episodes: u64,
    /// The best mean return of the last 100 episodes so far (what `models/best` holds); -inf before any.
    #[serde(deserialize_with = "f64_or_negative_infinity")]
    pub best_recent_return: f64,
    pub rng_seed: [u8; 32],
    pub rng_stream: u64,
    /// ChaCha's position in its stream (a u128, as text: JSON numbers stop at 2^53).
    pub rng_word_pos: String,
    /// Each optimiser's step count, in the order of the checkpoint's optimisers.
    pub optimizer_steps: Vec<u64>,
    /// Where the replay buffer writes next, when it was saved.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_buffer_next: Option<usize>,
    /// The returns of the last 100 training episodes (oldest first), so a resumed run compares its next
    /// episodes against `best_recent_return` over the same window (absent in older checkpoints: empty).
    #[serde(default)]
    pub recent_returns: Vec<f64>,
    /// The algorithm's own counters and statistics.
    #[serde(flatten)]
    pub extras: X,
}

/// The counters every training loop keeps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Counters {
    pub global_step: u64,
    pub nr_updates: u64,
    pub nr_episodes: u64,
    pub best_recent_return: f64,
}

impl<X> TrainingState<X> {
    pub fn counters(&self) -> Counters {
        Counters {
            global_step: self.global_step,
            nr_updates: self.nr_updates,
            nr_episodes: self.nr_episodes,
            best_recent_return: self.best_recent_return,
        }
    }

    /// The random generator exactly where it was when the checkpoint was written.
    pub fn rng(&self) -> Result<ChaCha8Rng> {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::from_seed(self.rng_seed);
        rng.set_stream(self.rng_stream);
        rng.set_word_pos(self.rng_word_pos.parse().context("rng_word_pos of the training state")?);
        Ok(rng)
    }
}

/// Columns an algorithm keeps beside the replay buffer's rows: (name, values, values per row).
pub type ReplayColumns<'a> = Vec<(&'a str, &'a [f32], usize)>;

/// Everything a latest checkpoint holds, borrowed from the training loop.
pub struct Latest<'a, I, X> {
    pub vars: &'a [(String, Var)],
    /// Each optimiser under its checkpoint name (`policy_optimizer`, ...).
    pub optimizers: &'a [(&'a str, &'a Adam)],
    pub info: &'a I,
    pub counters: Counters,
    /// The returns of the last 100 training episodes, oldest first.
    pub recent_returns: &'a [f64],
    pub rng: &'a ChaCha8Rng,
    /// The replay buffer, with `--save-replay-buffer`.
    pub replay_buffer: Option<&'a ReplayBuffer>,
    /// Columns an algorithm keeps beside the replay buffer's rows (name, values, width), saved with it.
    pub replay_columns: ReplayColumns<'a>,
    pub extras: X,
}

/// Writes a latest checkpoint into `dir` (`models/latest`), swapped in atomically.
pub fn save_latest<I: Serialize, X: Serialize>(dir: &Path, latest: &Latest<I, X>) -> Result<()> {
    let state = TrainingState {
        global_step: latest.counters.global_step,
        nr_updates: latest.counters.nr_updates,
        nr_episodes: latest.counters.nr_episodes,
        best_recent_return: latest.counters.best_recent_return,
        rng_seed: latest.rng.get_seed(),
        rng_stream: latest.rng.get_stream(),
        rng_word_pos: latest.rng.get_word_pos().to_string(),
        optimizer_steps: latest.optimizers.iter().map(|(_, o)| o.steps).collect(),
        replay_buffer_next: latest.replay_buffer.map(ReplayBuffer::write_position),
        recent_returns: latest.recent_returns.to_vec(),
        extras: &latest.extras,
    };
    commit_folder(dir, latest.counters.global_step, |fresh| {
        write_weights(fresh, latest.vars)?;
        write_json(fresh, CONFIG, latest.info)?;
        let device = Device::Cpu;
        let mut moments = HashMap::new();
        for (name, optimizer) in latest.optimizers {
            let pairs = optimizer.first_moments.iter().zip(&optimizer.second_moments);
            for (i, (m, v)) in pairs.enumerate() {
                moments.insert(format!("{name}.m.{i}"), Tensor::from_slice(m, m.len(), &device)?);
                moments.insert(format!("{name}.v.{i}"), Tensor::from_slice(v, v.len(), &device)?);
            }
        }
        candle_core::safetensors::save(&moments, fresh.join(OPTIMIZER))
            .context("writing the optimizer state")?;
        if let Some(buffer) = latest.replay_buffer {
            let mut arrays = HashMap::new();
            let own = buffer.to_arrays().into_iter().map(|a| (a.name, a.values, a.width));
            let extra = latest.replay_columns.iter().map(|&(n, v, w)| (n, SavedValues::F32(v), w));
            for (name, values, width) in own.chain(extra) {
                let tensor = match values {
                    SavedValues::F32(v) => {
                        Tensor::from_slice(v, (v.len() / width.max(1), width), &device)?
                    }
                    SavedValues::U8(v) => {
                        Tensor::from_slice(v, (v.len() / width.max(1), width), &device)?
                    }
                };
                arrays.insert(name.to_string(), tensor);
            }
            candle_core::safetensors::save(&arrays, fresh.join(REPLAY_BUFFER))
                .context("writing the replay buffer")?;
        }
        // Last: a folder with a training state is complete.
        write_json(fresh, STATE, &state)
    })
}

/// What [`load_latest`] restored besides the agent and the buffer.
pub struct Restored<X> {
    pub state: TrainingState<X>,
    /// The saved replay columns the buffer does not hold itself (see [`Latest::replay_columns`]).
    pub replay_columns: HashMap<String, Vec<f32>>,
}

/// Restores a latest checkpoint into freshly built networks (`vars`), optimisers and (if the checkpoint
/// holds one) replay buffer.
pub fn load_latest<X: DeserializeOwned>(
    dir: &Path,
    vars: &[(String, Var)],
    optimizers: &mut [(&str, &mut Adam)],
    buffer: Option<&mut ReplayBuffer>,
) -> Result<Restored<X>> {
    let dir = &resolve(dir)?;
    let state_path = dir.join(STATE);
    let text = std::fs::read_to_string(&state_path)
        .with_context(|| format!("{} has no training state to resume from", dir.display()))?;
    let state: TrainingState<X> =
        serde_json::from_str(&text).with_context(|| format!("reading {}", state_path.display()))?;
    load_weights(dir, vars)?;
    let saved = candle_core::safetensors::load(dir.join(OPTIMIZER), &Device::Cpu)
        .with_context(|| format!("reading {}", dir.join(OPTIMIZER).display()))?;
    if state.optimizer_steps.len() != optimizers.len() {
        bail!(
            "{} has {} optimizers, the agent {}",
            dir.display(),
            state.optimizer_steps.len(),
            optimizers.len()
        );
    }
    for ((name, optimizer), &steps) in optimizers.iter_mut().zip(&state.optimizer_steps) {
        optimizer.steps = steps;
        let pairs = optimizer.first_moments.iter_mut().zip(optimizer.second_moments.iter_mut());
        for (i, (m, v)) in pairs.enumerate() {
            for (moment, kind) in [(m, "m"), (v, "v")] {
                let key = format!("{name}.{kind}.{i}");
                let Some(tensor) = saved.get(&key) else { bail!("{OPTIMIZER} has no `{key}`") };
                let values: Vec<f32> = tensor.to_vec1()?;
                if values.len() != moment.len() {
                    bail!(
                        "{OPTIMIZER}: `{key}` has {} values, the network needs {}",
                        values.len(),
                        moment.len()
                    );
                }
                moment.copy_from_slice(&values);
            }
        }
    }
    let mut replay_columns = HashMap::new();
    if let (Some(next), Some(buffer)) = (state.replay_buffer_next, buffer) {
        let path = dir.join(REPLAY_BUFFER);
        let saved = candle_core::safetensors::load(&path, &Device::Cpu)
            .with_context(|| format!("reading {}", path.display()))?;
        let mut own = Vec::new();
        for (name, tensor) in saved {
            // Pixel observations are saved as bytes, everything else as floats.
            let values = match tensor.dtype() {
                candle_core::DType::U8 => ArrayValues::U8(tensor.flatten_all()?.to_vec1::<u8>()?),
                _ => ArrayValues::F32(tensor.flatten_all()?.to_vec1::<f32>()?),
            };
            match (ReplayBuffer::COLUMNS.contains(&name.as_str()), values) {
                (true, values) => own.push((name, values)),
                (false, ArrayValues::F32(values)) => drop(replay_columns.insert(name, values)),
                (false, ArrayValues::U8(_)) => bail!("{}: `{name}` is bytes", path.display()),
            }
        }
        buffer.restore(&own, next)?;
    }
    Ok(Restored { state, replay_columns })
}

/// `--resume RUN_DIR`: restores `RUN_DIR/models/latest` into the agent's `vars` and `optimizers` (and the
/// replay `buffer`, if the checkpoint holds one) and the random generator `rng`, and reseeds the env copies
/// past their original seeds (their episodes cannot be restored: they start afresh). `None` without
/// `--resume`, and for a run stopped before its first checkpoint: it starts again from step 0 (with the
/// run's saved configuration, which `parse_config` read), so "always pass `--resume`" is a correct
/// requeue script.
pub fn resume<X: DeserializeOwned>(
    run_dir: Option<&Path>,
    agent: &mut impl Checkpointed,
    buffer: Option<&mut ReplayBuffer>,
    (rng, vec_env, seed): (&mut ChaCha8Rng, &mut crate::VecEnv, u64),
) -> Result<Option<Restored<X>>> {
    let Some(run_dir) = run_dir else {
        return Ok(None);
    };
    let vars = agent.variables();
    let (vars, optimizers) = (&vars[..], &mut agent.optimizers()[..]);
    let latest = run_dir.join("models/latest");
    if !resolve(&latest)?.join(STATE).is_file() {
        crate::logging::log_line(&format!(
            "{} has no checkpoint yet: starting the run from step 0 with its saved configuration",
            run_dir.display()
        ));
        return Ok(None);
    }
    let has_buffer = buffer.is_some();
    let mut restored_rows = 0;
    let restored = match buffer {
        Some(buffer) => {
            let restored = load_latest(&latest, vars, optimizers, Some(&mut *buffer))?;
            restored_rows = buffer.len();
            restored
        }
        None => load_latest(&latest, vars, optimizers, None)?,
    };
    *rng = restored.state.rng()?;
    vec_env.set_seed(seed + restored.state.global_step);
    let buffer_note = match (has_buffer, restored.state.replay_buffer_next) {
        (false, _) => String::new(),
        (true, Some(_)) => format!("; replay buffer restored with {restored_rows} transitions"),
        (true, None) => "; replay buffer empty: it refills before updates resume".into(),
    };
    crate::logging::log_line(&format!(
        "resumed from {} at step {} ({} updates{buffer_note})",
        latest.display(),
        restored.state.global_step,
        restored.state.nr_updates
    ));
    Ok(Some(restored))
}

/// The folder a model path stands for: itself when it exists; otherwise (a kill in the moment a run folder
/// of the old layout moved to the new one) the newest complete `<name>@<step>` folder beside it.
pub fn resolve(dir: &Path) -> Result<PathBuf> {
    if dir.exists() {
        return Ok(dir.to_path_buf());
    }
    let (Some(parent), Some(name)) = (dir.parent(), dir.file_name().and_then(|n| n.to_str()))
    else {
        return Ok(dir.to_path_buf());
    };
    let newest = generations(parent, name)
        .into_iter()
        .filter(|(_, folder)| folder.join(CONFIG).is_file() && folder.join(WEIGHTS).is_file())
        .filter(|(_, folder)| name != "latest" || folder.join(STATE).is_file())
        .max_by_key(|(step, _)| *step);
    Ok(newest.map_or_else(|| dir.to_path_buf(), |(_, folder)| folder))
}

/// The `<name>@<step>[.<n>]` folders in `parent`, with their steps.
fn generations(parent: &Path, name: &str) -> Vec<(u64, PathBuf)> {
    let prefix = format!("{name}@");
    let Ok(entries) = std::fs::read_dir(parent) else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|entry| {
            let file_name = entry.file_name().into_string().ok()?;
            let step = file_name.strip_prefix(&prefix)?.split('.').next()?.parse().ok()?;
            Some((step, entry.path()))
        })
        .collect()
}

/// Writes a new version of the folder `dir` through `write` (into a fresh folder), syncs it to disk and
/// swaps it in with one rename of the `dir` symlink; then removes older versions.
fn commit_folder(
    dir: &Path,
    global_step: u64,
    write: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    let parent = dir.parent().context("a model folder needs a parent folder")?;
    let name = dir.file_name().and_then(|n| n.to_str()).context("a model folder needs a name")?;
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let current = std::fs::read_link(dir).ok();
    // A fresh name: `latest@<step>`, or `latest@<step>.<n>` when that one exists (saved twice at one step).
    let mut generation = format!("{name}@{global_step}");
    for n in 1.. {
        if !parent.join(&generation).exists() {
            break;
        }
        if current.as_deref() != Some(Path::new(&generation)) {
            std::fs::remove_dir_all(parent.join(&generation))?;
            break;
        }
        generation = format!("{name}@{global_step}.{n}");
    }
    let fresh = parent.join(&generation);
    std::fs::create_dir(&fresh).with_context(|| format!("creating {}", fresh.display()))?;
    write(&fresh)?;
    for entry in std::fs::read_dir(&fresh)? {
        File::open(entry?.path())?.sync_all()?;
    }
    sync_folder(&fresh)?;
    swap_in(parent, name, &generation)?;
    sync_folder(parent)?;
    // Older versions (the one replaced, and any a kill left half-written) go only now.
    for (_, folder) in generations(parent, name) {
        if folder != fresh {
            std::fs::remove_dir_all(&folder)
                .with_context(|| format!("removing {}", folder.display()))?;
        }
    }
    Ok(())
}

#[cfg(unix)]
fn swap_in(parent: &Path, name: &str, generation: &str) -> Result<()> {
    let dir = parent.join(name);
    if dir.is_dir() && std::fs::read_link(&dir).is_err() {
        // A run folder of the old layout: `models/latest` is a plain folder. Move it aside as a generation
        // of its own (a resume in between finds it by `resolve`), to be removed after the swap.
        std::fs::rename(&dir, parent.join(format!("{name}@0.legacy")))
            .with_context(|| format!("moving the old {} aside", dir.display()))?;
    }
    let link = parent.join(format!(".{name}.link"));
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink(generation, &link)
        .with_context(|| format!("creating {}", link.display()))?;
    std::fs::rename(&link, &dir).with_context(|| format!("swapping in {}", dir.display()))
}

/// Without symlinks the swap is a rename after a removal: a kill between the two leaves only the
/// `<name>@<step>` folder, which [`resolve`] then finds.
#[cfg(not(unix))]
fn swap_in(parent: &Path, name: &str, generation: &str) -> Result<()> {
    let dir = parent.join(name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    copy_folder(&parent.join(generation), &dir)
}

#[cfg(not(unix))]
fn copy_folder(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        std::fs::copy(entry.path(), to.join(entry.file_name()))?;
    }
    Ok(())
}

/// Makes a folder's entries durable (a no-op where folders cannot be opened, as on Windows).
fn sync_folder(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    File::open(dir)?.sync_all()?;
    let _ = dir;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use rand::{Rng, SeedableRng};

    fn var(values: &[f32]) -> Var {
        Var::from_tensor(&Tensor::new(values, &Device::Cpu).unwrap()).unwrap()
    }

    #[derive(Serialize, Deserialize, Debug, PartialEq, Default)]
    struct Extras {
        nr_iterations: u64,
    }

    /// save_latest -> load_latest restores every tensor, Adam moment and step, the RNG position, the
    /// counters (a -inf best return included) and every replay-buffer row, bit for bit.
    #[test]
    fn a_latest_checkpoint_round_trips_bit_for_bit() {
        let dir = std::env::temp_dir().join(format!("rlx-checkpoint-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let latest = dir.join("models/latest");
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let weights = var(&[1.5, -2.25, f32::MIN_POSITIVE]);
        let vars = vec![("policy.0".to_string(), weights.clone())];
        let mut adam = Adam::new(vec![weights.clone()], 0.01);
        adam.minimize(&weights.as_tensor().sqr().unwrap().sum_all().unwrap()).unwrap();
        let mut buffer = ReplayBuffer::new(4, 2, 1);
        for t in 0..6 {
            let x: f32 = rng.random();
            buffer.push(&[x, -x], &[x / 3.0], x * 7.0, &[x + 1.0, x], t % 2 == 0);
        }
        let discounts = [0.99f32, 0.0, 0.98, 0.97];
        let counters = Counters {
            global_step: 600,
            nr_updates: 42,
            nr_episodes: 3,
            best_recent_return: f64::NEG_INFINITY,
        };
        let info = serde_json::json!({"algorithm": "sac", "env_id": "Pendulum-v1"});
        let checkpoint = Latest {
            vars: &vars,
            optimizers: &[("policy_optimizer", &adam)],
            info: &info,
            counters,
            recent_returns: &[-3.5, 12.25],
            rng: &rng,
            replay_buffer: Some(&buffer),
            replay_columns: vec![("discounts", &discounts, 1)],
            extras: Extras { nr_iterations: 7 },
        };
        save_latest(&latest, &checkpoint).unwrap();
        // A second save at a later step replaces the first: one generation stays.
        save_latest(
            &latest,
            &Latest { counters: Counters { global_step: 700, ..counters }, ..checkpoint },
        )
        .unwrap();
        let folders: Vec<_> = std::fs::read_dir(dir.join("models"))
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(folders.len(), 2, "the link and one folder: {folders:?}");

        let fresh = var(&[0.0, 0.0, 0.0]);
        let fresh_vars = vec![("policy.0".to_string(), fresh.clone())];
        let mut fresh_adam = Adam::new(vec![fresh.clone()], 0.01);
        let mut fresh_buffer = ReplayBuffer::new(4, 2, 1);
        let restored: Restored<Extras> = load_latest(
            &latest,
            &fresh_vars,
            &mut [("policy_optimizer", &mut fresh_adam)],
            Some(&mut fresh_buffer),
        )
        .unwrap();
        let bits = |t: &Tensor| {
            t.to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(fresh.as_tensor()), bits(weights.as_tensor()));
        assert_eq!(fresh_adam.first_moments, adam.first_moments);
        assert_eq!(fresh_adam.second_moments, adam.second_moments);
        assert_eq!(fresh_adam.steps, 1);
        assert_eq!(restored.state.counters(), Counters { global_step: 700, ..counters });
        assert_eq!(restored.state.extras, Extras { nr_iterations: 7 });
        assert_eq!(restored.state.recent_returns, [-3.5, 12.25]);
        let mut restored_rng = restored.state.rng().unwrap();
        assert_eq!(restored_rng.random::<u64>(), rng.clone().random::<u64>());
        assert_eq!(fresh_buffer.to_arrays().len(), buffer.to_arrays().len());
        for (a, b) in fresh_buffer.to_arrays().iter().zip(buffer.to_arrays()) {
            assert_eq!((a.name, a.values), (b.name, b.values));
        }
        assert_eq!(fresh_buffer.write_position(), buffer.write_position());
        assert_eq!(restored.replay_columns["discounts"], discounts);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A run folder of the old layout (a plain `models/latest` folder) loads, and its first save replaces it
    /// by the link; while only a generation folder exists (a kill mid-move), `resolve` finds it.
    #[test]
    fn old_plain_folders_load_and_are_replaced_by_the_link() {
        let dir =
            std::env::temp_dir().join(format!("rlx-checkpoint-legacy-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let best = dir.join("models/best");
        std::fs::create_dir_all(&best).unwrap();
        let weights = var(&[3.0]);
        let vars = vec![("critic.0".to_string(), weights.clone())];
        write_weights(&best, &vars).unwrap();
        write_json(&best, CONFIG, &serde_json::json!({"env_id": "x"})).unwrap();
        let target = var(&[0.0]);
        load_weights(&best, &[("critic.0".to_string(), target.clone())]).unwrap();
        assert_eq!(target.as_tensor().to_vec1::<f32>().unwrap(), [3.0]);
        save_model(&best, &vars, &serde_json::json!({"env_id": "y"}), 10).unwrap();
        assert!(std::fs::read_link(&best).is_ok(), "models/best is now the link");
        assert!(!dir.join("models/best@0.legacy").exists());
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(best.join(CONFIG)).unwrap()).unwrap();
        assert_eq!(info["env_id"], "y");
        std::fs::remove_file(&best).unwrap();
        assert_eq!(resolve(&best).unwrap(), dir.join("models/best@10"));
        let zeros = Var::zeros(1, DType::F32, &Device::Cpu).unwrap();
        let error = load_weights(&best, &[("other".to_string(), zeros)]).unwrap_err();
        assert!(error.to_string().contains("has no tensor `other`"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
