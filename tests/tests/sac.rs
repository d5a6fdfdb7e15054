//! `sac` run as a user runs it: learning on real envs with fixed seeds, determinism, saved models and test
//! mode, and clear errors for bad input.

use rlx_tests::{
    binary, last_10_pendulum_episodes, progress, test_mode_returns, wait_for_checkpoint,
};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-sac-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn sac(args: &[&str]) -> Output {
    Command::new(binary("sac", "sac")).args(args).output().expect("running sac")
}

fn train(runs: &Path, args: &[&str]) {
    let mut all = vec!["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"];
    all.extend_from_slice(args);
    let output = sac(&all);
    assert!(
        output.status.success(),
        "sac {all:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}

/// 15k steps, RL-X's defaults but 64 hidden units (the paper's benchmark width; 256 units learn as well
/// and take 5x longer on CI's two cores).
fn pendulum_learns(seed: &str) {
    let runs = runs_dir(&format!("pendulum-{seed}"));
    train(
        &runs,
        &[
            "--env",
            "Pendulum-v1",
            "--seed",
            seed,
            "--total-timesteps",
            "15000",
            "--nr-hidden-units",
            "64",
            "--logging-frequency",
            "1000",
        ],
    );
    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "seed {seed}: mean of the last 10 episodes {mean} < -250");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn pendulum_learns_seed_1() {
    pendulum_learns("1");
}

#[test]
fn pendulum_learns_seed_2() {
    pendulum_learns("2");
}

#[test]
fn pendulum_learns_seed_3() {
    pendulum_learns("3");
}

#[test]
fn inverted_pendulum_learns_to_balance_and_the_saved_model_tests() {
    // Random actions keep InvertedPendulum-v5 up for 5 steps on average and 29 at most (1000 episodes, Gymnasium);
    // 60 is out of their reach.
    let runs = runs_dir("inverted-pendulum");
    train(
        &runs,
        &[
            "--env",
            "inverted-pendulum",
            "--seed",
            "1",
            "--total-timesteps",
            "6000",
            "--learning-starts",
            "1000",
            "--nr-hidden-units",
            "64",
            "--logging-frequency",
            "1000",
            "--save-model",
        ],
    );
    let returns = &progress(&runs)["rollout/episode_return"];
    let last: f64 = returns.last().unwrap().parse().unwrap();
    assert!(last >= 60.0, "last logged return {last}: {returns:?}");

    let best = runs.join("placeholder/placeholder/run/models/best");
    assert!(best.join("weights.safetensors").is_file() && best.join("config.json").is_file());
    assert!(runs.join("placeholder/placeholder/run/models/latest/weights.safetensors").is_file());
    let output = sac(&[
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
        episode_returns.iter().all(|&r| r >= 60.0),
        "deterministic test episodes: {episode_returns:?}"
    );
    assert!(stdout.contains("Mean return over 3 episodes"), "{stdout}");

    // Loading a model into an env of other shapes is refused with both shapes named.
    let output =
        sac(&["--mode", "test", "--env", "hopper", "--load-model", best.to_str().unwrap()]);
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(
        !output.status.success()
            && stderr.contains("InvertedPendulum-v5")
            && stderr.contains("Hopper-v5"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn the_same_seed_gives_the_same_progress_csv() {
    // 128 units: wide enough that the two critics' gradients are computed on two threads.
    let args = [
        "--env",
        "pendulum",
        "--seed",
        "7",
        "--total-timesteps",
        "2000",
        "--learning-starts",
        "1000",
        "--nr-hidden-units",
        "128",
        "--logging-frequency",
        "500",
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
    assert!(a["loss/q_loss"].iter().filter(|v| !v.is_empty()).count() >= 2, "updates were logged");
    for dir in [first, second] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn bad_input_is_refused_clearly() {
    let error_of = |args: &[&str]| {
        let output = sac(args);
        assert!(!output.status.success(), "sac {args:?} should fail");
        let stderr = String::from_utf8(output.stderr).unwrap();
        assert!(!stderr.contains("panicked"), "a clear error, not a panic: {stderr}");
        stderr
    };
    let discrete = error_of(&["--env", "CartPole-v1", "--total-timesteps", "10"]);
    assert!(
        discrete.contains("`CartPole-v1` has a discrete action space")
            && discrete.contains("sac supports continuous"),
        "{discrete}"
    );
    let bad_flag = error_of(&["--env", "pendulum", "--target-entropy", "lots"]);
    assert!(bad_flag.contains("expected `auto` or a number"), "{bad_flag}");
    let no_model = error_of(&["--env", "pendulum", "--mode", "test"]);
    assert!(no_model.contains("--load-model"), "{no_model}");
}

#[test]
fn a_killed_run_resumes_from_its_latest_checkpoint() {
    let runs = runs_dir("resume");
    let run_dir = runs.join("placeholder/placeholder/run");
    let mut child = Command::new(binary("sac", "sac"))
        .args([
            "--runs-dir",
            runs.to_str().unwrap(),
            "--run-name",
            "run",
            "--env",
            "pendulum",
            "--seed",
            "3",
            "--total-timesteps",
            "6000",
            "--learning-starts",
            "1000",
            "--nr-hidden-units",
            "32",
            "--logging-frequency",
            "500",
            "--save-model",
            "--save-latest-frequency",
            "1000",
            "--save-replay-buffer",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait for a checkpoint past the warm-up, then SIGKILL: no chance to clean up.
    let checkpoint_step = wait_for_checkpoint(&run_dir, 2000);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(checkpoint_step < 6000, "the run must be killed before it ends");

    let output = sac(&["--resume", run_dir.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains("resumed from") && stdout.contains("restored with"), "{stdout}");
    let columns = progress(&runs);
    let steps: Vec<u64> = columns["global_step"].iter().map(|s| s.parse().unwrap()).collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "one row per step, in order: {steps:?}");
    assert_eq!(*steps.last().unwrap(), 6000);
    let updates: Vec<u64> =
        columns["steps/nr_updates"].iter().map(|s| s.parse().unwrap()).collect();
    assert_eq!(*updates.last().unwrap(), 5000, "update counter carried over: {updates:?}");

    let missing = sac(&["--resume", "/nonexistent/run"]);
    let stderr = String::from_utf8(missing.stderr).unwrap();
    assert!(!missing.status.success() && stderr.contains("not a run folder"), "{stderr}");
    std::fs::remove_dir_all(&runs).unwrap();
}
