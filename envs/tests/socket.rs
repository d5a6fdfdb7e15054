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
    second.join().unwrap();

    // A reconnecting client must serve the same env.
    let third = thread::spawn(move || {
        let mut stream = connect(port);
        stream.write_all(br#"{"actionCount": 3, "observationCount": 2}"#).unwrap();
        thread::sleep(Duration::from_millis(200));
    });
    env.step(&[0.1], &mut obs, &mut []).unwrap(); // the second client hung up: truncated
    let mismatch = error_text(env.reset(None, &mut obs));
    assert!(mismatch.contains("differs from the first"), "{mismatch}");
    third.join().unwrap();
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
    for binary in [false, true] {
        let (listener, port) = free_listener();
        let mut java = std::process::Command::new("java");
        java.args(["-cp", classes.to_str().unwrap(), "RlxClient", "--demo", "--host", "127.0.0.1"])
            .args(["--port", &port.to_string()]);
        if binary {
            java.arg("--binary");
        }
        let mut child = java.spawn().unwrap();
        let mut env = SocketEnv::accept(listener, port, &options(false, 20_000)).unwrap();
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
