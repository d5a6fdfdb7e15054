//! Saving and loading models: a folder with `weights.safetensors` (every network's variables, named
//! `policy.3`, `critics.1`, `targets.5`, `log_alpha`, in the order the networks list them) and `config.json`
//! (the hyperparameters and the env the model was trained on).

use crate::config::Hyperparameters;
use crate::droq::Agent;
use anyhow::{bail, Context, Result};
use candle_core::{Tensor, Var};
use clap::parser::ValueSource;
use clap::ArgMatches;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

const WEIGHTS: &str = "weights.safetensors";
const CONFIG: &str = "config.json";

/// What a model folder says about itself besides its weights.
#[derive(Serialize, Deserialize)]
pub struct ModelInfo {
    pub env_id: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub global_step: u64,
    pub hyperparameters: Hyperparameters,
}

/// Every variable of the agent under its checkpoint name.
fn named_vars(agent: &Agent) -> Vec<(String, Var)> {
    let mut named = Vec::new();
    let mut add = |prefix: &str, vars: Vec<Var>| {
        named.extend(vars.into_iter().enumerate().map(|(i, v)| (format!("{prefix}.{i}"), v)));
    };
    add("policy", agent.policy.vars());
    add("critics", agent.critics.vars());
    add("targets", agent.target_critics.vars());
    named.push(("log_alpha".into(), agent.log_alpha.clone()));
    named
}

pub fn save(dir: &Path, agent: &Agent, info: &ModelInfo) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tensors: HashMap<String, Tensor> =
        named_vars(agent).into_iter().map(|(name, var)| (name, var.as_tensor().clone())).collect();
    // Write to temporary names first: a crash mid-save leaves the previous model intact.
    let weights_tmp = dir.join(format!("{WEIGHTS}.tmp"));
    candle_core::safetensors::save(&tensors, &weights_tmp)
        .with_context(|| format!("writing {}", weights_tmp.display()))?;
    let config_tmp = dir.join(format!("{CONFIG}.tmp"));
    std::fs::write(&config_tmp, serde_json::to_string_pretty(info)? + "\n")?;
    std::fs::rename(&weights_tmp, dir.join(WEIGHTS))?;
    std::fs::rename(&config_tmp, dir.join(CONFIG))?;
    Ok(())
}

pub fn read_info(dir: &Path) -> Result<ModelInfo> {
    let path = dir.join(CONFIG);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} is not a saved droq model (no {CONFIG})", dir.display()))?;
    serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))
}

/// Overwrites the agent's variables with the saved ones; the agent must have been built with the saved
/// shapes (see [`merge_hyperparameters`]).
pub fn load_weights(dir: &Path, agent: &Agent) -> Result<()> {
    let path = dir.join(WEIGHTS);
    let saved = candle_core::safetensors::load(&path, &candle_core::Device::Cpu)
        .with_context(|| format!("reading {}", path.display()))?;
    for (name, var) in named_vars(agent) {
        let Some(tensor) = saved.get(&name) else {
            bail!("{} has no tensor `{name}`", path.display());
        };
        if tensor.dims() != var.dims() {
            bail!(
                "{}: `{name}` is {:?}, the network needs {:?}",
                path.display(),
                tensor.dims(),
                var.dims()
            );
        }
        var.set(tensor)?;
    }
    Ok(())
}

/// The saved hyperparameters, except those given on the command line, which win (RL-X's rule).
pub fn merge_hyperparameters(
    saved: &Hyperparameters,
    current: &Hyperparameters,
    matches: &ArgMatches,
) -> Result<Hyperparameters> {
    let mut merged = serde_json::to_value(saved)?;
    let current = serde_json::to_value(current)?;
    for (key, value) in current.as_object().into_iter().flatten() {
        if matches.value_source(key) == Some(ValueSource::CommandLine) {
            merged[key] = value.clone();
        }
    }
    Ok(serde_json::from_value(merged)?)
}

/// What `--resume` needs besides the weights: counters and the random generator's position.
#[derive(Serialize, Deserialize)]
pub struct TrainingState {
    pub global_step: u64,
    pub nr_updates: u64,
    pub nr_episodes: u64,
    pub best_recent_return: f64,
    pub rng_seed: [u8; 32],
    pub rng_stream: u64,
    /// ChaCha's position in its stream (a u128, as text: JSON numbers stop at 2^53).
    pub rng_word_pos: String,
    pub optimizer_steps: [u64; 3],
    pub replay_buffer_next: Option<usize>,
}

const OPTIMIZER: &str = "optimizer.safetensors";
const STATE: &str = "training_state.json";
const REPLAY_BUFFER: &str = "replay_buffer.safetensors";

impl TrainingState {
    pub fn capture(rng: &rand_chacha::ChaCha8Rng) -> ([u8; 32], u64, String) {
        (rng.get_seed(), rng.get_stream(), rng.get_word_pos().to_string())
    }

    pub fn rng(&self) -> Result<rand_chacha::ChaCha8Rng> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::from_seed(self.rng_seed);
        rng.set_stream(self.rng_stream);
        rng.set_word_pos(self.rng_word_pos.parse().context("rng_word_pos of the training state")?);
        Ok(rng)
    }
}

fn optimizers(agent: &mut Agent) -> [(&'static str, &mut crate::optimizer::Adam); 3] {
    [
        ("policy_optimizer", &mut agent.policy_optimizer),
        ("critic_optimizer", &mut agent.critic_optimizer),
        ("alpha_optimizer", &mut agent.alpha_optimizer),
    ]
}

/// The latest checkpoint: the model, plus Adam's moments, the training state and (optionally) the buffer.
pub fn save_latest(
    dir: &Path,
    agent: &mut Agent,
    info: &ModelInfo,
    state: &TrainingState,
    buffer: Option<&crate::replay_buffer::ReplayBuffer>,
) -> Result<()> {
    save(dir, agent, info)?;
    let device = candle_core::Device::Cpu;
    let mut tensors = HashMap::new();
    for (name, optimizer) in optimizers(agent) {
        for (i, (m, v)) in optimizer.first_moments.iter().zip(&optimizer.second_moments).enumerate()
        {
            tensors.insert(format!("{name}.m.{i}"), Tensor::from_slice(m, m.len(), &device)?);
            tensors.insert(format!("{name}.v.{i}"), Tensor::from_slice(v, v.len(), &device)?);
        }
    }
    write_atomically(dir, OPTIMIZER, |path| Ok(candle_core::safetensors::save(&tensors, path)?))?;
    if let Some(buffer) = buffer {
        let mut tensors = HashMap::new();
        for array in buffer.to_arrays() {
            let rows = array.values.len() / array.width;
            let tensor = Tensor::from_slice(array.values, (rows, array.width), &device)?;
            tensors.insert(array.name.to_string(), tensor);
        }
        write_atomically(dir, REPLAY_BUFFER, |path| {
            Ok(candle_core::safetensors::save(&tensors, path)?)
        })?;
    }
    let text = serde_json::to_string_pretty(state)? + "\n";
    write_atomically(dir, STATE, |path| Ok(std::fs::write(path, &text)?))
}

/// The counters a latest checkpoint records.
pub struct Counters {
    pub global_step: u64,
    pub nr_updates: u64,
    pub nr_episodes: u64,
    pub best_recent_return: f64,
}

/// Writes the latest checkpoint of the run as it stands: the model, Adam's moments, the counters, the
/// random generator's position and, if given, the replay buffer.
pub fn save_latest_state(
    dir: &Path,
    agent: &mut Agent,
    info: &ModelInfo,
    counters: &Counters,
    rng: &rand_chacha::ChaCha8Rng,
    buffer: Option<&crate::replay_buffer::ReplayBuffer>,
) -> Result<()> {
    let (rng_seed, rng_stream, rng_word_pos) = TrainingState::capture(rng);
    let state = TrainingState {
        global_step: counters.global_step,
        nr_updates: counters.nr_updates,
        nr_episodes: counters.nr_episodes,
        best_recent_return: counters.best_recent_return,
        rng_seed,
        rng_stream,
        rng_word_pos,
        optimizer_steps: [
            agent.policy_optimizer.steps,
            agent.critic_optimizer.steps,
            agent.alpha_optimizer.steps,
        ],
        replay_buffer_next: buffer.map(|b| b.write_position()),
    };
    save_latest(dir, agent, info, &state, buffer)
}

/// Writes `name` in `dir` through a temporary file, so a kill mid-write leaves the previous version.
fn write_atomically(dir: &Path, name: &str, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = dir.join(format!("{name}.tmp"));
    write(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, dir.join(name))?;
    Ok(())
}

/// Restores what [`save_latest`] wrote into a freshly built agent (and buffer); returns the state.
pub fn load_latest(
    dir: &Path,
    agent: &mut Agent,
    buffer: &mut crate::replay_buffer::ReplayBuffer,
) -> Result<TrainingState> {
    let state_path = dir.join(STATE);
    let text = std::fs::read_to_string(&state_path)
        .with_context(|| format!("{} has no training state to resume from", dir.display()))?;
    let state: TrainingState =
        serde_json::from_str(&text).with_context(|| format!("reading {}", state_path.display()))?;
    load_weights(dir, agent)?;
    let saved = candle_core::safetensors::load(dir.join(OPTIMIZER), &candle_core::Device::Cpu)
        .with_context(|| format!("reading {}", dir.join(OPTIMIZER).display()))?;
    for ((name, optimizer), steps) in optimizers(agent).into_iter().zip(state.optimizer_steps) {
        optimizer.steps = steps;
        for (i, (m, v)) in
            optimizer.first_moments.iter_mut().zip(&mut optimizer.second_moments).enumerate()
        {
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
    if let Some(next) = state.replay_buffer_next {
        let saved =
            candle_core::safetensors::load(dir.join(REPLAY_BUFFER), &candle_core::Device::Cpu)
                .with_context(|| format!("reading {}", dir.join(REPLAY_BUFFER).display()))?;
        let arrays = saved
            .iter()
            .map(|(name, t)| Ok((name.as_str(), t.flatten_all()?.to_vec1::<f32>()?)))
            .collect::<Result<Vec<_>>>()?;
        buffer.restore(&arrays, next)?;
    }
    Ok(state)
}
