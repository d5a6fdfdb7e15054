//! The `envs` command line, run as a user would.

use rlx_tests::run_envs;

fn stdout(args: &[&str]) -> String {
    let output = run_envs(args);
    assert!(
        output.status.success(),
        "envs {args:?} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

fn json_lines(text: &str) -> Vec<serde_json::Value> {
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn list_shows_every_classic_env_with_its_short_name() {
    let listing = stdout(&["list"]);
    for (id, short) in [
        ("CartPole-v1", "cartpole"),
        ("Pendulum-v1", "pendulum"),
        ("MountainCar-v0", "mountain-car"),
        ("MountainCarContinuous-v0", "mountain-car-continuous"),
        ("Acrobot-v1", "acrobot"),
    ] {
        assert!(listing.lines().any(|l| l.starts_with(id) && l.contains(short)), "{id}: {listing}");
    }
}

#[test]
fn info_reports_spaces_and_time_limit() {
    let info: serde_json::Value = serde_json::from_str(&stdout(&["info", "Pendulum-v1"])).unwrap();
    assert_eq!(info["id"], "Pendulum-v1");
    assert_eq!(info["max_episode_steps"], 200);
    assert_eq!(info["action_space"]["kind"], "box");
    assert_eq!(info["action_space"]["high"][0], 2.0);
    assert_eq!(info["observation_space"]["shape"][0], 3);
    let cartpole: serde_json::Value = serde_json::from_str(&stdout(&["info", "cartpole"])).unwrap();
    assert_eq!(cartpole["action_space"], serde_json::json!({"kind": "discrete", "n": 2}));
}

#[test]
fn trace_pendulum_prints_a_start_line_and_200_step_lines() {
    let lines =
        json_lines(&stdout(&["trace", "pendulum", "--seed", "1", "--random-actions", "200"]));
    assert_eq!(lines.len(), 201);
    assert_eq!(lines[0].as_object().unwrap().len(), 1, "the start line holds the observation only");
    for (t, line) in lines[1..].iter().enumerate() {
        let keys: Vec<&String> = line.as_object().unwrap().keys().collect();
        assert_eq!(keys, ["observation", "reward", "terminated", "truncated", "info"], "step {t}");
        assert_eq!(line["observation"].as_array().unwrap().len(), 3);
        assert!(line["reward"].as_f64().unwrap() <= 0.0);
    }
    assert_eq!(lines[200]["truncated"], true, "Pendulum-v1 truncates at 200 steps");
    assert_eq!(lines[199]["truncated"], false);
    // Same seed, same trace.
    assert_eq!(
        stdout(&["trace", "pendulum", "--seed", "1", "--random-actions", "200"]),
        stdout(&["trace", "pendulum", "--seed", "1", "--random-actions", "200"])
    );
}

#[test]
fn trace_starts_from_a_given_state_and_replays_an_action_file() {
    let dir = std::env::temp_dir().join(format!("rlx-trace-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let actions = dir.join("actions.jsonl");
    std::fs::write(&actions, "[1]\n[1]\n[0]\n").unwrap();
    let lines = json_lines(&stdout(&[
        "trace",
        "CartPole-v1",
        "--seed",
        "5",
        "--init-state",
        r#"{"state": [0.1, 0.0, -0.05, 0.0]}"#,
        "--actions",
        actions.to_str().unwrap(),
    ]));
    assert_eq!(lines.len(), 4, "start + one line per action");
    let start: Vec<f32> = serde_json::from_value(lines[0]["observation"].clone()).unwrap();
    assert_eq!(start, [0.1, 0.0, -0.05, 0.0]);
    // One step of explicit Euler moves x by tau * x_dot = 0 and pushes x_dot to the right.
    let first: Vec<f32> = serde_json::from_value(lines[1]["observation"].clone()).unwrap();
    assert_eq!(first[0], 0.1);
    assert!(first[1] > 0.0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn trace_stops_at_the_end_of_the_episode() {
    // Random actions topple the pole long before 300 steps.
    let lines =
        json_lines(&stdout(&["trace", "cartpole", "--seed", "0", "--random-actions", "300"]));
    assert!(lines.len() < 301);
    let last = lines.last().unwrap();
    assert!(last["terminated"] == true || last["truncated"] == true);
}

#[test]
fn bench_reports_steps_per_second() {
    let report: serde_json::Value =
        serde_json::from_str(&stdout(&["bench", "cartpole", "--steps", "20000", "--nr-envs", "4"]))
            .unwrap();
    assert_eq!(report["env"], "CartPole-v1");
    assert_eq!(report["env_steps"], 20000);
    assert!(report["steps_per_second"].as_f64().unwrap() > 0.0);
    assert!(report["episodes"].as_u64().unwrap() > 0);
}

fn error_of(args: &[&str]) -> String {
    let output = run_envs(args);
    assert!(!output.status.success(), "envs {args:?} should fail");
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(!stderr.contains("panicked"), "a clear error, not a panic: {stderr}");
    stderr
}

#[test]
fn bad_input_gets_a_clear_error() {
    let unknown = error_of(&["info", "HalfCheetah-v9"]);
    assert!(
        unknown.contains("unknown env `HalfCheetah-v9`") && unknown.contains("CartPole-v1"),
        "{unknown}"
    );
    let wrong_state = error_of(&[
        "trace",
        "cartpole",
        "--seed",
        "1",
        "--init-state",
        r#"{"state": [1, 2]}"#,
        "--random-actions",
        "3",
    ]);
    assert!(wrong_state.contains("4 values, got 2"), "{wrong_state}");
    let not_json = error_of(&[
        "trace",
        "cartpole",
        "--seed",
        "1",
        "--init-state",
        "{state",
        "--random-actions",
        "3",
    ]);
    assert!(not_json.contains("--init-state is not valid JSON"), "{not_json}");
    let missing =
        error_of(&["trace", "cartpole", "--seed", "1", "--actions", "/nonexistent/actions.jsonl"]);
    assert!(missing.contains("/nonexistent/actions.jsonl"), "{missing}");
    let zero_envs = error_of(&["bench", "cartpole", "--nr-envs", "0"]);
    assert!(zero_envs.contains("--nr-envs"), "{zero_envs}");
}

#[test]
fn mujoco_info_shows_gymnasium_shapes() {
    let v5: serde_json::Value = serde_json::from_str(&stdout(&["info", "humanoid"])).unwrap();
    assert_eq!(v5["id"], "Humanoid-v5");
    assert_eq!(v5["observation_space"]["shape"][0], 348);
    assert_eq!(v5["action_space"]["shape"][0], 17);
    let low: Vec<f32> = serde_json::from_value(v5["action_space"]["low"].clone()).unwrap();
    let high: Vec<f32> = serde_json::from_value(v5["action_space"]["high"].clone()).unwrap();
    assert!(low.iter().all(|&l| l == -0.4) && high.iter().all(|&h| h == 0.4));
    let v4: serde_json::Value = serde_json::from_str(&stdout(&["info", "Humanoid-v4"])).unwrap();
    assert_eq!(v4["observation_space"]["shape"][0], 376);
    let listing = stdout(&["list"]);
    assert_eq!(listing.lines().filter(|l| l.ends_with("mujoco")).count(), 21, "{listing}");
}

#[test]
fn mujoco_trace_starts_from_qpos_and_qvel() {
    // Hopper's default pose, standing still: the first observation is qpos[1:] and zero velocities.
    let state = r#"{"qpos": [0, 1.25, 0, 0, 0, 0], "qvel": [0, 0, 0, 0, 0, 0]}"#;
    let lines = json_lines(&stdout(&[
        "trace",
        "hopper",
        "--seed",
        "0",
        "--init-state",
        state,
        "--random-actions",
        "5",
    ]));
    assert_eq!(lines.len(), 6);
    let start: Vec<f32> = serde_json::from_value(lines[0]["observation"].clone()).unwrap();
    assert_eq!(start, [1.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let info = lines[1]["info"].as_object().unwrap();
    for key in ["reward_forward", "reward_ctrl", "reward_survive", "x_velocity"] {
        assert!(info.contains_key(key), "{info:?}");
    }
}

#[test]
fn missing_mujoco_assets_name_the_setup_command() {
    let output = std::process::Command::new(rlx_tests::binary("envs", "envs"))
        .args(["info", "hopper"])
        .env("RLX_MUJOCO_ASSETS", "/nonexistent/assets")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(stderr.contains("scripts/setup") && stderr.contains("hopper.xml"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn missing_dm_control_assets_name_the_setup_command() {
    let output = std::process::Command::new(rlx_tests::binary("envs", "envs"))
        .args(["info", "dmc/walker-walk"])
        .env("RLX_DMC_ASSETS", "/nonexistent/dmc")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(stderr.contains("scripts/setup") && stderr.contains("walker.xml"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn dm_control_traces_start_from_qpos_qvel_and_the_task_state() {
    let state = r#"{"qpos": [0.0, 0.0], "qvel": [0.0, 0.0], "task": [0.1, 0.05]}"#;
    let output = std::process::Command::new(rlx_tests::binary("envs", "envs"))
        .args(["trace", "dmc/reacher-easy", "--seed", "1", "--random-actions", "3"])
        .args(["--init-state", state])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let lines: Vec<serde_json::Value> = String::from_utf8(output.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    let start: Vec<f32> = serde_json::from_value(lines[0]["observation"].clone()).unwrap();
    // qpos, then target minus fingertip: with both joints at 0 the fingertip lies on the x axis, so the
    // y component is the target's y.
    assert_eq!(&start[..2], &[0.0, 0.0]);
    assert!((start[3] - 0.05).abs() < 1e-6, "{start:?}");
}
