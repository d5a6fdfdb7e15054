//! `espo` run as a user runs it: CartPole-v1 learning with fixed seeds (RL-X's rollout shape), learning-rate
//! annealing (which crashes in RL-X), and train -> resume -> test.

use rlx_tests::{binary, progress, test_mode_returns};
use std::path::PathBuf;
use std::process::{Command, Output};

fn runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-espo-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn espo(args: &[&str]) -> Output {
    let output = Command::new(binary("espo", "espo")).args(args).output().expect("running espo");
    assert!(
        output.status.success(),
        "espo {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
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

/// 100k steps of RL-X's defaults (one env, 2048-step rollouts, 64-sample minibatches, up to 300 of them)
/// at the paper's 64 hidden units: about 2 s. Measured: all of seeds 1-5 end at 500.
fn cartpole_learns(seed: &str, extra: &[&str]) -> PathBuf {
    let runs = runs_dir(&format!("cartpole-{seed}"));
    let args = [
        &[
            "--env",
            "cartpole",
            "--seed",
            seed,
            "--total-timesteps",
            "100000",
            "--nr-hidden-units",
            "64",
        ][..],
        extra,
        &["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"],
    ]
    .concat();
    let stdout = String::from_utf8(espo(&args).stdout).unwrap();
    let mean = last_10_episode_mean(&stdout);
    assert!(mean >= 475.0, "seed {seed}: mean of the last 10 episodes {mean} < 475");
    runs
}

#[test]
fn cartpole_learns_seed_1() {
    let runs = cartpole_learns("1", &[]);
    // Every iteration stops early or at max_epochs, and logs why.
    let columns = progress(&runs);
    let epochs: Vec<f64> = columns["optim/nr_epochs"].iter().map(|v| v.parse().unwrap()).collect();
    let deltas: Vec<f64> =
        columns["policy_ratio/ratio_delta"].iter().map(|v| v.parse().unwrap()).collect();
    assert!(epochs.iter().all(|&e| (1.0..=300.0).contains(&e)), "{epochs:?}");
    for (e, d) in epochs.iter().zip(&deltas) {
        assert!(*e == 300.0 || *d > 0.25, "stopped after {e} steps at delta {d}");
    }
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn cartpole_learns_seed_2() {
    std::fs::remove_dir_all(cartpole_learns("2", &[])).unwrap();
}

#[test]
fn cartpole_learns_seed_3() {
    std::fs::remove_dir_all(cartpole_learns("3", &[])).unwrap();
}

#[test]
fn learning_rate_annealing_works_and_still_learns() {
    let runs = cartpole_learns("1", &["--anneal-learning-rate"]);
    let rates: Vec<f64> =
        progress(&runs)["lr/learning_rate"].iter().map(|v| v.parse().unwrap()).collect();
    assert!(rates.windows(2).all(|w| w[1] < w[0]), "{rates:?}");
    assert!(*rates.last().unwrap() < 0.05 * 3e-4, "{rates:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn trains_resumes_and_tests() {
    let runs = runs_dir("resume");
    let run_dir = runs.join("placeholder/placeholder/run");
    let runs_arg = runs.to_str().unwrap();
    let common = ["--env", "cartpole", "--nr-steps", "512", "--nr-hidden-units", "16"];
    espo(
        &[
            &common[..],
            &["--total-timesteps", "1024", "--runs-dir", runs_arg],
            &["--run-name", "run"],
        ]
        .concat(),
    );
    // A longer budget given on the command line wins over the saved one; the counters carry on.
    let output = espo(&["--resume", run_dir.to_str().unwrap(), "--total-timesteps", "2048"]);
    assert!(String::from_utf8_lossy(&output.stdout).contains("resumed from"));
    let steps: Vec<u64> =
        progress(&runs)["global_step"].iter().map(|s| s.parse().unwrap()).collect();
    assert_eq!(steps, [512, 1024, 1536, 2048]);

    let latest = run_dir.join("models/latest");
    // No --env: the model is tested on CartPole, where it was trained.
    let output = espo(&[
        "--mode",
        "test",
        "--load-model",
        latest.to_str().unwrap(),
        "--nr-test-episodes",
        "3",
    ]);
    let returns = test_mode_returns(&String::from_utf8_lossy(&output.stdout));
    assert_eq!(returns.len(), 3);
    assert!(returns.iter().all(|r| (1.0..=500.0).contains(r)), "{returns:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}
