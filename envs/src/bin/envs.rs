//! `envs`: list, inspect, trace and benchmark the environments from the command line.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use envs::{Env, PhysicalState, Space};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
#[command(name = "envs", version, about = "Inspect, trace and benchmark the rlx-rs environments")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List every environment with its short name.
    List,
    /// Show an environment's spaces, time limit and info values.
    Info { name: String },
    /// Reset with a seed, then print one JSON line for the start and one per step.
    Trace {
        name: String,
        #[arg(long)]
        seed: u64,
        /// Physical state to start from: {"state": [...]} (classic control) or {"qpos": [...], "qvel": [...]} (MuJoCo; the DeepMind Control reacher adds "task": [target x, y]).
        #[arg(long)]
        init_state: Option<String>,
        /// File of JSON lines, one action array per line.
        #[arg(long, conflicts_with = "random_actions", required_unless_present = "random_actions")]
        actions: Option<PathBuf>,
        /// Take this many uniformly random actions (drawn from a generator seeded with --seed).
        #[arg(long)]
        random_actions: Option<usize>,
    },
    /// Measure env steps per second with random actions.
    Bench {
        name: String,
        #[arg(long, default_value_t = 1_000_000)]
        steps: u64,
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
        nr_envs: u64,
        /// Worker threads (unset: as the algorithms choose, one per core for all but classic control).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        env_threads: Option<u64>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// For `socket`: the address and first port the copies listen on for their clients.
        #[arg(long, default_value = "localhost")]
        ip: String,
        #[arg(long, default_value_t = 5555)]
        port: u16,
    },
}

/// Writes one line to standard output (an error, not a panic, when the reader has gone).
macro_rules! out {
    ($($arg:tt)*) => { writeln!(std::io::stdout().lock(), $($arg)*)? };
}

fn main() {
    if let Err(error) = run(Cli::parse()) {
        // `envs list | head -3`: the reader closed the pipe; what it wanted it has.
        let broken_pipe = error.chain().any(|cause| {
            cause
                .downcast_ref::<std::io::Error>()
                .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
        });
        if broken_pipe {
            return;
        }
        eprintln!("error: {error:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::List => {
            out!("{:<30} {:<30} family", "id", "short name");
            for r in envs::registered() {
                out!("{:<30} {:<30} {}", r.id, r.short_name, r.family);
            }
            print_atari_games()?;
            out!(
                "{:<30} {:<30} socket (an env served by a client over TCP: envs/PROTOCOL.md)",
                "socket",
                "socket"
            );
            Ok(())
        }
        Command::Info { name } => {
            let env = envs::make(&name)?;
            out!("{}", serde_json::to_string_pretty(env.spec())?);
            Ok(())
        }
        Command::Trace { name, seed, init_state, actions, random_actions } => {
            trace(&name, seed, init_state.as_deref(), actions, random_actions)
        }
        Command::Bench { name, steps, nr_envs, env_threads, seed, ip, port } => {
            let args = envs::EnvArgs {
                env_threads,
                ip,
                port,
                reconnect: false,
                ..envs::EnvArgs::new(&name, nr_envs)
            };
            bench(&args, steps, seed)
        }
    }
}

fn read_action_lines(path: &PathBuf) -> Result<Vec<Vec<f32>>> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut actions = Vec::new();
    for (number, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        if line.trim().is_empty() {
            continue;
        }
        let action: Vec<f32> = serde_json::from_str(&line).with_context(|| {
            format!(
                "{} line {}: expected a JSON array of numbers, got `{line}`",
                path.display(),
                number + 1
            )
        })?;
        actions.push(action);
    }
    Ok(actions)
}

#[derive(serde::Serialize)]
struct TraceStart<'a> {
    observation: &'a [f32],
}

/// One step of a trace, in the field order the docs give.
#[derive(serde::Serialize)]
struct TraceStep<'a> {
    observation: &'a [f32],
    reward: f64,
    terminated: bool,
    truncated: bool,
    info: serde_json::Map<String, serde_json::Value>,
}

fn trace(
    name: &str,
    seed: u64,
    init_state: Option<&str>,
    actions: Option<PathBuf>,
    random_actions: Option<usize>,
) -> Result<()> {
    let mut env = envs::make(name)?;
    let spec = env.spec().clone();
    let actions = match (actions, random_actions) {
        (Some(path), _) => read_action_lines(&path)?,
        (None, Some(count)) => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut action = vec![0.0; spec.action_space.flat_dim()];
            (0..count)
                .map(|_| {
                    spec.action_space.sample(&mut rng, &mut action);
                    action.clone()
                })
                .collect()
        }
        (None, None) => bail!("give --actions FILE or --random-actions N"),
    };
    let mut observation = vec![0.0; spec.observation_space.flat_dim()];
    let mut info = vec![0.0; spec.info_names.len()];
    env.reset(Some(seed), &mut observation)?;
    if let Some(text) = init_state {
        let value: serde_json::Value =
            serde_json::from_str(text).context("--init-state is not valid JSON")?;
        env.set_state(&PhysicalState::from_json(&value)?, &mut observation)?;
    }
    let mut out = BufWriter::new(std::io::stdout().lock());
    writeln!(out, "{}", serde_json::to_string(&TraceStart { observation: &observation })?)?;
    for (step_index, action) in actions.iter().enumerate() {
        let step = env
            .step(action, &mut observation, &mut info)
            .with_context(|| format!("step {}", step_index + 1))?;
        let line = TraceStep {
            observation: &observation,
            reward: step.reward,
            terminated: step.terminated,
            truncated: step.truncated,
            info: spec
                .info_names
                .iter()
                .zip(&info)
                .map(|(name, value)| (name.clone(), json!(value)))
                .collect(),
        };
        writeln!(out, "{}", serde_json::to_string(&line)?)?;
        if step.done() {
            break;
        }
    }
    out.flush()?;
    Ok(())
}

/// Steps/s of `args.nr_envs` copies (a socket env too: then clients must connect) with random actions.
fn bench(args: &envs::EnvArgs, steps: u64, seed: u64) -> Result<()> {
    let (nr_envs, env_threads) = (args.nr_envs as usize, args.env_threads());
    let mut vec_env = args.make_vec(seed)?;
    let space: Space = vec_env.spec().action_space.clone();
    // Actions are drawn before timing, so the figure is the env's cost alone.
    const ACTION_BATCHES: usize = 1024;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dim = space.flat_dim();
    let mut actions = vec![0.0; ACTION_BATCHES * nr_envs * dim];
    for action in actions.chunks_mut(dim) {
        space.sample(&mut rng, action);
    }
    let vector_steps = steps.div_ceil(nr_envs as u64);
    vec_env.reset()?;
    let mut episodes = 0;
    let start = Instant::now();
    for i in 0..vector_steps as usize {
        let batch = i % ACTION_BATCHES;
        let slice = &actions[batch * nr_envs * dim..(batch + 1) * nr_envs * dim];
        episodes += vec_env.step(slice)?.episodes.len();
    }
    let seconds = start.elapsed().as_secs_f64();
    let env_steps = vector_steps * nr_envs as u64;
    let result = json!({
        "env": vec_env.spec().id,
        "nr_envs": nr_envs,
        "env_threads": env_threads,
        "env_steps": env_steps,
        "episodes": episodes,
        "seconds": seconds,
        "steps_per_second": env_steps as f64 / seconds,
    });
    out!("{result}");
    Ok(())
}

#[cfg(feature = "atari")]
fn print_atari_games() -> Result<()> {
    for id in envs::atari::available_games() {
        out!("{id:<30} {id:<30} atari");
    }
    Ok(())
}

#[cfg(not(feature = "atari"))]
fn print_atari_games() -> Result<()> {
    out!("ALE/<Game>-v5                  (build with --features atari)  atari");
    Ok(())
}
