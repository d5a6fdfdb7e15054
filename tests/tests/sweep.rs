//! `scripts/sweep`: a study of seeds x a hyperparameter grid run on this machine and on a real single-node
//! Slurm cluster (`scripts/slurm-local start`, Debian's slurm-wlm and munge), resumed after Ctrl-C and after
//! `scontrol requeue`, and reported (the table's means checked against the runs' own progress.csv).

use rlx_tests::{binary, logged_steps, progress_of, wait_or_kill, workspace_root};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::Once;
use std::time::{Duration, Instant};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-sweep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A Pendulum study of SAC at 16 units: 2 learning rates x 2 seeds, `total` steps each.
fn write_spec(dir: &Path, project: &str, total: u64, extra: &str) -> PathBuf {
    let spec = format!(
        r#"project = "{project}"
algorithm = "sac"
env = "Pendulum-v1"
seeds = [1, 2]
runs-dir = "{runs}"
[flags]
total-timesteps = {total}
learning-starts = 300
nr-hidden-units = 16
batch-size = 32
logging-frequency = 100
save-latest-frequency = 500
[grid]
learning-rate = [3e-4, 1e-3]
{extra}"#,
        runs = dir.join("runs").display()
    );
    let path = dir.join(format!("{project}.toml"));
    std::fs::write(&path, spec).unwrap();
    path
}

fn sweep(args: &[&str]) -> Command {
    // The binary the sweep runs (target/release/sac), built in this test's profile.
    binary("sac", "sac");
    let mut command = Command::new(workspace_root().join("scripts/sweep"));
    command.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    command
}

/// [`sweep`] started with SIGINT ignored, as a script's background job starts its children (an ignored
/// signal stays ignored across `exec`).
fn sweep_with_sigint_ignored(args: &[&str]) -> Command {
    binary("sac", "sac");
    let mut command = Command::new("bash");
    command
        .args(["-c", "trap '' INT; exec \"$0\" \"$@\""])
        .arg(workspace_root().join("scripts/sweep"));
    command.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    command
}

fn sweep_output(args: &[&str], limit: Duration) -> Output {
    wait_or_kill(sweep(args).spawn().unwrap(), limit)
}

fn text(output: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}

fn run_dirs(project: &Path) -> Vec<PathBuf> {
    ["learning-rate=0.0003", "learning-rate=0.001"]
        .iter()
        .flat_map(|e| [1, 2].map(|seed| project.join(e).join(format!("seed-{seed}"))))
        .collect()
}

/// Every run ran to `total` with each step logged once, in order.
fn assert_finished(project: &Path, total: u64) {
    for run_dir in run_dirs(project) {
        let steps = logged_steps(&run_dir);
        assert!(steps.windows(2).all(|w| w[0] < w[1]), "{}: {steps:?}", run_dir.display());
        assert_eq!(steps.last(), Some(&total), "{}", run_dir.display());
    }
}

/// The report's table (report.csv) against the runs' own progress.csv: per experiment the mean and sample
/// standard deviation of the last `rollout/episode_return_last_100`, best first; and a PNG of the curves.
fn assert_report(project: &Path) {
    let output = sweep_output(&["report", project.to_str().unwrap()], Duration::from_secs(120));
    assert!(output.status.success(), "{}", text(&output));
    let mut reader = csv::Reader::from_path(project.join("report.csv")).unwrap();
    let rows: Vec<csv::StringRecord> = reader.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 2, "one row per experiment");
    let mut means = Vec::new();
    for row in &rows {
        let finals: Vec<f64> = [1, 2]
            .iter()
            .map(|seed| {
                let run = project.join(&row[0]).join(format!("seed-{seed}"));
                progress_of(&run)["rollout/episode_return_last_100"]
                    .last()
                    .unwrap()
                    .parse()
                    .unwrap()
            })
            .collect();
        let mean = (finals[0] + finals[1]) / 2.0;
        let std = ((finals[0] - mean).powi(2) + (finals[1] - mean).powi(2)).sqrt(); // n - 1 = 1
        assert_eq!(&row[1], "2");
        let (reported_mean, reported_std): (f64, f64) =
            (row[2].parse().unwrap(), row[3].parse().unwrap());
        assert!((reported_mean - mean).abs() < 1e-9, "{}: {reported_mean} vs {mean}", &row[0]);
        assert!((reported_std - std).abs() < 1e-9, "{}: {reported_std} vs {std}", &row[0]);
        assert_eq!(&row[4], "1500");
        means.push(mean);
    }
    assert!(means[0] >= means[1], "best first: {means:?}");
    assert!(text(&output).contains("learning-rate=0.001"), "{}", text(&output));
    let png = std::fs::read(project.join("report.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 10_000, "a PNG with curves");
}

#[test]
fn a_local_sweep_runs_skips_finished_runs_and_reports() {
    let dir = temp_dir("local");
    let spec = write_spec(&dir, "local", 1500, "");
    let spec = spec.to_str().unwrap();
    let output =
        sweep_output(&["local", spec, "--jobs", "2", "--no-build"], Duration::from_secs(300));
    assert!(output.status.success(), "{}", text(&output));
    let project = dir.join("runs/local");
    assert_finished(&project, 1500);
    // Run again: nothing left to do.
    let again =
        sweep_output(&["local", spec, "--jobs", "2", "--no-build"], Duration::from_secs(60));
    assert!(text(&again).contains("4 finished, 0 to run"), "{}", text(&again));
    assert_report(&project);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Ctrl-C (SIGINT to the sweep's whole process group, as a terminal sends it) stops every run after its
/// step, saved, and starts no other; the same command again resumes them to the end. Also where the sweep
/// was started with SIGINT ignored (the runs stop on it regardless, so the sweep must too).
#[test]
fn a_local_sweep_stopped_by_ctrl_c_resumes_when_run_again() {
    for (name, ignored_at_start) in [("ctrl-c", false), ("ctrl-c-ignored", true)] {
        stop_with_ctrl_c_and_resume(name, ignored_at_start);
    }
}

fn stop_with_ctrl_c_and_resume(name: &str, ignored_at_start: bool) {
    let dir = temp_dir(name);
    let spec = write_spec(&dir, name, 20_000, "");
    let spec = spec.to_str().unwrap();
    let args = ["local", spec, "--jobs", "2", "--no-build"];
    let mut command = match ignored_at_start {
        true => sweep_with_sigint_ignored(&args),
        false => sweep(&args),
    };
    let child = command.process_group(0).spawn().unwrap();
    let project = dir.join("runs").join(name);
    let first = project.join("learning-rate=0.0003/seed-1/models/latest/training_state.json");
    let started = Instant::now();
    while !first.exists() {
        assert!(started.elapsed() < Duration::from_secs(120), "no checkpoint within 2 minutes");
        std::thread::sleep(Duration::from_millis(50));
    }
    let group = format!("-{}", child.id());
    assert!(Command::new("kill").args(["-s", "INT", "--", &group]).status().unwrap().success());
    let output = wait_or_kill(child, Duration::from_secs(60));
    assert_eq!(output.status.code(), Some(1), "{}", text(&output));
    assert!(text(&output).contains("2 run(s) stopped, saved"), "{}", text(&output));
    assert!(
        !text(&output).contains("learning-rate=0.001"),
        "no run started after Ctrl-C: {}",
        text(&output)
    );
    let log =
        std::fs::read_to_string(project.join("learning-rate=0.0003/seed-1/sweep.log")).unwrap();
    assert!(log.contains("stopped: SIGINT at step"), "{log}");

    let output =
        sweep_output(&["local", spec, "--jobs", "2", "--no-build"], Duration::from_secs(600));
    assert!(output.status.success(), "{}", text(&output));
    assert!(text(&output).contains("0 finished, 4 to run"), "{}", text(&output));
    for run_dir in run_dirs(&project) {
        let steps = logged_steps(&run_dir);
        assert!(steps.windows(2).all(|w| w[0] < w[1]), "{}: {steps:?}", run_dir.display());
        assert_eq!(steps.last(), Some(&20_000));
    }
    let log =
        std::fs::read_to_string(project.join("learning-rate=0.0003/seed-1/sweep.log")).unwrap();
    assert!(log.contains("resumed from"), "{log}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_specs_are_refused_before_anything_runs() {
    let dir = temp_dir("bad");
    let cases: [(&str, &str, &str); 5] = [
        ("algorithm", "algorithm = \"sac\"", "algorithm = \"sak\""),
        ("flag", "batch-size = 32", "batch-sise = 32"),
        ("value", "batch-size = 32", "batch-size = -32"),
        ("no-seeds", "seeds = [1, 2]", "seeds = []"),
        ("reserved", "batch-size = 32", "seed = 3"),
    ];
    let expected = [
        "unknown algorithm 'sak'",
        "refused its flags: error: unexpected argument '--batch-sise'",
        "refused its flags",
        "`seeds` must be a non-empty list",
        "`seed` is set by the sweep",
    ];
    for ((name, from, to), expected) in cases.iter().zip(expected) {
        let good = std::fs::read_to_string(write_spec(&dir, name, 1500, "")).unwrap();
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, good.replace(from, to)).unwrap();
        for mode in ["local", "slurm"] {
            let output = sweep_output(
                &[mode, path.to_str().unwrap(), "--no-build"],
                Duration::from_secs(60),
            );
            let text = text(&output);
            assert_eq!(output.status.code(), Some(2), "{name} {mode}: {text}");
            assert!(text.starts_with("sweep: ") && text.contains(expected), "{name}: {text}");
            assert!(!text.contains("Traceback"), "{text}");
            assert!(!dir.join("runs").join(name).exists(), "{name}: nothing written");
        }
    }
    // A time-limit warning the batch shell would never see (no B:).
    let spec = write_spec(&dir, "signal", 1500, "[slurm]\nsignal = \"USR1@60\"\n");
    let output = sweep_output(
        &["slurm", spec.to_str().unwrap(), "--dry-run", "--no-build"],
        Duration::from_secs(60),
    );
    assert_eq!(output.status.code(), Some(2), "{}", text(&output));
    assert!(text(&output).contains("B:USR1@<seconds>"), "{}", text(&output));
    // sbatch missing (a machine that is not a Slurm login node): said before anything is written.
    let spec = write_spec(&dir, "no-sbatch", 1500, "");
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    for tool in ["bash", "dirname", "python3"] {
        let path = Command::new("sh").args(["-c", &format!("command -v {tool}")]).output().unwrap();
        let path = String::from_utf8_lossy(&path.stdout).trim().to_string();
        std::os::unix::fs::symlink(path, bin.join(tool)).unwrap();
    }
    let output =
        sweep(&["slurm", spec.to_str().unwrap(), "--no-build"]).env("PATH", &bin).output().unwrap();
    assert_eq!(output.status.code(), Some(2), "{}", text(&output));
    assert!(text(&output).contains("sbatch not found"), "{}", text(&output));
    assert!(!dir.join("runs/no-sbatch").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

static CLUSTER: Once = Once::new();

/// The single-node cluster, started once per test process (installed with apt when missing).
fn cluster() {
    CLUSTER.call_once(|| {
        let output = Command::new(workspace_root().join("scripts/slurm-local"))
            .arg("start")
            .output()
            .unwrap();
        assert!(output.status.success(), "scripts/slurm-local start failed: {}", text(&output));
    });
}

fn submit(spec: &Path) -> String {
    let output =
        sweep_output(&["slurm", spec.to_str().unwrap(), "--no-build"], Duration::from_secs(60));
    assert!(output.status.success(), "{}", text(&output));
    String::from_utf8_lossy(&output.stdout).lines().last().unwrap().trim().to_string()
}

/// Waits (at most `limit`) until the job array has left the queue.
fn wait_for_job(job: &str, limit: Duration) {
    let started = Instant::now();
    loop {
        let queue = Command::new("squeue").args(["-h", "-j", job, "-o", "%i %T"]).output().unwrap();
        let queue = String::from_utf8_lossy(&queue.stdout).to_string();
        if queue.trim().is_empty() {
            return;
        }
        assert!(started.elapsed() < limit, "job {job} still queued after {limit:?}: {queue}");
        std::thread::sleep(Duration::from_millis(500));
    }
}

#[test]
fn a_slurm_sweep_runs_every_task_and_reports() {
    cluster();
    let dir = temp_dir("slurm");
    let spec = write_spec(&dir, "slurm", 1500, "[slurm]\ncpus-per-task = 1\ntime = \"00:10:00\"\n");
    let dry = sweep_output(
        &["slurm", spec.to_str().unwrap(), "--dry-run", "--no-build"],
        Duration::from_secs(60),
    );
    let script = String::from_utf8_lossy(&dry.stdout).to_string();
    assert!(!dir.join("runs/slurm").exists(), "a dry run writes nothing");
    for line in [
        "#SBATCH --array=0-3",
        "#SBATCH --requeue",
        "#SBATCH --signal=B:USR1@120",
        "#SBATCH --time=00:10:00",
        "--resume",
    ] {
        assert!(script.contains(line), "{line} missing from:\n{script}");
    }
    let job = submit(&spec);
    wait_for_job(&job, Duration::from_secs(300));
    let project = dir.join("runs/slurm");
    assert_finished(&project, 1500);
    assert_report(&project);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Submits a one-run study (12000 steps, a checkpoint every 500 with the replay buffer) and waits for its
/// first checkpoint; returns the array task's id and the run folder.
fn submit_one_run_after_its_first_checkpoint(dir: &Path) -> (String, String, PathBuf) {
    let spec = dir.join("one.toml");
    let runs = dir.join("runs");
    std::fs::write(
        &spec,
        format!(
            r#"project = "one"
algorithm = "sac"
env = "Pendulum-v1"
seeds = [1]
runs-dir = "{}"
[flags]
total-timesteps = 12000
learning-starts = 300
nr-hidden-units = 16
batch-size = 32
logging-frequency = 500
save-latest-frequency = 500
save-replay-buffer = true
[slurm]
cpus-per-task = 1
"#,
            runs.display()
        ),
    )
    .unwrap();
    let job = submit(&spec);
    let run_dir = runs.join("one/base/seed-1");
    rlx_tests::wait_for_checkpoint(&run_dir, 500);
    (job.clone(), format!("{job}_0"), run_dir)
}

fn log_of(run_dir: &Path) -> String {
    std::fs::read_to_string(run_dir.join("sweep.log")).unwrap()
}

/// Waits until the requeued `task` runs again. Slurm holds a requeued job back for two minutes (pending,
/// reason BeginTime), so this lets it start sooner once it is in that state; not at once: slurmd refuses
/// to launch a job whose credential is from the same second as the revocation of its previous run's ("Job
/// credential revoked", and the job ends failed), so 3 s later.
fn start_requeued_task(task: &str, run_dir: &Path) {
    let started = Instant::now();
    let mut held_since = None;
    while !log_of(run_dir).contains("restart 1") {
        assert!(
            started.elapsed() < Duration::from_secs(200),
            "never restarted:\n{}",
            log_of(run_dir)
        );
        let state =
            Command::new("squeue").args(["-h", "-j", task, "-o", "%T:%r"]).output().unwrap();
        if String::from_utf8_lossy(&state.stdout).trim() == "PENDING:BeginTime" {
            let since = *held_since.get_or_insert_with(Instant::now);
            if since.elapsed() > Duration::from_secs(3) {
                let update = format!("JobId={task}");
                Command::new("scontrol")
                    .args(["update", &update, "StartTime=now"])
                    .output()
                    .unwrap();
            }
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// The run stopped on `signal`, was resumed from the step it stopped at and finished with every step logged
/// once and, its replay buffer saved, as many updates as an uninterrupted run (12000 - 300).
fn assert_resumed_after(signal: &str, run_dir: &Path) {
    let log = log_of(run_dir);
    let stop = format!("stopped: {signal} at step ");
    let stopped_at: u64 = log
        .split(&stop)
        .nth(1)
        .unwrap_or_else(|| panic!("no `{stop}` in:\n{log}"))
        .split(':')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let resumed = format!("resumed from {}/models/latest at step {stopped_at}", run_dir.display());
    assert!(log.contains(&resumed), "{log}");
    let steps = logged_steps(run_dir);
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "each step once: {steps:?}");
    assert_eq!(steps.last(), Some(&12_000));
    let done = log.lines().find(|l| l.contains("done: ")).unwrap();
    assert!(done.contains("done: 12000 steps, 11700 updates"), "{done}");
}

/// `scontrol requeue` of a running task after its first checkpoint: Slurm sends SIGTERM to the job's
/// processes, the run stops saved, and the task Slurm requeued resumes it.
#[test]
fn a_requeued_slurm_task_resumes_its_run() {
    cluster();
    let dir = temp_dir("requeue");
    let (job, task, run_dir) = submit_one_run_after_its_first_checkpoint(&dir);
    let requeue = Command::new("scontrol").args(["requeue", &task]).output().unwrap();
    assert!(requeue.status.success(), "{}", text(&requeue));
    start_requeued_task(&task, &run_dir);
    wait_for_job(&job, Duration::from_secs(300));
    assert_resumed_after("SIGTERM", &run_dir);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The warning ahead of the time limit (`--signal=B:USR1@120`; sent here by hand with `scancel --signal
/// USR1 --batch`): the batch shell passes it to the run, which stops saved, and the task requeues itself.
#[test]
fn a_task_warned_of_its_time_limit_requeues_itself_and_resumes() {
    cluster();
    let dir = temp_dir("time-limit");
    let (job, task, run_dir) = submit_one_run_after_its_first_checkpoint(&dir);
    let warn =
        Command::new("scancel").args(["--signal", "USR1", "--batch", &task]).output().unwrap();
    assert!(warn.status.success(), "{}", text(&warn));
    start_requeued_task(&task, &run_dir);
    wait_for_job(&job, Duration::from_secs(300));
    assert!(log_of(&run_dir).contains("ahead of the time limit and saved; requeueing"));
    assert_resumed_after("SIGUSR1", &run_dir);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `scancel`: the run stops saved (resumable by a later `sweep slurm`), and the task stays cancelled.
#[test]
fn a_cancelled_task_stays_cancelled_and_resumable() {
    cluster();
    let dir = temp_dir("cancel");
    let (job, task, run_dir) = submit_one_run_after_its_first_checkpoint(&dir);
    let cancel = Command::new("scancel").arg(&task).output().unwrap();
    assert!(cancel.status.success(), "{}", text(&cancel));
    wait_for_job(&job, Duration::from_secs(60));
    std::thread::sleep(Duration::from_secs(3));
    let log = log_of(&run_dir);
    assert!(log.contains("stopped: SIGTERM at step"), "{log}");
    assert!(!log.contains("requeueing") && !log.contains("restart 1"), "{log}");
    let queue = Command::new("squeue").args(["-h", "-j", &job]).output().unwrap();
    assert!(String::from_utf8_lossy(&queue.stdout).trim().is_empty(), "still queued");
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("models/latest/training_state.json")).unwrap(),
    )
    .unwrap();
    assert!(state["global_step"].as_u64().unwrap() >= 500);
    std::fs::remove_dir_all(&dir).unwrap();
}
