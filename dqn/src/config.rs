//! Every flag of `dqn`: the hyperparameters (RL-X's names and defaults), the environment and the run.

use clap::Parser;
use envs::logging::RunArgs;
use envs::run::RunnerArgs;
use envs::EnvArgs;
use serde::{Deserialize, Serialize};

#[derive(Parser, Clone, Debug, Serialize, Deserialize)]
#[command(version, name = "dqn", about = "Deep Q-Network (Mnih et al. 2015) with RL-X's defaults")]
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

/// The loss on the TD error `Q(s, a) - y`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum QLoss {
    /// Squared for |error| <= 1, linear beyond (Mnih et al. 2015's error clipping; SB3's).
    Huber,
    /// The squared error (RL-X's).
    Squared,
}

/// The algorithm's hyperparameters: what a saved model carries and `--load-model` reapplies.
#[derive(clap::Args, Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Hyperparameters {
    /// Env steps to train for (all copies together).
    #[arg(long, default_value_t = 1_000_000_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub total_timesteps: u64,
    /// Adam step size.
    #[arg(long, default_value_t = 3e-4, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub learning_rate: f64,
    /// Decay the learning rate linearly to 0 over the run.
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub anneal_learning_rate: bool,
    /// Transitions the replay buffer holds.
    #[arg(long, default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub buffer_size: u64,
    /// Env steps of uniformly random actions before learning starts.
    #[arg(long, default_value_t = 20_000)]
    pub learning_starts: u64,
    /// Transitions per gradient step.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub batch_size: u64,
    /// Discount factor.
    #[arg(long, default_value_t = 0.99, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub gamma: f64,
    /// Exploration rate when learning starts.
    #[arg(long, default_value_t = 1.0, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub epsilon_start: f64,
    /// Exploration rate after the decay.
    #[arg(long, default_value_t = 0.01, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub epsilon_end: f64,
    /// Env steps (after learning starts) over which epsilon decays linearly from start to end.
    #[arg(long, default_value_t = 250_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub epsilon_decay_steps: u64,
    /// One gradient step every this many env steps.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub update_frequency: u64,
    /// Copy the Q network into the target network every this many env steps.
    #[arg(long, default_value_t = 8000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub target_update_frequency: u64,
    /// Units of the hidden layers (two for vector observations).
    #[arg(long, default_value_t = 512, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub nr_hidden_units: u64,
    /// Double DQN (van Hasselt et al. 2016): the target's action is the online network's argmax, its value
    /// the target network's (RL-X keeps this as a separate algorithm, `ddqn`).
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub double_q: bool,
    /// The loss on the TD error (not an RL-X key: RL-X squares it).
    #[arg(long, value_enum, default_value_t = QLoss::Huber)]
    pub q_loss: QLoss,
    /// Log (console, CSV, TensorBoard) every this many env steps.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub logging_frequency: u64,
    /// Evaluate the greedy policy every this many env steps (-1: never).
    #[arg(long, default_value_t = -1, value_parser = envs::run::flags::period_or_never, allow_negative_numbers = true)]
    pub evaluation_frequency: i64,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub evaluation_episodes: u64,
}
