//! `sac`: parse the config, make the env, build the agent, then train or test.
//!
//! `cargo run --release -p sac -- --env pendulum --total-timesteps 20000 --learning-starts 1000`

mod config;
mod networks;
mod sac;

use anyhow::{bail, Context, Result};
use config::{Config, Hyperparameters};
use envs::checkpoint::{self, Counters, Latest, ModelInfo, NoExtras};
use envs::logging::{log_line, Logger};
use envs::replay_buffer::{Batch, ReplayBuffer};
use envs::run::{self, ActionBounds, Every, Mode};
use envs::EnvSpec;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sac::Agent;
use std::time::Instant;

// Many short-lived tensors per update: mimalloc serves them faster than glibc's malloc.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const ALGORITHM: &str = "sac";

fn main() {
    run::exit_on_error(run());
}

fn run() -> Result<()> {
    let config: Config = run::parse_config::<Config, Hyperparameters>(ALGORITHM)?;
    match config.mode {
        Mode::ShowConfig => run::show_config(&config),
        Mode::Train => train(&config),
        Mode::Test => test(&config),
    }
}

fn train(config: &Config) -> Result<()> {
    let hp = &config.hp;
    let mut vec_env = config.env.make_vec(config.seed)?;
    let spec = vec_env.spec().clone();
    envs::require_vector_observations(&spec, ALGORITHM)?;
    let bounds = ActionBounds::of(&spec, ALGORITHM)?;
    let (obs_dim, action_dim, nr_envs) = (spec.observation_space.flat_dim(), spec.action_space.flat_dim(), vec_env.nr_envs());
    if hp.batch_size == 0 || hp.buffer_size < hp.batch_size {
        bail!("--buffer-size ({}) must hold at least one batch (--batch-size {})", hp.buffer_size, hp.batch_size);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut agent = make_agent(config, &spec, &mut rng)?;
    let mut buffer = ReplayBuffer::new(hp.buffer_size as usize, obs_dim, action_dim);
    let mut batch = Batch::default();

    // A resumed run continues from models/latest: weights, moments, counters, random state (and buffer).
    let mut counters = Counters { global_step: 0, nr_updates: 0, nr_episodes: 0, best_recent_return: f64::NEG_INFINITY };
    if let Some(run_dir) = &config.resume {
        let latest = run_dir.join("models/latest");
        let vars = agent.checkpoint_vars();
        let restored = checkpoint::load_latest::<NoExtras>(&latest, &vars, &mut agent.optimizers(), Some(&mut buffer))?;
        counters = restored.state.counters();
        rng = restored.state.rng()?;
        // The copies' episodes cannot be restored: they start afresh, seeded past the original seeds.
        vec_env.set_seed(config.seed + counters.global_step);
        log_line(&format!(
            "resumed from {} at step {} ({} updates; replay buffer {}; {} total steps)",
            latest.display(),
            counters.global_step,
            counters.nr_updates,
            match restored.state.replay_buffer_next {
                Some(_) => format!("restored with {} transitions", buffer.len()),
                None => "empty: it refills before updates resume".into(),
            },
            hp.total_timesteps
        ));
    }
    let resumed = config.resume.as_ref().map(|_| (counters.global_step, counters.nr_episodes));
    let mut logger = Logger::open(&config.run, config, hp.total_timesteps, resumed)?;
    let models = logger.run_dir().join("models");
    // Evaluation runs on its own copy (for `--env socket`, one more client on port + nr_envs).
    let mut eval_env = match hp.evaluation_frequency > 0 {
        true => Some(config.env.make_one(nr_envs)?),
        false => None,
    };
    let (mut should_log, mut should_save_latest, mut should_evaluate) = (
        Every::new(hp.logging_frequency, counters.global_step),
        Every::new(config.save_latest_frequency, counters.global_step),
        Every::or_never(hp.evaluation_frequency, counters.global_step),
    );
    let mut observations = vec_env.reset()?.to_vec();
    let mut policy_actions = vec![0.0f32; nr_envs * action_dim];
    let mut env_actions = vec![0.0f32; nr_envs * action_dim];
    let (mut acting_time, mut optimizing_time) = (0.0, 0.0);

    let mut env_failure = None;
    while counters.global_step < hp.total_timesteps {
        // Acting: uniform random actions until learning starts, then samples of the policy.
        let started = Instant::now();
        let learning = counters.global_step >= hp.learning_starts;
        match learning {
            true => policy_actions = agent.act(&observations, &mut rng)?,
            false => run::random_actions(&mut policy_actions, &mut rng),
        }
        bounds.rescale(&policy_actions, &mut env_actions);
        let step = match vec_env.step(&env_actions) {
            Ok(step) => step,
            Err(error) => {
                env_failure = Some(error);
                break;
            }
        };
        counters.global_step += nr_envs as u64;
        buffer.push_vector_step(&observations, &policy_actions, step);
        logger.add_step(&spec.info_names, step);
        let episodes_ended = !step.episodes.is_empty();
        observations.copy_from_slice(&step.observations);
        acting_time += started.elapsed().as_secs_f64();

        // Optimizing: one update per vector step once the warm-up is over (and the buffer holds a batch).
        if learning && buffer.len() >= hp.batch_size as usize {
            let started = Instant::now();
            if hp.anneal_learning_rate {
                agent.set_learning_rate(hp.learning_rate * (1.0 - counters.global_step as f64 / hp.total_timesteps as f64));
            }
            buffer.sample(hp.batch_size as usize, &mut rng, &mut batch);
            let metrics = agent.update(&batch, &mut rng)?;
            counters.nr_updates += 1;
            run::check_losses(&metrics, counters.global_step, &models)?;
            logger.add_all(&metrics);
            optimizing_time += started.elapsed().as_secs_f64();
        }

        // Saving: the best model by the mean return of the last 100 episodes, and the latest periodically.
        counters.nr_episodes = logger.nr_episodes();
        if config.save_model && learning && episodes_ended {
            if let Some(recent) = logger.recent_return().filter(|&r| r > counters.best_recent_return) {
                counters.best_recent_return = recent;
                let info = model_info(&spec, hp, counters.global_step);
                checkpoint::save_model(&models.join("best"), &agent.checkpoint_vars(), &info, counters.global_step)?;
            }
        }
        if config.save_model && should_save_latest.due(counters.global_step) && counters.global_step < hp.total_timesteps {
            save_latest(config, &spec, &mut agent, counters, &rng, &buffer)?;
        }

        // Evaluating and logging.
        if let (true, Some(eval_env)) = (should_evaluate.due(counters.global_step), eval_env.as_mut()) {
            let started = Instant::now();
            let returns = run::evaluate(eval_env.as_mut(), hp.evaluation_episodes, config.seed + 1_000_000, |obs, action| {
                Ok(bounds.rescale(&agent.act_deterministic(obs)?, action))
            })?;
            logger.add("eval/episode_return", run::mean(&returns));
            logger.add("time/evaluating_time", started.elapsed().as_secs_f64());
        }
        if should_log.due(counters.global_step) || counters.global_step >= hp.total_timesteps {
            logger.add("steps/nr_updates", counters.nr_updates as f64);
            logger.add("time/acting_time", acting_time);
            logger.add("time/optimizing_time", optimizing_time);
            logger.add("lr/learning_rate", agent.policy_optimizer.learning_rate);
            logger.write(counters.global_step)?;
            (acting_time, optimizing_time) = (0.0, 0.0);
        }
    }
    // The end of the run, or an env failure (a socket client's bad message, say): what was learned is kept.
    if config.save_model {
        save_latest(config, &spec, &mut agent, counters, &rng, &buffer)?;
    }
    if let Some(error) = env_failure {
        return Err(run::stopped_by_env(error, counters.global_step, logger.run_dir(), config.save_model));
    }
    log_line(&format!("done: {} steps, {} updates; run folder {}", counters.global_step, counters.nr_updates, logger.run_dir().display()));
    Ok(())
}

/// What a saved model says about itself.
fn model_info(spec: &EnvSpec, hp: &Hyperparameters, global_step: u64) -> ModelInfo<Hyperparameters> {
    ModelInfo {
        algorithm: ALGORITHM.into(),
        env_id: spec.id.clone(),
        obs_dim: spec.observation_space.flat_dim(),
        action_dim: spec.action_space.flat_dim(),
        global_step,
        hyperparameters: hp.clone(),
        extras: NoExtras {},
    }
}

/// Writes models/latest: the model, Adam's moments, the counters, the random state and (with
/// `--save-replay-buffer`) the buffer.
fn save_latest(config: &Config, spec: &EnvSpec, agent: &mut Agent, counters: Counters, rng: &ChaCha8Rng, buffer: &ReplayBuffer) -> Result<()> {
    let vars = agent.checkpoint_vars();
    let info = model_info(spec, &config.hp, counters.global_step);
    let optimizers = agent.optimizers().map(|(name, optimizer)| (name, &*optimizer));
    let latest = Latest {
        vars: &vars,
        optimizers: &optimizers,
        info: &info,
        counters,
        rng,
        replay_buffer: config.save_replay_buffer.then_some(buffer),
        replay_columns: Vec::new(),
        extras: NoExtras {},
    };
    let dir = config.run.run_dir().join("models/latest");
    checkpoint::save_latest(&dir, &latest)
}

/// Builds the agent, from `--load-model` if given (checking it fits the env).
fn make_agent(config: &Config, spec: &EnvSpec, rng: &mut ChaCha8Rng) -> Result<Agent> {
    let (obs_dim, action_dim) = (spec.observation_space.flat_dim(), spec.action_space.flat_dim());
    let agent = Agent::new(&config.hp, obs_dim, action_dim, rng)?;
    if let Some(dir) = &config.load_model {
        let info: ModelInfo<Hyperparameters> = checkpoint::read_info(dir, ALGORITHM)?;
        info.check_fits(dir, &spec.id, obs_dim, action_dim)?;
        checkpoint::load_weights(dir, &agent.checkpoint_vars())?;
        log_line(&format!("loaded model {} (trained on {} for {} steps)", dir.display(), info.env_id, info.global_step));
    }
    Ok(agent)
}

/// `--mode test`: deterministic episodes of a loaded model, `Episode i - Return: x` each, then the summary.
fn test(config: &Config) -> Result<()> {
    let mut env = config.env.make_one(0)?;
    let spec = env.spec().clone();
    envs::require_vector_observations(&spec, ALGORITHM)?;
    let bounds = ActionBounds::of(&spec, ALGORITHM)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let dir = config.load_model.as_deref().unwrap_or(std::path::Path::new("?"));
    let agent = make_agent(config, &spec, &mut rng).with_context(|| format!("loading {}", dir.display()))?;
    let returns = run::evaluate(env.as_mut(), config.nr_test_episodes, config.seed, |obs, action| {
        Ok(bounds.rescale(&agent.act_deterministic(obs)?, action))
    })?;
    run::print_test_returns(&returns);
    Ok(())
}
