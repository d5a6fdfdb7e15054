//! `tqc` run as a user runs it: Pendulum-v1 learning with a fixed seed, then test mode on the saved model.

use rlx_tests::binary;
use std::process::Command;

#[test]
fn pendulum_learns_and_the_saved_model_tests() {
    let runs = std::env::temp_dir().join(format!("rlx-tqc-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    // sac's budget (tests/tests/sac.rs): 15k steps, 64 units, a log row every 1000 steps. TQC learns
    // Pendulum about as fast as SAC (measured: the last rows at -171 and -123).
    let output = Command::new(binary("tqc", "tqc"))
        .args([
            "--env",
            "Pendulum-v1",
            "--seed",
            "1",
            "--total-timesteps",
            "15000",
        ])
        .args([
            "--nr-hidden-units",
            "64",
            "--logging-frequency",
            "1000",
            "--save-model",
        ])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let run = runs.join("placeholder/placeholder/run");
    let text = std::fs::read_to_string(run.join("progress.csv")).unwrap();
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
    // The quantile critics' loss and values are logged under SAC's names.
    assert!(!rows.last().unwrap()[column("loss/q_loss")].is_empty());

    let test = Command::new(binary("tqc", "tqc"))
        .args([
            "--mode",
            "test",
            "--env",
            "Pendulum-v1",
            "--nr-test-episodes",
            "3",
        ])
        .arg("--load-model")
        .arg(run.join("models/best"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&test.stdout);
    assert!(test.status.success(), "{stdout}");
    assert_eq!(stdout.matches("Episode ").count(), 3, "{stdout}");
    std::fs::remove_dir_all(&runs).unwrap();
}
