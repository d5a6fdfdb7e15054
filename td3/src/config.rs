//! Every flag of `td3`: the hyperparameters (RL-X's names and defaults), the environment and the run.

use clap::Parser;
use envs::logging::RunArgs;
use envs::run::RunnerArgs;
use envs::EnvArgs;
use serde::{Deserialize, Serialize};

#[derive(Parser, Clone, Debug, Serialize, Deserialize)]
#[command(
    version,
    name = "td3",
    about = "Twin Delayed DDPG (Fujimoto et al. 2018) with RL-X's defaults"
)]
pub struct Config {
    #[command(flatten)]
    #[serde(flatten)]
    pub runner: RunnerArgs,
    #[command(flatten)]
    #[serde(flatten)]
    pub env: EnvArgs,
    #[command(flatten)]
    #[serde(flatten)]
    pub run: RunArgs,
    #[command(flatten)]
    #[serde(flatten)]
    pub hp: Hyperparameters,
    /// Write `models/latest` every this many env steps (and at the end), with `--save-model`.
    #[arg(long, default_value_t = 50_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub save_latest_frequency: u64,
    /// Also save the replay buffer with `models/latest`, so `--resume` continues with the same data.
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub save_replay_buffer: bool,
}

/// The algorithm's hyperparameters: what a saved model carries and `--load-model` reapplies.
#[derive(clap::Args, Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Hyperparameters {
    /// Env steps to train for (all copies together).
    #[arg(long, default_value_t = 1_000_000_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub total_timesteps: u64,
    /// Adam step size of policy and critics.
    #[arg(long, default_value_t = 3e-4, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub learning_rate: f64,
    /// Decay the learning rate linearly to 0 over the run.
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub anneal_learning_rate: bool,
    /// Transitions the replay buffer holds.
    #[arg(long, default_value_t = 1_000_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub buffer_size: u64,
    /// Env steps of uniformly random actions before learning starts.
    #[arg(long, default_value_t = 5000)]
    pub learning_starts: u64,
    /// Transitions per gradient step.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub batch_size: u64,
    /// Polyak factor of the target policy and critics: target = (1 - tau) target + tau online.
    #[arg(long, default_value_t = 0.005, value_parser = envs::run::flags::fraction, allow_negative_numbers = true)]
    pub tau: f64,
    /// Discount factor.
    #[arg(long, default_value_t = 0.99, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub gamma: f64,
    /// Standard deviation of the Gaussian exploration noise added to the policy's actions (in [-1, 1] units).
    #[arg(long, default_value_t = 0.1, value_parser = envs::run::flags::non_negative, allow_negative_numbers = true)]
    pub epsilon: f64,
    /// Standard deviation of the target policy smoothing noise.
    #[arg(long, default_value_t = 0.2, value_parser = envs::run::flags::non_negative, allow_negative_numbers = true)]
    pub smoothing_epsilon: f64,
    /// The smoothing noise is clipped to +-this.
    #[arg(long, default_value_t = 0.5, value_parser = envs::run::flags::non_negative, allow_negative_numbers = true)]
    pub smoothing_clip_value: f64,
    /// One policy and target update every this many critic updates.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub policy_delay: u64,
    /// Units of each of the two hidden layers of policy and critics.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub nr_hidden_units: u64,
    /// Log (console, CSV, TensorBoard) every this many env steps.
    #[arg(long, default_value_t = 3000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub logging_frequency: u64,
    /// Evaluate the deterministic policy every this many env steps (-1: never).
    #[arg(long, default_value_t = -1, value_parser = envs::run::flags::period_or_never, allow_negative_numbers = true)]
    pub evaluation_frequency: i64,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub evaluation_episodes: u64,
}
