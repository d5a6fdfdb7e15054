//! `aqe` run as a user runs it: Pendulum-v1 learning with a fixed seed in a third of SAC's env steps.

use rlx_tests::{binary, last_10_pendulum_episodes, progress};
use std::process::Command;

#[test]
fn pendulum_learns_in_5000_steps() {
    let runs = std::env::temp_dir().join(format!("rlx-aqe-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    // 5 critic updates per env step (of 10 two-headed nets) let AQE learn from 4500 steps after a 500-step
    // warm-up what SAC needs 15k steps for (tests/tests/sac.rs); measured: last rows -216 and -119.
    let output = Command::new(binary("aqe", "aqe"))
        .args(["--env", "Pendulum-v1", "--seed", "1", "--total-timesteps", "5000"])
        .args(["--learning-starts", "500", "--nr-hidden-units", "32"])
        .args(["--logging-frequency", "1000"])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "mean of the last 10 episodes {mean} < -250");
    let columns = progress(&runs);
    assert_eq!(columns["steps/nr_policy_updates"].last().unwrap(), "4500");
    assert_eq!(columns["steps/nr_q_updates"].last().unwrap(), "22500");
    std::fs::remove_dir_all(&runs).unwrap();
}
