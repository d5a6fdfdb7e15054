//! Experiment logging shared by every algorithm crate.
//!
//! A training run lives in `runs/<project-name>/<exp-name>/<run-name>/` and holds `config.json` (every
//! hyperparameter and the command line), `progress.csv` (one row per log step), a TensorBoard event file
//! (with `--track-tb`) and `models/`. Metric tags follow RL-X (`rollout/episode_return`, `time/sps`, ...).
//!
//! ```no_run
//! # fn main() -> anyhow::Result<()> {
//! # let (run_args, config, total_timesteps) = (envs::logging::RunArgs::default(), (), 1000);
//! let mut logger = envs::logging::Logger::create(&run_args, &config, total_timesteps)?;
//! logger.add("loss/q_loss", 0.25); // any number of times per log step: the mean is logged
//! logger.write(1000)?; // console, progress.csv and TensorBoard, keyed by the env step
//! # Ok(()) }
//! ```

mod console;
mod csv;
mod tensorboard;

pub use console::{box_table, log_line, timestamp};
pub use csv::CsvLog;
pub use tensorboard::EventWriter;

use crate::vector::EpisodeEnd;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// How many finished episodes the "recent return" of the progress line averages, as SB3 and RL-X do.
const RECENT_EPISODES: usize = 100;

/// `<unix seconds>-<6 random hex digits>`: runs started in the same second (seeds of a sweep, tasks of a
/// job array on several nodes) get folders of their own.
fn default_run_name() -> String {
    let seconds = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    format!("{seconds}-{:06x}", rand::random::<u32>() & 0xff_ffff)
}

/// Where a resumed run continues: its checkpoint's step, episode count and last 100 episode returns
/// (all zero and empty for a run resumed before its first checkpoint, which starts again).
#[derive(Clone, Debug, Default)]
pub struct ResumeAt {
    pub global_step: u64,
    pub nr_episodes: u64,
    pub recent_returns: Vec<f64>,
}

/// Where a run is logged and what it tracks (`#[command(flatten)]` it into an algorithm's config).
#[derive(clap::Args, Clone, Debug, Serialize, Deserialize)]
pub struct RunArgs {
    /// Project folder under `runs/`.
    #[arg(long, default_value = "placeholder")]
    pub project_name: String,
    /// Experiment folder under the project.
    #[arg(long, default_value = "placeholder")]
    pub exp_name: String,
    /// Run folder under the experiment (default: the start time in Unix seconds and a random suffix).
    #[arg(long, default_value_t = default_run_name(), hide_default_value = true)]
    pub run_name: String,
    /// Print RL-X's table of all metrics at each log step (otherwise one progress line).
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub track_console: bool,
    /// Write a TensorBoard event file into the run folder.
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub track_tb: bool,
    /// Folder that holds all runs.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
}

impl Default for RunArgs {
    fn default() -> Self {
        RunArgs {
            project_name: "placeholder".into(),
            exp_name: "placeholder".into(),
            run_name: default_run_name(),
            track_console: false,
            track_tb: false,
            runs_dir: "runs".into(),
        }
    }
}

impl RunArgs {
    /// `runs/<project-name>/<exp-name>/<run-name>`.
    pub fn run_dir(&self) -> PathBuf {
        self.runs_dir.join(&self.project_name).join(&self.exp_name).join(&self.run_name)
    }
}

/// Writes metrics to the console, `progress.csv` and TensorBoard, keyed by the global env step.
pub struct Logger {
    run_dir: PathBuf,
    track_console: bool,
    csv: CsvLog,
    tensorboard: Option<EventWriter>,
    /// Sum and count of each metric added since the last write.
    pending: BTreeMap<String, (f64, u64)>,
    recent_returns: VecDeque<f64>,
    /// `env_info/<name>` for each info name, formatted once.
    env_info_tags: Vec<String>,
    nr_episodes: u64,
    total_timesteps: u64,
    started: Instant,
    last_write: (Instant, u64),
    /// The step of the last row written by this process.
    last_row: Option<u64>,
}

impl Logger {
    /// Creates the run folder with `config.json` (`config` plus the command line), `progress.csv`,
    /// `models/` and, with `--track-tb`, the event file.
    pub fn create(run: &RunArgs, config: &impl Serialize, total_timesteps: u64) -> Result<Logger> {
        let run_dir = run.run_dir();
        let models = run_dir.join("models");
        std::fs::create_dir_all(&models)
            .with_context(|| format!("creating run folder {}", models.display()))?;
        // Claimed by creating progress.csv exclusively: of two runs started into one folder, one gets it.
        let csv = CsvLog::create(&run_dir.join("progress.csv")).map_err(|error| {
            match error.downcast_ref::<std::io::Error>().map(std::io::Error::kind) {
                Some(std::io::ErrorKind::AlreadyExists) => anyhow::anyhow!(
                    "{} already holds a run; choose another --run-name (or --resume that run)",
                    run_dir.display()
                ),
                _ => error,
            }
        })?;
        let config_json = serde_json::json!({
            "command_line": std::env::args().collect::<Vec<_>>(),
            "config": config,
        });
        let config_path = run_dir.join("config.json");
        std::fs::write(&config_path, serde_json::to_string_pretty(&config_json)? + "\n")
            .with_context(|| format!("writing {}", config_path.display()))?;
        log_line(&format!("logging to {}", run_dir.display()));
        Logger::with(run, run_dir, csv, total_timesteps, ResumeAt::default())
    }

    /// Continues the run in `run`'s folder from a checkpoint (see [`ResumeAt`]): `progress.csv` keeps its
    /// rows up to that step (the resumed run logs the later ones again), and TensorBoard gets a new event
    /// file beside the old ones that starts with a `SessionLog START` just past that step, so TensorBoard
    /// drops the old files' later steps (PyTorch's `purge_step`) and, like the CSV, shows each step once.
    pub fn resume(run: &RunArgs, total_timesteps: u64, at: ResumeAt) -> Result<Logger> {
        let run_dir = run.run_dir();
        std::fs::create_dir_all(run_dir.join("models"))
            .with_context(|| format!("creating {}", run_dir.join("models").display()))?;
        let csv = CsvLog::resume(&run_dir.join("progress.csv"), at.global_step)?;
        log_line(&format!("resuming {} at step {}", run_dir.display(), at.global_step));
        let global_step = at.global_step;
        let mut logger = Logger::with(run, run_dir, csv, total_timesteps, at)?;
        if let Some(tensorboard) = &mut logger.tensorboard {
            tensorboard.write_session_start(global_step + 1)?;
            tensorboard.flush()?;
        }
        Ok(logger)
    }

    /// [`Logger::create`] for a new run, or [`Logger::resume`] for one continued at `resumed`.
    pub fn open(
        run: &RunArgs,
        config: &impl Serialize,
        total_timesteps: u64,
        resumed: Option<ResumeAt>,
    ) -> Result<Logger> {
        match resumed {
            None => Logger::create(run, config, total_timesteps),
            Some(at) => Logger::resume(run, total_timesteps, at),
        }
    }

    /// Adds one vector step's env infos and finished episodes (see [`Logger::add_env_infos`] and
    /// [`Logger::add_episodes`]).
    pub fn add_step(&mut self, info_names: &[String], step: &crate::VecStep) {
        self.add_env_infos(info_names, &step.infos);
        self.add_episodes(&step.episodes);
    }

    /// Adds a list of named metrics (see [`Logger::add`]).
    pub fn add_all(&mut self, metrics: &[(&str, f64)]) {
        for (name, value) in metrics {
            self.add(name, *value);
        }
    }

    fn with(
        run: &RunArgs,
        run_dir: PathBuf,
        csv: CsvLog,
        total_timesteps: u64,
        at: ResumeAt,
    ) -> Result<Logger> {
        let tensorboard = if run.track_tb { Some(EventWriter::create(&run_dir)?) } else { None };
        let now = Instant::now();
        let mut recent_returns = VecDeque::with_capacity(RECENT_EPISODES);
        let keep = at.recent_returns.len().saturating_sub(RECENT_EPISODES);
        recent_returns.extend(&at.recent_returns[keep..]);
        Ok(Logger {
            run_dir,
            track_console: run.track_console,
            csv,
            tensorboard,
            pending: BTreeMap::new(),
            recent_returns,
            env_info_tags: Vec::new(),
            nr_episodes: at.nr_episodes,
            total_timesteps,
            started: now,
            last_write: (now, at.global_step),
            last_row: None,
        })
    }

    pub fn nr_episodes(&self) -> u64 {
        self.nr_episodes
    }

    pub fn run_dir(&self) -> &std::path::Path {
        &self.run_dir
    }

    /// Adds one value of a metric; the logged value is the mean of those added since the last write.
    pub fn add(&mut self, tag: &str, value: f64) {
        match self.pending.get_mut(tag) {
            Some((sum, count)) => {
                *sum += value;
                *count += 1;
            }
            None => {
                self.pending.insert(tag.to_string(), (value, 1));
            }
        }
    }

    /// Adds one vector step's env info values as `env_info/<name>`: `values` holds `names.len()` values per
    /// env copy, and every copy's values count towards the logged mean.
    pub fn add_env_infos(&mut self, names: &[String], values: &[f64]) {
        if names.is_empty() {
            return;
        }
        if self.env_info_tags.len() != names.len() {
            self.env_info_tags = names.iter().map(|n| format!("env_info/{n}")).collect();
        }
        let tags = std::mem::take(&mut self.env_info_tags);
        for copy in values.chunks_exact(names.len()) {
            for (tag, value) in tags.iter().zip(copy) {
                self.add(tag, *value);
            }
        }
        self.env_info_tags = tags;
    }

    /// Adds finished training episodes as `rollout/episode_return` and `rollout/episode_length`.
    pub fn add_episodes(&mut self, episodes: &[EpisodeEnd]) {
        for episode in episodes {
            self.add("rollout/episode_return", episode.episode_return);
            self.add("rollout/episode_length", episode.episode_length as f64);
            if self.recent_returns.len() == RECENT_EPISODES {
                self.recent_returns.pop_front();
            }
            self.recent_returns.push_back(episode.episode_return);
            self.nr_episodes += 1;
        }
    }

    /// The returns of the last 100 training episodes, oldest first (what a checkpoint keeps).
    pub fn recent_returns(&self) -> Vec<f64> {
        self.recent_returns.iter().copied().collect()
    }

    /// The step of the last row this logger wrote, if it wrote one.
    pub fn last_row(&self) -> Option<u64> {
        self.last_row
    }

    /// Mean return of the last 100 training episodes, once there is one.
    pub fn recent_return(&self) -> Option<f64> {
        (!self.recent_returns.is_empty())
            .then(|| self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64)
    }

    /// Mean return of the last `n` training episodes (at most 100), once there is one.
    pub fn mean_of_last_returns(&self, n: usize) -> Option<f64> {
        let count = n.min(self.recent_returns.len());
        (count > 0)
            .then(|| self.recent_returns.iter().rev().take(count).sum::<f64>() / count as f64)
    }

    /// Writes the metrics added since the last write, plus `steps/nr_env_steps`, `steps/nr_episodes`,
    /// `time/sps` and (once an episode has ended) `rollout/episode_return_last_100`, at env step `global_step`.
    pub fn write(&mut self, global_step: u64) -> Result<()> {
        let now = Instant::now();
        let (last_time, last_step) = self.last_write;
        let seconds = now.duration_since(last_time).as_secs_f64();
        let sps = if seconds > 0.0 {
            global_step.saturating_sub(last_step) as f64 / seconds
        } else {
            0.0
        };
        let mut metrics: BTreeMap<String, f64> = std::mem::take(&mut self.pending)
            .into_iter()
            .map(|(tag, (sum, count))| (tag, sum / count as f64))
            .collect();
        // SB3's `rollout/ep_rew_mean`: the mean over the last 100 training episodes, at every write.
        if let Some(recent) = self.recent_return() {
            metrics.insert("rollout/episode_return_last_100".into(), recent);
        }
        metrics.insert("steps/nr_env_steps".into(), global_step as f64);
        metrics.insert("steps/nr_episodes".into(), self.nr_episodes as f64);
        // One decimal: the high-update-ratio algorithms run at a few steps per second.
        metrics.insert("time/sps".into(), (sps * 10.0).round() / 10.0);

        if self.track_console {
            println!("{}", box_table(&metrics));
        } else {
            log_line(&self.progress_line(global_step, sps));
        }
        self.csv.write_row(global_step, &metrics)?;
        if let Some(tensorboard) = &mut self.tensorboard {
            tensorboard
                .write_scalars(global_step, metrics.iter().map(|(t, v)| (t.as_str(), *v)))?;
            tensorboard.flush()?;
        }
        self.last_write = (now, global_step);
        self.last_row = Some(global_step);
        Ok(())
    }

    /// `step 30000/1000000 (3.0%) | 1234 steps/s | return 123.4 (last 100) | elapsed 0:00:24 | ETA 0:13:05`.
    fn progress_line(&self, global_step: u64, sps: f64) -> String {
        let elapsed = self.started.elapsed();
        let remaining = self.total_timesteps.saturating_sub(global_step);
        // The ETA at the rate since the last row: the whole run's average would count the fast random
        // warm-up of the off-policy algorithms and promise far too early an end.
        let eta = (sps > 0.0).then(|| Duration::from_secs_f64(remaining as f64 / sps));
        let done = 100.0 * global_step as f64 / self.total_timesteps.max(1) as f64;
        let recent = match self.recent_return() {
            Some(r) => format!("return {r:.2} (last {})", self.recent_returns.len()),
            None => "return - (no episode finished yet)".into(),
        };
        format!(
            "step {global_step}/{} ({done:.1}%) | {sps:.0} steps/s | {recent} | elapsed {} | ETA {}",
            self.total_timesteps,
            console::clock(Some(elapsed)),
            console::clock(eta)
        )
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn default_run_names_of_one_second_differ() {
        let names: std::collections::HashSet<String> =
            (0..20).map(|_| super::default_run_name()).collect();
        assert_eq!(names.len(), 20, "{names:?}");
        let name = names.iter().next().unwrap();
        let (seconds, suffix) = name.split_once('-').unwrap();
        assert!(seconds.parse::<u64>().unwrap() > 1_700_000_000);
        assert!(suffix.len() == 6 && suffix.chars().all(|c| c.is_ascii_hexdigit()), "{name}");
    }
}
