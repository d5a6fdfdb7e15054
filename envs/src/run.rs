//! The plumbing of a training run that is the same in every algorithm crate (feature `nn`): reading the
//! command line with RL-X's rules for `--load-model` and `--resume`, mapping policy actions to the env's
//! bounds, the schedule of periodic events, the loss guard, evaluation episodes and test mode. Plain
//! functions and types: the algorithm's `main` calls them and keeps its own loop.
//!
//! The config contract: an algorithm's `Config` is a clap `Parser` that flattens [`RunnerArgs`],
//! [`crate::EnvArgs`] and [`crate::logging::RunArgs`], and its hyperparameters, a `clap::Args` struct (what
//! a saved model carries) with RL-X's names. [`parse_config`] and [`Training::open`] read the flags they
//! need from the flattened config by those names.

use crate::checkpoint::{
    Checkpointed, Counters, Latest, ModelInfo, NoExtras, ReplayColumns, Restored, TrainingState,
};
use crate::logging::{log_line, Logger, RunArgs};
use crate::nn::{Adam, OnPolicyActions};
use crate::normalization::{ObservationNormalizer, RewardNormalizer};
use crate::replay_buffer::ReplayBuffer;
use crate::rollout_buffer::RolloutBuffer;
use crate::{Env, EnvArgs, EnvSpec, Space, VecEnv, VecStep};
use anyhow::{bail, Context, Result};
use clap::parser::ValueSource;
use clap::ArgMatches;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Instant;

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
    /// statistics; the replay buffer, with `--save-replay-buffer`).
    #[arg(long, conflicts_with = "load_model")]
    pub resume: Option<PathBuf>,
    /// Deterministic episodes that `--mode test` runs.
    #[arg(long, default_value_t = 10)]
    pub nr_test_episodes: u64,
    /// Compute threads for candle (1 is fastest for these network sizes on 2 cores).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub threads: u64,
}

/// Runs `main`'s body and turns an error into `error: <chain>` on stderr and exit status 1.
pub fn exit_on_error(result: Result<()>) {
    if let Err(error) = result {
        eprintln!("error: {error:#}");
        std::process::exit(1);
    }
}

/// Sets candle's and rayon's thread count. Called before the first tensor op: unset, candle re-reads
/// /proc/cpuinfo on every matmul (ten times slower at these sizes).
pub fn set_threads(threads: u64) {
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    std::env::set_var("CANDLE_NUM_THREADS", threads.to_string());
}

/// The configuration of this run: the command line, then RL-X's rules.
/// - `--load-model DIR`: the model's hyperparameters (`H`'s keys), except those given on the command line;
///   in test mode without `--env`, the env the model was trained on.
/// - `--resume RUN_DIR`: the run's saved configuration, with hyperparameters given on the command line
///   applied on top (so `--total-timesteps` can extend a run), logging back into that same folder.
/// - `--mode test` needs `--load-model` and writes nothing.
///
/// Also sets the thread count (see [`set_threads`]).
pub fn parse_config<C, H>(algorithm: &str) -> Result<C>
where
    C: clap::Parser + Serialize + DeserializeOwned,
    H: clap::Args,
{
    let matches = C::command().get_matches();
    let config = C::from_arg_matches(&matches)?;
    let given = |key: &str| matches.value_source(key) == Some(ValueSource::CommandLine);
    let hyperparameters: Vec<String> = H::augment_args(clap::Command::new("hyperparameters"))
        .get_arguments()
        .map(|arg| arg.get_id().to_string())
        .collect();
    let mut value = serde_json::to_value(&config)?;
    if let Some(dir) = value["load_model"].as_str().map(PathBuf::from) {
        let path = crate::checkpoint::resolve(&dir)?.join(crate::checkpoint::CONFIG);
        let saved = read_json(&path).with_context(|| {
            format!("{} is not a saved {algorithm} model (no config.json); pass a run's models/best or models/latest folder", dir.display())
        })?;
        for key in hyperparameters.iter().filter(|key| !given(key)) {
            if let Some(saved_value) = saved["hyperparameters"].get(key) {
                value[key] = saved_value.clone();
            }
        }
        if value["mode"] == "test" && !given("env") {
            if let Some(env_id) = saved.get("env_id") {
                value["env"] = env_id.clone();
            }
        }
    }
    if let Some(run_dir) = value["resume"].as_str().map(PathBuf::from) {
        value = resumed_config(&run_dir, &value, &hyperparameters, &matches)?;
    }
    set_threads(value["threads"].as_u64().unwrap_or(1));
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

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path)?;
    serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))
}

/// The saved configuration of the run in `run_dir` with the hyperparameters given on this command line
/// (from `current`) applied on top, logging back into that folder.
fn resumed_config(
    run_dir: &Path,
    current: &Value,
    hyperparameters: &[String],
    matches: &ArgMatches,
) -> Result<Value> {
    let path = run_dir.join("config.json");
    let saved = read_json(&path)
        .with_context(|| format!("{} is not a run folder (no config.json)", run_dir.display()))?;
    let Some(mut config) = saved.get("config").cloned() else {
        bail!("{} is not a run's config.json (no `config`): pass the run folder, e.g. runs/<project>/<experiment>/<run>", path.display());
    };
    for key in hyperparameters {
        if matches.value_source(key) == Some(ValueSource::CommandLine) {
            config[key] = current[key].clone();
        }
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
    config["mode"] = Value::from("train");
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

    pub fn is_discrete(&self) -> bool {
        matches!(self, ActionSpace::Discrete { .. })
    }

    /// Outputs of the policy network per row (means or logits).
    pub fn policy_outputs(&self) -> usize {
        match self {
            ActionSpace::Continuous(bounds) => bounds.low.len(),
            ActionSpace::Discrete { n } => *n,
        }
    }

    /// Values the env takes (and a rollout stores) per action.
    pub fn width(&self) -> usize {
        match self {
            ActionSpace::Continuous(bounds) => bounds.low.len(),
            ActionSpace::Discrete { .. } => 1,
        }
    }

    /// Env actions for policy actions (rows of [`ActionSpace::width`] values).
    pub fn to_env(&self, actions: &[f32], out: &mut [f32]) {
        match self {
            ActionSpace::Continuous(bounds) => bounds.rescale(actions, out),
            ActionSpace::Discrete { .. } => out.copy_from_slice(actions),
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

/// The bookkeeping of a training run: its counters, logger and schedule, the time spent acting and
/// optimizing since the last log, and how its models are saved. The algorithm's loop owns the env and the
/// agent and tells it what happened; it answers what is due (RL-X's `should_log`, `should_save`,
/// `should_evaluate`) and writes the logs and checkpoints.
pub struct Training {
    pub counters: Counters,
    pub logger: Logger,
    /// `<run>/models`, where `best` and `latest` go.
    pub models: PathBuf,
    pub total_timesteps: u64,
    algorithm: String,
    spec: EnvSpec,
    /// What saved models record as their hyperparameters.
    hyperparameters: Value,
    /// `--save-model`, `--save-replay-buffer`.
    save_model: bool,
    save_replay_buffer: bool,
    log: Every,
    latest: Every,
    evaluation: Every,
    evaluation_env: Option<Box<dyn Env>>,
    evaluation_episodes: u64,
    evaluation_seed: u64,
    acting_time: f64,
    optimizing_time: f64,
    env_failure: Option<anyhow::Error>,
}

impl Training {
    /// A new run folder, or (`resumed`) the run continued from its checkpoint. What it needs besides the
    /// algorithm's name, hyperparameters (what saved models record) and env comes from the config by the
    /// contract's names: the run folder (`runs_dir`, `project_name`, `exp_name`, `run_name`, `track_*`),
    /// `total_timesteps`, `logging_frequency` (absent: every step), `save_latest_frequency`,
    /// `evaluation_frequency` and `evaluation_episodes` (absent: never), `save_model`,
    /// `save_replay_buffer` (absent: off), `seed` and, for the evaluation copy, the env flags.
    pub fn open<X>(
        algorithm: &str,
        config: &impl Serialize,
        hyperparameters: &impl Serialize,
        spec: &EnvSpec,
        resumed: Option<&Restored<X>>,
    ) -> Result<Training> {
        let flags = serde_json::to_value(config)?;
        let number = |key: &str, absent: i64| flags[key].as_i64().unwrap_or(absent);
        let total_timesteps =
            flags["total_timesteps"].as_u64().context("the config's total_timesteps")?;
        let run: RunArgs =
            serde_json::from_value(flags.clone()).context("the config's run folder flags")?;
        let env: EnvArgs =
            serde_json::from_value(flags.clone()).context("the config's env flags")?;
        let resumed = resumed.map(|r| &r.state);
        let counters = resumed.map_or(
            Counters {
                global_step: 0,
                nr_updates: 0,
                nr_episodes: 0,
                best_recent_return: f64::NEG_INFINITY,
            },
            TrainingState::counters,
        );
        let logger = Logger::open(
            &run,
            config,
            total_timesteps,
            resumed.map(|s| (s.global_step, s.nr_episodes)),
        )?;
        let step = counters.global_step;
        let evaluation_frequency = number("evaluation_frequency", -1);
        // Evaluation runs on its own copy (for `--env socket`, one more client on port + nr_envs).
        let evaluation_env = match evaluation_frequency > 0 {
            true => Some(env.make_one(number("nr_envs", 1) as usize)?),
            false => None,
        };
        Ok(Training {
            counters,
            models: logger.run_dir().join("models"),
            logger,
            total_timesteps,
            algorithm: algorithm.into(),
            spec: spec.clone(),
            hyperparameters: serde_json::to_value(hyperparameters)?,
            save_model: flags["save_model"] == true,
            save_replay_buffer: flags["save_replay_buffer"] == true,
            log: Every::new(number("logging_frequency", 1) as u64, step),
            latest: Every::new(number("save_latest_frequency", i64::MAX) as u64, step),
            evaluation: Every::or_never(evaluation_frequency, step),
            evaluation_env,
            evaluation_episodes: number("evaluation_episodes", 0) as u64,
            // Evaluation episodes are seeded apart from the training copies'.
            evaluation_seed: number("seed", 0) as u64 + 1_000_000,
            acting_time: 0.0,
            optimizing_time: 0.0,
            env_failure: None,
        })
    }

    pub fn global_step(&self) -> u64 {
        self.counters.global_step
    }

    /// Whether the run has env steps left (and the env has not failed).
    pub fn running(&self) -> bool {
        self.counters.global_step < self.total_timesteps && self.env_failure.is_none()
    }

    /// The learning rate `initial` decayed linearly to 0 over the run, at the current step.
    pub fn annealed(&self, initial: f64) -> f64 {
        initial * (1.0 - self.counters.global_step as f64 / self.total_timesteps as f64)
    }

    /// Counts one vector step (all copies) begun at `started`, logging its infos and finished episodes;
    /// returns whether an episode ended.
    pub fn record_step(&mut self, step: &VecStep, started: Instant) -> bool {
        self.counters.global_step += step.rewards.len() as u64;
        self.logger.add_step(&self.spec.info_names, step);
        self.counters.nr_episodes = self.logger.nr_episodes();
        self.acting_time += started.elapsed().as_secs_f64();
        !step.episodes.is_empty()
    }

    /// Keeps the error of a failed env step: the loop ends, the run is saved and [`Training::finish`]
    /// reports it.
    pub fn record_env_failure(&mut self, error: anyhow::Error) {
        self.env_failure = Some(error);
    }

    /// Counts `updates` updates begun at `started`, stopping on a non-finite loss, and logs their metrics.
    pub fn record_update(
        &mut self,
        updates: u64,
        metrics: &[(&str, f64)],
        started: Instant,
    ) -> Result<()> {
        self.counters.nr_updates += updates;
        check_losses(metrics, self.counters.global_step, &self.models)?;
        self.logger.add_all(metrics);
        self.optimizing_time += started.elapsed().as_secs_f64();
        Ok(())
    }

    /// With `--save-model`: whether the mean return of the last 100 episodes beats the best so far, so
    /// `models/best` is due (call it when an episode ended).
    pub fn new_best(&mut self) -> bool {
        match self.logger.recent_return() {
            Some(recent) if self.save_model && recent > self.counters.best_recent_return => {
                self.counters.best_recent_return = recent;
                true
            }
            _ => false,
        }
    }

    /// With `--save-model`: whether a periodic `models/latest` is due (the last one is written after the
    /// loop).
    pub fn latest_due(&mut self) -> bool {
        self.latest.due(self.counters.global_step) && self.running() && self.save_model
    }

    /// When an evaluation is due (`--evaluation-frequency`), runs `--evaluation-episodes` episodes of
    /// `policy` (see [`evaluate`]) on the evaluation copy and logs their mean return and the time taken.
    pub fn evaluate_if_due(
        &mut self,
        policy: impl FnMut(&[f32], &mut [f32]) -> Result<()>,
    ) -> Result<()> {
        let due = self.evaluation.due(self.counters.global_step);
        let Some(env) = self.evaluation_env.as_mut().filter(|_| due) else {
            return Ok(());
        };
        let started = Instant::now();
        let returns =
            evaluate(env.as_mut(), self.evaluation_episodes, self.evaluation_seed, policy)?;
        self.logger.add("eval/episode_return", mean(&returns));
        self.logger.add("time/evaluating_time", started.elapsed().as_secs_f64());
        Ok(())
    }

    /// What a model saved now says about itself.
    pub fn model_info<X>(&self, extras: X) -> ModelInfo<&Value, X> {
        ModelInfo::new(
            &self.algorithm,
            &self.spec,
            self.counters.global_step,
            &self.hyperparameters,
            extras,
        )
    }

    /// Saves `models/best`; `extras` are what else the model needs (observation statistics, say).
    pub fn save_best(&self, agent: &impl Checkpointed, extras: impl Serialize) -> Result<()> {
        let info = self.model_info(extras);
        crate::checkpoint::save_model(
            &self.models.join("best"),
            &agent.variables(),
            &info,
            self.counters.global_step,
        )
    }

    /// With `--save-model`, saves `models/latest`: the model, Adam's moments, the counters, `rng`'s
    /// position and, with `--save-replay-buffer`, the replay `buffer`.
    pub fn save_latest(
        &self,
        agent: &mut impl Checkpointed,
        rng: &ChaCha8Rng,
        buffer: Option<&ReplayBuffer>,
    ) -> Result<()> {
        self.save_latest_with(agent, rng, (buffer, Vec::new()), (NoExtras {}, NoExtras {}))
    }

    /// [`Training::save_latest`] with what else the algorithm keeps: `model_extras` in the model's
    /// config.json, `state_extras` in the training state, `replay_columns` beside the buffer's rows.
    pub fn save_latest_with(
        &self,
        agent: &mut impl Checkpointed,
        rng: &ChaCha8Rng,
        (buffer, replay_columns): (Option<&ReplayBuffer>, ReplayColumns),
        (model_extras, state_extras): (impl Serialize, impl Serialize),
    ) -> Result<()> {
        if !self.save_model {
            return Ok(());
        }
        let (vars, info) = (agent.variables(), self.model_info(model_extras));
        let optimizers: Vec<(&str, &Adam)> =
            agent.optimizers().into_iter().map(|(n, o)| (n, &*o)).collect();
        let latest = Latest {
            vars: &vars,
            optimizers: &optimizers,
            info: &info,
            counters: self.counters,
            rng,
            replay_buffer: buffer.filter(|_| self.save_replay_buffer),
            replay_columns,
            extras: state_extras,
        };
        crate::checkpoint::save_latest(&self.models.join("latest"), &latest)
    }

    /// Writes a log row when one is due (and at the end): `extra` metrics, the acting and optimizing time
    /// since the last row, and the logger's own.
    pub fn log_if_due(&mut self, extra: &[(&str, f64)]) -> Result<()> {
        if self.log.due(self.counters.global_step)
            || self.counters.global_step >= self.total_timesteps
        {
            self.write_log(extra)?;
        }
        Ok(())
    }

    /// Writes a log row now (see [`Training::log_if_due`]).
    pub fn write_log(&mut self, extra: &[(&str, f64)]) -> Result<()> {
        self.logger.add_all(extra);
        self.logger.add("time/acting_time", self.acting_time);
        self.logger.add("time/optimizing_time", self.optimizing_time);
        self.logger.write(self.counters.global_step)?;
        (self.acting_time, self.optimizing_time) = (0.0, 0.0);
        Ok(())
    }

    /// The end of the run: `done`, the mean return of the last 10 episodes and the run folder, or the env's
    /// failure and how to resume.
    pub fn finish(self) -> Result<()> {
        let (steps, updates, run_dir) =
            (self.counters.global_step, self.counters.nr_updates, self.logger.run_dir());
        if let Some(error) = self.env_failure {
            return Err(stopped_by_env(error, steps, run_dir, self.save_model));
        }
        let last_10 = self
            .logger
            .mean_of_last_returns(10)
            .map_or("no episode ended".into(), |r| format!("{r:.2}"));
        log_line(&format!(
            "done: {steps} steps, {updates} updates; mean return of the last 10 episodes: {last_10}; run folder {}",
            run_dir.display()
        ));
        Ok(())
    }

    /// Whether models are saved (`--save-model`).
    pub fn saves_models(&self) -> bool {
        self.save_model
    }
}

/// The env side of an off-policy loop: the vector env with its spec and action bounds, the observations
/// the policy acts on, its actions, and the replay buffer every transition goes to.
pub struct OffPolicyEnv {
    pub vec_env: VecEnv,
    pub spec: EnvSpec,
    pub bounds: ActionBounds,
    pub buffer: ReplayBuffer,
    /// The copies' current observations, one row each.
    pub observations: Vec<f32>,
    /// The policy's actions in [-1, 1], one row per copy (stored in the buffer as they are).
    pub policy_actions: Vec<f32>,
    env_actions: Vec<f32>,
    seed: u64,
}

impl OffPolicyEnv {
    /// `--nr-envs` copies of `--env` with a replay buffer of `buffer_size` transitions; refuses image
    /// observations, discrete or unbounded actions and a buffer smaller than a batch.
    pub fn new(
        env: &EnvArgs,
        seed: u64,
        algorithm: &str,
        (buffer_size, batch_size): (u64, u64),
    ) -> Result<OffPolicyEnv> {
        let vec_env = env.make_vec(seed)?;
        let spec = vec_env.spec().clone();
        crate::require_vector_observations(&spec, algorithm)?;
        let bounds = ActionBounds::of(&spec, algorithm)?;
        check_batch_fits(batch_size, buffer_size)?;
        let (obs_dim, action_dim, nr_envs) =
            (spec.observation_space.flat_dim(), spec.action_space.flat_dim(), vec_env.nr_envs());
        Ok(OffPolicyEnv {
            buffer: ReplayBuffer::new(buffer_size as usize, obs_dim, action_dim),
            observations: vec![0.0; nr_envs * obs_dim],
            policy_actions: vec![0.0; nr_envs * action_dim],
            env_actions: vec![0.0; nr_envs * action_dim],
            vec_env,
            spec,
            bounds,
            seed,
        })
    }

    /// `--resume RUN_DIR` (see [`crate::checkpoint::resume`]): the agent, the replay buffer and `rng` as
    /// the run's latest checkpoint left them; `None` without `--resume`.
    pub fn resume(
        &mut self,
        run_dir: Option<&Path>,
        agent: &mut impl Checkpointed,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<Restored<NoExtras>>> {
        let resuming = (rng, &mut self.vec_env, self.seed);
        crate::checkpoint::resume(run_dir, agent, Some(&mut self.buffer), resuming)
    }

    /// Resets every copy (after a resume reseeded them) for the first observations.
    pub fn reset(&mut self) -> Result<()> {
        self.observations.copy_from_slice(self.vec_env.reset()?);
        Ok(())
    }

    /// Steps every copy with its policy action mapped to the env's bounds, stores the transitions (each
    /// copy's true next observation, so a truncated episode bootstraps from where it ended) and records the
    /// step begun at `started` in `training`; returns whether an episode ended, or `None` when the env
    /// failed (recorded in `training`: end the loop).
    pub fn step(&mut self, training: &mut Training, started: Instant) -> Option<bool> {
        self.bounds.rescale(&self.policy_actions, &mut self.env_actions);
        match self.vec_env.step(&self.env_actions) {
            Ok(step) => {
                self.buffer.push_vector_step(&self.observations, &self.policy_actions, step);
                self.observations.copy_from_slice(&step.observations);
                Some(training.record_step(step, started))
            }
            Err(error) => {
                training.record_env_failure(error);
                None
            }
        }
    }
}

/// The env copy evaluation runs on, when it runs (for `--env socket`, one more client on port + nr_envs).
pub fn evaluation_env(
    env: &EnvArgs,
    evaluation_frequency: i64,
    nr_envs: usize,
) -> Result<Option<Box<dyn Env>>> {
    match evaluation_frequency > 0 {
        true => Ok(Some(env.make_one(nr_envs)?)),
        false => Ok(None),
    }
}

/// What an on-policy model keeps besides its weights (in its config.json).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct OnPolicyModel {
    /// A categorical policy (else a Gaussian one).
    pub discrete: bool,
    /// With `--normalize-observations`: the statistics the policy's inputs were normalised with.
    pub observation_normalizer: Option<ObservationNormalizer>,
}

/// What an on-policy checkpoint keeps besides the counters every run has (in its training state).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct OnPolicyState {
    pub nr_iterations: u64,
    /// With `--normalize-rewards`: the running return statistics.
    pub reward_normalizer: Option<RewardNormalizer>,
}

/// The env side of an on-policy loop: the vector env with its spec and action space, the observations
/// the policy acts on (normalised with `--normalize-observations`), and the running statistics.
pub struct OnPolicyEnv {
    pub vec_env: VecEnv,
    pub spec: EnvSpec,
    pub action_space: ActionSpace,
    /// The copies' current observations as the networks see them, one row each.
    pub observations: Vec<f32>,
    pub observation_normalizer: Option<ObservationNormalizer>,
    pub reward_normalizer: Option<RewardNormalizer>,
    env_actions: Vec<f32>,
    rewards: Vec<f32>,
    /// The copies truncated in the last step and their true final observations, for the bootstrap.
    truncated_rows: Vec<usize>,
    final_observations: Vec<f32>,
    seed: u64,
}

impl OnPolicyEnv {
    /// `--nr-envs` copies of `--env`, with the running statistics `normalize` = (observations, rewards,
    /// gamma) asks for.
    pub fn new(
        env: &EnvArgs,
        seed: u64,
        algorithm: &str,
        normalize: (bool, bool, f64),
    ) -> Result<OnPolicyEnv> {
        let vec_env = env.make_vec(seed)?;
        let spec = vec_env.spec().clone();
        let action_space = ActionSpace::of(&spec, algorithm)?;
        let (obs_dim, nr_envs) = (spec.observation_space.flat_dim(), vec_env.nr_envs());
        if normalize.0 && matches!(spec.observation_space, Space::Image { .. }) {
            bail!("env `{}` has image observations: the CNN scales pixels by 1/255 itself, drop --normalize-observations", spec.id);
        }
        Ok(OnPolicyEnv {
            observations: vec![0.0; nr_envs * obs_dim],
            observation_normalizer: normalize.0.then(|| ObservationNormalizer::new(obs_dim)),
            reward_normalizer: normalize.1.then(|| RewardNormalizer::new(nr_envs, normalize.2)),
            env_actions: vec![0.0; nr_envs * action_space.width()],
            rewards: vec![0.0; nr_envs],
            truncated_rows: Vec::new(),
            final_observations: Vec::new(),
            vec_env,
            spec,
            action_space,
            seed,
        })
    }

    /// `--resume RUN_DIR` (see [`crate::checkpoint::resume`]): the agent, `rng` and the running statistics as
    /// the run's latest checkpoint left them; `None` without `--resume`.
    pub fn resume(
        &mut self,
        run_dir: Option<&Path>,
        agent: &mut impl Checkpointed,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<Restored<OnPolicyState>>> {
        let resuming = (rng, &mut self.vec_env, self.seed);
        let restored: Option<Restored<OnPolicyState>> =
            crate::checkpoint::resume(run_dir, agent, None, resuming)?;
        if let (Some(restored), Some(run_dir)) = (&restored, run_dir) {
            let info: ModelInfo<Value, OnPolicyModel> =
                crate::checkpoint::read_info(&run_dir.join("models/latest"), "")?;
            self.observation_normalizer = info.extras.observation_normalizer;
            self.reward_normalizer.clone_from(&restored.state.extras.reward_normalizer);
        }
        Ok(restored)
    }

    /// Resets every copy (after a resume reseeded them) for the first observations.
    pub fn reset(&mut self) -> Result<()> {
        self.observations.copy_from_slice(self.vec_env.reset()?);
        if let Some(normalizer) = &mut self.observation_normalizer {
            normalizer.stats.update(&self.observations);
            normalizer.normalize(&mut self.observations);
        }
        Ok(())
    }

    /// What a model saved now keeps besides its weights.
    pub fn model_extras(&self) -> OnPolicyModel {
        OnPolicyModel {
            discrete: self.action_space.is_discrete(),
            observation_normalizer: self.observation_normalizer.clone(),
        }
    }

    /// What `models/latest` keeps besides the weights: the model's extras and the training state's.
    pub fn latest_extras(&self, nr_iterations: u64) -> (OnPolicyModel, OnPolicyState) {
        (
            self.model_extras(),
            OnPolicyState { nr_iterations, reward_normalizer: self.reward_normalizer.clone() },
        )
    }

    /// A rollout of `nr_steps` vector steps of these copies.
    pub fn rollout_buffer(&self, nr_steps: u64) -> RolloutBuffer {
        let obs_dim = self.spec.observation_space.flat_dim();
        RolloutBuffer::new(
            nr_steps as usize,
            self.vec_env.nr_envs(),
            obs_dim,
            self.action_space.width(),
        )
    }

    /// Fills `buffer` with a rollout: each vector step, `act` chooses for every copy's observation (one
    /// batched forward pass), the copies step, and the transitions are stored (rewards normalised with
    /// `--normalize-rewards`; a truncated episode bootstraps from `values` of its true final observation).
    /// Returns `false` when the env failed (recorded in `training`; the rollout is incomplete: end the
    /// loop).
    pub fn collect(
        &mut self,
        (buffer, training): (&mut RolloutBuffer, &mut Training),
        mut act: impl FnMut(&[f32]) -> Result<OnPolicyActions>,
        mut values: impl FnMut(&[f32]) -> Result<Vec<f32>>,
    ) -> Result<bool> {
        buffer.clear();
        while !buffer.is_full() {
            let (started, chosen) = (Instant::now(), act(&self.observations)?);
            if !self.step(chosen, (&mut *buffer, &mut *training), &mut values, started)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// An [`evaluate`] policy: `act`'s actions for an observation normalised with the run's statistics
    /// (not updated by evaluation), as env actions.
    pub fn policy<'a>(
        &'a self,
        act: impl Fn(&[f32]) -> Result<Vec<f32>> + 'a,
    ) -> impl FnMut(&[f32], &mut [f32]) -> Result<()> + 'a {
        let normalizer = self.observation_normalizer.as_ref();
        self.action_space.policy(move |observation| {
            act(&crate::normalization::normalized(normalizer, observation))
        })
    }

    /// One vector step of [`OnPolicyEnv::collect`]: stores `chosen` in the rollout, steps every copy with it, stores the outcome (rewards normalised
    /// with `--normalize-rewards`) and records the step begun at `started` in `training`. A truncated
    /// episode bootstraps from `values` of its true final observation. Returns `false` when the env failed
    /// (recorded in `training`: end the loop).
    fn step(
        &mut self,
        chosen: OnPolicyActions,
        (buffer, training): (&mut RolloutBuffer, &mut Training),
        values: &mut impl FnMut(&[f32]) -> Result<Vec<f32>>,
        started: Instant,
    ) -> Result<bool> {
        buffer.push_inputs(&self.observations, &chosen.actions, &chosen.log_probs, &chosen.values);
        self.action_space.to_env(&chosen.actions, &mut self.env_actions);
        let step = match self.vec_env.step(&self.env_actions) {
            Ok(step) => step,
            Err(error) => {
                training.record_env_failure(error);
                return Ok(false);
            }
        };
        self.rewards.copy_from_slice(&step.rewards);
        if let Some(normalizer) = &mut self.reward_normalizer {
            normalizer.normalize(&mut self.rewards, |i| step.terminated[i] || step.truncated[i]);
        }
        let (t, nr_envs, obs_dim) =
            (buffer.len, self.rewards.len(), self.spec.observation_space.flat_dim());
        buffer.push_outcome(&self.rewards, &step.terminated, &step.truncated);
        self.truncated_rows.clear();
        self.final_observations.clear();
        for i in (0..nr_envs).filter(|&i| step.truncated[i] && !step.terminated[i]) {
            self.truncated_rows.push(i);
            self.final_observations
                .extend_from_slice(&step.next_observations[i * obs_dim..(i + 1) * obs_dim]);
        }
        if !self.truncated_rows.is_empty() {
            if let Some(normalizer) = &self.observation_normalizer {
                normalizer.normalize(&mut self.final_observations);
            }
            for (&i, value) in self.truncated_rows.iter().zip(values(&self.final_observations)?) {
                buffer.truncation_values[t * nr_envs + i] = value;
            }
        }
        training.record_step(step, started);
        self.observations.copy_from_slice(&step.observations);
        if let Some(normalizer) = &mut self.observation_normalizer {
            normalizer.stats.update(&self.observations);
            normalizer.normalize(&mut self.observations);
        }
        Ok(true)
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
    mut policy: impl FnMut(&[f32], &mut [f32]) -> Result<()>,
) -> Result<Vec<f64>> {
    let spec = env.spec().clone();
    let mut observation = vec![0.0; spec.observation_space.flat_dim()];
    let mut info = vec![0.0; spec.info_names.len()];
    let mut env_action = vec![0.0; spec.action_space.flat_dim()];
    let mut returns = Vec::new();
    for episode in 0..episodes {
        env.reset(Some(seed + episode), &mut observation)?;
        let mut episode_return = 0.0;
        loop {
            policy(&observation, &mut env_action)?;
            let step = env.step(&env_action, &mut observation, &mut info)?;
            episode_return += step.reward;
            if env.reports_own_episodes() {
                if let Some((game_return, _)) = env.finished_episode() {
                    episode_return = game_return;
                    break;
                }
                if step.done() {
                    env.reset(None, &mut observation)?;
                }
            } else if step.done() {
                break;
            }
        }
        returns.push(episode_return);
    }
    Ok(returns)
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

    #[test]
    fn actions_rescale_from_the_unit_box_with_clipping() {
        let bounds = ActionBounds { low: vec![-2.0, 0.0], high: vec![2.0, 10.0] };
        let mut out = [0.0; 4];
        bounds.rescale(&[0.5, -1.0, 3.0, 0.0], &mut out);
        assert_eq!(out, [1.0, 0.0, 2.0, 5.0]);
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
