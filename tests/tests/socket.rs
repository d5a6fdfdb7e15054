//! `sac --env socket` trained end to end on Pendulum-v1 served by the Python Gymnasium client
//! (`clients/python`, run from the test venv), reaching the threshold of the native Pendulum test.

use rlx_tests::{binary, last_10_pendulum_episodes, wait_or_kill, workspace_root};
use std::process::{Command, Stdio};
use std::time::Duration;

/// A port nobody listens on right now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn sac_learns_pendulum_served_by_the_python_gymnasium_client() {
    let runs = std::env::temp_dir().join(format!("rlx-socket-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    let port = free_port().to_string();
    let root = workspace_root();
    let python = root.join(".venv/bin/python");
    assert!(python.exists(), "run scripts/setup first (it makes .venv)");
    // The binary before the clients: they give up connecting after a minute, and a build can take longer.
    let sac = binary("sac", "sac");
    // The server needs a token (from the environment, as PROTOCOL.md advises); the client has it, and an
    // intruder with a wrong one is refused without disturbing training.
    let client_with = |token: &str| {
        Command::new(&python)
            .args(["-m", "rlx_client", "--env", "Pendulum-v1", "--seed", "1"])
            .args(["--host", "127.0.0.1", "--port", &port, "--token", token])
            .current_dir(root.join("clients/python"))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting the Python client")
    };
    let intruder = client_with("guessed");
    let mut client = client_with("s3cret-for-this-test");
    // The native test's settings (tests/tests/sac.rs): 15k steps, 64 units, a log row every 1000 steps.
    let trainer = Command::new(sac)
        .env("RLX_SOCKET_TOKEN", "s3cret-for-this-test")
        .args(["--env", "socket", "--ip", "127.0.0.1", "--port", &port])
        .args(["--total-timesteps", "15000", "--nr-hidden-units", "64"])
        .args(["--logging-frequency", "1000", "--seed", "1"])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let output = wait_or_kill(trainer, Duration::from_secs(600));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains(&format!("waiting for client on port {port}")), "{stdout}");
    // sac's exit closes the connection, and the client exits on its own.
    assert!(client.wait().unwrap().success());
    let intruder = intruder.wait_with_output().unwrap();
    let intruder_said = String::from_utf8_lossy(&intruder.stderr);
    assert!(
        !intruder.status.success() && intruder_said.contains("refused this client"),
        "{intruder_said}"
    );
    assert!(stdout.contains("refused the connection"), "{stdout}");
    let config =
        std::fs::read_to_string(runs.join("placeholder/placeholder/run/config.json")).unwrap();
    assert!(
        !config.contains("s3cret") && !config.contains("socket_token"),
        "the token stays out of config.json"
    );

    let mean = last_10_pendulum_episodes(&runs);
    assert!(mean >= -250.0, "mean of the last 10 episodes {mean} < -250");
    std::fs::remove_dir_all(&runs).unwrap();
}

/// A connection to `port`, retrying for up to a minute while the trainer starts and binds it.
fn connect_when_listening(port: u16) -> std::net::TcpStream {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        match std::net::TcpStream::connect(("127.0.0.1", port)) {
            // Retrying a free ephemeral port can connect the socket to itself (TCP simultaneous open):
            // the client would then serve itself and hold the port until the trainer binds it and
            // waits forever. Such a connection is dropped and retried.
            Ok(stream) if stream.local_addr().ok() == stream.peer_addr().ok() => {
                drop(stream);
                std::thread::sleep(std::time::Duration::from_millis(20))
            }
            Ok(stream) => return stream,
            Err(_) if std::time::Instant::now() < deadline => {
                std::thread::sleep(std::time::Duration::from_millis(20))
            }
            Err(e) => panic!("connecting to port {port}: {e}"),
        }
    }
}

/// A client that serves `good_steps` valid steps (3 observations, 1 action, episodes of 200 steps) and then
/// a malformed reply.
fn faulty_client(port: u16, good_steps: usize) -> std::thread::JoinHandle<()> {
    use std::io::{BufRead, BufReader, Write};
    std::thread::spawn(move || {
        let mut stream = connect_when_listening(port);
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        stream
            .write_all(br#"{"actionCount": 1, "observationCount": 3}{"observation": [1, 0, 0]}"#)
            .unwrap();
        let mut action = Vec::new();
        for step in 1..=good_steps {
            // Actions are `{"action":[x]}`: read up to the closing brace.
            action.clear();
            if reader.read_until(b'}', &mut action).unwrap_or(0) == 0 {
                return;
            }
            let truncated = step % 200 == 0;
            let reply = format!(
                r#"{{"observation": [1, 0, {step}], "reward": -1.0, "terminated": false, "truncated": {truncated}}}"#
            );
            stream.write_all(reply.as_bytes()).unwrap();
            if truncated {
                stream.write_all(br#"{"observation": [1, 0, 0]}"#).unwrap();
            }
        }
        action.clear();
        let _ = reader.read_until(b'}', &mut action);
        let _ = stream.write_all(br#"{"observation": [1, 0, oops]}"#);
        std::thread::sleep(std::time::Duration::from_millis(500));
    })
}

#[test]
fn a_malformed_reply_stops_training_with_the_port_named_and_the_model_saved() {
    let runs = std::env::temp_dir().join(format!("rlx-socket-fault-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    let port = free_port();
    let trainer = Command::new(binary("sac", "sac"))
        .args(["--env", "socket", "--ip", "127.0.0.1", "--port", &port.to_string()])
        .args(["--total-timesteps", "5000", "--learning-starts", "1000"])
        .args(["--nr-hidden-units", "16", "--save-model"])
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let client = faulty_client(port, 1500);
    let output = wait_or_kill(trainer, Duration::from_secs(180));
    client.join().expect("the faulty client ran to its end");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success() && !stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains(&format!("socket env on port {port}: malformed"))
            && stderr.contains("--resume"),
        "{stderr}"
    );
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            runs.join("placeholder/placeholder/run/models/latest/training_state.json"),
        )
        .expect("models/latest was written when the env failed"),
    )
    .unwrap();
    assert_eq!(state["global_step"], 1500);
    assert_eq!(state["nr_updates"], 500);
    std::fs::remove_dir_all(&runs).unwrap();
}

/// The peak resident memory of a running process, in bytes (Linux's VmHWM).
fn peak_rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmHWM in /proc/PID/status");
    kib * 1024
}

/// Connects to `port` (retrying while the trainer starts), sends `handshake` and returns what the server
/// answered before it closed the connection.
fn answer_to(port: u16, handshake: &[u8]) -> String {
    use std::io::{Read, Write};
    let mut stream = connect_when_listening(port);
    stream.write_all(handshake).unwrap();
    let mut answer = String::new();
    let _ = stream.read_to_string(&mut answer);
    answer
}

const HUGE_HANDSHAKE: &[u8] = br#"{"actionCount": 100000000, "observationCount": 100000000}"#;

#[test]
fn an_oversized_handshake_is_refused_within_a_second_and_memory_stays_small() {
    // With --reconnect false, training ends with the error that names the limit.
    let port = free_port();
    let sac = Command::new(binary("sac", "sac"))
        .args(["--env", "socket", "--ip", "127.0.0.1", "--port", &port.to_string()])
        .args(["--reconnect", "false", "--runs-dir", "/nonexistent-never-written"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let answer = answer_to(port, HUGE_HANDSHAKE);
    let sent = std::time::Instant::now();
    let output = wait_or_kill(sac, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(sent.elapsed() < std::time::Duration::from_secs(1), "{:?}", sent.elapsed());
    assert!(answer.contains("over the limit of 1000000 values"), "{answer}");
    assert!(!output.status.success() && !stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("`actionCount` 100000000 is over the limit of 1000000 values (--socket-max-values raises it)"),
        "{stderr}"
    );

    // With reconnect on (the default), the port drops that client and waits for another, holding only a
    // few MB.
    let port = free_port();
    let mut sac = Command::new(binary("sac", "sac"))
        .args(["--env", "socket", "--ip", "127.0.0.1", "--port", &port.to_string()])
        .args(["--runs-dir", "/nonexistent-never-written"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let answer = answer_to(port, HUGE_HANDSHAKE);
    assert!(answer.contains("over the limit"), "{answer}");
    let again = answer_to(port, br#"{"actionCount": 1, "observationCount": 100000000}"#);
    assert!(again.contains("`observationCount` 100000000"), "{again}");
    let peak = peak_rss(sac.id());
    assert!(sac.try_wait().unwrap().is_none(), "still waiting for a client");
    sac.kill().unwrap();
    let output = sac.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("waiting for another client"), "{stdout}");
    assert!(peak < 200 << 20, "peak RSS {} MB while refusing", peak >> 20);
}

#[test]
fn a_replay_buffer_too_big_for_the_machine_is_refused_at_once() {
    // The binary first (`binary` may build it), then the clock.
    let sac = binary("sac", "sac");
    let started = std::time::Instant::now();
    let output = Command::new(sac)
        .args(["--env", "pendulum", "--buffer-size", "100000000000"])
        .args(["--runs-dir", "/nonexistent-never-written"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(started.elapsed() < std::time::Duration::from_secs(5), "{:?}", started.elapsed());
    assert!(!output.status.success() && !stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("the replay buffer (--buffer-size 100000000000 of 3 observations and 1 actions) needs about 3600.00 GB")
            && stderr.contains("lower --buffer-size"),
        "{stderr}"
    );
}

#[test]
fn an_evaluation_copy_that_serves_another_env_is_refused() {
    use std::io::Write;
    // Copy 0 trains on port P, the evaluation copy listens on P + 1; their clients name different extras.
    let first = free_port();
    let port = (first..first + 200)
        .find(|&p| {
            std::net::TcpListener::bind(("127.0.0.1", p)).is_ok()
                && std::net::TcpListener::bind(("127.0.0.1", p + 1)).is_ok()
        })
        .expect("two free consecutive ports");
    let sac = Command::new(binary("sac", "sac"))
        .args(["--env", "socket", "--ip", "127.0.0.1", "--port", &port.to_string()])
        .args(["--evaluation-frequency", "1000", "--reconnect", "false"])
        .args([
            "--runs-dir",
            std::env::temp_dir()
                .join(format!("rlx-socket-eval-{}", std::process::id()))
                .to_str()
                .unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let connect = |port: u16, names: &str| {
        let mut stream = connect_when_listening(port);
        let handshake =
            format!(r#"{{"actionCount": 1, "observationCount": 3, "extraValueNames": [{names}]}}"#);
        stream.write_all(handshake.as_bytes()).unwrap();
        stream
    };
    let _training = connect(port, r#""speed""#);
    let _evaluation = connect(port + 1, r#""height""#);
    let output = wait_or_kill(sac, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success() && !stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("the evaluation copy serves another env")
            && stderr.contains("height")
            && stderr.contains("speed"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(
        std::env::temp_dir().join(format!("rlx-socket-eval-{}", std::process::id())),
    );
}

/// Serves 3-value observations `[sin t, cos t, critic_only(t)]` in 20-step episodes, reward 0, to the
/// trainer on `port` with `handshake_extra` in the handshake, until it hangs up; returns every action it
/// received, as sent.
fn indexed_client(
    port: u16,
    handshake_extra: &'static str,
    critic_only: fn(usize) -> f32,
) -> std::thread::JoinHandle<Vec<String>> {
    use std::io::{BufRead, BufReader, Write};
    std::thread::spawn(move || {
        let mut stream = connect_when_listening(port);
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        let observation = |t: usize| {
            let x = t as f32 * 0.3;
            format!("[{}, {}, {}]", x.sin(), x.cos(), critic_only(t))
        };
        let handshake = format!(r#"{{"actionCount": 1, "observationCount": 3{handshake_extra}}}"#);
        stream.write_all(handshake.as_bytes()).unwrap();
        stream.write_all(format!(r#"{{"observation": {}}}"#, observation(0)).as_bytes()).unwrap();
        let (mut actions, mut action) = (Vec::new(), Vec::new());
        for t in 1.. {
            action.clear();
            if reader.read_until(b'}', &mut action).unwrap_or(0) == 0 {
                return actions;
            }
            actions.push(String::from_utf8_lossy(&action).trim().to_string());
            let truncated = t % 20 == 0;
            let reply = format!(
                r#"{{"observation": {}, "reward": 0.0, "terminated": false, "truncated": {truncated}}}"#,
                observation(t % 20)
            );
            if stream.write_all(reply.as_bytes()).is_err() {
                return actions;
            }
            if truncated
                && stream
                    .write_all(format!(r#"{{"observation": {}}}"#, observation(0)).as_bytes())
                    .is_err()
            {
                return actions;
            }
        }
        actions
    })
}

/// RL-X's asymmetric actor-critic end to end, for all nine algorithms: trained over the socket with
/// `policyObservationIndices: [0, 1]` (the critics see all three values), the saved model's test-mode
/// actions do not change when the third value does. Trained without the indices, SAC's do: the check can
/// fail.
#[test]
fn the_policy_ignores_a_critic_only_input_over_the_socket() {
    let short: &[(&str, &[&str])] = &[
        ("sac", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("tqc", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("redq", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("droq", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("aqe", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("td3", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("crossq", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("mpo", &["--learning-starts", "50", "--batch-size", "16", "--total-timesteps", "100"]),
        ("ppo", &["--nr-steps", "40", "--minibatch-size", "20", "--total-timesteps", "80"]),
        ("espo", &["--nr-steps", "40", "--minibatch-size", "20", "--total-timesteps", "80"]),
    ];
    let policy_only = r#", "policyObservationIndices": [0, 1]"#;
    let run = |package: &str,
               flags: &[&str],
               handshake_extra: &'static str|
     -> (Vec<String>, Vec<String>) {
        let runs = std::env::temp_dir().join(format!(
            "rlx-socket-indices-{package}-{}-{}",
            handshake_extra.len(),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&runs);
        let port = free_port();
        let common = ["--env", "socket", "--ip", "127.0.0.1", "--port", &port.to_string()];
        // CrossQ names its two widths apart (RL-X's keys).
        let width: &[&str] = match package {
            "crossq" => &["--critic-nr-hidden-units", "8", "--policy-nr-hidden-units", "8"],
            _ => &["--nr-hidden-units", "8"],
        };
        let trainer = Command::new(binary(package, package))
            .args(common)
            .args(width)
            .args(flags)
            .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let client = indexed_client(port, handshake_extra, |t| t as f32);
        let output = wait_or_kill(trainer, Duration::from_secs(120));
        assert!(output.status.success(), "{package}: {}", String::from_utf8_lossy(&output.stderr));
        client.join().unwrap();
        let model = runs.join("placeholder/placeholder/run/models/latest");
        let test = |critic_only: fn(usize) -> f32| -> Vec<String> {
            let port = free_port();
            let tester = Command::new(binary(package, package))
                .args(["--env", "socket", "--ip", "127.0.0.1", "--port", &port.to_string()])
                .args([
                    "--mode",
                    "test",
                    "--nr-test-episodes",
                    "2",
                    "--load-model",
                    model.to_str().unwrap(),
                ])
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            let client = indexed_client(port, handshake_extra, critic_only);
            let output = wait_or_kill(tester, Duration::from_secs(60));
            assert!(
                output.status.success(),
                "{package} test: {}",
                String::from_utf8_lossy(&output.stderr)
            );
            client.join().unwrap()
        };
        let outcome = (test(|_| 0.0), test(|t| 50.0 * (t as f32).sin()));
        let _ = std::fs::remove_dir_all(&runs);
        outcome
    };
    for (package, flags) in short {
        let (calm, varied) = run(package, flags, policy_only);
        assert_eq!(calm.len(), 40, "{package}: two 20-step test episodes");
        assert_eq!(calm, varied, "{package}: the policy's actions follow values 0 and 1 only");
    }
    let (calm, varied) = run("sac", short[0].1, "");
    assert_ne!(calm, varied, "without indices the policy sees the third value");
}
