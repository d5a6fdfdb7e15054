//! `redq` run as a user runs it: Pendulum-v1 learning with a fixed seed in about a quarter of SAC's env steps.

use rlx_tests::binary;
use std::process::Command;

#[test]
fn pendulum_learns_in_4000_steps() {
    let runs = std::env::temp_dir().join(format!("rlx-redq-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    // 20 critic updates per env step let REDQ learn from 3500 steps after a 500-step warm-up what SAC needs
    // 15k steps for (tests/tests/sac.rs); 32 units keep the 10 x 20 critic passes per step affordable.
    let output = Command::new(binary("redq", "redq"))
        .args([
            "--env",
            "Pendulum-v1",
            "--seed",
            "1",
            "--total-timesteps",
            "4000",
        ])
        .args(["--learning-starts", "500", "--nr-hidden-units", "32"])
        .args(["--logging-frequency", "1000"])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let text =
        std::fs::read_to_string(runs.join("placeholder/placeholder/run/progress.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // Pendulum's episodes are 200 steps, so the last two rows hold the last 10 episodes.
    let returns: Vec<f64> = rows
        .iter()
        .map(|r| r[column("rollout/episode_return")].parse().unwrap())
        .collect();
    let mean = (returns[returns.len() - 1] + returns[returns.len() - 2]) / 2.0;
    assert!(mean >= -250.0, "mean of the last 10 episodes {mean} < -250");
    let last = rows.last().unwrap();
    assert_eq!(last[column("steps/nr_policy_updates")], "3500");
    assert_eq!(last[column("steps/nr_q_updates")], "70000");
    std::fs::remove_dir_all(&runs).unwrap();
}
