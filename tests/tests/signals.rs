//! Stopping and resuming: SIGTERM (a cluster's time limit or preemption), SIGINT (Ctrl-C) and SIGUSR1
//! (`sbatch --signal`) end a run after its current step with `models/latest` saved and exit status 75;
//! `--resume` then finishes it to its full length with each step logged once. Covered: sac and ppo with
//! every signal, tqc, redq, mpo and espo with one each; a second signal exits at once; a run killed before its
//! first checkpoint starts again under `--resume`.

use rlx_tests::{binary, logged_steps, wait_or_kill};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The status of a run a signal stopped, saved and resumable (sysexits' EX_TEMPFAIL).
const STOPPED: i32 = 75;

fn runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-signals-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A short run of `package` on a small env and network, logging often, in `runs`/placeholder/placeholder/run.
fn start(package: &str, runs: &Path, total: u64, extra: &[&str]) -> Child {
    let common: Vec<&str> = match package {
        "ppo" | "espo" => {
            vec!["--env", "cartpole", "--nr-steps", "256", "--nr-hidden-units", "16"]
        }
        // CrossQ names its two widths apart (RL-X's keys).
        "crossq" => vec![
            "--env",
            "pendulum",
            "--learning-starts",
            "300",
            "--critic-nr-hidden-units",
            "16",
            "--policy-nr-hidden-units",
            "16",
            "--batch-size",
            "32",
            "--logging-frequency",
            "100",
        ],
        // DQN: discrete actions.
        "dqn" => vec![
            "--env",
            "cartpole",
            "--learning-starts",
            "300",
            "--nr-hidden-units",
            "16",
            "--batch-size",
            "32",
            "--logging-frequency",
            "100",
        ],
        _ => vec![
            "--env",
            "pendulum",
            "--learning-starts",
            "300",
            "--nr-hidden-units",
            "16",
            "--batch-size",
            "32",
            "--logging-frequency",
            "100",
        ],
    };
    // A flag given in `extra` replaces the default's (clap takes a flag once).
    let common: Vec<&str> =
        common.chunks(2).filter(|pair| !extra.contains(&pair[0])).flatten().copied().collect();
    let total = total.to_string();
    let runs = runs.to_str().unwrap();
    let run = ["--total-timesteps", &total, "--runs-dir", runs, "--run-name", "run"];
    Command::new(binary(package, package))
        .args(common)
        .args(run)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits (at most a minute) until the run has logged a row at `step` or later.
fn wait_for_row(run_dir: &Path, step: u64) {
    let started = Instant::now();
    while !std::fs::read_to_string(run_dir.join("progress.csv")).is_ok_and(|text| {
        text.lines()
            .skip(1)
            .filter_map(|l| l.split(',').next()?.parse::<u64>().ok())
            .any(|s| s >= step)
    }) {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no row at step {step} within a minute"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn send(signal: &str, child: &Child) {
    let status =
        Command::new("kill").args(["-s", signal, &child.id().to_string()]).status().unwrap();
    assert!(status.success(), "kill -s {signal}");
}

fn training_state(run_dir: &Path) -> serde_json::Value {
    let path = run_dir.join("models/latest/training_state.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

/// Stops a run of `package` with `signal` once it has learned a while, checks what it left, resumes it and
/// checks the resumed run finished with every step logged once.
fn stops_and_resumes(package: &str, signal: &str, total: u64, stop_after: u64, extra: &[&str]) {
    let runs = runs_dir(&format!("{package}-{signal}"));
    let run_dir = runs.join("placeholder/placeholder/run");
    let child = start(package, &runs, total, extra);
    wait_for_row(&run_dir, stop_after);
    send(signal, &child);
    let output = wait_or_kill(child, Duration::from_secs(60));
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(STOPPED), "{package} {signal}:\n{stdout}\n{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let line =
        stdout.lines().find(|l| l.contains("stopped: ")).unwrap_or_else(|| panic!("{stdout}"));
    assert!(line.contains(&format!("stopped: SIG{signal} at step ")), "{line}");
    assert!(line.contains(&format!("--resume {}", run_dir.display())), "{line}");
    let stopped_at: u64 =
        line.split(" at step ").nth(1).unwrap().split(':').next().unwrap().parse().unwrap();
    assert!(stopped_at >= stop_after && stopped_at < total, "{line}");
    // models/latest holds the step it stopped at, and the last row is that step.
    let state = training_state(&run_dir);
    assert_eq!(state["global_step"], stopped_at);
    assert!(
        !state["recent_returns"].as_array().unwrap().is_empty(),
        "the last-100 window is saved"
    );
    assert_eq!(*logged_steps(&run_dir).last().unwrap(), stopped_at);
    let updates_at_stop = state["nr_updates"].as_u64().unwrap();
    assert!(updates_at_stop > 0);

    let resumed = Command::new(binary(package, package))
        .args(["--resume", run_dir.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let output = wait_or_kill(resumed, Duration::from_secs(120));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains(&format!("at step {stopped_at}")), "{stdout}");
    assert!(stdout.contains(&format!("done: {total} steps")), "{stdout}");
    let steps = logged_steps(&run_dir);
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "each step logged once, in order: {steps:?}");
    assert_eq!(*steps.last().unwrap(), total);
    // The counters continue (with --save-model false the end is not saved: the stop's checkpoint stays).
    let final_state = training_state(&run_dir);
    if !extra.contains(&"false") {
        assert_eq!(final_state["global_step"], total);
        assert!(final_state["nr_updates"].as_u64().unwrap() > updates_at_stop);
    }
    let done = stdout.lines().find(|l| l.contains("done: ")).unwrap();
    let updates: u64 =
        done.split(" steps, ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!(updates > updates_at_stop, "{done}");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn sac_stops_on_sigterm_and_resumes() {
    stops_and_resumes("sac", "TERM", 2000, 600, &[]);
}

#[test]
fn sac_stops_on_sigint_and_resumes() {
    stops_and_resumes("sac", "INT", 2000, 600, &[]);
}

/// With the replay buffer: the resumed run updates from the transitions it had.
#[test]
fn sac_stops_on_sigusr1_and_resumes_with_its_replay_buffer() {
    stops_and_resumes("sac", "USR1", 2000, 600, &["--save-replay-buffer"]);
}

#[test]
fn ppo_stops_on_sigterm_and_resumes() {
    stops_and_resumes("ppo", "TERM", 8192, 1024, &[]);
}

#[test]
fn ppo_stops_on_sigint_and_resumes() {
    stops_and_resumes("ppo", "INT", 8192, 1024, &[]);
}

/// Even with `--save-model false` a stopped run is saved, so that it can be resumed.
#[test]
fn ppo_stops_on_sigusr1_and_resumes_without_save_model() {
    stops_and_resumes("ppo", "USR1", 8192, 1024, &["--save-model", "false"]);
}

#[test]
fn tqc_stops_on_sigterm_and_resumes() {
    stops_and_resumes("tqc", "TERM", 2000, 600, &[]);
}

#[test]
fn td3_stops_on_sigint_and_resumes() {
    stops_and_resumes("td3", "INT", 2000, 600, &[]);
}

#[test]
fn crossq_stops_on_sigusr1_and_resumes() {
    stops_and_resumes("crossq", "USR1", 1500, 600, &[]);
}

#[test]
fn dqn_stops_on_sigterm_and_resumes() {
    stops_and_resumes("dqn", "TERM", 2000, 600, &[]);
}

#[test]
fn redq_stops_on_sigusr1_and_resumes() {
    stops_and_resumes("redq", "USR1", 1200, 500, &[]);
}

#[test]
fn mpo_stops_on_sigusr1_and_resumes() {
    stops_and_resumes("mpo", "USR1", 2000, 600, &[]);
}

#[test]
fn espo_stops_on_sigint_and_resumes() {
    stops_and_resumes("espo", "INT", 8192, 1024, &[]);
}

/// A second signal before the first one's stop is done exits at once (status 130), and what the last
/// periodic save left stays whole.
#[test]
fn a_second_signal_exits_at_once() {
    let runs = runs_dir("twice");
    let run_dir = runs.join("placeholder/placeholder/run");
    // 256 units: a step takes long enough that both signals land in it. Two different signals, so the
    // kernel cannot merge them into one.
    let child = start(
        "sac",
        &runs,
        100_000,
        &["--save-latest-frequency", "400", "--nr-hidden-units", "256"],
    );
    rlx_tests::wait_for_checkpoint(&run_dir, 400);
    // One shell sends both with its builtin `kill`, microseconds apart: two `kill` processes were far enough
    // apart on a loaded machine (CI) that the first signal's stop had finished before the second came.
    let status = Command::new("sh")
        .args(["-c", "kill -s TERM \"$1\" && kill -s INT \"$1\"", "sh", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success(), "kill -s TERM, then INT");
    let started = Instant::now();
    let output = wait_or_kill(child, Duration::from_secs(30));
    assert_eq!(output.status.code(), Some(130), "{}", String::from_utf8_lossy(&output.stdout));
    assert!(started.elapsed() < Duration::from_secs(5));
    assert!(!String::from_utf8_lossy(&output.stdout).contains("stopped: "));
    let state = training_state(&run_dir);
    assert!(state["global_step"].as_u64().unwrap() >= 400);
    std::fs::remove_dir_all(&runs).unwrap();
}

/// `--resume` of a run killed (SIGKILL: no chance to save) before its first checkpoint starts it from step
/// 0 with its saved configuration and finishes it; the rows the killed process wrote are not kept twice.
#[test]
fn resume_before_the_first_checkpoint_starts_the_run() {
    let runs = runs_dir("no-checkpoint");
    let run_dir = runs.join("placeholder/placeholder/run");
    let mut child = start("sac", &runs, 1500, &[]);
    wait_for_row(&run_dir, 200);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!run_dir.join("models/latest").exists());
    let output = Command::new(binary("sac", "sac"))
        .args(["--resume", run_dir.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains("no checkpoint yet: starting the run from step 0"), "{stdout}");
    assert!(stdout.contains("done: 1500 steps"), "{stdout}");
    let steps = logged_steps(&run_dir);
    assert_eq!(steps, (1..=15).map(|i| i * 100).collect::<Vec<u64>>());
    // The saved configuration was used: 16 units, as the first start had.
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config["config"]["nr_hidden_units"], 16);
    assert_eq!(training_state(&run_dir)["global_step"], 1500);
    std::fs::remove_dir_all(&runs).unwrap();
}
