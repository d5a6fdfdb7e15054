//! `tqc`: parse the config, make the env, build the agent, then train or test.
//!
//! `cargo run --release -p tqc -- --env pendulum --total-timesteps 20000 --learning-starts 1000`

mod checkpoint;
mod config;
mod ensemble_mlp;
mod fused_linear;
mod networks;
mod optimizer;
mod quantile_loss;
mod replay_buffer;
mod tqc;

use anyhow::{bail, Context, Result};
use clap::parser::ValueSource;
use clap::{CommandFactory, FromArgMatches};
use config::{Config, Mode};
use envs::logging::{log_line, Logger};
use envs::{Space, SpaceKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use replay_buffer::{Batch, ReplayBuffer};
use std::time::Instant;
use tqc::Agent;

// Many short-lived tensors per update: mimalloc serves them faster than glibc's malloc.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    if let Err(error) = run() {
        eprintln!("error: {error:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let matches = Config::command().get_matches();
    let mut config = Config::from_arg_matches(&matches)?;
    // Set before candle's first matmul: unset, candle re-reads /proc/cpuinfo on every matmul (10x slower).
    std::env::set_var("RAYON_NUM_THREADS", config.threads.to_string());
    std::env::set_var("CANDLE_NUM_THREADS", config.threads.to_string());
    if let Some(dir) = &config.load_model {
        let saved = checkpoint::read_info(dir)?;
        config.hp =
            checkpoint::merge_hyperparameters(&saved.hyperparameters, &config.hp, &matches)?;
        // Without --env, a model is tested on the env it was trained on.
        if config.mode == Mode::Test
            && matches.value_source("env") != Some(ValueSource::CommandLine)
        {
            config.env.env = saved.env_id;
        }
    }
    if let Some(run_dir) = config.resume.clone() {
        config = resumed_config(&run_dir, &config, &matches)?;
    }
    match config.mode {
        Mode::ShowConfig => {
            println!("{}", serde_json::to_string_pretty(&config)?);
            Ok(())
        }
        Mode::Train => train(&config),
        Mode::Test => {
            // Saving is on by default for training; in test mode only an explicit --save-model is a mistake.
            let save_model_given =
                matches.value_source("save_model") == Some(ValueSource::CommandLine);
            test(&config, save_model_given)
        }
    }
}

/// The configuration of the run in `run_dir`, with hyperparameters given on this command line applied on
/// top (so `--total-timesteps` can extend a run), logging back into that same folder.
fn resumed_config(
    run_dir: &std::path::Path,
    current: &Config,
    matches: &clap::ArgMatches,
) -> Result<Config> {
    let path = run_dir.join("config.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} is not a run folder (no config.json)", run_dir.display()))?;
    let saved: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
    let mut config: Config = serde_json::from_value(saved["config"].clone())
        .with_context(|| format!("reading {}", path.display()))?;
    config.hp = checkpoint::merge_hyperparameters(&config.hp, &current.hp, matches)?;
    let names: Vec<String> = run_dir.iter().map(|c| c.to_string_lossy().into_owned()).collect();
    let [.., project, exp, run] = names.as_slice() else {
        bail!("{} is not of the form <runs>/<project>/<experiment>/<run>", run_dir.display());
    };
    config.run.runs_dir = run_dir
        .parent()
        .and_then(|p| p.parent())
        .and_then(|p| p.parent())
        .unwrap_or(std::path::Path::new("."))
        .to_path_buf();
    (config.run.project_name, config.run.exp_name, config.run.run_name) =
        (project.clone(), exp.clone(), run.clone());
    config.resume = Some(run_dir.to_path_buf());
    config.mode = Mode::Train;
    Ok(config)
}

/// The env's action space as (low, high) per dimension; the policy acts in [-1, 1] and is rescaled.
fn action_bounds(space: &Space, env_id: &str) -> Result<(Vec<f32>, Vec<f32>)> {
    match space {
        Space::Box { low, high, .. } if low.iter().chain(high).all(|b| b.is_finite()) => Ok((low.clone(), high.clone())),
        _ => bail!("env `{env_id}` has an unbounded action space ({space}); tqc needs finite bounds to rescale to"),
    }
}

/// Maps policy actions in [-1, 1] to the env's [low, high].
fn rescale(actions: &[f32], (low, high): &(Vec<f32>, Vec<f32>), out: &mut [f32]) {
    let dim = low.len();
    for (i, (a, o)) in actions.iter().zip(out.iter_mut()).enumerate() {
        let (lo, hi) = (low[i % dim], high[i % dim]);
        *o = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
    }
}

/// Builds the agent, from `--load-model` if given (checking it fits the env).
fn make_agent(
    config: &Config,
    env_id: &str,
    obs_dim: usize,
    action_dim: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Agent> {
    let agent = Agent::new(&config.hp, obs_dim, action_dim, rng)?;
    if let Some(dir) = &config.load_model {
        let info = checkpoint::read_info(dir)?;
        if (info.obs_dim, info.action_dim) != (obs_dim, action_dim) {
            bail!(
                "the model in {} was trained on `{}` ({} observations, {} actions); `{env_id}` has {obs_dim} and {action_dim}",
                dir.display(),
                info.env_id,
                info.obs_dim,
                info.action_dim
            );
        }
        checkpoint::load_weights(dir, &agent)?;
        log_line(&format!(
            "loaded model {} (trained on {} for {} steps)",
            dir.display(),
            info.env_id,
            info.global_step
        ));
    }
    Ok(agent)
}

fn train(config: &Config) -> Result<()> {
    let hp = &config.hp;
    let mut vec_env = config.env.make_vec(config.seed)?;
    let spec = vec_env.spec().clone();
    envs::require_vector_observations(&spec, "tqc")?;
    envs::require_action_space(&spec, SpaceKind::Continuous, "tqc")?;
    let bounds = action_bounds(&spec.action_space, &spec.id)?;
    let (obs_dim, action_dim, nr_envs) =
        (spec.observation_space.flat_dim(), spec.action_space.flat_dim(), vec_env.nr_envs());
    if hp.batch_size == 0 || hp.buffer_size < hp.batch_size {
        bail!(
            "--buffer-size ({}) must hold at least one batch (--batch-size {})",
            hp.buffer_size,
            hp.batch_size
        );
    }

    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut agent = make_agent(config, &spec.id, obs_dim, action_dim, &mut rng)?;
    let mut buffer = ReplayBuffer::new(hp.buffer_size as usize, obs_dim, action_dim);
    let mut batch = Batch::default();
    let (mut logger, resumed) = match &config.resume {
        None => (Logger::create(&config.run, config, hp.total_timesteps)?, None),
        Some(run_dir) => {
            let state = resume(run_dir, config, &mut agent, &mut buffer)?;
            let logger = Logger::resume(
                &config.run,
                hp.total_timesteps,
                state.global_step,
                state.nr_episodes,
            )?;
            (logger, Some(state))
        }
    };
    let (mut global_step, mut nr_updates, mut best_recent_return) = match &resumed {
        None => (0, 0, f64::NEG_INFINITY),
        Some(state) => {
            rng = state.rng()?;
            // The copies' episodes cannot be restored: they start afresh, seeded past the original seeds.
            vec_env.set_seed(config.seed + state.global_step);
            (state.global_step, state.nr_updates, state.best_recent_return)
        }
    };
    let models = logger.run_dir().join("models");
    // Evaluation runs on its own copy (for `--env socket`, one more client on port + nr_envs).
    let mut eval_env = match hp.evaluation_frequency > 0 {
        true => Some(config.env.make_one(nr_envs)?),
        false => None,
    };

    let mut observations = vec_env.reset()?.to_vec();
    let mut policy_actions = vec![0.0f32; nr_envs * action_dim];
    let mut env_actions = vec![0.0f32; nr_envs * action_dim];
    let next_multiple = |frequency: u64| (global_step / frequency.max(1) + 1) * frequency.max(1);
    let mut next_log = next_multiple(hp.logging_frequency);
    let mut next_latest = next_multiple(config.save_latest_frequency);
    let mut next_eval =
        u64::try_from(hp.evaluation_frequency).map(next_multiple).unwrap_or(u64::MAX);
    let (mut acting_time, mut optimizing_time) = (0.0, 0.0);

    // What a saved model says about itself.
    let info = |global_step| checkpoint::ModelInfo {
        env_id: spec.id.clone(),
        obs_dim,
        action_dim,
        global_step,
        hyperparameters: hp.clone(),
    };

    while global_step < hp.total_timesteps {
        // Act: uniform random actions until learning starts, then samples of the policy.
        let started = Instant::now();
        let learning = global_step >= hp.learning_starts;
        if learning {
            policy_actions = agent.act(&observations, obs_dim, &mut rng)?;
        } else {
            policy_actions.iter_mut().for_each(|a| *a = rng.random_range(-1.0..=1.0));
        }
        rescale(&policy_actions, &bounds, &mut env_actions);
        let step = match vec_env.step(&env_actions) {
            Ok(step) => step,
            // An env failure (a socket client's bad message, say) must not cost what was learned.
            Err(error) if config.save_model => {
                let counters = checkpoint::Counters {
                    global_step,
                    nr_updates,
                    nr_episodes: logger.nr_episodes(),
                    best_recent_return,
                };
                let saved_buffer = config.save_replay_buffer.then_some(&buffer);
                checkpoint::save_latest_state(
                    &models.join("latest"),
                    &mut agent,
                    &info(global_step),
                    &counters,
                    &rng,
                    saved_buffer,
                )?;
                return Err(error.context(format!(
                    "training stopped at step {global_step}; models/latest holds it: `--resume {}` continues",
                    logger.run_dir().display()
                )));
            }
            Err(error) => return Err(error),
        };
        global_step += nr_envs as u64;

        // Store: the true next observation, so a truncated episode bootstraps from where it really ended.
        for i in 0..nr_envs {
            buffer.push(
                &observations[i * obs_dim..(i + 1) * obs_dim],
                &policy_actions[i * action_dim..(i + 1) * action_dim],
                step.rewards[i],
                &step.final_observations[i * obs_dim..(i + 1) * obs_dim],
                step.terminated[i],
            );
        }
        logger.add_env_infos(&spec.info_names, &step.infos);
        logger.add_episodes(&step.episodes);
        let episodes_ended = !step.episodes.is_empty();
        observations.copy_from_slice(&step.observations);
        acting_time += started.elapsed().as_secs_f64();

        // Learn: one update per vector step once the warm-up is over (and the buffer holds a batch).
        if learning && buffer.len() >= hp.batch_size as usize {
            let started = Instant::now();
            if hp.anneal_learning_rate {
                agent.set_learning_rate(
                    hp.learning_rate * (1.0 - global_step as f64 / hp.total_timesteps as f64),
                );
            }
            buffer.sample(hp.batch_size as usize, &mut rng, &mut batch);
            let metrics = agent.update(&batch, obs_dim, &mut rng)?;
            nr_updates += 1;
            for (name, value) in [
                ("loss/q_loss", metrics.q_loss),
                ("loss/policy_loss", metrics.policy_loss),
                ("loss/entropy_loss", metrics.entropy_loss),
            ] {
                if !value.is_finite() {
                    bail!("{name} is {value} at step {global_step}: training diverged; the last saved models stay in {}", models.display());
                }
                logger.add(name, value);
            }
            logger.add("entropy/entropy", metrics.entropy);
            logger.add("entropy/alpha", metrics.alpha);
            logger.add("q_value/q_value", metrics.q_value);
            logger.add("gradients/policy_grad_norm", metrics.policy_grad_norm);
            logger.add("gradients/critic_grad_norm", metrics.critic_grad_norm);
            logger.add("gradients/entropy_grad_norm", metrics.entropy_grad_norm);
            optimizing_time += started.elapsed().as_secs_f64();
        }

        // Save: the best model by the mean return of the last 100 episodes, and the latest periodically.
        if config.save_model && learning && episodes_ended {
            if let Some(recent) = logger.recent_return() {
                if recent > best_recent_return {
                    best_recent_return = recent;
                    checkpoint::save(&models.join("best"), &agent, &info(global_step))?;
                }
            }
        }
        if config.save_model && (global_step >= next_latest || global_step >= hp.total_timesteps) {
            let counters = checkpoint::Counters {
                global_step,
                nr_updates,
                nr_episodes: logger.nr_episodes(),
                best_recent_return,
            };
            let saved_buffer = config.save_replay_buffer.then_some(&buffer);
            checkpoint::save_latest_state(
                &models.join("latest"),
                &mut agent,
                &info(global_step),
                &counters,
                &rng,
                saved_buffer,
            )?;
            next_latest += config.save_latest_frequency;
        }

        // Evaluate and log.
        if let (true, Some(eval_env)) = (global_step >= next_eval, eval_env.as_mut()) {
            let started = Instant::now();
            let returns = evaluate(
                &agent,
                eval_env.as_mut(),
                hp.evaluation_episodes,
                config.seed + 1_000_000,
            )?;
            logger.add("eval/episode_return", mean(&returns));
            logger.add("time/evaluating_time", started.elapsed().as_secs_f64());
            next_eval += hp.evaluation_frequency as u64;
        }
        if global_step >= next_log || global_step >= hp.total_timesteps {
            logger.add("steps/nr_updates", nr_updates as f64);
            logger.add("time/acting_time", acting_time);
            logger.add("time/optimizing_time", optimizing_time);
            logger.add("lr/learning_rate", agent.policy_optimizer.learning_rate);
            logger.write(global_step)?;
            (acting_time, optimizing_time) = (0.0, 0.0);
            next_log += hp.logging_frequency;
        }
    }
    log_line(&format!(
        "done: {global_step} steps, {nr_updates} updates; run folder {}",
        logger.run_dir().display()
    ));
    Ok(())
}

/// Loads the latest checkpoint of the run in `run_dir` into `agent` and `buffer`.
fn resume(
    run_dir: &std::path::Path,
    config: &Config,
    agent: &mut Agent,
    buffer: &mut ReplayBuffer,
) -> Result<checkpoint::TrainingState> {
    let latest = run_dir.join("models/latest");
    let state = checkpoint::load_latest(&latest, agent, buffer)?;
    let restored = match state.replay_buffer_next {
        Some(_) => format!("restored with {} transitions", buffer.len()),
        None => "empty: it refills before updates resume".into(),
    };
    log_line(&format!(
        "resumed from {} at step {} ({} updates; replay buffer {restored}; {} total steps)",
        latest.display(),
        state.global_step,
        state.nr_updates,
        config.hp.total_timesteps
    ));
    Ok(state)
}

/// Undiscounted returns of `episodes` deterministic episodes (tanh of the policy mean).
fn evaluate(agent: &Agent, env: &mut dyn envs::Env, episodes: u64, seed: u64) -> Result<Vec<f64>> {
    let spec = env.spec().clone();
    let bounds = action_bounds(&spec.action_space, &spec.id)?;
    let obs_dim = spec.observation_space.flat_dim();
    let mut observation = vec![0.0; obs_dim];
    let mut info = vec![0.0; spec.info_names.len()];
    let mut env_action = vec![0.0; spec.action_space.flat_dim()];
    let mut returns = Vec::new();
    for episode in 0..episodes {
        env.reset(Some(seed + episode), &mut observation)?;
        let mut episode_return = 0.0;
        loop {
            let action = agent.act_deterministic(&observation, obs_dim)?;
            rescale(&action, &bounds, &mut env_action);
            let step = env.step(&env_action, &mut observation, &mut info)?;
            episode_return += step.reward;
            if step.done() {
                break;
            }
        }
        returns.push(episode_return);
    }
    Ok(returns)
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

/// `--mode test`: deterministic episodes of a loaded model, `Episode i - Return: x` each, then the summary.
fn test(config: &Config, save_model_given: bool) -> Result<()> {
    let Some(dir) = &config.load_model else {
        bail!(
            "--mode test needs --load-model PATH (a models/best or models/latest folder of a run)"
        );
    };
    if (save_model_given && config.save_model) || config.run.track_tb {
        bail!("--mode test writes nothing: drop --save-model and --track-tb");
    }
    let mut env = config.env.make_one(0)?;
    let spec = env.spec().clone();
    envs::require_vector_observations(&spec, "tqc")?;
    envs::require_action_space(&spec, SpaceKind::Continuous, "tqc")?;
    let (obs_dim, action_dim) = (spec.observation_space.flat_dim(), spec.action_space.flat_dim());
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let agent = make_agent(config, &spec.id, obs_dim, action_dim, &mut rng)
        .with_context(|| format!("loading {}", dir.display()))?;
    let returns = evaluate(&agent, env.as_mut(), config.nr_test_episodes, config.seed)?;
    for (i, r) in returns.iter().enumerate() {
        println!("Episode {} - Return: {r}", i + 1);
    }
    let m = mean(&returns);
    let std =
        (returns.iter().map(|r| (r - m).powi(2)).sum::<f64>() / returns.len().max(1) as f64).sqrt();
    println!("Mean return over {} episodes: {m} +- {std}", returns.len());
    Ok(())
}
