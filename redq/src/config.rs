//! Every flag of `redq`: the hyperparameters (RL-X's names and defaults), the environment and the run.

use clap::{Parser, ValueEnum};
use envs::logging::RunArgs;
use envs::nn::TargetEntropy;
use envs::run::RunnerArgs;
use envs::EnvArgs;
use serde::{Deserialize, Serialize};

#[derive(Parser, Clone, Debug, Serialize, Deserialize)]
#[command(
    version,
    name = "redq",
    about = "Randomized Ensembled Double Q-learning (Chen et al. 2021) with RL-X's defaults"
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
    /// Adam step size of policy, critics and temperature.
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
    /// Polyak factor of the target critics: target = (1 - tau) target + tau critic.
    #[arg(long, default_value_t = 0.005, value_parser = envs::run::flags::fraction, allow_negative_numbers = true)]
    pub tau: f64,
    /// Discount factor.
    #[arg(long, default_value_t = 0.99, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub gamma: f64,
    /// Entropy the temperature is tuned towards: `auto` is -(action dimensions).
    #[arg(long, default_value = "auto", allow_negative_numbers = true)]
    pub target_entropy: TargetEntropy,
    /// Lower clip of the policy's log standard deviation.
    #[arg(long, default_value_t = -20.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub log_std_min: f64,
    /// Upper clip of the policy's log standard deviation.
    #[arg(long, default_value_t = 2.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub log_std_max: f64,
    /// Critics in the ensemble.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub ensemble_size: u64,
    /// Target critics drawn at random (without replacement) for each target's minimum.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..))]
    pub in_target_minimization_size: u64,
    /// Critic updates per vector step, each on a fresh batch (the update-to-data ratio).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    pub q_update_steps: u64,
    /// How the policy loss combines the critics: `min` (RL-X's implementation, the default) or `mean` (the REDQ paper).
    #[arg(long, value_enum, default_value_t = PolicyQ::Min)]
    pub policy_q: PolicyQ,
    /// Units of each of the two hidden layers of policy and critics.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub nr_hidden_units: u64,
    /// Log (console, CSV, TensorBoard) every this many env steps.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub logging_frequency: u64,
    /// Evaluate the deterministic policy every this many env steps (-1: never).
    #[arg(long, default_value_t = -1, value_parser = envs::run::flags::period_or_never, allow_negative_numbers = true)]
    pub evaluation_frequency: i64,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub evaluation_episodes: u64,
}

/// The critics' value the policy maximises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyQ {
    Mean,
    Min,
}
