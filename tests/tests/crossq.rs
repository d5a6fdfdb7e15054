//! `crossq` run as a user runs it: Pendulum-v1 learning with a fixed seed and test mode on the saved model,
//! and Hopper trained, resumed (the normalisation statistics come back with the weights) and tested.

use rlx_tests::{binary, last_10_pendulum_episodes, progress, test_mode_returns};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Command, Output};

fn runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-crossq-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn crossq(args: &[&str]) -> Output {
    let output = Command::new(binary("crossq", "crossq")).args(args).output().expect("crossq");
    assert!(
        output.status.success(),
        "crossq {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn last(columns: &BTreeMap<String, Vec<String>>, column: &str) -> u64 {
    columns[column].iter().rev().find(|v| !v.is_empty()).unwrap().parse().unwrap()
}

/// RL-X's defaults but 64-unit networks (its 2048-unit critics take ~100x longer here) and learning from
/// step 3000: 7000 updates. Measured (seed 1, 12k steps): -172 by 7000 steps, -121 at 12000; random -1200.
#[test]
fn pendulum_learns_and_the_saved_model_tests() {
    let runs = runs_dir("pendulum");
    let small = ["--critic-nr-hidden-units", "64", "--policy-nr-hidden-units", "64"];
    let budget =
        ["--total-timesteps", "10000", "--learning-starts", "3000", "--logging-frequency", "1000"];
    let run = ["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"];
    crossq(&[&["--env", "Pendulum-v1", "--seed", "1"][..], &small, &budget, &run].concat());
    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "mean of the last 10 episodes {mean} < -250");
    let columns = progress(&runs);
    assert_eq!(last(&columns, "steps/nr_critic_updates"), 7000);
    assert_eq!(last(&columns, "steps/nr_policy_updates"), 7000 / 3, "policy delay 3");

    let best = runs.join("placeholder/placeholder/run/models/best");
    let output = crossq(&[
        "--mode",
        "test",
        "--load-model",
        best.to_str().unwrap(),
        "--nr-test-episodes",
        "3",
    ]);
    let returns = test_mode_returns(&String::from_utf8_lossy(&output.stdout));
    assert_eq!(returns.len(), 3);
    assert!(returns.iter().all(|r| *r > -600.0), "the saved policy swings up: {returns:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}

/// Hopper (MuJoCo), tiny networks: trains and saves; `--resume` continues the counters with the policy
/// delay's rhythm; `--mode test` runs the saved policy.
#[test]
fn hopper_trains_resumes_and_tests() {
    let runs = runs_dir("hopper");
    let run_dir = runs.join("placeholder/placeholder/run");
    let small = ["--critic-nr-hidden-units", "16", "--policy-nr-hidden-units", "16"];
    let more = ["--learning-starts", "1000", "--logging-frequency", "100", "--save-replay-buffer"];
    let run = ["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"];
    crossq(&[&["--env", "hopper", "--total-timesteps", "1100"][..], &small, &more, &run].concat());
    assert_eq!(last(&progress(&runs), "steps/nr_policy_updates"), 33);
    let output = crossq(&["--resume", run_dir.to_str().unwrap(), "--total-timesteps", "1200"]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("restored with 1100 transitions"), "{stdout}");
    let columns = progress(&runs);
    assert_eq!(last(&columns, "steps/nr_critic_updates"), 200);
    assert_eq!(last(&columns, "steps/nr_policy_updates"), 66);
    let latest = run_dir.join("models/latest");
    let output = crossq(&[
        "--mode",
        "test",
        "--load-model",
        latest.to_str().unwrap(),
        "--nr-test-episodes",
        "2",
    ]);
    let returns = test_mode_returns(&String::from_utf8_lossy(&output.stdout));
    assert!(returns.len() == 2 && returns.iter().all(|r| r.is_finite()), "{returns:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}
