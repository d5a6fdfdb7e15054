//! `tqc` run as a user runs it: Pendulum-v1 learning with a fixed seed, then test mode on the saved model.

use rlx_tests::{binary, last_10_pendulum_episodes, progress};
use std::process::Command;

#[test]
fn pendulum_learns_and_the_saved_model_tests() {
    let runs = std::env::temp_dir().join(format!("rlx-tqc-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    // sac's budget (tests/tests/sac.rs): 15k steps, 64 units, a log row every 1000 steps. TQC learns
    // Pendulum about as fast as SAC (measured: the last rows at -171 and -123).
    let output = Command::new(binary("tqc", "tqc"))
        .args(["--env", "Pendulum-v1", "--seed", "1", "--total-timesteps", "15000"])
        .args(["--nr-hidden-units", "64", "--logging-frequency", "1000", "--save-model"])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let run = runs.join("placeholder/placeholder/run");
    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "mean of the last 10 episodes {mean} < -250");
    // The quantile critics' loss is logged under SAC's name.
    assert!(!progress(&runs)["loss/q_loss"].last().unwrap().is_empty());

    let test = Command::new(binary("tqc", "tqc"))
        .args(["--mode", "test", "--env", "Pendulum-v1", "--nr-test-episodes", "3"])
        .arg("--load-model")
        .arg(run.join("models/best"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&test.stdout);
    assert!(test.status.success(), "{stdout}");
    assert_eq!(stdout.matches("Episode ").count(), 3, "{stdout}");
    std::fs::remove_dir_all(&runs).unwrap();
}
