//! N copies of one environment, stepped together with automatic resets.
//!
//! Copy `i` is seeded with `seed + i`. When a copy's episode ends, `step` reports the transition's true final
//! observation (for bootstrapping on truncation) and the episode's return and length, then resets that copy
//! so `observations` is always what the policy acts on next. Copies may be stepped on worker threads; each
//! copy owns its state and random generator, so results do not depend on the number of threads.

use crate::env::{Env, EnvSpec};
use crate::registry;
use crate::socket::{make_socket_envs, SocketOptions, SOCKET_ENV_ID};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

mod workers;
use workers::{Steppable, Workers};

/// The environment flags every algorithm crate takes (`#[command(flatten)]` it into the crate's config).
#[derive(clap::Args, Clone, Debug, Serialize, Deserialize)]
pub struct EnvArgs {
    /// Environment: a Gymnasium id (`Pendulum-v1`) or short name (`pendulum`); `envs list` shows them all.
    /// The default is RL-X's benchmark task, in Gymnasium's current version.
    #[arg(long, default_value = "humanoid")]
    pub env: String,
    /// Number of environment copies stepped in parallel.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub nr_envs: u64,
    /// Threads that step the copies (1: the calling thread alone). Handing copies to threads costs
    /// microseconds per vector step, and a worker polls for the next step for up to 1 ms before it sleeps,
    /// so it pays off for MuJoCo, DeepMind Control, Atari and socket envs, not for classic control.
    /// Unset: one per core (up to `--nr-envs`) for those, 1 for classic control. Results do not depend on
    /// it.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    #[serde(default)]
    pub env_threads: Option<u64>,
    /// `--env socket`: the address the env copies listen on for their clients.
    #[arg(long, default_value = "localhost")]
    #[serde(default = "default_ip")]
    pub ip: String,
    /// `--env socket`: copy i listens on this port + i (an evaluation copy on port + nr_envs).
    #[arg(long, default_value_t = 5555)]
    #[serde(default = "default_port")]
    pub port: u16,
    /// `--env socket`: after a client disconnects, wait for it to reconnect (its episode ends as truncated)
    /// instead of stopping with an error.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    #[serde(default = "default_reconnect")]
    pub reconnect: bool,
    /// `--env socket`: seconds a connected client may take for any whole message (0: no limit); past it,
    /// training stops with an error naming the port.
    #[arg(long, default_value_t = 60.0, value_parser = step_timeout_seconds, allow_negative_numbers = true)]
    #[serde(default = "default_step_timeout")]
    pub step_timeout: f64,
    /// `--env socket`: the most values a client's handshake may declare for `actionCount` and for
    /// `observationCount` (networks and buffers are sized from them).
    #[arg(long, default_value_t = crate::socket::DEFAULT_MAX_VALUES as u64, value_parser = clap::value_parser!(u64).range(1..=1 << 32), allow_negative_numbers = true)]
    #[serde(default = "default_socket_max_values")]
    pub socket_max_values: u64,
    /// `--env socket`: a shared secret every client must send as `"token"` in its handshake. Prefer the
    /// environment variable (it stays out of `ps`); never written to config.json, so give it again to
    /// `--resume`.
    #[arg(long, env = crate::socket::TOKEN_VARIABLE, hide_env_values = true)]
    #[serde(skip)]
    pub socket_token: Option<String>,
}

fn default_ip() -> String {
    "localhost".into()
}
fn default_port() -> u16 {
    5555
}
fn default_reconnect() -> bool {
    true
}
fn default_step_timeout() -> f64 {
    60.0
}
fn default_socket_max_values() -> u64 {
    crate::socket::DEFAULT_MAX_VALUES as u64
}

/// The longest `--step-timeout` taken as a limit (a year); beyond it, give 0 for none.
const MAX_STEP_TIMEOUT: f64 = 365.0 * 86400.0;

/// `--step-timeout`: 0 (no limit) or from a millisecond to a year (a read timeout is whole milliseconds
/// or more; a zero one would mean "none" to the socket).
fn step_timeout_seconds(text: &str) -> Result<f64, String> {
    match text.trim().parse::<f64>() {
        Ok(0.0) => Ok(0.0),
        Ok(seconds) if (0.001..=MAX_STEP_TIMEOUT).contains(&seconds) => Ok(seconds),
        Ok(seconds) if seconds.is_finite() && seconds > 0.0 && seconds < 0.001 => {
            Err(format!("{seconds} s is below the shortest timeout, 0.001 s (0 means no limit)"))
        }
        Ok(seconds) if seconds > MAX_STEP_TIMEOUT => {
            Err(format!("{seconds} s is over a year (0 means no limit)"))
        }
        _ => Err(format!("expected seconds >= 0 (0: no limit), got `{text}`")),
    }
}

impl EnvArgs {
    /// Every flag at its default but `--env` and `--nr-envs`: for code that makes envs without a command
    /// line (set the public fields after, e.g. `env_threads`).
    pub fn new(env: &str, nr_envs: u64) -> EnvArgs {
        use clap::{Args, FromArgMatches};
        let nr_envs = nr_envs.to_string();
        let matches = EnvArgs::augment_args(clap::Command::new("envs")).try_get_matches_from([
            "envs",
            "--env",
            env,
            "--nr-envs",
            &nr_envs,
        ]);
        match matches.and_then(|m| EnvArgs::from_arg_matches(&m)) {
            Ok(args) => args,
            // Only `nr_envs == 0` can fail here: keep the copies at least one.
            Err(_) => EnvArgs::new(env, 1),
        }
    }

    /// `--env-threads`, or where it is unset what is fast for this env: every core (at most one per copy)
    /// where a step costs far more than the microseconds of handing it to a thread, the calling thread for
    /// classic control (and for one copy).
    pub fn env_threads(&self) -> usize {
        if let Some(threads) = self.env_threads {
            return threads as usize;
        }
        let cheap = registry::lookup(&self.env).is_ok_and(|r| r.family == "classic control");
        if self.nr_envs <= 1 || cheap {
            return 1;
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        cores.min(self.nr_envs as usize)
    }

    /// Whether `--env` names the socket env (served by clients over TCP).
    pub fn is_socket(&self) -> bool {
        registry::normalized(&self.env) == SOCKET_ENV_ID
    }

    pub fn socket_options(&self) -> Result<SocketOptions> {
        // Checked again here for EnvArgs built in code (the command line's parser already checked it).
        let step_timeout = step_timeout_seconds(&self.step_timeout.to_string())
            .map_err(|e| anyhow::anyhow!("--step-timeout: {e}"))?;
        let token =
            self.socket_token.clone().or_else(|| std::env::var(crate::socket::TOKEN_VARIABLE).ok());
        if token.as_deref() == Some("") {
            bail!(
                "the socket token (--socket-token or {}) is empty",
                crate::socket::TOKEN_VARIABLE
            );
        }
        Ok(SocketOptions {
            ip: self.ip.clone(),
            port: self.port,
            reconnect: self.reconnect,
            step_timeout: (step_timeout > 0.0)
                .then(|| std::time::Duration::from_secs_f64(step_timeout)),
            max_values: self.socket_max_values as usize,
            token,
        })
    }

    /// The training env: `--nr-envs` copies of `--env`, copy i seeded with seed + i.
    pub fn make_vec(&self, seed: u64) -> Result<VecEnv> {
        if self.is_socket() {
            let envs = make_socket_envs(&self.socket_options()?, 0, self.nr_envs as usize)?;
            return VecEnv::from_envs(envs, seed, self.env_threads());
        }
        VecEnv::new(&self.env, self.nr_envs as usize, seed, self.env_threads())
    }

    /// One more copy of `--env` (for evaluation or test mode); a socket copy listens on port + `index`.
    pub fn make_one(&self, index: usize) -> Result<Box<dyn Env>> {
        if self.is_socket() {
            let mut envs = make_socket_envs(&self.socket_options()?, index, 1)?;
            return Ok(envs.remove(0));
        }
        registry::make(&self.env)
    }
}

/// An episode that ended in the last step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeEnd {
    /// Which copy it ran in.
    pub env_index: usize,
    /// Undiscounted sum of rewards.
    pub episode_return: f64,
    pub episode_length: usize,
}

/// What one vector step produced, copy `i` at `[i * dim..(i + 1) * dim]` of each flat array.
#[derive(Clone, Debug, Default)]
pub struct VecStep {
    /// Observations to act on next: after an episode's end, the first observation of the new episode.
    pub observations: Vec<f32>,
    /// The true next observation of this transition, also for copies that were reset (store this one in a
    /// replay buffer, and bootstrap from it on truncation).
    pub next_observations: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Steps that never happened ([`Env::step_interrupted`]: a socket client disconnected mid-step): the
    /// episode ends (truncated) but the transition is a placeholder that learners must not store.
    pub interrupted: Vec<bool>,
    /// `spec().info_names.len()` values per copy, from the transition's step.
    pub infos: Vec<f64>,
    /// Episodes that ended in this step, by copy index.
    pub episodes: Vec<EpisodeEnd>,
}

/// One copy, the action it steps with next and its part of the last step.
struct Copy {
    env: Box<dyn Env>,
    action: Vec<f32>,
    observation: Vec<f32>,
    next_observation: Vec<f32>,
    info: Vec<f64>,
    reward: f64,
    terminated: bool,
    truncated: bool,
    interrupted: bool,
    episode_return: f64,
    episode_length: usize,
    ended: Option<(f64, usize)>,
}

impl Steppable for Copy {
    fn step(&mut self) -> Result<()> {
        let step = self.env.step(&self.action, &mut self.next_observation, &mut self.info)?;
        self.reward = step.reward;
        self.terminated = step.terminated;
        self.truncated = step.truncated;
        self.interrupted = self.env.step_interrupted();
        self.episode_return += step.reward;
        self.episode_length += 1;
        self.ended = None;
        if self.env.reports_own_episodes() {
            self.ended = self.env.finished_episode();
        }
        if step.done() {
            if !self.env.reports_own_episodes() {
                self.ended = Some((self.episode_return, self.episode_length));
            }
            self.episode_return = 0.0;
            self.episode_length = 0;
            self.env.reset(None, &mut self.observation)?;
        } else {
            self.observation.copy_from_slice(&self.next_observation);
        }
        Ok(())
    }
}

pub struct VecEnv {
    spec: EnvSpec,
    /// The copies, and the worker threads that step them beside the calling thread.
    copies: Workers<Copy>,
    seed: u64,
    last: VecStep,
}

impl VecEnv {
    /// `nr_envs` copies of the env named `name`, stepped on `env_threads` threads.
    pub fn new(name: &str, nr_envs: usize, seed: u64, env_threads: usize) -> Result<VecEnv> {
        let envs = (0..nr_envs).map(|_| registry::make(name)).collect::<Result<Vec<_>>>()?;
        VecEnv::from_envs(envs, seed, env_threads)
    }

    /// Wraps already-made copies of one environment.
    pub fn from_envs(envs: Vec<Box<dyn Env>>, seed: u64, env_threads: usize) -> Result<VecEnv> {
        let Some(first) = envs.first() else {
            bail!("a vector env needs at least one env copy");
        };
        if env_threads == 0 {
            bail!("--env-threads must be at least 1");
        }
        let spec = first.spec().clone();
        if let Some(other) = envs.iter().find(|e| e.spec().id != spec.id) {
            bail!(
                "all copies of a vector env must be one env, got `{}` and `{}`",
                spec.id,
                other.spec().id
            );
        }
        let (obs_dim, action_dim) =
            (spec.observation_space.flat_dim(), spec.action_space.flat_dim());
        let info_dim = spec.info_names.len();
        let n = envs.len();
        let copies = envs
            .into_iter()
            .map(|env| Copy {
                env,
                action: vec![0.0; action_dim],
                observation: vec![0.0; obs_dim],
                next_observation: vec![0.0; obs_dim],
                info: vec![0.0; info_dim],
                reward: 0.0,
                terminated: false,
                truncated: false,
                interrupted: false,
                episode_return: 0.0,
                episode_length: 0,
                ended: None,
            })
            .collect::<Vec<_>>();
        // The calling thread steps copies too: one worker fewer than the threads asked.
        let copies =
            Workers::new(copies, env_threads.min(n)).context("starting env worker threads")?;
        let last = VecStep {
            observations: vec![0.0; n * obs_dim],
            next_observations: vec![0.0; n * obs_dim],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            interrupted: vec![false; n],
            infos: vec![0.0; n * info_dim],
            episodes: Vec::with_capacity(n),
        };
        Ok(VecEnv { spec, copies, seed, last })
    }

    /// The spec of one copy.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    pub fn nr_envs(&self) -> usize {
        self.copies.len()
    }

    /// Seeds the next `reset`: copy `i` gets `seed + i`.
    pub fn set_seed(&mut self, seed: u64) {
        self.seed = seed;
    }

    /// Resets every copy, copy `i` with seed `seed + i`, and returns the first observations.
    pub fn reset(&mut self) -> Result<&[f32]> {
        for i in 0..self.copies.len() {
            let copy = &mut *self.copies.copy(i);
            copy.env
                .reset(Some(self.seed + i as u64), &mut copy.observation)
                .with_context(|| format!("resetting env copy {i}"))?;
            copy.next_observation.copy_from_slice(&copy.observation);
            copy.info.fill(0.0);
            (copy.reward, copy.terminated, copy.truncated, copy.interrupted) =
                (0.0, false, false, false);
            (copy.episode_return, copy.episode_length, copy.ended) = (0.0, 0, None);
        }
        self.gather();
        Ok(&self.last.observations)
    }

    /// The observations to act on next.
    pub fn observations(&self) -> &[f32] {
        &self.last.observations
    }

    /// Steps every copy with its slice of `actions` (`nr_envs * action_space.flat_dim()` values).
    pub fn step(&mut self, actions: &[f32]) -> Result<&VecStep> {
        let action_dim = self.spec.action_space.flat_dim();
        if actions.len() != self.copies.len() * action_dim {
            bail!(
                "env `{}`: expected {} actions ({} copies x {action_dim}), got {}",
                self.spec.id,
                self.copies.len() * action_dim,
                self.copies.len(),
                actions.len()
            );
        }
        for (i, action) in actions.chunks(action_dim).enumerate() {
            self.copies.copy(i).action.copy_from_slice(action);
        }
        self.copies.step_all()?;
        self.gather();
        Ok(&self.last)
    }

    /// Copies each copy's part of the step into the flat arrays of `last`.
    fn gather(&mut self) {
        let obs_dim = self.spec.observation_space.flat_dim();
        let info_dim = self.spec.info_names.len();
        let last = &mut self.last;
        last.episodes.clear();
        for i in 0..self.copies.len() {
            let copy = &*self.copies.copy(i);
            last.observations[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(&copy.observation);
            last.next_observations[i * obs_dim..(i + 1) * obs_dim]
                .copy_from_slice(&copy.next_observation);
            last.infos[i * info_dim..(i + 1) * info_dim].copy_from_slice(&copy.info);
            last.rewards[i] = copy.reward as f32;
            last.terminated[i] = copy.terminated;
            last.truncated[i] = copy.truncated;
            last.interrupted[i] = copy.interrupted;
            if let Some((episode_return, episode_length)) = copy.ended {
                last.episodes.push(EpisodeEnd { env_index: i, episode_return, episode_length });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_threads_default_to_every_core_where_a_step_is_expensive() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        assert_eq!(
            EnvArgs::new("cartpole", 16).env_threads(),
            1,
            "classic control steps in ~100 ns"
        );
        assert_eq!(EnvArgs::new("humanoid", 1).env_threads(), 1, "one copy needs no worker");
        assert_eq!(EnvArgs::new("humanoid", 24).env_threads(), cores.min(24));
        assert_eq!(EnvArgs::new("socket", 1000).env_threads(), cores.min(1000));
        assert_eq!(EnvArgs::new("dmc/cartpole-swingup", 2).env_threads(), cores.min(2));
        let given = EnvArgs { env_threads: Some(3), ..EnvArgs::new("cartpole", 16) };
        assert_eq!(given.env_threads(), 3);
        assert_eq!(EnvArgs::new("pendulum", 0).nr_envs, 1);
    }
}
