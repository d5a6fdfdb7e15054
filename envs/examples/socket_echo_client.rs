//! The cheapest possible client of the socket env, for measuring the protocol's own cost: K copies (one
//! thread each) of an env with M observations and N actions that answers every action at once with the same
//! observation, reward 1 and an episode end every 1000 steps. Exits when the server closes the connections.
//!
//! `cargo run --release -p envs --example socket_echo_client -- PORT K M N [binary]`

use std::io::{BufReader, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

fn connect(port: u16) -> std::io::Result<TcpStream> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match TcpStream::connect(("127.0.0.1", port)) {
            Ok(stream) => return Ok(stream),
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => return Err(e),
        }
    }
}

/// Reads one message: a JSON object (brace matching; actions hold no strings) or a binary frame.
fn read_message(
    stream: &mut BufReader<TcpStream>,
    binary: bool,
    buffer: &mut Vec<u8>,
) -> std::io::Result<()> {
    buffer.clear();
    if binary {
        let mut header = [0u8; 4];
        stream.read_exact(&mut header)?;
        buffer.resize(u32::from_le_bytes(header) as usize, 0);
        return stream.read_exact(buffer);
    }
    let (mut depth, mut byte) = (0, [0u8; 1]);
    loop {
        stream.read_exact(&mut byte)?;
        buffer.push(byte[0]);
        match byte[0] {
            b'{' => depth += 1,
            b'}' => {
                depth -= 1;
                if depth == 0 {
                    return Ok(());
                }
            }
            _ => {}
        }
    }
}

fn serve(port: u16, observations: usize, actions: usize, binary: bool) -> std::io::Result<()> {
    let mut stream = connect(port)?;
    stream.set_nodelay(true)?;
    let version = if binary { r#", "binaryVersion": 1"# } else { "" };
    let handshake =
        format!(r#"{{"actionCount": {actions}, "observationCount": {observations}{version}}}"#);
    stream.write_all(handshake.as_bytes())?;
    let values: Vec<f32> = (0..observations).map(|i| i as f32 * 0.01).collect();
    let frame = |kind: u8, payload: &[u8]| {
        let mut bytes = ((payload.len() + 1) as u32).to_le_bytes().to_vec();
        bytes.push(kind);
        bytes.extend_from_slice(payload);
        bytes
    };
    let floats: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let list = serde_json::to_string(&values).unwrap();
    let first = if binary {
        frame(1, &floats)
    } else {
        format!(r#"{{"observation": {list}}}"#).into_bytes()
    };
    let reply = |end: bool| {
        if binary {
            let mut payload = floats.clone();
            payload.extend_from_slice(&1.0f64.to_le_bytes());
            payload.extend_from_slice(&[0, u8::from(end)]);
            frame(3, &payload)
        } else {
            format!(r#"{{"observation": {list}, "reward": 1.0, "terminated": false, "truncated": {end}}}"#)
                .into_bytes()
        }
    };
    let (step_reply, end_reply) = (reply(false), reply(true));
    stream.write_all(&first)?;
    let (mut buffer, mut reader) = (Vec::new(), BufReader::new(stream.try_clone()?));
    for step in 1u64.. {
        if read_message(&mut reader, binary, &mut buffer).is_err() {
            return Ok(()); // the server is done
        }
        if step % 1000 == 0 {
            stream.write_all(&end_reply)?;
            stream.write_all(&first)?;
        } else {
            stream.write_all(&step_reply)?;
        }
    }
    Ok(())
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let number =
        |i: usize, default: usize| args.get(i).and_then(|a| a.parse().ok()).unwrap_or(default);
    let (port, copies, observations, actions) =
        (number(0, 5555) as u16, number(1, 1), number(2, 17), number(3, 6));
    let binary = args.get(4).is_some_and(|a| a == "binary");
    let threads: Vec<_> = (0..copies)
        .map(|i| std::thread::spawn(move || serve(port + i as u16, observations, actions, binary)))
        .collect();
    for thread in threads {
        thread.join().unwrap().unwrap();
    }
}
