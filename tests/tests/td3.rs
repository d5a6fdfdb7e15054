//! `td3` run as a user runs it: Pendulum-v1 learning with fixed seeds and test mode on the saved model,
//! the same seed giving the same progress.csv, and Hopper trained, resumed (the policy delay keeps its
//! rhythm across the resume) and tested.

use rlx_tests::{binary, last_10_pendulum_episodes, progress, test_mode_returns};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-td3-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn td3(args: &[&str]) -> Output {
    let output = Command::new(binary("td3", "td3")).args(args).output().expect("running td3");
    assert!(
        output.status.success(),
        "td3 {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn train(runs: &Path, args: &[&str]) {
    td3(&[&["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"][..], args].concat());
}

fn last(columns: &BTreeMap<String, Vec<String>>, column: &str) -> u64 {
    columns[column].iter().rev().find(|v| !v.is_empty()).unwrap().parse().unwrap()
}

/// sac's budget (tests/tests/sac.rs): RL-X's defaults but 64 hidden units, 15k steps (5000 of them random).
/// Measured: the last 10 episodes at -158 (seed 1) and -133 (seed 2); random actions give about -1200.
fn pendulum_learns(seed: &str) {
    let runs = runs_dir(&format!("pendulum-{seed}"));
    let budget =
        ["--total-timesteps", "15000", "--nr-hidden-units", "64", "--logging-frequency", "1000"];
    train(&runs, &[&["--env", "Pendulum-v1", "--seed", seed][..], &budget].concat());
    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "seed {seed}: mean of the last 10 episodes {mean} < -250");
    let columns = progress(&runs);
    assert_eq!(last(&columns, "steps/nr_critic_updates"), 10_000);
    assert_eq!(last(&columns, "steps/nr_policy_updates"), 5_000, "one policy step per two");

    let best = runs.join("placeholder/placeholder/run/models/best");
    let output =
        td3(&["--mode", "test", "--load-model", best.to_str().unwrap(), "--nr-test-episodes", "3"]);
    let returns = test_mode_returns(&String::from_utf8_lossy(&output.stdout));
    assert_eq!(returns.len(), 3);
    assert!(returns.iter().all(|r| *r > -600.0), "the saved policy swings up: {returns:?}");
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
fn the_same_seed_gives_the_same_progress_csv() {
    // 128 units: wide enough that the two critics are computed on two threads.
    let args = ["--env", "pendulum", "--seed", "7", "--total-timesteps", "2000"];
    let more =
        ["--learning-starts", "1000", "--nr-hidden-units", "128", "--logging-frequency", "500"];
    let (first, second) = (runs_dir("determinism-a"), runs_dir("determinism-b"));
    train(&first, &[&args[..], &more].concat());
    train(&second, &[&args[..], &more].concat());
    let (a, b) = (progress(&first), progress(&second));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (column, values) in &a {
        if !column.starts_with("time/") {
            assert_eq!(values, &b[column], "column {column}");
        }
    }
    assert!(
        a["loss/policy_loss"].iter().filter(|v| !v.is_empty()).count() >= 2,
        "updates were logged"
    );
    for dir in [first, second] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

/// Hopper (MuJoCo), tiny networks: trains and saves, `--resume` continues with the counters and the
/// policy delay's rhythm (policy steps stay half the critic steps), `--mode test` runs the saved policy on
/// the env it was trained on.
#[test]
fn hopper_trains_resumes_and_tests() {
    let runs = runs_dir("hopper");
    let run_dir = runs.join("placeholder/placeholder/run");
    let small =
        ["--nr-hidden-units", "16", "--learning-starts", "1000", "--logging-frequency", "100"];
    let first = ["--env", "hopper", "--total-timesteps", "1101", "--save-replay-buffer"];
    train(&runs, &[&first[..], &small].concat());
    let columns = progress(&runs);
    assert_eq!(last(&columns, "steps/nr_critic_updates"), 101);
    assert_eq!(last(&columns, "steps/nr_policy_updates"), 50);

    let output = td3(&["--resume", run_dir.to_str().unwrap(), "--total-timesteps", "1201"]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.contains("resumed from") && stdout.contains("restored with 1101 transitions"),
        "{stdout}"
    );
    let columns = progress(&runs);
    assert_eq!(last(&columns, "global_step"), 1201);
    assert_eq!(last(&columns, "steps/nr_critic_updates"), 201);
    assert_eq!(last(&columns, "steps/nr_policy_updates"), 100);

    let latest = run_dir.join("models/latest");
    let output = td3(&[
        "--mode",
        "test",
        "--load-model",
        latest.to_str().unwrap(),
        "--nr-test-episodes",
        "2",
    ]);
    let returns = test_mode_returns(&String::from_utf8_lossy(&output.stdout));
    assert_eq!(returns.len(), 2, "two test episodes on Hopper");
    assert!(returns.iter().all(|r| r.is_finite()), "{returns:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn bad_input_is_refused_clearly() {
    let output = Command::new(binary("td3", "td3"))
        .args(["--env", "CartPole-v1", "--total-timesteps", "10"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success() && !stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("`CartPole-v1` has a discrete action space") && stderr.contains("td3"),
        "{stderr}"
    );
}
