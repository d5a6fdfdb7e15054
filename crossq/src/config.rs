//! Every flag of `crossq`: the hyperparameters (RL-X's names and defaults), the environment and the run.

use clap::Parser;
use envs::logging::RunArgs;
use envs::nn::TargetEntropy;
use envs::run::RunnerArgs;
use envs::EnvArgs;
use serde::{Deserialize, Serialize};

#[derive(Parser, Clone, Debug, Serialize, Deserialize)]
#[command(version, name = "crossq", about = "CrossQ (Bhatt et al. 2024) with RL-X's defaults")]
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
    /// Adam step size of policy, critics and temperature.
    #[arg(long, default_value_t = 1e-3, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub learning_rate: f64,
    /// Decay the learning rate linearly to 0 over the run.
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub anneal_learning_rate: bool,
    /// Adam's first-moment decay for the policy.
    #[arg(long, default_value_t = 0.5, value_parser = envs::run::flags::decay_rate, allow_negative_numbers = true)]
    pub policy_adam_b1: f64,
    /// Adam's first-moment decay for the critics.
    #[arg(long, default_value_t = 0.5, value_parser = envs::run::flags::decay_rate, allow_negative_numbers = true)]
    pub critic_adam_b1: f64,
    /// Transitions the replay buffer holds.
    #[arg(long, default_value_t = 10_000_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub buffer_size: u64,
    /// Env steps of uniformly random actions before learning starts.
    #[arg(long, default_value_t = 5000)]
    pub learning_starts: u64,
    /// Transitions per gradient step (the critics see twice as many rows: s and s' together).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(2..), allow_negative_numbers = true)]
    pub batch_size: u64,
    /// Discount factor.
    #[arg(long, default_value_t = 0.99, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub gamma: f64,
    /// Critics; targets and the policy loss take their minimum.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub ensemble_size: u64,
    /// One policy and temperature step every this many critic steps.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub policy_delay: u64,
    /// Entropy the temperature is tuned towards: `auto` is -(action dimensions).
    #[arg(long, default_value = "auto", allow_negative_numbers = true)]
    pub target_entropy: TargetEntropy,
    /// Lower clip of the policy's log standard deviation.
    #[arg(long, default_value_t = -20.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub log_std_min: f64,
    /// Upper clip of the policy's log standard deviation.
    #[arg(long, default_value_t = 2.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub log_std_max: f64,
    /// How much of its running statistics a Batch Renormalization layer keeps per training batch.
    #[arg(long, default_value_t = 0.99, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub batch_renorm_momentum: f64,
    /// Training batches a Batch Renormalization layer normalises with batch statistics alone, before it
    /// corrects them towards its running statistics.
    #[arg(long, default_value_t = 100_000)]
    pub batch_renorm_warmup_steps: u64,
    /// Units of each of the policy's two hidden layers.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub policy_nr_hidden_units: u64,
    /// Units of each of a critic's two hidden layers (CrossQ's critics are wide).
    #[arg(long, default_value_t = 2048, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub critic_nr_hidden_units: u64,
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
