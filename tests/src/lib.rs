//! Helpers for the workspace's end-to-end tests (in `tests/tests/`), which run the binaries as a user would.

use std::path::PathBuf;
use std::process::{Child, Command, Output};
use std::sync::Once;
use std::time::{Duration, Instant};

static BUILD: Once = Once::new();

/// The root of the workspace.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Path of binary `bin` of package `package`, built first (in the profile these tests run in) so a test
/// never runs a stale binary. Cargo builds no binaries of other packages for a crate's tests by itself.
pub fn binary(package: &str, bin: &str) -> PathBuf {
    let test_exe = std::env::current_exe().expect("path of the test binary");
    // target/<profile>/deps/<test> -> target/<profile>
    let profile_dir = test_exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("test binaries live in target/<profile>/deps")
        .to_path_buf();
    let release = profile_dir.file_name().is_some_and(|n| n == "release");
    BUILD.call_once(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut build = Command::new(cargo);
        build.current_dir(workspace_root()).args(["build", "--quiet", "--workspace", "--bins"]);
        // The same features as the test build, so the binaries are not rebuilt without them.
        if cfg!(feature = "atari") {
            build.args(["--features", "envs/atari,ppo/atari"]);
        }
        if release {
            build.arg("--release");
        }
        let status = build.status().expect("running cargo build");
        assert!(status.success(), "cargo build of the workspace's binaries failed");
    });
    let path = profile_dir.join(bin);
    assert!(path.exists(), "{} was not built by package {package}", path.display());
    path
}

/// Waits for `child` (spawned with piped stdout and stderr) for at most `limit`, reading both pipes as it
/// runs so a chatty child cannot block on a full pipe. A child still running at the deadline is killed and
/// the test fails with what it printed: a trainer that waits for a client that never comes (the client
/// failed first) fails the test instead of hanging the suite.
pub fn wait_or_kill(mut child: Child, limit: Duration) -> Output {
    use std::io::Read;
    fn drain(pipe: Option<impl Read + Send + 'static>) -> std::thread::JoinHandle<Vec<u8>> {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            if let Some(mut pipe) = pipe {
                let _ = pipe.read_to_end(&mut bytes);
            }
            bytes
        })
    }
    let (stdout, stderr) = (drain(child.stdout.take()), drain(child.stderr.take()));
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(status) = child.try_wait().expect("polling the child") {
            break Some(status);
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let output = Output {
        status: status.unwrap_or_else(|| child.wait().expect("reaping the killed child")),
        stdout: stdout.join().unwrap(),
        stderr: stderr.join().unwrap(),
    };
    assert!(
        status.is_some(),
        "still running after {limit:?}, killed\nstdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// Runs `envs` with `args` and returns its output.
pub fn run_envs(args: &[&str]) -> Output {
    Command::new(binary("envs", "envs")).args(args).output().expect("running envs")
}

/// The `progress.csv` of the run named `run` in `runs` (default project and experiment folders), as
/// column name -> the column's cells, one per logged row.
pub fn progress(runs: &std::path::Path) -> std::collections::BTreeMap<String, Vec<String>> {
    progress_of(&runs.join("placeholder/placeholder/run"))
}

/// The logged steps of the run in `run_dir`, in file order.
pub fn logged_steps(run_dir: &std::path::Path) -> Vec<u64> {
    progress_of(run_dir)["global_step"].iter().map(|s| s.parse().expect("a step")).collect()
}

/// The `progress.csv` of the run in `run_dir`, as column name -> the column's cells, one per logged row.
pub fn progress_of(run_dir: &std::path::Path) -> std::collections::BTreeMap<String, Vec<String>> {
    let path = run_dir.join("progress.csv");
    let mut reader =
        csv::Reader::from_path(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let header: Vec<String> =
        reader.headers().expect("a header row").iter().map(String::from).collect();
    let mut columns: std::collections::BTreeMap<String, Vec<String>> =
        header.iter().map(|h| (h.clone(), Vec::new())).collect();
    for record in reader.records() {
        let record = record.unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
        for (name, cell) in header.iter().zip(record.iter()) {
            columns.get_mut(name).expect("a header name").push(cell.to_string());
        }
    }
    columns
}

/// Pendulum-v1 ends every episode at 200 steps, so with a log row every 1000 steps the last two rows of
/// `rollout/episode_return` hold exactly the last 10 training episodes: their mean.
pub fn last_10_pendulum_episodes(runs: &std::path::Path) -> f64 {
    let returns = &progress(runs)["rollout/episode_return"];
    let last: Vec<f64> =
        returns[returns.len() - 2..].iter().map(|r| r.parse().expect("a logged return")).collect();
    (last[0] + last[1]) / 2.0
}

/// The returns of `--mode test`'s `Episode i - Return: x` lines.
pub fn test_mode_returns(stdout: &str) -> Vec<f64> {
    stdout
        .lines()
        .filter_map(|l| l.strip_prefix("Episode ").and_then(|rest| rest.split("Return: ").nth(1)))
        .map(|r| r.trim().parse().expect("a number after `Return: `"))
        .collect()
}

/// Waits (at most 2 minutes) until the run in `run_dir` has a latest checkpoint at step `min_step` or
/// later, and returns its step.
pub fn wait_for_checkpoint(run_dir: &std::path::Path, min_step: u64) -> u64 {
    let state_path = run_dir.join("models/latest/training_state.json");
    let started = std::time::Instant::now();
    loop {
        let step = std::fs::read_to_string(&state_path)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["global_step"].as_u64());
        match step {
            Some(step) if step >= min_step => return step,
            _ if started.elapsed().as_secs() > 120 => {
                panic!("no checkpoint past step {min_step} within 2 minutes")
            }
            _ => std::thread::sleep(std::time::Duration::from_millis(20)),
        }
    }
}
