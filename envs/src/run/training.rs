//! [`Training`]: a run's counters, logger, schedule and saved models.

use super::stop::{self, Stopped};
use super::{check_losses, evaluate_episodes, mean, stopped_by_env, Every};
use crate::checkpoint::{
    Checkpointed, Counters, Latest, ModelInfo, NoExtras, ReplayColumns, Restored, TrainingState,
};
use crate::logging::{log_line, Logger, ResumeAt, RunArgs};
use crate::nn::Adam;
use crate::replay_buffer::ReplayBuffer;
use crate::{Env, EnvArgs, EnvSpec, VecStep};
use anyhow::{bail, Context, Result};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde_json::Value;
use std::cell::Cell;
use std::path::PathBuf;
use std::time::Instant;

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
    /// Time in `save_best`/`save_latest` since the last row (a `Cell`: saving only reads the run).
    saving_time: Cell<f64>,
    /// How long writing the previous row took (RL-X's `time/logging_time_prev`).
    logging_time_prev: Option<f64>,
    env_failure: Option<anyhow::Error>,
}

impl Training {
    /// A new run folder, or (`resumed`) the run continued from its checkpoint; with `--resume` and no
    /// checkpoint yet, the run starts again in its folder. From here on SIGINT, SIGTERM and SIGUSR1 stop
    /// the run after the current step, saved and resumable (see [`stop`]). What it needs besides the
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
        stop::watch_signals()?;
        let resumed = resumed.map(|r| &r.state);
        let resume_at = match (resumed, flags["resume"].is_string()) {
            (Some(state), _) => Some(ResumeAt {
                global_step: state.global_step,
                nr_episodes: state.nr_episodes,
                recent_returns: state.recent_returns.clone(),
            }),
            // `--resume` of a run stopped before its first checkpoint: it starts again in its folder.
            (None, true) => Some(ResumeAt::default()),
            (None, false) => None,
        };
        let counters = resumed.map_or(
            Counters {
                global_step: 0,
                nr_updates: 0,
                nr_episodes: 0,
                best_recent_return: f64::NEG_INFINITY,
            },
            TrainingState::counters,
        );
        let logger = Logger::open(&run, config, total_timesteps, resume_at)?;
        let step = counters.global_step;
        let evaluation_frequency = number("evaluation_frequency", -1);
        // Evaluation runs on its own copy (for `--env socket`, one more client on port + nr_envs).
        let evaluation_env = match evaluation_frequency > 0 {
            true => Some(env.make_one(number("nr_envs", 1) as usize)?),
            false => None,
        };
        // A socket evaluation copy is served by its own client, which could describe another env.
        if let Some(evaluation) = &evaluation_env {
            let other = evaluation.spec();
            if other.observation_space != spec.observation_space
                || other.action_space != spec.action_space
                || other.info_names != spec.info_names
                || other.observation_indices != spec.observation_indices
            {
                bail!(
                    "the evaluation copy serves another env than the training copies: {} observations, {} actions, extra values {:?}, {:?} against {}, {}, {:?}, {:?}",
                    other.observation_space.flat_dim(),
                    other.action_space.flat_dim(),
                    other.info_names,
                    other.observation_indices,
                    spec.observation_space.flat_dim(),
                    spec.action_space.flat_dim(),
                    spec.info_names,
                    spec.observation_indices
                );
            }
        }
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
            saving_time: Cell::new(0.0),
            logging_time_prev: None,
            env_failure: None,
        })
    }

    pub fn global_step(&self) -> u64 {
        self.counters.global_step
    }

    /// Whether the run has env steps left (and the env has not failed, and no signal asked it to stop).
    pub fn running(&self) -> bool {
        self.unfinished() && stop::stop_requested().is_none()
    }

    /// Env steps left and the env has not failed.
    fn unfinished(&self) -> bool {
        self.counters.global_step < self.total_timesteps && self.env_failure.is_none()
    }

    /// The signal that stopped the run before its end, if one did.
    fn stopped_by(&self) -> Option<&'static str> {
        stop::stop_requested().filter(|_| self.unfinished())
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
    /// `policy` (see [`super::evaluate`]) on the evaluation copy and logs their mean return and length and
    /// the time taken.
    pub fn evaluate_if_due(
        &mut self,
        policy: impl FnMut(&[f32], &mut [f32]) -> Result<()>,
    ) -> Result<()> {
        let due = self.evaluation.due(self.counters.global_step);
        let Some(env) = self.evaluation_env.as_mut().filter(|_| due) else {
            return Ok(());
        };
        let started = Instant::now();
        let episodes = evaluate_episodes(
            env.as_mut(),
            self.evaluation_episodes,
            self.evaluation_seed,
            policy,
        )?;
        let returns: Vec<f64> = episodes.iter().map(|&(r, _)| r).collect();
        let lengths: Vec<f64> = episodes.iter().map(|&(_, l)| l as f64).collect();
        self.logger.add("eval/episode_return", mean(&returns));
        self.logger.add("eval/episode_length", mean(&lengths));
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
        let started = Instant::now();
        let info = self.model_info(extras);
        crate::checkpoint::save_model(
            &self.models.join("best"),
            &agent.variables(),
            &info,
            self.counters.global_step,
        )?;
        self.saving_time.set(self.saving_time.get() + started.elapsed().as_secs_f64());
        Ok(())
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
    /// config.json, `state_extras` in the training state, `replay_columns` beside the buffer's rows. A run a
    /// signal stopped is saved even with `--save-model false`, so that it can be resumed.
    pub fn save_latest_with(
        &self,
        agent: &mut impl Checkpointed,
        rng: &ChaCha8Rng,
        (buffer, replay_columns): (Option<&ReplayBuffer>, ReplayColumns),
        (model_extras, state_extras): (impl Serialize, impl Serialize),
    ) -> Result<()> {
        if !self.save_model && self.stopped_by().is_none() {
            return Ok(());
        }
        let started = Instant::now();
        let (vars, info) = (agent.variables(), self.model_info(model_extras));
        let optimizers: Vec<(&str, &Adam)> =
            agent.optimizers().into_iter().map(|(n, o)| (n, &*o)).collect();
        let latest = Latest {
            vars: &vars,
            optimizers: &optimizers,
            info: &info,
            counters: self.counters,
            recent_returns: &self.logger.recent_returns(),
            rng,
            replay_buffer: buffer.filter(|_| self.save_replay_buffer),
            replay_columns,
            extras: state_extras,
        };
        crate::checkpoint::save_latest(&self.models.join("latest"), &latest)?;
        self.saving_time.set(self.saving_time.get() + started.elapsed().as_secs_f64());
        Ok(())
    }

    /// Writes a log row when one is due (and at the end): `extra` metrics, the acting, optimizing and saving
    /// time since the last row, how long writing the previous row took, and the logger's own.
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
        self.logger.add("time/saving_time", self.saving_time.replace(0.0));
        if let Some(previous) = self.logging_time_prev {
            self.logger.add("time/logging_time_prev", previous);
        }
        let started = Instant::now();
        self.logger.write(self.counters.global_step)?;
        self.logging_time_prev = Some(started.elapsed().as_secs_f64());
        (self.acting_time, self.optimizing_time) = (0.0, 0.0);
        Ok(())
    }

    /// The end of the run: `done`, the mean return of the last 10 episodes and the run folder; or the env's
    /// failure and how to resume; or, for a run a signal stopped (after the loop saved it), a last log row
    /// at the step it stopped and [`Stopped`].
    pub fn finish(mut self) -> Result<()> {
        if let Some(signal) = self.stopped_by() {
            if self.logger.last_row() != Some(self.counters.global_step) {
                self.write_log(&[("steps/nr_updates", self.counters.nr_updates as f64)])?;
            }
            let run_dir = self.logger.run_dir().to_path_buf();
            return Err(Stopped { signal, global_step: self.counters.global_step, run_dir }.into());
        }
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
