//! `sac --env socket` trained end to end on Pendulum-v1 served by the Python Gymnasium client
//! (`clients/python`, run from the test venv), reaching the threshold of the native Pendulum test.

use rlx_tests::{binary, workspace_root};
use std::process::{Command, Stdio};

/// A port nobody listens on right now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn sac_learns_pendulum_served_by_the_python_gymnasium_client() {
    let runs = std::env::temp_dir().join(format!("rlx-socket-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    let port = free_port().to_string();
    let root = workspace_root();
    let python = root.join(".venv/bin/python");
    assert!(python.exists(), "run scripts/setup first (it makes .venv)");
    let mut client = Command::new(&python)
        .args(["-m", "rlx_client", "--env", "Pendulum-v1", "--seed", "1"])
        .args(["--host", "127.0.0.1", "--port", &port])
        .current_dir(root.join("clients/python"))
        .stdout(Stdio::null())
        .spawn()
        .expect("starting the Python client");
    // The native test's settings (tests/tests/sac.rs): 15k steps, 64 units, a log row every 1000 steps.
    let output = Command::new(binary("sac", "sac"))
        .args(["--env", "socket", "--ip", "127.0.0.1", "--port", &port])
        .args(["--total-timesteps", "15000", "--nr-hidden-units", "64"])
        .args(["--logging-frequency", "1000", "--seed", "1"])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        stdout.contains(&format!("waiting for client on port {port}")),
        "{stdout}"
    );
    // sac's exit closes the connection, and the client exits on its own.
    assert!(client.wait().unwrap().success());

    // Pendulum's episodes are 200 steps, so the last two log rows hold the last 10 episodes.
    let text =
        std::fs::read_to_string(runs.join("placeholder/placeholder/run/progress.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = header
        .iter()
        .position(|h| *h == "rollout/episode_return")
        .unwrap();
    let rows: Vec<f64> = lines
        .map(|l| l.split(',').nth(column).unwrap().parse().unwrap())
        .collect();
    let mean = (rows[rows.len() - 1] + rows[rows.len() - 2]) / 2.0;
    assert!(mean >= -250.0, "mean of the last 10 episodes {mean} < -250");
    std::fs::remove_dir_all(&runs).unwrap();
}
