//! `dqn`: parse the config, make the env, build the agent, then train or test.
//!
//! `cargo run --release -p dqn -- --env cartpole --total-timesteps 50000 --learning-starts 1000`

mod config;
mod dqn;
mod networks;

use anyhow::Result;
use config::{Config, Hyperparameters};
use dqn::Agent;
use envs::checkpoint::{self, NoExtras};
use envs::replay_buffer::Batch;
use envs::run::{self, ActionSpace, Every, Mode, OffPolicyEnv, Training};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

// Many short-lived tensors per update: mimalloc serves them faster than glibc's malloc.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const ALGORITHM: &str = "dqn";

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
    let sizes = (hp.buffer_size, hp.batch_size);
    let mut env = OffPolicyEnv::discrete(&config.env, config.runner.seed, ALGORITHM, sizes)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.runner.seed);
    let mut agent = make_agent(config, &env.spec, &mut rng)?;
    let resumed = env.resume(config.runner.resume.as_deref(), &mut agent, &mut rng)?;
    let mut training = Training::open(ALGORITHM, config, hp, &env.spec, resumed.as_ref())?;
    // Both are due at multiples of their frequency; made from the (resumed) step, they keep the rhythm.
    let mut update_due = Every::new(hp.update_frequency, training.global_step());
    let mut target_update_due = Every::new(hp.target_update_frequency, training.global_step());
    let mut batch = Batch::default();
    env.reset()?;
    while training.running() {
        // Acting: uniformly random actions until learning starts, then epsilon-greedy.
        let (started, learning) = (Instant::now(), training.global_step() >= hp.learning_starts);
        let epsilon = dqn::epsilon(hp, training.global_step());
        match learning {
            true => env.policy_actions = agent.act(&env.observations, epsilon, &mut rng)?,
            false => agent.random_actions(&mut env.policy_actions, &mut rng),
        }
        let Some(episodes_ended) = env.step(&mut training, started) else { break };

        // Optimizing: one gradient step every `update_frequency` env steps once learning has started,
        // and the target network copied every `target_update_frequency`.
        let global_step = training.global_step();
        let update_now = update_due.due(global_step);
        let target_now = target_update_due.due(global_step);
        if learning && env.buffer.len() >= hp.batch_size as usize && update_now {
            let started = Instant::now();
            if hp.anneal_learning_rate {
                agent.set_learning_rate(training.annealed(hp.learning_rate));
            }
            env.buffer.sample(hp.batch_size as usize, &mut rng, &mut batch);
            let metrics = agent.update(&batch)?;
            training.record_update(1, &metrics, started)?;
        }
        if learning && target_now {
            agent.update_target()?;
        }

        // Saving: the best model by the mean return of the last 100 episodes, and the latest periodically.
        if learning && episodes_ended && training.new_best() {
            training.save_best(&agent, NoExtras {})?;
        }
        if training.latest_due() {
            training.save_latest(&mut agent, &rng, Some(&env.buffer))?;
        }

        // Evaluating and logging.
        training.evaluate_if_due(env.action_space.policy(|obs| agent.act_greedy(obs)))?;
        training.log_if_due(&[
            ("steps/nr_updates", training.counters.nr_updates as f64),
            ("epsilon/epsilon", if learning { epsilon } else { 1.0 }),
            ("lr/learning_rate", agent.optimizer.learning_rate),
        ])?;
    }
    // The end of the run, or an env failure (a socket client's bad message, say): what was learned is kept.
    training.save_latest(&mut agent, &rng, Some(&env.buffer))?;
    training.finish()
}

/// Builds the agent, from `--load-model` if given (checking it fits the env).
fn make_agent(config: &Config, spec: &envs::EnvSpec, rng: &mut ChaCha8Rng) -> Result<Agent> {
    let image = match spec.observation_space {
        envs::Space::Image { channels, height, width } => Some([channels, height, width]),
        _ => None,
    };
    let observations = (spec.observation_space.flat_dim(), image, &spec.observation_indices);
    let nr_actions = ActionSpace::of(spec, ALGORITHM)?.policy_outputs();
    let agent = Agent::new(&config.hp, observations, nr_actions, rng)?;
    if let Some(dir) = &config.runner.load_model {
        checkpoint::load_model::<Hyperparameters, NoExtras>(dir, ALGORITHM, spec, &agent)?;
    }
    Ok(agent)
}

/// `--mode test`: greedy episodes of a loaded model, `Episode i - Return: x` each, then the summary.
fn test(config: &Config) -> Result<()> {
    let mut env = config.env.make_one(0)?;
    let spec = env.spec().clone();
    envs::require_action_space(&spec, envs::SpaceKind::Discrete, ALGORITHM)?;
    let actions = ActionSpace::of(&spec, ALGORITHM)?;
    let agent = make_agent(config, &spec, &mut ChaCha8Rng::seed_from_u64(config.runner.seed))?;
    let policy = actions.policy(|obs| agent.act_greedy(obs));
    run::print_test_returns(&run::evaluate(
        env.as_mut(),
        config.runner.nr_test_episodes,
        config.runner.seed,
        policy,
    )?);
    Ok(())
}
