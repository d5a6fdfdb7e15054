//! `redq` run as a user runs it: Pendulum-v1 learning with a fixed seed in about a quarter of SAC's env steps.

use rlx_tests::{binary, last_10_pendulum_episodes, progress};
use std::process::Command;

#[test]
fn pendulum_learns_in_4000_steps() {
    let runs = std::env::temp_dir().join(format!("rlx-redq-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    // 20 critic updates per env step let REDQ learn from 3500 steps after a 500-step warm-up what SAC needs
    // 15k steps for (tests/tests/sac.rs); 32 units keep the 10 x 20 critic passes per step affordable.
    let output = Command::new(binary("redq", "redq"))
        .args(["--env", "Pendulum-v1", "--seed", "1", "--total-timesteps", "4000"])
        .args(["--learning-starts", "500", "--nr-hidden-units", "32"])
        .args(["--logging-frequency", "1000"])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "mean of the last 10 episodes {mean} < -250");
    let columns = progress(&runs);
    assert_eq!(columns["steps/nr_policy_updates"].last().unwrap(), "3500");
    assert_eq!(columns["steps/nr_q_updates"].last().unwrap(), "70000");
    std::fs::remove_dir_all(&runs).unwrap();
}
