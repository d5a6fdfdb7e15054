//! Saving and loading models: a folder with `weights.safetensors` (every network's variables, named
//! `policy.3`, `critic0.1`, `target1.5`, `log_alpha`, in the order the networks list them) and `config.json`
//! (the hyperparameters and the env the model was trained on).

use crate::config::Hyperparameters;
use crate::sac::Agent;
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
        named.extend(
            vars.into_iter()
                .enumerate()
                .map(|(i, v)| (format!("{prefix}.{i}"), v)),
        );
    };
    add("policy", agent.policy.vars());
    for (i, critic) in agent.critics.iter().enumerate() {
        add(&format!("critic{i}"), critic.vars());
    }
    for (i, target) in agent.target_critics.iter().enumerate() {
        add(&format!("target{i}"), target.vars());
    }
    named.push(("log_alpha".into(), agent.log_alpha.clone()));
    named
}

pub fn save(dir: &Path, agent: &Agent, info: &ModelInfo) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tensors: HashMap<String, Tensor> = named_vars(agent)
        .into_iter()
        .map(|(name, var)| (name, var.as_tensor().clone()))
        .collect();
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
        .with_context(|| format!("{} is not a saved sac model (no {CONFIG})", dir.display()))?;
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
