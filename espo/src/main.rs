//! `espo`: parse the config, make the vector env, build the agent, then train or test.
//!
//! `cargo run --release -p espo -- --env cartpole --nr-envs 8 --nr-steps 256 --total-timesteps 100000`

mod checkpoint;
mod config;
mod espo;
mod fused_linear;
mod networks;
mod normalization;
mod optimizer;
mod rollout_buffer;
mod tanh;

use anyhow::{bail, Context, Result};
use clap::parser::ValueSource;
use clap::{CommandFactory, FromArgMatches};
use config::{Config, Mode};
use envs::logging::{log_line, Logger};
use envs::{EnvSpec, Space};
use espo::Agent;
use normalization::{ObservationNormalizer, RewardNormalizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rollout_buffer::RolloutBuffer;
use std::path::Path;
use std::time::Instant;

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
fn resumed_config(run_dir: &Path, current: &Config, matches: &clap::ArgMatches) -> Result<Config> {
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
        .unwrap_or(Path::new("."))
        .to_path_buf();
    (config.run.project_name, config.run.exp_name, config.run.run_name) =
        (project.clone(), exp.clone(), run.clone());
    config.resume = Some(run_dir.to_path_buf());
    config.mode = Mode::Train;
    Ok(config)
}

/// How policy outputs become env actions.
enum ActionSpace {
    /// Gaussian samples are clipped to [-1, 1] and rescaled to [low, high] (RL-X's action clipping and
    /// rescaling); the rollout keeps the unclipped sample.
    Continuous { low: Vec<f32>, high: Vec<f32> },
    /// The action is an index in 0..n.
    Discrete { n: usize },
}

impl ActionSpace {
    fn of(spec: &EnvSpec) -> Result<ActionSpace> {
        match &spec.action_space {
            Space::Box { low, high, .. } if low.iter().chain(high).all(|b| b.is_finite()) => {
                Ok(ActionSpace::Continuous { low: low.clone(), high: high.clone() })
            }
            Space::Discrete { n } => Ok(ActionSpace::Discrete { n: *n }),
            space => bail!("env `{}` has an unbounded action space ({space}); espo needs finite bounds to rescale to", spec.id),
        }
    }

    /// Outputs of the policy network per row (means or logits).
    fn policy_outputs(&self) -> usize {
        match self {
            ActionSpace::Continuous { low, .. } => low.len(),
            ActionSpace::Discrete { n } => *n,
        }
    }

    /// Values the env takes (and the rollout stores) per action.
    fn width(&self) -> usize {
        match self {
            ActionSpace::Continuous { low, .. } => low.len(),
            ActionSpace::Discrete { .. } => 1,
        }
    }

    fn to_env(&self, actions: &[f32], out: &mut [f32]) {
        match self {
            ActionSpace::Continuous { low, high } => {
                let dim = low.len();
                for (i, (a, o)) in actions.iter().zip(out.iter_mut()).enumerate() {
                    let (lo, hi) = (low[i % dim], high[i % dim]);
                    *o = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
                }
            }
            ActionSpace::Discrete { .. } => out.copy_from_slice(actions),
        }
    }
}

/// Builds the agent and the observation normaliser, from `--load-model` if given (checking it fits the env).
fn make_agent(
    config: &Config,
    spec: &EnvSpec,
    actions: &ActionSpace,
    rng: &mut ChaCha8Rng,
) -> Result<(Agent, Option<ObservationNormalizer>)> {
    let obs_dim = spec.observation_space.flat_dim();
    let (outputs, discrete) =
        (actions.policy_outputs(), matches!(actions, ActionSpace::Discrete { .. }));
    let agent = Agent::new(&config.hp, obs_dim, outputs, discrete, rng)?;
    let mut normalizer =
        config.hp.normalize_observations.then(|| ObservationNormalizer::new(obs_dim));
    if let Some(dir) = &config.load_model {
        let info = checkpoint::read_info(dir)?;
        if (info.obs_dim, info.action_dim, info.discrete) != (obs_dim, outputs, discrete) {
            bail!(
                "the model in {} was trained on `{}` ({} observations, {} {} actions); `{}` has {obs_dim} and {outputs} {}",
                dir.display(),
                info.env_id,
                info.obs_dim,
                info.action_dim,
                if info.discrete { "discrete" } else { "continuous" },
                spec.id,
                if discrete { "discrete" } else { "continuous" },
            );
        }
        checkpoint::load_weights(dir, &agent)?;
        if info.observation_normalizer.is_some() {
            normalizer = info.observation_normalizer;
        }
        log_line(&format!(
            "loaded model {} (trained on {} for {} steps)",
            dir.display(),
            info.env_id,
            info.global_step
        ));
    }
    Ok((agent, normalizer))
}

fn train(config: &Config) -> Result<()> {
    let hp = &config.hp;
    let mut vec_env = config.env.make_vec(config.seed)?;
    let spec = vec_env.spec().clone();
    envs::require_vector_observations(&spec, "espo")?;
    let action_space = ActionSpace::of(&spec)?;
    let (obs_dim, width, nr_envs) =
        (spec.observation_space.flat_dim(), action_space.width(), vec_env.nr_envs());
    let rollout_size = hp.nr_steps as usize * nr_envs;
    if hp.minibatch_size as usize > rollout_size {
        bail!(
            "--minibatch-size ({}) exceeds the rollout of --nr-steps x --nr-envs = {} x {nr_envs} = {rollout_size} transitions",
            hp.minibatch_size,
            hp.nr_steps
        );
    }

    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let (mut agent, mut obs_normalizer) = make_agent(config, &spec, &action_space, &mut rng)?;
    let mut reward_normalizer =
        hp.normalize_rewards.then(|| RewardNormalizer::new(nr_envs, hp.gamma));
    let (mut logger, resumed) = match &config.resume {
        None => (Logger::create(&config.run, config, hp.total_timesteps)?, None),
        Some(run_dir) => {
            let latest = run_dir.join("models/latest");
            let state = checkpoint::load_latest(&latest, &mut agent)?;
            let info = checkpoint::read_info(&latest)?;
            obs_normalizer = info.observation_normalizer;
            reward_normalizer.clone_from(&state.reward_normalizer);
            log_line(&format!(
                "resumed from {} at step {} ({} iterations, {} updates; {} total steps)",
                latest.display(),
                state.global_step,
                state.nr_iterations,
                state.nr_updates,
                hp.total_timesteps
            ));
            let logger = Logger::resume(
                &config.run,
                hp.total_timesteps,
                state.global_step,
                state.nr_episodes,
            )?;
            (logger, Some(state))
        }
    };
    let (mut global_step, mut nr_updates, mut nr_iterations, mut best_recent_return) =
        match &resumed {
            None => (0, 0, 0, f64::NEG_INFINITY),
            Some(state) => {
                rng = state.rng()?;
                // The copies' episodes cannot be restored: they start afresh, seeded past the original seeds.
                vec_env.set_seed(config.seed + state.global_step);
                (state.global_step, state.nr_updates, state.nr_iterations, state.best_recent_return)
            }
        };
    let models = logger.run_dir().join("models");
    // Evaluation runs on its own copy (for `--env socket`, one more client on port + nr_envs).
    let mut eval_env = match hp.evaluation_frequency > 0 {
        true => Some(config.env.make_one(nr_envs)?),
        false => None,
    };
    let mut buffer = RolloutBuffer::new(hp.nr_steps as usize, nr_envs, obs_dim, width);

    // `observations` is what the networks see: normalised if asked for.
    let mut observations = vec_env.reset()?.to_vec();
    if let Some(normalizer) = &mut obs_normalizer {
        normalizer.stats.update(&observations);
        normalizer.normalize(&mut observations);
    }
    let mut env_actions = vec![0.0f32; nr_envs * width];
    let mut rewards = vec![0.0f32; nr_envs];
    let mut truncated_rows: Vec<usize> = Vec::new();
    let mut final_observations: Vec<f32> = Vec::new();
    let mut next_latest = next_multiple(global_step, config.save_latest_frequency);
    let mut next_eval = u64::try_from(hp.evaluation_frequency)
        .map(|frequency| next_multiple(global_step, frequency))
        .unwrap_or(u64::MAX);

    // What a saved model says about itself.
    let info = |global_step, normalizer: &Option<ObservationNormalizer>| checkpoint::ModelInfo {
        env_id: spec.id.clone(),
        obs_dim,
        action_dim: action_space.policy_outputs(),
        discrete: matches!(action_space, ActionSpace::Discrete { .. }),
        global_step,
        hyperparameters: hp.clone(),
        observation_normalizer: normalizer.clone(),
    };

    while global_step < hp.total_timesteps {
        let iteration_start = global_step;
        if hp.anneal_learning_rate {
            agent.set_learning_rate(
                hp.learning_rate * (1.0 - global_step as f64 / hp.total_timesteps as f64),
            );
        }

        // Collect: nr_steps vector steps, one batched forward pass over all copies per step.
        let started = Instant::now();
        buffer.clear();
        while !buffer.is_full() {
            let acting = agent.act(&observations, obs_dim, &mut rng)?;
            buffer.push_inputs(&observations, &acting.actions, &acting.log_probs, &acting.values);
            action_space.to_env(&acting.actions, &mut env_actions);
            let step = match vec_env.step(&env_actions) {
                Ok(step) => step,
                // An env failure (a socket client's bad message, say) must not cost what was learned: save
                // the state of the last finished iteration (this rollout is lost).
                Err(error) if config.save_model => {
                    let counters = checkpoint::Counters {
                        global_step: iteration_start,
                        nr_updates,
                        nr_iterations,
                        nr_episodes: logger.nr_episodes(),
                        best_recent_return,
                    };
                    checkpoint::save_latest_state(
                        &models.join("latest"),
                        &mut agent,
                        &info(iteration_start, &obs_normalizer),
                        &counters,
                        &rng,
                        reward_normalizer.as_ref(),
                    )?;
                    return Err(error.context(format!(
                        "training stopped at step {iteration_start}; models/latest holds it: `--resume {}` continues",
                        logger.run_dir().display()
                    )));
                }
                Err(error) => return Err(error),
            };
            global_step += nr_envs as u64;
            rewards.copy_from_slice(&step.rewards);
            if let Some(normalizer) = &mut reward_normalizer {
                normalizer.normalize(&mut rewards, |i| step.terminated[i] || step.truncated[i]);
            }
            let t = buffer.len;
            buffer.push_outcome(&rewards, &step.terminated, &step.truncated);

            // A truncated episode bootstraps from the value of its true final observation.
            truncated_rows.clear();
            final_observations.clear();
            for i in (0..nr_envs).filter(|&i| step.truncated[i] && !step.terminated[i]) {
                truncated_rows.push(i);
                final_observations
                    .extend_from_slice(&step.final_observations[i * obs_dim..(i + 1) * obs_dim]);
            }
            if !truncated_rows.is_empty() {
                if let Some(normalizer) = &obs_normalizer {
                    normalizer.normalize(&mut final_observations);
                }
                let values = agent.values(&final_observations, obs_dim)?;
                for (&i, value) in truncated_rows.iter().zip(values) {
                    buffer.truncation_values[t * nr_envs + i] = value;
                }
            }

            logger.add_env_infos(&spec.info_names, &step.infos);
            logger.add_episodes(&step.episodes);
            observations.copy_from_slice(&step.observations);
            if let Some(normalizer) = &mut obs_normalizer {
                normalizer.stats.update(&observations);
                normalizer.normalize(&mut observations);
            }
        }
        logger.add("time/acting_time", started.elapsed().as_secs_f64());

        let started = Instant::now();
        let last_values = agent.values(&observations, obs_dim)?;
        buffer.compute_advantages(&last_values, hp.gamma as f32, hp.gae_lambda as f32);
        logger.add("time/calc_adv_and_return_time", started.elapsed().as_secs_f64());

        // Learn: minibatch steps until the policy has moved far enough (or max_epochs).
        let started = Instant::now();
        let metrics = agent.update(&buffer, hp, &mut rng).with_context(|| {
            format!(
                "at step {global_step}: training diverged; the last saved models stay in {}",
                models.display()
            )
        })?;
        nr_updates += metrics.nr_updates;
        nr_iterations += 1;
        logger.add("time/optimizing_time", started.elapsed().as_secs_f64());
        for (name, value) in [
            ("loss/policy_gradient_loss", metrics.policy_gradient_loss),
            ("loss/critic_loss", metrics.critic_loss),
            ("loss/entropy_loss", metrics.entropy_loss),
            ("policy_ratio/approx_kl", metrics.approx_kl),
            ("policy_ratio/ratio_delta", metrics.ratio_delta),
            ("optim/nr_epochs", metrics.nr_updates as f64),
            ("gradients/policy_grad_norm", metrics.policy_grad_norm),
            ("gradients/critic_grad_norm", metrics.critic_grad_norm),
            (
                "v_value/explained_variance",
                espo::explained_variance(&buffer.values, &buffer.returns),
            ),
            ("steps/nr_updates", nr_updates as f64),
            ("lr/learning_rate", agent.policy_optimizer.learning_rate),
        ] {
            logger.add(name, value);
        }
        let stds = agent.policy.std_devs()?;
        if !stds.is_empty() {
            let mean_std = stds.iter().map(|&s| f64::from(s)).sum::<f64>() / stds.len() as f64;
            logger.add("policy/std_dev", mean_std);
        }

        // Save: the best model by the mean return of the last 100 episodes, and the latest periodically.
        let started = Instant::now();
        if config.save_model {
            if let Some(recent) = logger.recent_return() {
                if recent > best_recent_return {
                    best_recent_return = recent;
                    checkpoint::save(
                        &models.join("best"),
                        &agent,
                        &info(global_step, &obs_normalizer),
                    )?;
                }
            }
            if global_step >= next_latest || global_step >= hp.total_timesteps {
                let counters = checkpoint::Counters {
                    global_step,
                    nr_updates,
                    nr_iterations,
                    nr_episodes: logger.nr_episodes(),
                    best_recent_return,
                };
                checkpoint::save_latest_state(
                    &models.join("latest"),
                    &mut agent,
                    &info(global_step, &obs_normalizer),
                    &counters,
                    &rng,
                    reward_normalizer.as_ref(),
                )?;
                next_latest = next_multiple(global_step, config.save_latest_frequency);
            }
            logger.add("time/saving_time", started.elapsed().as_secs_f64());
        }

        // Evaluate and log (once per iteration).
        if let (true, Some(eval_env)) = (global_step >= next_eval, eval_env.as_mut()) {
            let started = Instant::now();
            let returns = evaluate(
                &agent,
                obs_normalizer.as_ref(),
                eval_env.as_mut(),
                hp.evaluation_episodes,
                config.seed + 1_000_000,
            )?;
            logger.add("eval/episode_return", mean(&returns));
            logger.add("time/evaluating_time", started.elapsed().as_secs_f64());
            next_eval = next_multiple(global_step, hp.evaluation_frequency as u64);
        }
        logger.write(global_step)?;
    }
    let last_10 =
        logger.mean_of_last_returns(10).map_or("no episode ended".into(), |r| format!("{r:.2}"));
    log_line(&format!(
        "done: {global_step} steps, {nr_iterations} iterations, {nr_updates} updates; mean return of the last 10 episodes: {last_10}; run folder {}",
        logger.run_dir().display()
    ));
    Ok(())
}

/// The first multiple of `frequency` after `step` (iterations end between multiples, so events fire after
/// the iteration that reaches one).
fn next_multiple(step: u64, frequency: u64) -> u64 {
    (step / frequency.max(1) + 1) * frequency.max(1)
}

/// Undiscounted returns of `episodes` deterministic episodes (the Gaussian's mean, or the likeliest action).
fn evaluate(
    agent: &Agent,
    normalizer: Option<&ObservationNormalizer>,
    env: &mut dyn envs::Env,
    episodes: u64,
    seed: u64,
) -> Result<Vec<f64>> {
    let spec = env.spec().clone();
    let action_space = ActionSpace::of(&spec)?;
    let obs_dim = spec.observation_space.flat_dim();
    let mut observation = vec![0.0; obs_dim];
    let mut info = vec![0.0; spec.info_names.len()];
    let mut env_action = vec![0.0; action_space.width()];
    let mut returns = Vec::new();
    for episode in 0..episodes {
        env.reset(Some(seed + episode), &mut observation)?;
        let mut episode_return = 0.0;
        loop {
            if let Some(normalizer) = normalizer {
                normalizer.normalize(&mut observation);
            }
            let action = agent.act_deterministic(&observation, obs_dim)?;
            action_space.to_env(&action, &mut env_action);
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
    envs::require_vector_observations(&spec, "espo")?;
    let action_space = ActionSpace::of(&spec)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let (agent, normalizer) = make_agent(config, &spec, &action_space, &mut rng)
        .with_context(|| format!("loading {}", dir.display()))?;
    let returns =
        evaluate(&agent, normalizer.as_ref(), env.as_mut(), config.nr_test_episodes, config.seed)?;
    for (i, r) in returns.iter().enumerate() {
        println!("Episode {} - Return: {r}", i + 1);
    }
    let m = mean(&returns);
    let std =
        (returns.iter().map(|r| (r - m).powi(2)).sum::<f64>() / returns.len().max(1) as f64).sqrt();
    println!("Mean return over {} episodes: {m} +- {std}", returns.len());
    Ok(())
}
