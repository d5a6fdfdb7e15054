//! The plumbing of a training run that is the same in every algorithm crate (feature `nn`): reading the
//! command line with RL-X's rules for `--load-model` and `--resume`, mapping policy actions to the env's
//! bounds, the schedule of periodic events, the loss guard, evaluation episodes and test mode. Plain
//! functions and types: the algorithm's `main` calls them and keeps its own loop.
//!
//! The config contract: an algorithm's `Config` is a clap `Parser` that flattens [`RunnerArgs`],
//! [`crate::EnvArgs`] and [`crate::logging::RunArgs`], and its hyperparameters, a `clap::Args` struct (what
//! a saved model carries) with RL-X's names. [`parse_config`] and [`Training::open`] read the flags they
//! need from the flattened config by those names.

pub mod flags;
mod off_policy;
mod on_policy;
pub mod stop;
mod training;

pub use off_policy::OffPolicyEnv;
pub use on_policy::{OnPolicyEnv, OnPolicyModel, OnPolicyState};
pub use training::Training;

/// What `OnPolicyEnv::collect`'s `act` returns (defined with the agent in `envs::nn`).
pub use crate::nn::OnPolicyActions;

use crate::{Env, EnvSpec, Space};
use anyhow::{bail, Context, Result};
use clap::parser::ValueSource;
use clap::ArgMatches;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// What a run does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    Train,
    /// Deterministic episodes of a loaded model.
    Test,
    /// Print the merged configuration and exit.
    ShowConfig,
}

/// The flags every algorithm crate has, RL-X's runner's (`#[command(flatten)]` and `#[serde(flatten)]` them
/// into the config).
#[derive(clap::Args, Clone, Debug, Serialize, Deserialize)]
pub struct RunnerArgs {
    /// What to do: train, test a loaded model, or print the merged configuration.
    #[arg(long, value_enum, default_value_t = Mode::Train)]
    pub mode: Mode,
    /// Seed of everything random: env copy i gets seed + i, the networks' init, exploration and the
    /// sampling of minibatches.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Save `models/best` (best mean return of the last 100 episodes) and `models/latest` in the run folder
    /// (`--save-model false` to save nothing).
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub save_model: bool,
    /// A saved model folder (e.g. runs/p/e/r/models/best) to test or to train from.
    #[arg(long)]
    pub load_model: Option<PathBuf>,
    /// Continue a stopped run (its folder, e.g. runs/p/e/r) from its `models/latest` checkpoint: weights,
    /// Adam moments, step counters and random state, and what else the algorithm saves (normalisation
    /// statistics; the replay buffer, with `--save-replay-buffer`). A run with no checkpoint yet starts
    /// from step 0 with its saved configuration. SIGINT, SIGTERM or SIGUSR1 stop a run after its current
    /// step with models/latest written and exit status 75.
    #[arg(long, conflicts_with = "load_model")]
    pub resume: Option<PathBuf>,
    /// Deterministic episodes that `--mode test` runs.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub nr_test_episodes: u64,
    /// Compute threads of an update [default: one per core]: matmuls of 8M multiply-adds or more (a layer of
    /// 256 units on a batch of 256) split over them; with two or more, critic pairs and ensembles of 64 units
    /// or more compute their halves on two, and the SAC family's policy its batch's halves. candle's
    /// elementwise ops stay on one thread (faster at these sizes). 1 keeps the update on one core. Not a limit on the process: `--env-threads` steps the env copies, and MuJoCo's and the
    /// logger's own work comes on top.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub threads: Option<u64>,
}

/// Runs `main`'s body and turns an error into `error: <chain>` on stderr and exit status 1; a run a
/// signal stopped (see [`stop`]) says `stopped: ...` and exits with [`stop::STOPPED_EXIT_STATUS`].
pub fn exit_on_error(result: Result<()>) {
    match result {
        Ok(()) => {}
        Err(error) if error.downcast_ref::<stop::Stopped>().is_some() => {
            crate::logging::log_line(&format!("stopped: {error}"));
            std::process::exit(stop::STOPPED_EXIT_STATUS);
        }
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::exit(1);
        }
    }
}

/// Sets the threads of an update (`None`: one per core): wide matmuls split over them
/// ([`crate::nn::set_matmul_threads`]); candle's own ops and rayon's global pool get one. Called before the
/// first tensor op: unset, candle re-reads /proc/cpuinfo on every matmul (ten times slower at these sizes).
/// Also keeps the allocator's freed memory for the next update ([`crate::memory::keep_freed_memory`]).
pub fn set_threads(threads: Option<u64>) {
    crate::memory::keep_freed_memory();
    std::env::set_var("RAYON_NUM_THREADS", "1");
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    crate::nn::set_matmul_threads(match threads {
        Some(threads) => threads as usize,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    });
}

/// The configuration of this run: the command line, then RL-X's rules.
/// - `--load-model DIR`: the model's hyperparameters (`H`'s keys), except those given on the command line;
///   without `--env`, the env the model was trained on.
/// - `--resume RUN_DIR`: the run's saved configuration, with the hyperparameters and the run-time flags
///   given on the command line applied on top (so `--total-timesteps` can extend a run), logging back into
///   that same folder. Flags that would make it another run (`--env`, `--nr-envs`, `--seed`, the run
///   folder's names) are refused when they differ from the saved ones.
/// - `--mode test` needs `--load-model` and writes nothing; `--mode show-config` prints what a run would use
///   (with `--resume`, the resumed configuration) and runs nothing.
///
/// Also sets the thread count (see [`set_threads`]).
pub fn parse_config<C, H>(algorithm: &str) -> Result<C>
where
    C: clap::Parser + Serialize + DeserializeOwned,
    H: clap::Args,
{
    let matches = match C::command().try_get_matches() {
        Ok(matches) => matches,
        Err(error) => exit_with_suggestion::<C>(error),
    };
    let config = C::from_arg_matches(&matches)?;
    // The socket token is never serialised (it must not reach config.json), so the merged configuration
    // below loses it: hand a `--socket-token` on to the socket env through its environment variable.
    if let Ok(Some(token)) = matches.try_get_one::<String>("socket_token") {
        std::env::set_var(crate::socket::TOKEN_VARIABLE, token);
    }
    let given = |key: &str| matches.value_source(key) == Some(ValueSource::CommandLine);
    let hyperparameters: Vec<String> = H::augment_args(clap::Command::new("hyperparameters"))
        .get_arguments()
        .map(|arg| arg.get_id().to_string())
        .collect();
    let mut value = serde_json::to_value(&config)?;
    if value["mode"] == "test" && !value["resume"].is_null() {
        bail!("--mode test tests a saved model and --resume continues training: to test the run's latest model, pass --load-model <run>/models/latest instead of --resume");
    }
    if let Some(dir) = value["load_model"].as_str().map(PathBuf::from) {
        let info = crate::checkpoint::read_info::<Value, Value>(&dir, algorithm)?;
        for key in hyperparameters.iter().filter(|key| !given(key)) {
            if let Some(saved_value) = info.hyperparameters.get(key) {
                value[key] = saved_value.clone();
            }
        }
        // Without --env, a model trains on and is tested on the env it was trained on.
        if !given("env") {
            value["env"] = Value::from(info.env_id);
        }
    }
    if let Some(run_dir) = value["resume"].as_str().map(PathBuf::from) {
        value = resumed_config::<C>(&run_dir, &value, &hyperparameters, &matches)?;
    }
    set_threads(value["threads"].as_u64());
    if value["mode"] == "test" {
        if value["load_model"].is_null() {
            bail!("--mode test needs --load-model PATH (a models/best or models/latest folder of a run)");
        }
        if (given("save_model") && value["save_model"] == true) || value["track_tb"] == true {
            bail!("--mode test writes nothing: drop --save-model and --track-tb");
        }
    }
    serde_json::from_value(value).context("the merged configuration")
}

/// Prints clap's error and exits with its status (2 for usage errors). For an unknown flag, suggests the
/// flag it most likely meant by edit distance with swaps (`--evn` -> `--env`), where clap's own guess,
/// which counts no swaps, misses it.
fn exit_with_suggestion<C: clap::CommandFactory>(error: clap::Error) -> ! {
    use clap::error::{ContextKind, ContextValue, ErrorKind};
    if error.kind() == ErrorKind::UnknownArgument {
        if let Some(ContextValue::String(typed)) = error.get(ContextKind::InvalidArg) {
            let flag =
                typed.trim_start_matches('-').split('=').next().unwrap_or_default().to_string();
            let command = C::command();
            let best = command
                .get_arguments()
                .filter_map(|arg| arg.get_long())
                .map(|long| (edit_distance(&flag, long), long.to_string()))
                .min();
            if let Some((distance, long)) = best.filter(|(d, _)| *d <= 2 && !flag.is_empty()) {
                let _ = distance;
                let mut command = command;
                command
                    .error(
                        ErrorKind::UnknownArgument,
                        format!(
                            "unexpected argument '{typed}'; did you mean '--{long}'? (see --help)"
                        ),
                    )
                    .exit();
            }
        }
    }
    error.exit()
}

/// The optimal string alignment distance: insertions, deletions, substitutions and swaps of neighbours
/// each cost 1.
fn edit_distance(a: &str, b: &str) -> usize {
    let (a, b): (Vec<char>, Vec<char>) = (a.chars().collect(), b.chars().collect());
    let mut d = vec![vec![0usize; b.len() + 1]; a.len() + 1];
    for (i, row) in d.iter_mut().enumerate() {
        row[0] = i;
    }
    for (j, cell) in d[0].iter_mut().enumerate() {
        *cell = j;
    }
    for i in 1..=a.len() {
        for j in 1..=b.len() {
            let cost = usize::from(a[i - 1] != b[j - 1]);
            d[i][j] = (d[i - 1][j] + 1).min(d[i][j - 1] + 1).min(d[i - 1][j - 1] + cost);
            if i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1] {
                d[i][j] = d[i][j].min(d[i - 2][j - 2] + 1);
            }
        }
    }
    d[a.len()][b.len()]
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path)?;
    serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))
}

/// Flags that define which run a run folder holds: they cannot change when it resumes.
const FIXED_ON_RESUME: [&str; 7] =
    ["env", "nr_envs", "seed", "runs_dir", "project_name", "exp_name", "run_name"];

/// Whether a saved and a given value of `key` are the same setting (an env by either of its names).
fn same_setting(key: &str, saved: Option<&Value>, given: Option<&Value>) -> bool {
    let id = |value: Option<&Value>| {
        value.and_then(Value::as_str).and_then(|name| crate::lookup(name).ok()).map(|r| r.id)
    };
    saved == given || (key == "env" && id(saved).is_some() && id(saved) == id(given))
}

/// The saved configuration of the run in `run_dir` with the hyperparameters and run-time flags given on
/// this command line (from `current`) applied on top, logging back into that folder.
fn resumed_config<C: clap::CommandFactory>(
    run_dir: &Path,
    current: &Value,
    hyperparameters: &[String],
    matches: &ArgMatches,
) -> Result<Value> {
    let path = run_dir.join("config.json");
    let saved = read_json(&path).with_context(|| {
        format!("{} is not a run folder (no config.json); pass a run's folder, runs/<project>/<experiment>/<run>", run_dir.display())
    })?;
    let Some(mut config) = saved.get("config").cloned() else {
        let hint = match run_dir.file_name().and_then(|n| n.to_str()) {
            Some(name) if name.starts_with("latest") || name.starts_with("best") => {
                format!(
                    " (that is a saved model: the run folder is {})",
                    run_dir.ancestors().nth(2).unwrap_or(run_dir).display()
                )
            }
            _ => String::new(),
        };
        bail!(
            "{} is not a run folder: pass runs/<project>/<experiment>/<run>{hint}",
            run_dir.display()
        );
    };
    for arg in C::command().get_arguments() {
        let key = arg.get_id().as_str();
        if matches.value_source(key) != Some(ValueSource::CommandLine)
            || ["resume", "mode"].contains(&key)
        {
            continue;
        }
        if FIXED_ON_RESUME.contains(&key) && !hyperparameters.iter().any(|h| h == key) {
            if !same_setting(key, config.get(key), current.get(key)) {
                let flag = format!("--{}", arg.get_long().unwrap_or(key));
                bail!("{flag} cannot change when a run resumes (the run in {} has {}): drop {flag}, or start a new run", run_dir.display(), config[key]);
            }
            continue;
        }
        config[key] = current[key].clone();
    }
    let names: Vec<String> = run_dir.iter().map(|c| c.to_string_lossy().into_owned()).collect();
    let [.., project, experiment, run] = names.as_slice() else {
        bail!("{} is not of the form <runs>/<project>/<experiment>/<run>", run_dir.display());
    };
    let runs_dir = run_dir.ancestors().nth(3).unwrap_or(Path::new("."));
    config["runs_dir"] = Value::from(runs_dir.to_string_lossy().into_owned());
    config["project_name"] = Value::from(project.clone());
    config["exp_name"] = Value::from(experiment.clone());
    config["run_name"] = Value::from(run.clone());
    config["resume"] = Value::from(run_dir.to_string_lossy().into_owned());
    // show-config prints the resumed configuration; anything else continues training.
    config["mode"] = match current["mode"] == "show-config" {
        true => Value::from("show-config"),
        false => Value::from("train"),
    };
    config["threads"] = current["threads"].clone();
    Ok(config)
}

/// `--mode show-config`: the merged configuration as JSON.
pub fn show_config(config: &impl Serialize) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(config)?);
    Ok(())
}

/// A continuous action space's bounds: the policy acts in [-1, 1] and [`ActionBounds::rescale`] maps it.
#[derive(Clone, Debug)]
pub struct ActionBounds {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl ActionBounds {
    /// The env's box bounds; an error naming the env for unbounded or discrete action spaces.
    pub fn of(spec: &EnvSpec, algorithm: &str) -> Result<ActionBounds> {
        crate::require_action_space(spec, crate::SpaceKind::Continuous, algorithm)?;
        match &spec.action_space {
            Space::Box { low, high, .. } if low.iter().chain(high).all(|b| b.is_finite()) => {
                Ok(ActionBounds { low: low.clone(), high: high.clone() })
            }
            space => bail!("env `{}` has an unbounded action space ({space}); {algorithm} needs finite bounds to rescale to", spec.id),
        }
    }

    /// An [`evaluate`] policy: `act`'s actions for an observation, mapped to the env's bounds.
    pub fn policy<'a>(
        &'a self,
        act: impl Fn(&[f32]) -> Result<Vec<f32>> + 'a,
    ) -> impl FnMut(&[f32], &mut [f32]) -> Result<()> + 'a {
        move |observation, action| {
            self.rescale(&act(observation)?, action);
            Ok(())
        }
    }

    /// Maps policy actions (rows of the action dimension) from [-1, 1] to [low, high], clipping first.
    pub fn rescale(&self, actions: &[f32], out: &mut [f32]) {
        let dim = self.low.len();
        for (i, (a, o)) in actions.iter().zip(out.iter_mut()).enumerate() {
            let (lo, hi) = (self.low[i % dim], self.high[i % dim]);
            *o = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
        }
    }
}

/// How policy outputs become env actions, for algorithms that handle both kinds (PPO, ESPO).
#[derive(Clone, Debug)]
pub enum ActionSpace {
    /// Gaussian samples are clipped to [-1, 1] and rescaled to [low, high] (RL-X's action clipping and
    /// rescaling); the rollout keeps the unclipped sample.
    Continuous(ActionBounds),
    /// Gaussian samples go to the env as they are (`--action-clipping-and-rescaling false`); `dim` values
    /// per action.
    Unscaled { dim: usize },
    /// The action is an index in 0..n.
    Discrete { n: usize },
}

impl ActionSpace {
    pub fn of(spec: &EnvSpec, algorithm: &str) -> Result<ActionSpace> {
        match &spec.action_space {
            Space::Discrete { n } => Ok(ActionSpace::Discrete { n: *n }),
            _ => Ok(ActionSpace::Continuous(ActionBounds::of(spec, algorithm)?)),
        }
    }

    /// RL-X's `action_clipping_and_rescaling`: with `on` false, continuous actions reach the env unclipped
    /// and unscaled (the env's own handling of out-of-bound actions applies); discrete ones are unchanged.
    pub fn with_clipping_and_rescaling(self, on: bool) -> ActionSpace {
        match self {
            ActionSpace::Continuous(bounds) if !on => {
                ActionSpace::Unscaled { dim: bounds.low.len() }
            }
            space => space,
        }
    }

    pub fn is_discrete(&self) -> bool {
        matches!(self, ActionSpace::Discrete { .. })
    }

    /// Outputs of the policy network per row (means or logits).
    pub fn policy_outputs(&self) -> usize {
        match self {
            ActionSpace::Continuous(bounds) => bounds.low.len(),
            ActionSpace::Unscaled { dim } => *dim,
            ActionSpace::Discrete { n } => *n,
        }
    }

    /// Values the env takes (and a rollout stores) per action.
    pub fn width(&self) -> usize {
        match self {
            ActionSpace::Continuous(bounds) => bounds.low.len(),
            ActionSpace::Unscaled { dim } => *dim,
            ActionSpace::Discrete { .. } => 1,
        }
    }

    /// Env actions for policy actions (rows of [`ActionSpace::width`] values).
    pub fn to_env(&self, actions: &[f32], out: &mut [f32]) {
        match self {
            ActionSpace::Continuous(bounds) => bounds.rescale(actions, out),
            ActionSpace::Unscaled { .. } | ActionSpace::Discrete { .. } => {
                out.copy_from_slice(actions)
            }
        }
    }

    /// An [`evaluate`] policy: `act`'s actions for an observation, as env actions.
    pub fn policy<'a>(
        &'a self,
        mut act: impl FnMut(&[f32]) -> Result<Vec<f32>> + 'a,
    ) -> impl FnMut(&[f32], &mut [f32]) -> Result<()> + 'a {
        move |observation, action| {
            self.to_env(&act(observation)?, action);
            Ok(())
        }
    }
}

/// Uniform random actions in [-1, 1] (the off-policy warm-up before learning starts).
pub fn random_actions(actions: &mut [f32], rng: &mut impl rand::Rng) {
    actions.iter_mut().for_each(|a| *a = rng.random_range(-1.0..=1.0));
}

/// A periodic event (log, save, evaluate): due at the first step at or past each multiple of its
/// frequency (steps advance by the number of env copies, or by a whole rollout).
#[derive(Clone, Copy, Debug)]
pub struct Every {
    frequency: u64,
    next: u64,
}

impl Every {
    /// Every `frequency` env steps, counting from `global_step` (non-zero when resumed).
    pub fn new(frequency: u64, global_step: u64) -> Every {
        let frequency = frequency.max(1);
        Every { frequency, next: (global_step / frequency + 1) * frequency }
    }

    /// Every `frequency` env steps, or never for a negative one (RL-X's `-1`).
    pub fn or_never(frequency: i64, global_step: u64) -> Every {
        match u64::try_from(frequency) {
            Ok(frequency) => Every::new(frequency, global_step),
            Err(_) => Every { frequency: 1, next: u64::MAX },
        }
    }

    /// Whether the event is due at `global_step`; if so, the next one is scheduled.
    pub fn due(&mut self, global_step: u64) -> bool {
        if global_step < self.next {
            return false;
        }
        self.next = (global_step / self.frequency + 1) * self.frequency;
        true
    }
}

/// Refuses a replay buffer that cannot hold one batch.
pub fn check_batch_fits(batch_size: u64, buffer_size: u64) -> Result<()> {
    if batch_size == 0 || buffer_size < batch_size {
        bail!("--buffer-size ({buffer_size}) must hold at least one batch (--batch-size {batch_size})");
    }
    Ok(())
}

/// Stops training on a loss that is not finite, naming it, the step and where the saved models are.
pub fn check_losses(metrics: &[(&str, f64)], global_step: u64, models: &Path) -> Result<()> {
    for (name, value) in metrics.iter().filter(|(name, _)| name.starts_with("loss/")) {
        if !value.is_finite() {
            bail!(
                "{name} is {value} at step {global_step}: training diverged; the last saved models stay in {}",
                models.display()
            );
        }
    }
    Ok(())
}

/// The error of a run the env stopped (a socket client's bad message, say), saying how to continue it.
pub fn stopped_by_env(
    error: anyhow::Error,
    global_step: u64,
    run_dir: &Path,
    saved: bool,
) -> anyhow::Error {
    match saved {
        true => error.context(format!(
            "training stopped at step {global_step}; models/latest holds it: `--resume {}` continues",
            run_dir.display()
        )),
        false => error.context(format!("training stopped at step {global_step} (--save-model false: nothing saved)")),
    }
}

/// Undiscounted returns of `episodes` episodes, the first seeded `seed`, then `seed + 1`, ...; `policy`
/// writes the env action for an observation. For envs that report their own episodes (Atari: a training
/// episode per life, clipped rewards), the whole game's score.
pub fn evaluate(
    env: &mut dyn Env,
    episodes: u64,
    seed: u64,
    policy: impl FnMut(&[f32], &mut [f32]) -> Result<()>,
) -> Result<Vec<f64>> {
    Ok(evaluate_episodes(env, episodes, seed, policy)?.into_iter().map(|(r, _)| r).collect())
}

/// [`evaluate`] with each episode's length (env steps; for envs that report their own episodes, the
/// game's) beside its return.
pub fn evaluate_episodes(
    env: &mut dyn Env,
    episodes: u64,
    seed: u64,
    mut policy: impl FnMut(&[f32], &mut [f32]) -> Result<()>,
) -> Result<Vec<(f64, usize)>> {
    let spec = env.spec().clone();
    let mut observation = vec![0.0; spec.observation_space.flat_dim()];
    let mut info = vec![0.0; spec.info_names.len()];
    let mut env_action = vec![0.0; spec.action_space.flat_dim()];
    let mut finished = Vec::new();
    for episode in 0..episodes {
        env.reset(Some(seed + episode), &mut observation)?;
        let (mut episode_return, mut length) = (0.0, 0);
        loop {
            policy(&observation, &mut env_action)?;
            let step = env.step(&env_action, &mut observation, &mut info)?;
            episode_return += step.reward;
            length += 1;
            if env.reports_own_episodes() {
                if let Some(game) = env.finished_episode() {
                    (episode_return, length) = game;
                    break;
                }
                if step.done() {
                    env.reset(None, &mut observation)?;
                }
            } else if step.done() {
                break;
            }
        }
        finished.push((episode_return, length));
    }
    Ok(finished)
}

pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

/// `--mode test`'s report: `Episode i - Return: x` per episode (RL-X's lines), then the mean and standard
/// deviation.
pub fn print_test_returns(returns: &[f64]) {
    for (i, r) in returns.iter().enumerate() {
        println!("Episode {} - Return: {r}", i + 1);
    }
    let m = mean(returns);
    let std =
        (returns.iter().map(|r| (r - m).powi(2)).sum::<f64>() / returns.len().max(1) as f64).sqrt();
    println!("Mean return over {} episodes: {m} +- {std}", returns.len());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_fire_at_the_first_step_past_each_multiple() {
        let mut every = Every::new(1000, 0);
        let fired: Vec<u64> = (1..=30).map(|i| i * 300).filter(|&s| every.due(s)).collect();
        assert_eq!(fired, [1200, 2100, 3000, 4200, 5100, 6000, 7200, 8100, 9000]);
        // Resumed at 2500: the next is 3000.
        let mut resumed = Every::new(1000, 2500);
        assert!(!resumed.due(2999) && resumed.due(3000));
        let mut never = Every::or_never(-1, 0);
        assert!(!never.due(u64::MAX - 1));
    }

    /// With clipping and rescaling off, Gaussian samples reach the env as they are.
    #[test]
    fn unscaled_actions_reach_the_env_unchanged() {
        let bounds = ActionBounds { low: vec![-2.0, 0.0], high: vec![2.0, 10.0] };
        let space = ActionSpace::Continuous(bounds).with_clipping_and_rescaling(false);
        assert_eq!((space.width(), space.policy_outputs(), space.is_discrete()), (2, 2, false));
        let mut out = [0.0; 2];
        space.to_env(&[3.5, -1.5], &mut out);
        assert_eq!(out, [3.5, -1.5]);
        let kept = ActionSpace::Discrete { n: 3 }.with_clipping_and_rescaling(false);
        assert!(matches!(kept, ActionSpace::Discrete { n: 3 }));
    }

    #[test]
    fn actions_rescale_from_the_unit_box_with_clipping() {
        let bounds = ActionBounds { low: vec![-2.0, 0.0], high: vec![2.0, 10.0] };
        let mut out = [0.0; 4];
        bounds.rescale(&[0.5, -1.0, 3.0, 0.0], &mut out);
        assert_eq!(out, [1.0, 0.0, 2.0, 5.0]);
    }

    #[test]
    fn edit_distance_counts_a_swap_as_one() {
        assert_eq!(edit_distance("evn", "env"), 1);
        assert_eq!(edit_distance("seed", "seed"), 0);
        assert_eq!(edit_distance("lerning-rate", "learning-rate"), 1);
        assert!(edit_distance("evn", "evaluation-episodes") > 2);
    }

    #[test]
    fn only_non_finite_losses_stop_training() {
        let models = Path::new("runs/p/e/r/models");
        assert!(check_losses(
            &[("loss/q_loss", 1.0), ("v_value/explained_variance", f64::NAN)],
            5,
            models
        )
        .is_ok());
        let error =
            check_losses(&[("loss/q_loss", f64::INFINITY)], 5, models).unwrap_err().to_string();
        assert!(
            error.contains("loss/q_loss is inf at step 5") && error.contains("runs/p/e/r/models"),
            "{error}"
        );
    }
}
