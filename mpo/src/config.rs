//! Every flag of `mpo`: the hyperparameters (RL-X's names and defaults), the environment and the run.

use clap::Parser;
use envs::logging::RunArgs;
use envs::run::RunnerArgs;
use envs::EnvArgs;
use serde::{Deserialize, Serialize};

#[derive(Parser, Clone, Debug, Serialize, Deserialize)]
#[command(
    version,
    name = "mpo",
    about = "Maximum a Posteriori Policy Optimisation (Abdolmaleki et al. 2018) with RL-X's (Acme's) defaults"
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
    /// Adam step size of the policy and the critic.
    #[arg(long, default_value_t = 3e-4, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub agent_learning_rate: f64,
    /// Adam step size of the dual variables (temperatures and KL multipliers).
    #[arg(long, default_value_t = 1e-2, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub dual_learning_rate: f64,
    /// Decay the agent's learning rate linearly to 0 over the run.
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub anneal_agent_learning_rate: bool,
    /// Decay the dual learning rate linearly to 0 over the run.
    #[arg(long, default_value_t = false, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub anneal_dual_learning_rate: bool,
    /// n-step transitions the replay buffer holds.
    #[arg(long, default_value_t = 1_000_000, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub buffer_size: u64,
    /// Env steps of uniformly random actions before learning starts.
    #[arg(long, default_value_t = 5000)]
    pub learning_starts: u64,
    /// Transitions per update.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..), allow_negative_numbers = true)]
    pub batch_size: u64,
    /// The acting policy takes the target policy's weights every this many vector steps.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    pub actor_update_period: u64,
    /// The target networks take the online networks' weights every this many updates.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub target_network_update_period: u64,
    /// Discount factor.
    #[arg(long, default_value_t = 0.99, value_parser = envs::run::flags::unit_interval, allow_negative_numbers = true)]
    pub gamma: f64,
    /// Rewards summed into one transition before bootstrapping (n-step returns).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..))]
    pub n_steps: u64,
    /// One update every this many vector steps.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..))]
    pub optimize_every_n_steps: u64,
    /// Actions sampled from the target policy per state, for the critic's target and the E-step.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    pub action_sampling_number: u64,
    /// Each optimiser rescales its gradient to at most this global L2 norm.
    #[arg(long, default_value_t = 40.0, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub max_grad_norm: f64,
    /// KL bound of the E-step's non-parametric policy (sets the temperature eta).
    #[arg(long, default_value_t = 0.1, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub epsilon_non_parametric: f64,
    /// KL bound of the M-step on the policy's mean.
    #[arg(long, default_value_t = 0.01, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub epsilon_parametric_mu: f64,
    /// KL bound of the M-step on the policy's standard deviation.
    #[arg(long, default_value_t = 1e-6, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub epsilon_parametric_sigma: f64,
    /// KL bound of the out-of-bound action penalty's own E-step.
    #[arg(long, default_value_t = 0.001, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub epsilon_penalty: f64,
    /// Initial pre-softplus value of the temperature eta.
    #[arg(long, default_value_t = 10.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub init_log_eta: f64,
    /// Initial pre-softplus value of the mean's KL multiplier.
    #[arg(long, default_value_t = 10.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub init_log_alpha_mean: f64,
    /// Initial pre-softplus value of the standard deviation's KL multiplier.
    #[arg(long, default_value_t = 1000.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub init_log_alpha_stddev: f64,
    /// Initial pre-softplus value of the penalty's temperature.
    #[arg(long, default_value_t = 10.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub init_log_penalty_temperature: f64,
    /// The policy's standard deviation at initialisation (for a zero pre-activation).
    #[arg(long, default_value_t = 0.5, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub policy_init_scale: f64,
    /// Floor of the policy's standard deviation.
    #[arg(long, default_value_t = 1e-6, value_parser = envs::run::flags::non_negative, allow_negative_numbers = true)]
    pub policy_min_scale: f64,
    /// Clip sampled actions to [-1, 1] before they reach the env (and the critic).
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub action_clipping: bool,
    /// Map the policy's [-1, 1] to the env's action bounds.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub action_rescaling: bool,
    /// Lowest return of the critic's categorical support.
    #[arg(long, default_value_t = -1600.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub v_min: f64,
    /// Highest return of the critic's categorical support.
    #[arg(long, default_value_t = 1600.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub v_max: f64,
    /// Atoms of the critic's categorical support (evenly spaced on [v_min, v_max]).
    #[arg(long, default_value_t = 51, value_parser = clap::value_parser!(u64).range(2..))]
    pub nr_atoms: u64,
    /// Units of each of the three hidden layers of policy and critic.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..))]
    pub nr_hidden_units: u64,
    /// Added to the dual variables after the softplus, keeping them positive.
    #[arg(long, default_value_t = 1e-8, value_parser = envs::run::flags::positive, allow_negative_numbers = true)]
    pub float_epsilon: f64,
    /// Floor of the temperatures' pre-softplus values.
    #[arg(long, default_value_t = -18.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub min_log_temperature: f64,
    /// Floor of the KL multipliers' pre-softplus values.
    #[arg(long, default_value_t = -18.0, value_parser = envs::run::flags::finite, allow_negative_numbers = true)]
    pub min_log_alpha: f64,
    /// Feed the networks observations normalised by running mean and variance.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true", action = clap::ArgAction::Set)]
    pub enable_observation_normalization: bool,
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
