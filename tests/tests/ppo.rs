//! `ppo` run as a user runs it: learning on real envs (discrete and continuous) with fixed seeds,
//! determinism, saved models and test mode, resume after a kill, and clear errors for bad input.

use rlx_tests::{binary, progress, test_mode_returns, wait_for_checkpoint};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-ppo-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn ppo(args: &[&str]) -> Output {
    Command::new(binary("ppo", "ppo")).args(args).output().expect("running ppo")
}

/// Trains into `runs` and returns stdout.
fn train(runs: &Path, args: &[&str]) -> String {
    let mut all = vec!["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"];
    all.extend_from_slice(args);
    let output = ppo(&all);
    assert!(
        output.status.success(),
        "ppo {all:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

/// The mean return of the last 10 training episodes, from the run's final line.
fn last_10_episode_mean(stdout: &str) -> f64 {
    stdout
        .split("mean return of the last 10 episodes: ")
        .nth(1)
        .and_then(|rest| rest.split(';').next())
        .and_then(|value| value.trim().parse().ok())
        .unwrap_or_else(|| panic!("no last-10 mean in:\n{stdout}"))
}

/// 8 copies x 250 steps = 2000 per iteration, so 50 iterations end exactly at 100k steps. 64 hidden units
/// (the paper's width), 2 minibatches of 1000, and a learning rate of 1e-3 keep it near 10 s.
fn small_rollouts(env: &str, seed: &str) -> Vec<String> {
    [
        "--env",
        env,
        "--seed",
        seed,
        "--total-timesteps",
        "100000",
        "--nr-envs",
        "8",
        "--nr-steps",
        "250",
        "--minibatch-size",
        "250",
        "--nr-hidden-units",
        "64",
        "--learning-rate",
        "1e-3",
    ]
    .map(String::from)
    .to_vec()
}

fn learns(env: &str, seed: &str, threshold: f64, extra: &[&str]) -> PathBuf {
    let runs = runs_dir(&format!("{env}-{seed}"));
    let mut args = small_rollouts(env, seed);
    args.extend(extra.iter().map(|a| a.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let stdout = train(&runs, &args);
    let mean = last_10_episode_mean(&stdout);
    assert!(
        mean >= threshold,
        "{env} seed {seed}: mean of the last 10 episodes {mean} < {threshold}"
    );
    let steps = &progress(&runs)["global_step"];
    assert_eq!(steps.last().unwrap(), "100000", "within 100k steps");
    runs
}

#[test]
fn cartpole_learns_seed_1() {
    std::fs::remove_dir_all(learns("CartPole-v1", "1", 475.0, &[])).unwrap();
}

#[test]
fn cartpole_learns_seed_2() {
    std::fs::remove_dir_all(learns("CartPole-v1", "2", 475.0, &[])).unwrap();
}

#[test]
fn cartpole_learns_seed_3() {
    std::fs::remove_dir_all(learns("CartPole-v1", "3", 475.0, &[])).unwrap();
}

/// DeepMind Control's cartpole-swingup with CleanRL's PPO settings for dm_control (one env, 2048-step
/// rollouts, 32 minibatches, 64 units, observation and reward normalisation, annealed learning rate).
/// Over 1M steps this reaches 858-878 (3 seeds, BENCHMARKS.md; CleanRL reports ~640); 200k steps (~15 s)
/// is where seed 1 passes 400, so 300 is a margin that still needs a swing-up (random play earns < 30).
#[test]
fn dmc_cartpole_swingup_learns_seed_1() {
    let runs = runs_dir("dmc-cartpole-swingup");
    let stdout = train(
        &runs,
        &[
            "--env",
            "dmc/cartpole-swingup",
            "--seed",
            "1",
            "--total-timesteps",
            "200000",
            "--nr-hidden-units",
            "64",
            "--normalize-observations",
            "--normalize-rewards",
            "--anneal-learning-rate",
            "--save-model",
            "false",
        ],
    );
    let mean = last_10_episode_mean(&stdout);
    assert!(mean >= 300.0, "mean of the last 10 episodes {mean} < 300");
    let lengths = &progress(&runs)["rollout/episode_length"];
    assert!(
        lengths.iter().all(|l| l.is_empty() || l == "1000"),
        "DeepMind Control episodes are 1000 steps: {lengths:?}"
    );
    std::fs::remove_dir_all(runs).unwrap();
}

#[test]
fn inverted_pendulum_learns_seed_1_and_the_saved_model_tests() {
    let runs = learns("InvertedPendulum-v5", "1", 900.0, &["--save-model"]);
    let best = runs.join("placeholder/placeholder/run/models/best");
    assert!(best.join("weights.safetensors").is_file() && best.join("config.json").is_file());
    assert!(runs.join("placeholder/placeholder/run/models/latest/optimizer.safetensors").is_file());
    let output = ppo(&[
        "--mode",
        "test",
        "--env",
        "inverted-pendulum",
        "--load-model",
        best.to_str().unwrap(),
        "--nr-test-episodes",
        "3",
    ]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let stdout = String::from_utf8(output.stdout).unwrap();
    let episode_returns = test_mode_returns(&stdout);
    assert_eq!(episode_returns.len(), 3, "{stdout}");
    assert!(
        episode_returns.iter().all(|&r| r >= 900.0),
        "deterministic test episodes: {episode_returns:?}"
    );
    assert!(stdout.contains("Mean return over 3 episodes"), "{stdout}");

    // A continuous model does not load into a discrete env.
    let output =
        ppo(&["--mode", "test", "--env", "cartpole", "--load-model", best.to_str().unwrap()]);
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(
        !output.status.success()
            && stderr.contains("InvertedPendulum-v5")
            && stderr.contains("CartPole-v1"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn inverted_pendulum_learns_seed_2() {
    std::fs::remove_dir_all(learns("InvertedPendulum-v5", "2", 900.0, &[])).unwrap();
}

#[test]
fn inverted_pendulum_learns_seed_3() {
    std::fs::remove_dir_all(learns("InvertedPendulum-v5", "3", 900.0, &[])).unwrap();
}

#[test]
fn the_same_seed_gives_the_same_progress_csv() {
    // Both normalisations on, and worker threads stepping the copies: none of it may change the numbers.
    let args = [
        "--env",
        "pendulum",
        "--seed",
        "7",
        "--total-timesteps",
        "2048",
        "--nr-envs",
        "4",
        "--env-threads",
        "2",
        "--nr-steps",
        "128",
        "--minibatch-size",
        "128",
        "--nr-epochs",
        "2",
        "--nr-hidden-units",
        "32",
        "--normalize-observations",
        "--normalize-rewards",
    ];
    let (first, second) = (runs_dir("determinism-a"), runs_dir("determinism-b"));
    train(&first, &args);
    train(&second, &args);
    let (a, b) = (progress(&first), progress(&second));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (column, values) in &a {
        if !column.starts_with("time/") {
            assert_eq!(values, &b[column], "column {column}");
        }
    }
    assert_eq!(a["global_step"].len(), 4, "one row per iteration");
    for dir in [first, second] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn bad_input_is_refused_clearly() {
    let error_of = |args: &[&str]| {
        let output = ppo(args);
        assert!(!output.status.success(), "ppo {args:?} should fail");
        let stderr = String::from_utf8(output.stderr).unwrap();
        assert!(!stderr.contains("panicked"), "a clear error, not a panic: {stderr}");
        stderr
    };
    let minibatch = error_of(&["--env", "cartpole", "--nr-steps", "100", "--minibatch-size", "64"]);
    assert!(
        minibatch.contains("--minibatch-size (64) must divide") && minibatch.contains("100"),
        "{minibatch}"
    );
    let zero = error_of(&["--env", "cartpole", "--nr-epochs", "0"]);
    assert!(zero.contains("--nr-epochs"), "{zero}");
    let unknown = error_of(&["--env", "cartpool"]);
    assert!(unknown.contains("cartpool"), "{unknown}");
    let no_model = error_of(&["--env", "cartpole", "--mode", "test"]);
    assert!(no_model.contains("--load-model"), "{no_model}");
}

#[test]
fn a_killed_run_resumes_from_its_latest_checkpoint() {
    let runs = runs_dir("resume");
    let run_dir = runs.join("placeholder/placeholder/run");
    let mut child = Command::new(binary("ppo", "ppo"))
        .args([
            "--runs-dir",
            runs.to_str().unwrap(),
            "--run-name",
            "run",
            "--env",
            "cartpole",
            "--seed",
            "3",
            "--total-timesteps",
            "40000",
            "--nr-envs",
            "4",
            "--nr-steps",
            "250",
            "--minibatch-size",
            "250",
            "--nr-hidden-units",
            "32",
            "--normalize-observations",
            "--save-model",
            "--save-latest-frequency",
            "1000",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait for a checkpoint a few iterations in, then SIGKILL: no chance to clean up.
    let checkpoint_step = wait_for_checkpoint(&run_dir, 3000);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(checkpoint_step < 40000, "the run must be killed before it ends");

    let output = ppo(&["--resume", run_dir.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains("resumed from"), "{stdout}");
    let columns = progress(&runs);
    let steps: Vec<u64> = columns["global_step"].iter().map(|s| s.parse().unwrap()).collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "one row per iteration, in order: {steps:?}");
    assert_eq!(*steps.last().unwrap(), 40000);
    // 40 iterations of 4 minibatches x 10 epochs, whether or not the run was interrupted.
    assert_eq!(columns["steps/nr_updates"].last().unwrap(), "1600");
    let saved: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("models/latest/config.json")).unwrap(),
    )
    .unwrap();
    assert!(
        saved["observation_normalizer"]["stats"]["count"].as_f64().unwrap() > 39000.0,
        "the observation statistics carried over the kill"
    );
    std::fs::remove_dir_all(&runs).unwrap();
}
