//! `models/latest` under SIGKILL: a run killed at random moments (many of them while it writes a
//! checkpoint, every 100 steps, replay buffer included) always finds a whole checkpoint to resume from, and
//! the run finishes with the counters of an uninterrupted one.

use rlx_tests::{binary, progress, wait_for_checkpoint};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

const TOTAL: u64 = 20_000;
const LEARNING_STARTS: u64 = 500;

fn sac(args: &[&str]) -> Command {
    let mut command = Command::new(binary("sac", "sac"));
    command.args(args).stdout(Stdio::null()).stderr(Stdio::piped());
    command
}

/// What `models/latest` holds must be one checkpoint: the weights' config, the training state and the
/// replay buffer all of one step.
fn assert_whole_checkpoint(latest: &Path) {
    let read = |name: &str| -> serde_json::Value {
        let text =
            std::fs::read_to_string(latest.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{name} is not whole JSON: {e}"))
    };
    let (info, state) = (read("config.json"), read("training_state.json"));
    assert_eq!(
        info["global_step"], state["global_step"],
        "config.json and training_state.json of one checkpoint"
    );
    assert!(
        latest.join("optimizer.safetensors").is_file()
            && latest.join("replay_buffer.safetensors").is_file()
    );
    // One transition per step into a buffer that never wraps: it writes next where the step count is.
    assert_eq!(state["replay_buffer_next"], state["global_step"], "the replay buffer of that step");
}

#[test]
fn a_run_killed_at_random_moments_always_resumes_with_its_counters() {
    let runs = std::env::temp_dir().join(format!("rlx-checkpoint-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    let run_dir = runs.join("placeholder/placeholder/run");
    let latest = run_dir.join("models/latest");
    let (total, learning_starts) = (TOTAL.to_string(), LEARNING_STARTS.to_string());
    let fresh = [
        "--runs-dir",
        runs.to_str().unwrap(),
        "--run-name",
        "run",
        "--env",
        "pendulum",
        "--seed",
        "5",
        "--total-timesteps",
        &total,
        "--learning-starts",
        &learning_starts,
        "--nr-hidden-units",
        "16",
        "--batch-size",
        "64",
        "--logging-frequency",
        "1000",
        "--save-latest-frequency",
        "100",
        "--save-replay-buffer",
    ];
    // The first run is killed once it has a checkpoint (before one, there is nothing to resume).
    let mut child = sac(&fresh).spawn().unwrap();
    wait_for_checkpoint(&run_dir, 100);
    child.kill().unwrap();
    child.wait().unwrap();
    assert_whole_checkpoint(&latest);

    // Then resumed and killed again after pseudo-random delays (a fixed sequence; where they land in the
    // run depends on the machine's speed), each time finding a whole checkpoint. Checkpoints take about a
    // fifth of this run's time: the same kills of the earlier, file-by-file checkpoints left config.json
    // and training_state.json of different steps in 39 of 300 kills.
    let mut delay: u64 = 12_345;
    let mut kills = 1;
    for _ in 0..40 {
        delay = (delay * 1_103_515_245 + 12_345) % (1 << 31);
        let mut child = sac(&["--resume", run_dir.to_str().unwrap()]).spawn().unwrap();
        std::thread::sleep(Duration::from_millis(30 + delay % 270));
        match child.try_wait().unwrap() {
            Some(status) => {
                let mut stderr = String::new();
                std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
                assert!(status.success(), "a resumed run failed:\n{stderr}");
                break;
            }
            None => {
                child.kill().unwrap();
                child.wait().unwrap();
                kills += 1;
            }
        }
        assert_whole_checkpoint(&latest);
        // Every resume rewrites progress.csv (dropping rows past the checkpoint): never left truncated.
        let csv = std::fs::read_to_string(run_dir.join("progress.csv")).expect("progress.csv");
        assert!(csv.is_empty() || csv.starts_with("global_step"), "{csv}");
    }
    assert!(kills >= 10, "the run should be killed many times, not {kills}");

    // Finish the run.
    let output = sac(&["--resume", run_dir.to_str().unwrap()]).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_whole_checkpoint(&latest);
    let columns = progress(&runs);
    let steps: Vec<u64> = columns["global_step"].iter().map(|s| s.parse().unwrap()).collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "one row per log step, in order: {steps:?}");
    assert_eq!(*steps.last().unwrap(), TOTAL);
    // One update per step from learning_starts on, however often the run was killed.
    let updates: u64 = columns["steps/nr_updates"].last().unwrap().parse().unwrap();
    assert_eq!(updates, TOTAL - LEARNING_STARTS);
    // Only the link and the folder it points to remain: no half-written checkpoints left behind.
    let models: Vec<String> = std::fs::read_dir(run_dir.join("models"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| name.starts_with("latest"))
        .collect();
    assert_eq!(models.len(), 2, "{models:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}
