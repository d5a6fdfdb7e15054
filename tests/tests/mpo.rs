//! `mpo` run as a user runs it: Pendulum-v1 learning with fixed seeds, then train -> resume -> test.

use rlx_tests::{binary, last_10_pendulum_episodes, progress, test_mode_returns};
use std::path::PathBuf;
use std::process::{Command, Output};

fn runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-mpo-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn mpo(args: &[&str]) -> Output {
    let output = Command::new(binary("mpo", "mpo")).args(args).output().expect("running mpo");
    assert!(
        output.status.success(),
        "mpo {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// 20k steps, 32 units, a 1000-step warm-up, and the target and acting networks refreshed 4-5x as often as
/// RL-X's defaults (every 25 updates and 200 steps instead of 100 and 1000): with the defaults the acting
/// policy trails the learner by up to 1400 steps and Pendulum needs 30k steps at 64 units, 4x this test's
/// CPU time. The M-step's KL bound on the standard deviation, 1e-6, keeps exploration near its initial 0.5 the
/// whole run, so these are noisy episodes.
fn pendulum_learns(seed: &str) {
    let runs = runs_dir(&format!("pendulum-{seed}"));
    let runs_arg = runs.to_str().unwrap();
    mpo(&[
        "--env",
        "Pendulum-v1",
        "--seed",
        seed,
        "--total-timesteps",
        "20000",
        "--learning-starts",
        "1000",
        "--nr-hidden-units",
        "32",
        "--actor-update-period",
        "200",
        "--target-network-update-period",
        "25",
        "--logging-frequency",
        "1000",
        "--save-model",
        "false",
        "--runs-dir",
        runs_arg,
        "--run-name",
        "run",
    ]);
    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "seed {seed}: mean of the last 10 episodes {mean} < -250");
    let columns = progress(&runs);
    // One update every 4 steps after the warm-up.
    assert_eq!(columns["steps/nr_updates"].last().unwrap(), "4750");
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
fn trains_resumes_and_tests() {
    let runs = runs_dir("resume");
    let run_dir = runs.join("placeholder/placeholder/run");
    let runs_arg = runs.to_str().unwrap();
    let common = [
        "--env",
        "hopper",
        "--learning-starts",
        "1000",
        "--nr-hidden-units",
        "16",
        "--logging-frequency",
        "100",
    ];
    mpo(&[
        &common[..],
        &["--total-timesteps", "1200", "--save-replay-buffer"],
        &["--runs-dir", runs_arg, "--run-name", "run"],
    ]
    .concat());
    // A longer budget given on the command line wins over the saved one; the counters carry on.
    let output = mpo(&["--resume", run_dir.to_str().unwrap(), "--total-timesteps", "1400"]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("resumed from"), "{stdout}");
    let columns = progress(&runs);
    assert_eq!(columns["global_step"].last().unwrap(), "1400");
    // One update every 4 steps after the 1000-step warm-up.
    assert_eq!(columns["steps/nr_updates"].last().unwrap(), "100");

    let latest = run_dir.join("models/latest");
    let output = mpo(&[
        "--mode",
        "test",
        "--env",
        "hopper",
        "--load-model",
        latest.to_str().unwrap(),
        "--nr-test-episodes",
        "2",
    ]);
    let returns = test_mode_returns(&String::from_utf8_lossy(&output.stdout));
    assert_eq!(returns.len(), 2);
    assert!(returns.iter().all(|r| r.is_finite()), "{returns:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}

/// RL-X's observation normalisation: the statistics come from the sampled batches (observations and next
/// observations of each update), not from the env's observations. So the saved count is 2 x batch x updates.
#[test]
fn observation_statistics_come_from_the_sampled_batches() {
    let runs = runs_dir("normalizer");
    let output = mpo(&[
        "--env",
        "pendulum",
        "--total-timesteps",
        "700",
        "--learning-starts",
        "300",
        "--batch-size",
        "64",
        "--nr-hidden-units",
        "16",
        "--runs-dir",
        runs.to_str().unwrap(),
        "--run-name",
        "run",
    ]);
    assert!(output.status.success());
    let latest = runs.join("placeholder/placeholder/run/models/latest");
    let read = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(latest.join(name)).unwrap()).unwrap()
    };
    let updates = read("training_state.json")["nr_updates"].as_f64().unwrap();
    assert_eq!(updates, 100.0, "one update per 4 steps from step 300");
    let count = read("config.json")["observation_normalizer"]["stats"]["count"].as_f64().unwrap();
    assert_eq!(count, 2.0 * 64.0 * updates);
    let _ = std::fs::remove_dir_all(&runs);
}
