//! The run folder a training run leaves behind: config.json, progress.csv and a TensorBoard file that
//! TensorBoard itself reads back.

use envs::logging::{Logger, ResumeAt, RunArgs};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn temp_runs_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-logging-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn run_args(runs_dir: &Path, track_tb: bool) -> RunArgs {
    RunArgs {
        project_name: "proj".into(),
        exp_name: "exp".into(),
        run_name: "run1".into(),
        track_console: true,
        track_tb,
        runs_dir: runs_dir.to_path_buf(),
    }
}

/// Logs three steps, with `eval/episode_return` appearing only at the second.
fn log_three_steps(logger: &mut Logger) {
    logger.add("loss/q_loss", 1.0);
    logger.add("loss/q_loss", 2.0);
    logger.add_episodes(&[envs::EpisodeEnd {
        env_index: 0,
        episode_return: -150.5,
        episode_length: 200,
    }]);
    logger.write(1000).unwrap();
    logger.add("loss/q_loss", 0.5);
    logger.add("eval/episode_return", -120.0);
    logger.write(2000).unwrap();
    logger.add("loss/q_loss", 0.25);
    logger.write(3000).unwrap();
}

#[test]
fn run_folder_holds_config_and_progress_csv() {
    let runs = temp_runs_dir("csv");
    let config = serde_json::json!({"learning_rate": 0.0003, "env": "pendulum"});
    let mut logger = Logger::create(&run_args(&runs, false), &config, 3000).unwrap();
    log_three_steps(&mut logger);
    let run_dir = runs.join("proj/exp/run1");
    assert_eq!(logger.run_dir(), run_dir);
    assert!(run_dir.join("models").is_dir());

    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(saved["config"]["learning_rate"], 0.0003);
    assert!(saved["command_line"].as_array().is_some_and(|a| !a.is_empty()));

    let csv = std::fs::read_to_string(run_dir.join("progress.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 4, "{csv}");
    let header: Vec<&str> = lines[0].split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let cell =
        |row: usize, name: &str| lines[row].split(',').nth(column(name)).unwrap().to_string();
    assert_eq!(cell(1, "global_step"), "1000");
    assert_eq!(cell(1, "loss/q_loss"), "1.5", "the mean of the values added");
    assert_eq!(cell(1, "rollout/episode_return"), "-150.5");
    assert_eq!(cell(1, "eval/episode_return"), "", "a column added later is blank before");
    assert_eq!(cell(2, "eval/episode_return"), "-120");
    assert_eq!(cell(3, "loss/q_loss"), "0.25");
    assert_eq!(cell(3, "steps/nr_episodes"), "1");
    // The 100-episode running mean (SB3's ep_rew_mean) is written at every row once an episode ended,
    // also at rows where none ended.
    assert_eq!(cell(1, "rollout/episode_return_last_100"), "-150.5");
    assert_eq!(cell(3, "rollout/episode_return_last_100"), "-150.5");
    assert_eq!(cell(3, "rollout/episode_return"), "");
    assert!(lines.iter().all(|l| l.split(',').count() == header.len()), "{csv}");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn tensorboard_reads_back_every_scalar() {
    let runs = temp_runs_dir("tb");
    let mut logger = Logger::create(&run_args(&runs, true), &serde_json::json!({}), 3000).unwrap();
    log_three_steps(&mut logger);
    drop(logger);

    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    assert!(python.exists(), "{} is missing: run scripts/setup", python.display());
    let output = Command::new(&python)
        .arg(root.join("scripts/read_tensorboard.py"))
        .arg(runs.join("proj/exp/run1"))
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let mut scalars: BTreeMap<(String, i64), f64> = BTreeMap::new();
    for line in String::from_utf8(output.stdout).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let key = (v["tag"].as_str().unwrap().to_string(), v["step"].as_i64().unwrap());
        scalars.insert(key, v["value"].as_f64().unwrap());
    }
    let at = |tag: &str, step: i64| scalars.get(&(tag.to_string(), step)).copied();
    assert_eq!(at("loss/q_loss", 1000), Some(1.5));
    assert_eq!(at("loss/q_loss", 2000), Some(0.5));
    assert_eq!(at("loss/q_loss", 3000), Some(0.25));
    assert_eq!(at("rollout/episode_return", 1000), Some(-150.5));
    assert_eq!(at("rollout/episode_length", 1000), Some(200.0));
    assert_eq!(at("eval/episode_return", 2000), Some(-120.0));
    assert_eq!(at("steps/nr_env_steps", 3000), Some(3000.0));
    assert!(at("time/sps", 3000).is_some());
    assert_eq!(at("rollout/episode_return_last_100", 3000), Some(-150.5));
    // 3 writes: 3 x (q_loss + nr_env_steps + nr_episodes + sps + last-100 mean) + 2 episode metrics + 1
    // eval metric.
    assert_eq!(scalars.len(), 18, "{scalars:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn a_resumed_run_keeps_rows_up_to_its_checkpoint_and_appends() {
    let runs = temp_runs_dir("resume");
    let args = run_args(&runs, false);
    let mut logger = Logger::create(&args, &serde_json::json!({}), 3000).unwrap();
    log_three_steps(&mut logger);
    drop(logger);
    let again = Logger::create(&args, &serde_json::json!({}), 3000).err().unwrap().to_string();
    assert!(again.contains("already holds a run"), "{again}");

    // A checkpoint at step 2000: the row of step 3000 is logged again by the resumed process.
    let at = ResumeAt { global_step: 2000, nr_episodes: 1, recent_returns: vec![-150.5] };
    let mut resumed = Logger::resume(&args, 4000, at).unwrap();
    assert_eq!(resumed.nr_episodes(), 1);
    // The window of the last 100 episodes continues from the checkpoint's, not empty.
    assert_eq!(resumed.recent_return(), Some(-150.5));
    resumed.add_episodes(&[envs::EpisodeEnd {
        env_index: 0,
        episode_return: -50.5,
        episode_length: 200,
    }]);
    assert_eq!(resumed.recent_return(), Some(-100.5));
    resumed.add("loss/q_loss", 0.125);
    resumed.write(3000).unwrap();
    let csv = std::fs::read_to_string(runs.join("proj/exp/run1/progress.csv")).unwrap();
    let steps: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(steps, ["1000", "2000", "3000"], "{csv}");
    assert!(csv.lines().last().unwrap().contains("0.125"), "{csv}");
    std::fs::remove_dir_all(&runs).unwrap();
}

/// Every (tag, step) of a run folder's event files as TensorBoard's own reader sees them, with how often
/// each appears.
fn tensorboard_scalars(run_dir: &Path) -> BTreeMap<(String, i64), Vec<f64>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    assert!(python.exists(), "{} is missing: run scripts/setup", python.display());
    let output = Command::new(&python)
        .arg(root.join("scripts/read_tensorboard.py"))
        .arg(run_dir)
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let mut scalars: BTreeMap<(String, i64), Vec<f64>> = BTreeMap::new();
    for line in String::from_utf8(output.stdout).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let key = (v["tag"].as_str().unwrap().to_string(), v["step"].as_i64().unwrap());
        scalars.entry(key).or_default().push(v["value"].as_f64().unwrap());
    }
    scalars
}

#[test]
fn a_resumed_run_shows_each_step_once_in_tensorboard() {
    let runs = temp_runs_dir("tb-resume");
    let args = run_args(&runs, true);
    let mut logger = Logger::create(&args, &serde_json::json!({}), 3000).unwrap();
    log_three_steps(&mut logger);
    drop(logger);
    // Resumed (in the same second: a second event file) from a checkpoint at 2000: 3000 is logged again.
    let at = ResumeAt { global_step: 2000, nr_episodes: 1, recent_returns: vec![-150.5] };
    let mut resumed = Logger::resume(&args, 4000, at).unwrap();
    resumed.add("loss/q_loss", 0.125);
    resumed.write(3000).unwrap();
    resumed.add("loss/q_loss", 0.0625);
    resumed.write(4000).unwrap();
    drop(resumed);
    let files = std::fs::read_dir(runs.join("proj/exp/run1"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains("tfevents"))
        .count();
    assert_eq!(files, 2);
    let scalars = tensorboard_scalars(&runs.join("proj/exp/run1"));
    let q = |step: i64| scalars.get(&("loss/q_loss".to_string(), step)).cloned();
    assert_eq!(q(1000), Some(vec![1.5]));
    assert_eq!(q(2000), Some(vec![0.5]), "the checkpoint's own step is kept, as in progress.csv");
    assert_eq!(q(3000), Some(vec![0.125]), "the step logged before the kill is dropped");
    assert_eq!(q(4000), Some(vec![0.0625]));
    // A tag the resumed run did not log again is dropped past the checkpoint too.
    assert_eq!(scalars.get(&("rollout/episode_return".to_string(), 1000)), Some(&vec![-150.5]));
    assert!(scalars.keys().all(|(_, step)| *step <= 4000));
    assert!(scalars.values().all(|values| values.len() == 1), "{scalars:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn env_infos_of_every_copy_count_towards_the_logged_mean() {
    let runs = temp_runs_dir("env-infos");
    let mut logger = Logger::create(&run_args(&runs, false), &serde_json::json!({}), 10).unwrap();
    let names = ["speed".to_string(), "height".to_string()];
    // Two copies per step: (speed, height) = (1, 10) and (3, 30), then (5, 50) and (7, 70).
    logger.add_env_infos(&names, &[1.0, 10.0, 3.0, 30.0]);
    logger.add_env_infos(&names, &[5.0, 50.0, 7.0, 70.0]);
    logger.write(2).unwrap();
    let text = std::fs::read_to_string(logger.run_dir().join("progress.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    let value =
        |tag: &str| -> f64 { row[header.iter().position(|h| *h == tag).unwrap()].parse().unwrap() };
    assert_eq!(value("env_info/speed"), 4.0);
    assert_eq!(value("env_info/height"), 40.0);
    std::fs::remove_dir_all(&runs).unwrap();
}
