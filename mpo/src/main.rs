//! `mpo`: parse the config, make the env, build the agent, then train or test.
//!
//! `cargo run --release -p mpo -- --env pendulum --total-timesteps 20000 --learning-starts 1000`

mod config;
mod mpo;
mod networks;
mod replay_buffer;

use anyhow::Result;
use config::{Config, Hyperparameters};
use envs::checkpoint::{self, Checkpointed, NoExtras};
use envs::normalization::UnclippedNormalizer;
use envs::replay_buffer::{Batch, ReplayBuffer};
use envs::run::{self, ActionBounds, Mode, Training};
use envs::EnvSpec;
use mpo::Agent;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use replay_buffer::{NStepCollector, NStepReplayBuffer};
use serde::{Deserialize, Serialize};
use std::time::Instant;

// Many short-lived tensors per update: mimalloc serves them faster than glibc's malloc.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const ALGORITHM: &str = "mpo";

/// What an MPO model keeps besides its weights (in its config.json).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct ModelExtras {
    /// With `--enable-observation-normalization`: the statistics the networks' inputs were normalised with.
    observation_normalizer: Option<UnclippedNormalizer>,
}

fn main() {
    run::exit_on_error(run());
}

fn run() -> Result<()> {
    let config: Config = run::parse_config::<Config, Hyperparameters>(ALGORITHM)?;
    match config.runner.mode {
        Mode::ShowConfig => run::show_config(&config),
        Mode::Train => train(&config),
        Mode::Test => test(&config),
    }
}

fn train(config: &Config) -> Result<()> {
    let (hp, seed) = (&config.hp, config.runner.seed);
    let mut vec_env = config.env.make_vec(seed)?;
    let (spec, nr_envs) = (vec_env.spec().clone(), vec_env.nr_envs());
    envs::require_vector_observations(&spec, ALGORITHM)?;
    let bounds = ActionBounds::of(&spec, ALGORITHM)?;
    run::check_batch_fits(hp.batch_size, hp.buffer_size)?;
    let (obs_dim, action_dim) = (spec.observation_space.flat_dim(), spec.action_space.flat_dim());
    // The replay ring and its discounts, checked against this machine's memory before anything is built.
    let replay_bytes =
        ReplayBuffer::bytes_needed(hp.buffer_size as usize, obs_dim, action_dim, false)
            + 4 * hp.buffer_size;
    envs::memory::reserve(
        "the replay buffer (--buffer-size)",
        replay_bytes,
        "lower --buffer-size",
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut agent, mut normalizer) = make_agent(config, &spec, &mut rng)?;
    let mut buffer = NStepReplayBuffer::new(hp.buffer_size as usize, obs_dim, action_dim);
    let resuming = (&mut rng, &mut vec_env, seed);
    let resumed = checkpoint::resume::<NoExtras>(
        config.runner.resume.as_deref(),
        &mut agent,
        Some(&mut buffer.ring),
        resuming,
    )?;
    if let (Some(restored), Some(run_dir)) = (&resumed, &config.runner.resume) {
        if let Some(discounts) = restored.replay_columns.get("discounts") {
            buffer.restore_discounts(discounts)?;
        }
        let info: checkpoint::ModelInfo<Hyperparameters, ModelExtras> =
            checkpoint::read_info(&run_dir.join("models/latest"), ALGORITHM)?;
        normalizer = info.extras.observation_normalizer;
    }
    let mut training = Training::open(ALGORITHM, config, hp, &spec, resumed.as_ref())?;
    let mut collectors: Vec<NStepCollector> =
        (0..nr_envs).map(|_| NStepCollector::new(hp.n_steps as usize, hp.gamma, obs_dim)).collect();
    let (mut batch, mut discounts) = (Batch::default(), Vec::new());
    let mut observations = vec_env.reset()?.to_vec();
    let mut normalized_observations = observations.clone();
    let mut policy_actions = vec![0.0f32; nr_envs * action_dim];
    let mut env_actions = vec![0.0f32; nr_envs * action_dim];
    // Vector steps taken: the clock of the update, target and acting-policy periods.
    let mut iteration = training.global_step() / nr_envs as u64;
    while training.running() {
        // Acting: uniform random actions until learning starts, then samples of the acting policy on
        // observations normalised by the statistics of the batches the updates sampled so far.
        let (started, learning) = (Instant::now(), training.global_step() >= hp.learning_starts);
        normalized_observations.copy_from_slice(&observations);
        normalize(&normalizer, &mut normalized_observations);
        match learning {
            true => policy_actions = agent.act(&normalized_observations, obs_dim, &mut rng)?,
            false => run::random_actions(&mut policy_actions, &mut rng),
        }
        to_env(&policy_actions, &bounds, hp, &mut env_actions);
        let step = match vec_env.step(&env_actions) {
            Ok(step) => step,
            Err(error) => {
                training.record_env_failure(error);
                break;
            }
        };
        iteration += 1;
        // n-step transitions of raw observations (the update normalises them): each copy's collector
        // completes them, ending at the true next observation so a truncated episode bootstraps from where
        // it really ended.
        for (i, collector) in collectors.iter_mut().enumerate() {
            let (obs, action) = (
                &observations[i * obs_dim..(i + 1) * obs_dim],
                &policy_actions[i * action_dim..(i + 1) * action_dim],
            );
            if step.interrupted[i] {
                collector.end_before_interrupted_step(&mut buffer, obs);
                continue;
            }
            let next_obs = &step.next_observations[i * obs_dim..(i + 1) * obs_dim];
            collector.push(
                &mut buffer,
                (obs, action, step.rewards[i]),
                next_obs,
                step.terminated[i],
                step.terminated[i] || step.truncated[i],
            );
        }
        observations.copy_from_slice(&step.observations);
        let episodes_ended = training.record_step(step, started);

        // Optimizing: one update every `optimize_every_n_steps` vector steps once the warm-up is over; hard
        // target copies every `target_network_update_period` updates; the acting policy follows the target
        // one every `actor_update_period` vector steps.
        if learning
            && buffer.len() >= hp.batch_size as usize
            && iteration.is_multiple_of(hp.optimize_every_n_steps)
        {
            let started = Instant::now();
            let agent_rate = if hp.anneal_agent_learning_rate {
                training.annealed(hp.agent_learning_rate)
            } else {
                hp.agent_learning_rate
            };
            let dual_rate = if hp.anneal_dual_learning_rate {
                training.annealed(hp.dual_learning_rate)
            } else {
                hp.dual_learning_rate
            };
            agent.set_learning_rates(agent_rate, dual_rate);
            buffer.sample(hp.batch_size as usize, &mut rng, (&mut batch, &mut discounts));
            // As RL-X: the batch's observations and next observations update the statistics, then both
            // are normalised with them.
            if let Some(normalizer) = &mut normalizer {
                normalizer.stats.update(&batch.observations);
                normalizer.stats.update(&batch.next_observations);
            }
            normalize(&normalizer, &mut batch.observations);
            normalize(&normalizer, &mut batch.next_observations);
            let metrics = agent.update((&batch, &discounts), obs_dim, &mut rng)?;
            training.record_update(1, &metrics.named(), started)?;
            if training.counters.nr_updates.is_multiple_of(hp.target_network_update_period) {
                agent.update_targets()?;
            }
        }
        if learning && iteration.is_multiple_of(hp.actor_update_period) {
            agent.update_acting_policy()?;
        }

        // Saving: the best model by the mean return of the last 100 episodes, and the latest periodically.
        let extras = || ModelExtras { observation_normalizer: normalizer.clone() };
        if learning && episodes_ended && training.new_best() {
            training.save_best(&agent, extras())?;
        }
        if training.latest_due() {
            save_latest(&training, &mut agent, (&rng, &buffer), extras())?;
        }

        // Evaluating (the online policy's mean, as RL-X) and logging.
        let policy = |obs: &[f32], action: &mut [f32]| {
            let mut obs = obs.to_vec();
            normalize(&normalizer, &mut obs);
            to_env(&agent.act_deterministic(&obs, obs_dim)?, &bounds, hp, action);
            Ok(())
        };
        training.evaluate_if_due(policy)?;
        training.log_if_due(&[("steps/nr_updates", training.counters.nr_updates as f64)])?;
    }
    // The end of the run, or an env failure (a socket client's bad message, say): what was learned is kept.
    let extras = ModelExtras { observation_normalizer: normalizer.clone() };
    save_latest(&training, &mut agent, (&rng, &buffer), extras)?;
    training.finish()
}

/// Writes models/latest: the model with its observation statistics, Adam's moments, the counters, the
/// random state and (with `--save-replay-buffer`) the buffer with its discounts.
fn save_latest(
    training: &Training,
    agent: &mut impl Checkpointed,
    (rng, buffer): (&ChaCha8Rng, &NStepReplayBuffer),
    extras: ModelExtras,
) -> Result<()> {
    let replay = (Some(&buffer.ring), vec![("discounts", buffer.stored_discounts(), 1)]);
    training.save_latest_with(agent, rng, replay, (extras, NoExtras {}))
}

/// What the env receives for policy actions: clipped to [-1, 1] (`--action-clipping`), then mapped to the
/// env's [low, high] (`--action-rescaling`).
fn to_env(actions: &[f32], bounds: &ActionBounds, hp: &Hyperparameters, out: &mut [f32]) {
    let dim = bounds.low.len();
    for (i, (&a, o)) in actions.iter().zip(out.iter_mut()).enumerate() {
        let a = if hp.action_clipping { a.clamp(-1.0, 1.0) } else { a };
        let (lo, hi) = (bounds.low[i % dim], bounds.high[i % dim]);
        *o = if hp.action_rescaling { lo + (a + 1.0) * 0.5 * (hi - lo) } else { a };
    }
}

/// Normalises `obs` in place when there is a normaliser.
fn normalize(normalizer: &Option<UnclippedNormalizer>, obs: &mut [f32]) {
    if let Some(normalizer) = normalizer {
        normalizer.normalize(obs);
    }
}

/// Builds the agent and its observation normaliser, from `--load-model` if given (checking it fits the
/// env).
fn make_agent(
    config: &Config,
    spec: &EnvSpec,
    rng: &mut ChaCha8Rng,
) -> Result<(Agent, Option<UnclippedNormalizer>)> {
    let obs_dim = spec.observation_space.flat_dim();
    let observations = (obs_dim, &spec.observation_indices);
    let agent = Agent::new(&config.hp, observations, spec.action_space.flat_dim(), rng)?;
    let mut normalizer =
        config.hp.enable_observation_normalization.then(|| UnclippedNormalizer::new(obs_dim));
    if let Some(dir) = &config.runner.load_model {
        let info: checkpoint::ModelInfo<Hyperparameters, ModelExtras> =
            checkpoint::load_model(dir, ALGORITHM, spec, &agent)?;
        if normalizer.is_some() {
            normalizer = info.extras.observation_normalizer;
        }
    }
    Ok((agent, normalizer))
}

/// `--mode test`: deterministic episodes of a loaded model, `Episode i - Return: x` each, then the summary.
fn test(config: &Config) -> Result<()> {
    let mut env = config.env.make_one(0)?;
    let spec = env.spec().clone();
    envs::require_vector_observations(&spec, ALGORITHM)?;
    let bounds = ActionBounds::of(&spec, ALGORITHM)?;
    let (agent, normalizer) =
        make_agent(config, &spec, &mut ChaCha8Rng::seed_from_u64(config.runner.seed))?;
    let obs_dim = spec.observation_space.flat_dim();
    let policy = |obs: &[f32], action: &mut [f32]| {
        let mut obs = obs.to_vec();
        normalize(&normalizer, &mut obs);
        to_env(&agent.act_deterministic(&obs, obs_dim)?, &bounds, &config.hp, action);
        Ok(())
    };
    run::print_test_returns(&run::evaluate(
        env.as_mut(),
        config.runner.nr_test_episodes,
        config.runner.seed,
        policy,
    )?);
    Ok(())
}
