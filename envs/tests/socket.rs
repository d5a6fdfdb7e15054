//! The socket env against real TCP clients (threads in this process, and the Java reference client): split
//! and coalesced messages, large messages, each documented fault, disconnect and reconnect, timeouts, and
//! the binary framing. The server must answer each with the documented behaviour and never hang.

use envs::socket::{listen, SocketEnv, SocketOptions};
use envs::Env;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::thread;
use std::time::Duration;

fn options(reconnect: bool, timeout_ms: u64) -> SocketOptions {
    SocketOptions {
        ip: "127.0.0.1".into(),
        port: 0,
        reconnect,
        step_timeout: Some(Duration::from_millis(timeout_ms)),
        max_values: envs::socket::DEFAULT_MAX_VALUES,
        token: None,
    }
}

/// A listener on a free port, and the port.
fn free_listener() -> (TcpListener, u16) {
    let listener = listen("127.0.0.1", 0).unwrap();
    let port = listener.local_addr().unwrap().port();
    (listener, port)
}

fn connect(port: u16) -> TcpStream {
    let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream.set_nodelay(true).unwrap();
    stream
}

/// Reads one JSON object from the server (byte by byte: the test's side need not be fast).
fn read_json(stream: &mut TcpStream) -> serde_json::Value {
    let (mut bytes, mut depth, mut byte) = (Vec::new(), 0, [0u8]);
    loop {
        stream.read_exact(&mut byte).unwrap();
        bytes.push(byte[0]);
        match byte[0] {
            b'{' => depth += 1,
            b'}' => {
                depth -= 1;
                if depth == 0 {
                    return serde_json::from_slice(&bytes).unwrap();
                }
            }
            _ => {}
        }
    }
}

fn error_text<T>(result: anyhow::Result<T>) -> String {
    match result {
        Ok(_) => panic!("expected an error"),
        Err(error) => format!("{error:#}"),
    }
}

#[test]
fn json_messages_split_across_writes_or_coalesced_in_one() {
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        // Handshake and first observation coalesced in one write.
        stream
            .write_all(br#"{"actionCount": 2, "observationCount": 3, "extraValueNames": ["speed"]}{"observation": [1, 2, 3]}"#)
            .unwrap();
        let action = read_json(&mut stream);
        assert_eq!(action["action"], serde_json::json!([0.5, -0.25]));
        // The reply split into pieces, with pauses so they arrive in separate reads.
        let reply = br#"{"observation": [4, 5, 6], "reward": 1.5, "terminated": false, "truncated": true, "extraValueNames": ["speed"], "extraValues": [7.5]}"#;
        for piece in reply.chunks(9) {
            stream.write_all(piece).unwrap();
            thread::sleep(Duration::from_millis(2));
        }
        stream.write_all(br#" {"observation": [0, 0, 1]}"#).unwrap();
        let _ = read_json(&mut stream); // the second action; then hang up
    });
    let mut env = SocketEnv::accept(listener, port, &options(false, 5000)).unwrap();
    assert_eq!(env.spec().observation_space.flat_dim(), 3);
    assert_eq!(env.spec().action_space.flat_dim(), 2);
    assert_eq!(env.spec().info_names, ["speed"]);
    let mut obs = [0.0f32; 3];
    let mut info = [0.0f64; 1];
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [1.0, 2.0, 3.0]);
    let step = env.step(&[0.5, -0.25], &mut obs, &mut info).unwrap();
    assert_eq!((step.reward, step.terminated, step.truncated), (1.5, false, true));
    assert_eq!((obs, info), ([4.0, 5.0, 6.0], [7.5]));
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [0.0, 0.0, 1.0]);
    env.step(&[0.0, 0.0], &mut obs, &mut info).expect_err("client hung up without reconnect");
    client.join().unwrap();
}

#[test]
fn messages_over_64_kib_arrive_whole() {
    let count = 20_000; // about 200 KB of JSON per observation
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        let values: Vec<f64> = (0..count).map(|i| i as f64 * 0.001).collect();
        let handshake = serde_json::json!({"actionCount": 1, "observationCount": count});
        stream.write_all(handshake.to_string().as_bytes()).unwrap();
        let obs = serde_json::json!({ "observation": values });
        stream.write_all(obs.to_string().as_bytes()).unwrap();
        read_json(&mut stream);
        let reply = serde_json::json!({"observation": values, "reward": -1.0, "terminated": true, "truncated": false});
        stream.write_all(reply.to_string().as_bytes()).unwrap();
    });
    let mut env = SocketEnv::accept(listener, port, &options(false, 5000)).unwrap();
    let mut obs = vec![0.0f32; count];
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs[count - 1], (count - 1) as f32 * 0.001);
    let step = env.step(&[0.0], &mut obs, &mut []).unwrap();
    assert!(step.terminated && obs[12345] == 12.345);
    client.join().unwrap();
}

/// Starts a client that sends the handshake (2 observations, 1 action) and then `after` as its first
/// message, and returns the server's error for the reset that reads it.
fn reset_error_for(after: &'static [u8]) -> String {
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        stream.write_all(br#"{"actionCount": 1, "observationCount": 2}"#).unwrap();
        stream.write_all(after).unwrap();
        thread::sleep(Duration::from_millis(300));
    });
    let mut env = SocketEnv::accept(listener, port, &options(false, 2000)).unwrap();
    let message = error_text(env.reset(None, &mut [0.0; 2]));
    assert!(message.contains(&format!("port {port}")), "{message}");
    client.join().unwrap();
    message
}

#[test]
fn malformed_json_wrong_lengths_and_nan_are_named_errors() {
    let malformed = reset_error_for(br#"{"observation": [1, 2}"#);
    assert!(malformed.contains("malformed") && malformed.contains("invalid JSON"), "{malformed}");
    let not_json = reset_error_for(b"hello");
    assert!(not_json.contains("expected a JSON object"), "{not_json}");
    let wrong_length = reset_error_for(br#"{"observation": [1, 2, 3]}"#);
    assert!(
        wrong_length.contains("3 values") && wrong_length.contains("observationCount 2"),
        "{wrong_length}"
    );
    let nan = reset_error_for(br#"{"observation": [NaN, 1]}"#);
    assert!(nan.contains("NaN"), "{nan}");
    let missing = reset_error_for(br#"{"obs": [1, 2]}"#);
    assert!(missing.contains("no `observation` array"), "{missing}");

    // A bad handshake is refused when the copy is made.
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        stream.write_all(br#"{"actionCount": 0}"#).unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    let handshake = error_text(SocketEnv::accept(listener, port, &options(false, 2000)));
    assert!(
        handshake.contains("bad handshake") && handshake.contains("actionCount"),
        "{handshake}"
    );
    client.join().unwrap();
}

#[test]
fn a_disconnect_mid_episode_truncates_it_and_the_port_waits_for_a_reconnect() {
    let (listener, port) = free_listener();
    let first = thread::spawn(move || {
        let mut stream = connect(port);
        stream
            .write_all(br#"{"actionCount": 1, "observationCount": 2}{"observation": [1, 1]}"#)
            .unwrap();
        read_json(&mut stream); // takes the action, then crashes
    });
    let mut env = SocketEnv::accept(listener, port, &options(true, 5000)).unwrap();
    let mut obs = [0.0f32; 2];
    env.reset(None, &mut obs).unwrap();
    let step = env.step(&[0.3], &mut obs, &mut []).unwrap();
    first.join().unwrap();
    assert!(step.truncated && !step.terminated && step.reward == 0.0);
    assert!(
        env.step_interrupted(),
        "a disconnect's step is marked: learners store nothing from it"
    );
    assert_eq!(obs, [1.0, 1.0], "the final observation is the last one received");

    // The next episode starts once the simulator is back.
    let second = thread::spawn(move || {
        thread::sleep(Duration::from_millis(100));
        let mut stream = connect(port);
        stream
            .write_all(br#"{"actionCount": 1, "observationCount": 2}{"observation": [5, 5]}"#)
            .unwrap();
        read_json(&mut stream);
        stream
            .write_all(
                br#"{"observation": [6, 6], "reward": 2, "terminated": false, "truncated": false}"#,
            )
            .unwrap();
    });
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [5.0, 5.0]);
    let step = env.step(&[0.1], &mut obs, &mut []).unwrap();
    assert_eq!((step.reward, obs), (2.0, [6.0, 6.0]));
    assert!(!env.step_interrupted());
    second.join().unwrap();

    // A reconnecting client must serve the same env: one that does not is told why and dropped, and the
    // port waits on for the right one.
    let third = thread::spawn(move || {
        let mut stream = connect(port);
        stream.write_all(br#"{"actionCount": 3, "observationCount": 2}"#).unwrap();
        let refusal = read_json(&mut stream);
        let mut right = connect(port);
        right
            .write_all(br#"{"actionCount": 1, "observationCount": 2}{"observation": [7, 7]}"#)
            .unwrap();
        thread::sleep(Duration::from_millis(200));
        refusal
    });
    env.step(&[0.1], &mut obs, &mut []).unwrap(); // the second client hung up: truncated
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [7.0, 7.0]);
    let refusal = third.join().unwrap();
    assert!(refusal["error"].as_str().unwrap().contains("differs from the first"), "{refusal}");
}

#[test]
fn a_hung_client_times_out_with_an_error_naming_the_port() {
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        stream
            .write_all(br#"{"actionCount": 1, "observationCount": 1}{"observation": [0]}"#)
            .unwrap();
        read_json(&mut stream);
        thread::sleep(Duration::from_millis(1500)); // never answers in time
    });
    let mut env = SocketEnv::accept(listener, port, &options(true, 200)).unwrap();
    env.reset(None, &mut [0.0]).unwrap();
    let started = std::time::Instant::now();
    let message = error_text(env.step(&[0.0], &mut [0.0], &mut []));
    assert!(started.elapsed() < Duration::from_millis(1200), "it waited for the timeout only");
    assert!(
        message.contains(&format!("port {port}")) && message.contains("within 0.2 s"),
        "{message}"
    );
    client.join().unwrap();
}

fn frame(kind: u8, payload: &[u8]) -> Vec<u8> {
    let mut bytes = ((payload.len() + 1) as u32).to_le_bytes().to_vec();
    bytes.push(kind);
    bytes.extend_from_slice(payload);
    bytes
}

#[test]
fn binary_frames_round_trip() {
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        stream
            .write_all(br#"{"actionCount": 2, "observationCount": 2, "extraValueNames": ["a"], "binaryVersion": 1}"#)
            .unwrap();
        let floats = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut first = frame(1, &floats(&[1.5, -2.5]));
        first.truncate(first.len() - 3); // split mid-frame
        stream.write_all(&first).unwrap();
        thread::sleep(Duration::from_millis(5));
        stream.write_all(&frame(1, &floats(&[1.5, -2.5]))[first.len()..]).unwrap();
        let mut header = [0u8; 5];
        stream.read_exact(&mut header).unwrap();
        assert_eq!((u32::from_le_bytes(header[..4].try_into().unwrap()), header[4]), (9, 2));
        let mut action = [0u8; 8];
        stream.read_exact(&mut action).unwrap();
        let mut payload = floats(&[3.0, 4.0]);
        payload.extend_from_slice(&0.75f64.to_le_bytes());
        payload.extend_from_slice(&[1, 0]);
        payload.extend(floats(&[9.0]));
        stream.write_all(&frame(3, &payload)).unwrap();
        action
    });
    let mut env = SocketEnv::accept(listener, port, &options(false, 5000)).unwrap();
    let (mut obs, mut info) = ([0.0f32; 2], [0.0f64; 1]);
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [1.5, -2.5]);
    let step = env.step(&[0.25, -1.0], &mut obs, &mut info).unwrap();
    assert_eq!((step.reward, step.terminated, step.truncated), (0.75, true, false));
    assert_eq!((obs, info), ([3.0, 4.0], [9.0]));
    let action = client.join().unwrap();
    assert_eq!(&action[..4], &0.25f32.to_le_bytes());
    assert_eq!(&action[4..], &(-1.0f32).to_le_bytes());
}

/// The Java reference client, compiled with the machine's javac, against the server in both framings.
#[test]
fn the_java_client_round_trips() {
    let classes = std::env::temp_dir().join(format!("rlx-java-{}", std::process::id()));
    std::fs::create_dir_all(&classes).unwrap();
    let source = concat!(env!("CARGO_MANIFEST_DIR"), "/../clients/java/RlxClient.java");
    let compiled = std::process::Command::new("javac")
        .args(["-d", classes.to_str().unwrap(), source])
        .status()
        .expect("javac runs (scripts/setup installs a JDK)");
    assert!(compiled.success(), "javac failed on {source}");
    let java = |port: u16, binary: bool, token: Option<&str>| {
        let mut java = std::process::Command::new("java");
        java.args(["-cp", classes.to_str().unwrap(), "RlxClient", "--demo", "--host", "127.0.0.1"])
            .args(["--port", &port.to_string()])
            .env_remove("RLX_SOCKET_TOKEN")
            .stderr(std::process::Stdio::piped());
        if binary {
            java.arg("--binary");
        }
        if let Some(token) = token {
            java.args(["--token", token]);
        }
        java.spawn().unwrap()
    };
    // JSON, binary, and JSON against a server with a token, with an intruder that has a wrong one.
    for (binary, token) in [(false, None), (true, None), (false, Some("correct horse"))] {
        let (listener, port) = free_listener();
        let intruder = token.map(|_| java(port, false, Some("wrong")));
        let mut child = java(port, binary, token);
        let options = SocketOptions { token: token.map(String::from), ..options(false, 20_000) };
        let mut env = SocketEnv::accept(listener, port, &options).unwrap();
        if let Some(intruder) = intruder {
            let output = intruder.wait_with_output().unwrap();
            let stderr = String::from_utf8_lossy(&output.stderr);
            assert!(
                !output.status.success() && stderr.contains("refused this client"),
                "{:?} {stderr}",
                output.status
            );
        }
        let mut obs = [0.0f32; 2];
        env.reset(None, &mut obs).unwrap();
        assert_eq!(obs, [0.0, 0.0]);
        for step_index in 1..=7 {
            let action = step_index as f32 * 0.1;
            let step = env.step(&[action], &mut obs, &mut []).unwrap();
            let in_episode = if step_index <= 5 { step_index } else { step_index - 5 };
            assert_eq!(obs, [in_episode as f32, action], "binary {binary}");
            assert!((step.reward - f64::from(action)).abs() < 1e-6);
            assert_eq!(step.truncated, step_index == 5);
            if step.truncated {
                env.reset(None, &mut obs).unwrap();
                assert_eq!(obs, [0.0, 0.0]);
            }
        }
        drop(env); // closes the connection: the client exits
        assert!(child.wait().unwrap().success());
    }
    std::fs::remove_dir_all(&classes).unwrap();
}

fn token_options(reconnect: bool) -> SocketOptions {
    SocketOptions { token: Some("correct horse".into()), ..options(reconnect, 5000) }
}

/// Connects, sends `handshake` and returns the server's refusal (`{"error": ...}`), read before it closes.
fn refused_with(port: u16, handshake: &[u8]) -> String {
    let mut stream = connect(port);
    stream.write_all(handshake).unwrap();
    let refusal = read_json(&mut stream);
    let mut rest = Vec::new();
    stream.read_to_end(&mut rest).unwrap();
    assert!(rest.is_empty(), "the server closes a refused connection");
    refusal["error"].as_str().expect("an error message").to_string()
}

#[test]
fn with_a_token_only_the_right_client_is_served_and_intruders_never_end_training() {
    // Reconnect off: the strict setting, where any other handshake fault would end training.
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let missing = refused_with(port, br#"{"actionCount": 1, "observationCount": 2}"#);
        assert!(missing.contains("no token"), "{missing}");
        let wrong = refused_with(
            port,
            br#"{"actionCount": 1, "observationCount": 2, "token": "correct horsf"}"#,
        );
        assert!(wrong.contains("a wrong token"), "{wrong}");
        let mut right = connect(port);
        right
            .write_all(br#"{"actionCount": 1, "observationCount": 2, "token": "correct horse"}{"observation": [1, 2]}"#)
            .unwrap();
        let action = read_json(&mut right);
        assert_eq!(action["action"], serde_json::json!([0.5]));
        // While the right client is attached (the server waits for its reply), an intruder, even one with
        // the token, is refused at once.
        let intruder = refused_with(
            port,
            br#"{"actionCount": 1, "observationCount": 2, "token": "correct horse"}"#,
        );
        assert!(intruder.contains("already has a client"), "{intruder}");
        right
            .write_all(
                br#"{"observation": [3, 4], "reward": 1, "terminated": true, "truncated": false}"#,
            )
            .unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    let mut env = SocketEnv::accept(listener, port, &token_options(false)).unwrap();
    let mut obs = [0.0f32; 2];
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [1.0, 2.0]);
    let step = env.step(&[0.5], &mut obs, &mut []).unwrap();
    assert!(step.terminated && obs == [3.0, 4.0]);
    client.join().unwrap();
}

#[test]
fn a_reconnecting_client_must_present_the_token_again() {
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let handshake = br#"{"actionCount": 1, "observationCount": 1, "token": "correct horse"}{"observation": [1]}"#;
        connect(port).write_all(handshake).unwrap(); // and hangs up at once
        thread::sleep(Duration::from_millis(100));
        let tokenless = refused_with(port, br#"{"actionCount": 1, "observationCount": 1}"#);
        assert!(tokenless.contains("no token"), "{tokenless}");
        let mut back = connect(port);
        back.write_all(handshake).unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    let mut env = SocketEnv::accept(listener, port, &token_options(true)).unwrap();
    let mut obs = [0.0f32; 1];
    env.reset(None, &mut obs).unwrap();
    let step = env.step(&[0.0], &mut obs, &mut []).unwrap();
    assert!(step.truncated && env.step_interrupted());
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [1.0]);
    client.join().unwrap();
}

#[test]
fn an_oversized_handshake_is_refused_before_anything_is_sized_from_it() {
    let huge = br#"{"actionCount": 100000000, "observationCount": 100000000}"#;
    // Reconnect off: the error ends the wait, naming the limit and the flag that raises it.
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        stream.write_all(huge).unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    let started = std::time::Instant::now();
    let error = error_text(SocketEnv::accept(listener, port, &options(false, 5000)));
    assert!(started.elapsed() < Duration::from_secs(1), "{:?}", started.elapsed());
    assert!(
        error.contains("100000000 is over the limit of 1000000 values")
            && error.contains("--socket-max-values"),
        "{error}"
    );
    client.join().unwrap();

    // Reconnect on: that client is told why and dropped; a port probe (connect, close) is logged; the next
    // good client is served.
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let refusal = refused_with(port, huge);
        assert!(refusal.contains("over the limit"), "{refusal}");
        drop(connect(port)); // nc -z
        thread::sleep(Duration::from_millis(100));
        let mut good = connect(port);
        good.write_all(br#"{"actionCount": 1, "observationCount": 1}{"observation": [9]}"#)
            .unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    let mut env = SocketEnv::accept(listener, port, &options(true, 5000)).unwrap();
    let mut obs = [0.0f32; 1];
    env.reset(None, &mut obs).unwrap();
    assert_eq!(obs, [9.0]);
    client.join().unwrap();
}

/// Starts a client that sends a handshake of 2 observations, 1 action (binary framing if `binary`) and the
/// first observation, reads the action and answers `reply`; returns the server's error for that step.
fn step_error_for(binary: bool, extras: &'static str, reply: Vec<u8>) -> String {
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        let handshake = match binary {
            true => format!(
                r#"{{"actionCount": 1, "observationCount": 2, "binaryVersion": 1{extras}}}"#
            ),
            false => format!(r#"{{"actionCount": 1, "observationCount": 2{extras}}}"#),
        };
        stream.write_all(handshake.as_bytes()).unwrap();
        if binary {
            let obs: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
            stream.write_all(&frame(1, &obs)).unwrap();
            let mut action = [0u8; 9];
            stream.read_exact(&mut action).unwrap();
        } else {
            stream.write_all(br#"{"observation": [1, 2]}"#).unwrap();
            read_json(&mut stream);
        }
        stream.write_all(&reply).unwrap();
        thread::sleep(Duration::from_millis(300));
    });
    let mut env = SocketEnv::accept(listener, port, &options(false, 2000)).unwrap();
    let mut obs = [0.0f32; 2];
    let mut info = vec![0.0f64; env.spec().info_names.len()];
    env.reset(None, &mut obs).unwrap();
    let message = error_text(env.step(&[0.0], &mut obs, &mut info));
    client.join().unwrap();
    message
}

#[test]
fn values_finite_as_f64_but_not_as_f32_and_non_finite_extras_are_refused() {
    let big_reward = step_error_for(
        false,
        "",
        br#"{"observation": [1, 2], "reward": 1e39, "terminated": false, "truncated": false}"#
            .to_vec(),
    );
    assert!(big_reward.contains("reward 1e39 ") && big_reward.contains("32-bit"), "{big_reward}");
    let big_extra = step_error_for(
        false,
        r#", "extraValueNames": ["speed"]"#,
        br#"{"observation": [1, 2], "reward": 0, "terminated": false, "truncated": false, "extraValues": [1e39]}"#.to_vec(),
    );
    assert!(big_extra.contains("extra value 0 (`speed`) is inf"), "{big_extra}");
    // A binary step frame with a NaN extra value.
    let mut payload: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
    payload.extend(0.5f64.to_le_bytes());
    payload.extend([0, 0]);
    payload.extend(f32::NAN.to_le_bytes());
    let nan_extra = step_error_for(true, r#", "extraValueNames": ["speed"]"#, frame(3, &payload));
    assert!(nan_extra.contains("extra value 0 (`speed`) is NaN"), "{nan_extra}");
}

#[test]
fn a_binary_observation_frame_must_hold_whole_values() {
    for extra in 1..4 {
        let (listener, port) = free_listener();
        let client = thread::spawn(move || {
            let mut stream = connect(port);
            stream
                .write_all(br#"{"actionCount": 1, "observationCount": 2, "binaryVersion": 1}"#)
                .unwrap();
            stream.write_all(&frame(1, &vec![0u8; 8 + extra])).unwrap();
            thread::sleep(Duration::from_millis(200));
        });
        let mut env = SocketEnv::accept(listener, port, &options(false, 2000)).unwrap();
        let error = error_text(env.reset(None, &mut [0.0; 2]));
        assert!(
            error.contains(&format!("an observation frame of {} payload bytes", 8 + extra)),
            "{error}"
        );
        client.join().unwrap();
    }
}

#[test]
fn copies_must_agree_on_their_extra_value_names() {
    // Two consecutive free ports are not guaranteed; find a pair by trying.
    let first = free_listener().1;
    let port = (first..first + 200)
        .find(|&p| {
            TcpListener::bind(("127.0.0.1", p)).is_ok()
                && TcpListener::bind(("127.0.0.1", p + 1)).is_ok()
        })
        .expect("two free consecutive ports");
    let client = thread::spawn(move || {
        let mut a = connect(port);
        a.write_all(br#"{"actionCount": 1, "observationCount": 1, "extraValueNames": ["speed"]}"#)
            .unwrap();
        let mut b = connect(port + 1);
        b.write_all(br#"{"actionCount": 1, "observationCount": 1, "extraValueNames": ["height"]}"#)
            .unwrap();
        thread::sleep(Duration::from_millis(300));
    });
    let options = SocketOptions { port, ..options(false, 2000) };
    let error = error_text(envs::socket::make_socket_envs(&options, 0, 2));
    assert!(
        error.contains("must serve one env") && error.contains("speed") && error.contains("height"),
        "{error}"
    );
    client.join().unwrap();
}

/// RL-X's asymmetric actor-critic over the socket: a handshake may give `policyObservationIndices` and
/// `criticObservationIndices`, which the env's spec then carries; lists that point past the observation or
/// are empty are refused with the list named.
#[test]
fn observation_indices_come_with_the_handshake_and_are_checked() {
    let (listener, port) = free_listener();
    let client = thread::spawn(move || {
        let mut stream = connect(port);
        stream
            .write_all(br#"{"actionCount": 1, "observationCount": 3, "policyObservationIndices": [0, 1], "criticObservationIndices": [2, 0, 1]}"#)
            .unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    let env = SocketEnv::accept(listener, port, &options(false, 5000)).unwrap();
    let indices = &env.spec().observation_indices;
    assert_eq!(indices.policy.as_deref(), Some(&[0, 1][..]));
    assert_eq!(indices.critic.as_deref(), Some(&[2, 0, 1][..]));
    client.join().unwrap();

    for (handshake, expected) in [
        (
            &br#"{"actionCount": 1, "observationCount": 3, "policyObservationIndices": [0, 3]}"#[..],
            "policy_observation_indices has 3, but observations have 3 values",
        ),
        (
            &br#"{"actionCount": 1, "observationCount": 3, "criticObservationIndices": []}"#[..],
            "critic_observation_indices is empty",
        ),
        (
            &br#"{"actionCount": 1, "observationCount": 3, "policyObservationIndices": [-1]}"#[..],
            "`policyObservationIndices` must be an array of non-negative integers",
        ),
    ] {
        let (listener, port) = free_listener();
        let client = thread::spawn(move || {
            let mut stream = connect(port);
            stream.write_all(handshake).unwrap();
            thread::sleep(Duration::from_millis(200));
        });
        let error = error_text(SocketEnv::accept(listener, port, &options(false, 5000)));
        assert!(error.contains(expected), "{error}");
        client.join().unwrap();
    }
}
