//! `crossq`: parse the config, make the env, build the agent, then train or test.
//!
//! `cargo run --release -p crossq -- --env pendulum --total-timesteps 20000 --learning-starts 1000`

mod config;
mod crossq;
mod networks;

use anyhow::Result;
use config::{Config, Hyperparameters};
use crossq::Agent;
use envs::checkpoint::{self, NoExtras};
use envs::replay_buffer::Batch;
use envs::run::{self, ActionBounds, Mode, OffPolicyEnv, Training};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

// Many short-lived tensors per update: mimalloc serves them faster than glibc's malloc.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const ALGORITHM: &str = "crossq";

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
    let hp = &config.hp;
    let mut env = OffPolicyEnv::new(
        &config.env,
        config.runner.seed,
        ALGORITHM,
        (hp.buffer_size, hp.batch_size),
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.runner.seed);
    let mut agent = make_agent(config, &env.spec, &mut rng)?;
    let resumed = env.resume(config.runner.resume.as_deref(), &mut agent, &mut rng)?;
    let mut training = Training::open(ALGORITHM, config, hp, &env.spec, resumed.as_ref())?;
    let mut batch = Batch::default();
    env.reset()?;
    while training.running() {
        // Acting: uniform random actions until learning starts, then samples of the policy.
        let (started, learning) = (Instant::now(), training.global_step() >= hp.learning_starts);
        match learning {
            true => env.policy_actions = agent.act(&env.observations, &mut rng)?,
            false => run::random_actions(&mut env.policy_actions, &mut rng),
        }
        let Some(episodes_ended) = env.step(&mut training, started) else { break };

        // Optimizing: a critic step per vector step once the warm-up is over; every `policy_delay`-th one
        // also steps the policy and the temperature. Counting critic steps (saved with the run) keeps the
        // rhythm across `--resume`.
        if learning && env.buffer.len() >= hp.batch_size as usize {
            let started = Instant::now();
            if hp.anneal_learning_rate {
                agent.set_learning_rate(training.annealed(hp.learning_rate));
            }
            let delayed_step = (training.counters.nr_updates + 1) % hp.policy_delay == 0;
            env.buffer.sample(hp.batch_size as usize, &mut rng, &mut batch);
            training.record_update(1, &agent.update(&batch, delayed_step, &mut rng)?, started)?;
        }

        // Saving: the best model by the mean return of the last 100 episodes, and the latest periodically.
        if learning && episodes_ended && training.new_best() {
            training.save_best(&agent, NoExtras {})?;
        }
        if training.latest_due() {
            training.save_latest(&mut agent, &rng, Some(&env.buffer))?;
        }

        // Evaluating and logging.
        training.evaluate_if_due(env.action_space.policy(|obs| agent.act_deterministic(obs)))?;
        let critic_updates = training.counters.nr_updates;
        let learning_rate = agent.policy_optimizer.learning_rate;
        training.log_if_due(&[
            ("steps/nr_critic_updates", critic_updates as f64),
            ("steps/nr_policy_updates", (critic_updates / hp.policy_delay) as f64),
            ("lr/learning_rate", learning_rate),
        ])?;
    }
    // The end of the run, or an env failure (a socket client's bad message, say): what was learned is kept.
    training.save_latest(&mut agent, &rng, Some(&env.buffer))?;
    training.finish()
}

/// Builds the agent, from `--load-model` if given (checking it fits the env).
fn make_agent(config: &Config, spec: &envs::EnvSpec, rng: &mut ChaCha8Rng) -> Result<Agent> {
    let observations = (spec.observation_space.flat_dim(), &spec.observation_indices);
    let agent = Agent::new(&config.hp, observations, spec.action_space.flat_dim(), rng)?;
    if let Some(dir) = &config.runner.load_model {
        checkpoint::load_model::<Hyperparameters, NoExtras>(dir, ALGORITHM, spec, &agent)?;
    }
    Ok(agent)
}

/// `--mode test`: deterministic episodes of a loaded model, `Episode i - Return: x` each, then the summary.
fn test(config: &Config) -> Result<()> {
    let mut env = config.env.make_one(0)?;
    let spec = env.spec().clone();
    envs::require_vector_observations(&spec, ALGORITHM)?;
    let bounds = ActionBounds::of(&spec, ALGORITHM)?;
    let agent = make_agent(config, &spec, &mut ChaCha8Rng::seed_from_u64(config.runner.seed))?;
    let policy = bounds.policy(|obs| agent.act_deterministic(obs));
    run::print_test_returns(&run::evaluate(
        env.as_mut(),
        config.runner.nr_test_episodes,
        config.runner.seed,
        policy,
    )?);
    Ok(())
}
