//! Environments that live in another process: a TCP server per env copy that speaks RL-X's socket protocol
//! (bare JSON objects), or its opt-in binary framing. The simulator (a RoboCup agent, a Python Gymnasium
//! env, anything) is the client. `envs/PROTOCOL.md` documents both modes byte by byte.
//!
//! Copy `i` listens on `port + i`. A copy's constructor waits for its client and reads the handshake, which
//! fixes the spaces: `actionCount` actions in [-1, 1] and `observationCount` unbounded observations. Faults
//! are errors naming the port and what was wrong, never zeros in place of data; a client that disconnects
//! mid-episode ends that episode as truncated and, with `reconnect`, the port waits for it to come back.

mod framing;

use crate::env::{Env, EnvSpec, Step};
use crate::logging::log_line;
use crate::spaces::Space;
use anyhow::{bail, Context, Result};
pub use framing::MAX_MESSAGE_BYTES;
use framing::{f32s, frame, MessageReader, ReadError};
use serde_json::{json, Value};
use std::io::Write;
use std::net::{TcpListener, TcpStream};
use std::time::Duration;

/// The env id every socket copy reports.
pub const SOCKET_ENV_ID: &str = "socket";
/// The binary framing version this server speaks (`binaryVersion` in the handshake).
pub const BINARY_VERSION: u64 = 1;

/// Binary frame kinds.
const KIND_OBSERVATION: u8 = 1;
const KIND_ACTION: u8 = 2;
const KIND_STEP: u8 = 3;

/// How a socket env copy listens and what it tolerates.
#[derive(Clone, Debug)]
pub struct SocketOptions {
    pub ip: String,
    pub port: u16,
    /// After a disconnect, wait for the client to reconnect (otherwise the disconnect is an error).
    pub reconnect: bool,
    /// Longest wait for a client's message once it is connected (None: forever).
    pub step_timeout: Option<Duration>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Framing {
    Json,
    Binary,
}

/// What the client said it is.
#[derive(Clone, Debug, PartialEq)]
struct Handshake {
    action_count: usize,
    observation_count: usize,
    extra_value_names: Vec<String>,
    framing: Framing,
}

struct Connection {
    stream: TcpStream,
    reader: MessageReader,
}

/// One env copy served by a client over TCP.
pub struct SocketEnv {
    spec: EnvSpec,
    handshake: Handshake,
    listener: TcpListener,
    port: u16,
    options: SocketOptions,
    connection: Option<Connection>,
    /// The latest observation, returned as the final one if the client disconnects mid-episode.
    last_observation: Vec<f32>,
    warned_unnamed_extras: bool,
}

/// Binds `port` (with SO_REUSEADDR, as std does on Unix) on `ip`.
pub fn listen(ip: &str, port: u16) -> Result<TcpListener> {
    TcpListener::bind((ip, port))
        .with_context(|| format!("socket env: cannot listen on {ip}:{port} (port taken?)"))
}

impl SocketEnv {
    /// Waits on `listener` for the client of `port` and reads its handshake.
    pub fn accept(listener: TcpListener, port: u16, options: &SocketOptions) -> Result<SocketEnv> {
        let (connection, handshake) = wait_for_client(&listener, port, options, None)?;
        let spec = EnvSpec {
            id: SOCKET_ENV_ID.into(),
            observation_space: Space::uniform_box(
                handshake.observation_count,
                f32::NEG_INFINITY,
                f32::INFINITY,
            ),
            action_space: Space::uniform_box(handshake.action_count, -1.0, 1.0),
            max_episode_steps: None,
            reward_threshold: None,
            info_names: handshake.extra_value_names.clone(),
        };
        Ok(SocketEnv {
            spec,
            last_observation: vec![0.0; handshake.observation_count],
            handshake,
            listener,
            port,
            options: options.clone(),
            connection: Some(connection),
            warned_unnamed_extras: false,
        })
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    fn problem(&self, what: impl std::fmt::Display) -> anyhow::Error {
        anyhow::anyhow!("socket env on port {}: {what}", self.port)
    }

    /// Reads the next message, JSON or binary as the handshake chose.
    fn read(&mut self, waiting_for: &str) -> Result<Option<Message>> {
        let port = self.port;
        let timeout = self.options.step_timeout;
        let connection = self.connection.as_mut().expect("connected");
        let result = match self.handshake.framing {
            Framing::Json => connection.reader.next_json(&mut connection.stream).map(Message::Json),
            Framing::Binary => connection
                .reader
                .next_frame(&mut connection.stream)
                .map(|(kind, payload)| Message::Frame(kind, payload)),
        };
        match result {
            Ok(message) => Ok(Some(message)),
            Err(ReadError::Disconnected) => Ok(None),
            Err(ReadError::TimedOut) => bail!(
                "socket env on port {port}: no {waiting_for} from the client within {:.1} s (--step-timeout)",
                timeout.unwrap_or_default().as_secs_f64()
            ),
            Err(ReadError::Malformed(what)) => {
                bail!("socket env on port {port}: malformed {waiting_for}: {what}")
            }
        }
    }

    /// Writes `bytes`; false if the client is gone.
    fn write(&mut self, bytes: &[u8]) -> bool {
        let connection = self.connection.as_mut().expect("connected");
        connection.stream.write_all(bytes).is_ok()
    }

    /// Checks an observation's length and values and copies it out.
    fn take_observation(&mut self, values: &[f32], observation: &mut [f32]) -> Result<()> {
        if values.len() != self.handshake.observation_count {
            return Err(self.problem(format!(
                "an observation of {} values, but the handshake said observationCount {}",
                values.len(),
                self.handshake.observation_count
            )));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(self.problem(format!(
                "observation value {i} is {} (values must be finite)",
                values[i]
            )));
        }
        observation.copy_from_slice(values);
        self.last_observation.copy_from_slice(values);
        Ok(())
    }

    fn lost_client(&mut self) -> Result<()> {
        self.connection = None;
        if !self.options.reconnect {
            return Err(
                self.problem("the client disconnected (start with --reconnect to wait for it)")
            );
        }
        log_line(&format!(
            "socket env on port {}: client disconnected; its episode ends as truncated and the port waits for a reconnect",
            self.port
        ));
        Ok(())
    }
}

enum Message {
    Json(Value),
    Frame(u8, Vec<u8>),
}

/// Accepts the next client on `listener` and reads its handshake; with `expected`, the handshake must match
/// it (a reconnecting client serves the same env).
fn wait_for_client(
    listener: &TcpListener,
    port: u16,
    options: &SocketOptions,
    expected: Option<&Handshake>,
) -> Result<(Connection, Handshake)> {
    log_line(&format!(
        "socket env: waiting for client on port {port}{}",
        if expected.is_some() { " to reconnect" } else { "" }
    ));
    let (stream, peer) = listener
        .accept()
        .with_context(|| format!("socket env on port {port}: accepting a client"))?;
    stream.set_nodelay(true).ok();
    stream
        .set_read_timeout(options.step_timeout)
        .with_context(|| format!("socket env on port {port}: setting the read timeout"))?;
    // The handshake is JSON in both framings.
    let mut connection = Connection { stream, reader: MessageReader::default() };
    let value = match connection.reader.next_json(&mut connection.stream) {
        Ok(value) => value,
        Err(ReadError::Disconnected) => {
            bail!("socket env on port {port}: the client ({peer}) disconnected before its handshake")
        }
        Err(ReadError::TimedOut) => bail!(
            "socket env on port {port}: no handshake from the client ({peer}) within {:.1} s (--step-timeout)",
            options.step_timeout.unwrap_or_default().as_secs_f64()
        ),
        Err(ReadError::Malformed(what)) => {
            bail!("socket env on port {port}: malformed handshake: {what}")
        }
    };
    let handshake = parse_handshake(&value)
        .with_context(|| format!("socket env on port {port}: bad handshake {value}"))?;
    if let Some(expected) = expected {
        if &handshake != expected {
            bail!(
                "socket env on port {port}: the reconnecting client's handshake {value} differs from the first one ({} actions, {} observations)",
                expected.action_count,
                expected.observation_count
            );
        }
    }
    log_line(&format!(
        "socket env on port {port}: client {peer} connected ({} actions, {} observations, {})",
        handshake.action_count,
        handshake.observation_count,
        match handshake.framing {
            Framing::Json => "JSON messages",
            Framing::Binary => "binary frames",
        }
    ));
    Ok((connection, handshake))
}

fn parse_handshake(value: &Value) -> Result<Handshake> {
    let count = |key: &str| -> Result<usize> {
        match value.get(key).and_then(Value::as_u64) {
            Some(n) if n >= 1 => Ok(n as usize),
            _ => bail!("`{key}` must be a positive integer"),
        }
    };
    let extra_value_names = match value.get("extraValueNames") {
        None => Vec::new(),
        Some(names) => serde_json::from_value::<Vec<String>>(names.clone())
            .context("`extraValueNames` must be an array of strings")?,
    };
    let framing = match value.get("binaryVersion") {
        None => Framing::Json,
        Some(v) if v.as_u64() == Some(BINARY_VERSION) => Framing::Binary,
        Some(v) => {
            bail!("binaryVersion {v} is not supported; this server speaks version {BINARY_VERSION}")
        }
    };
    Ok(Handshake {
        action_count: count("actionCount")?,
        observation_count: count("observationCount")?,
        extra_value_names,
        framing,
    })
}

/// The numbers of `key` in a JSON message, as f32.
fn json_floats(value: &Value, key: &str) -> Result<Vec<f32>, String> {
    let Some(array) = value.get(key).and_then(Value::as_array) else {
        return Err(format!("no `{key}` array in {}", shorten(value)));
    };
    array
        .iter()
        .map(|v| v.as_f64().map(|x| x as f32))
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| format!("`{key}` must hold numbers only, got {}", shorten(value)))
}

fn shorten(value: &Value) -> String {
    let text = value.to_string();
    if text.len() > 200 {
        format!("{}...", &text[..text.char_indices().nth(200).map_or(text.len(), |(i, _)| i)])
    } else {
        text
    }
}

impl Env for SocketEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Reads the observation the client sends at each episode start (seeds are the client's business).
    /// After a disconnect, first waits for the client to reconnect.
    fn reset(&mut self, _seed: Option<u64>, observation: &mut [f32]) -> Result<()> {
        loop {
            if self.connection.is_none() {
                let (connection, _) = wait_for_client(
                    &self.listener,
                    self.port,
                    &self.options,
                    Some(&self.handshake),
                )?;
                self.connection = Some(connection);
            }
            match self.read("first observation of an episode")? {
                None => self.lost_client()?,
                Some(Message::Json(value)) => {
                    let values = json_floats(&value, "observation").map_err(|e| self.problem(e))?;
                    return self.take_observation(&values, observation);
                }
                Some(Message::Frame(KIND_OBSERVATION, payload)) => {
                    return self.take_observation(&f32s(&payload), observation);
                }
                Some(Message::Frame(kind, _)) => {
                    return Err(self.problem(format!(
                        "expected an observation frame (kind {KIND_OBSERVATION}), got kind {kind}"
                    )))
                }
            }
        }
    }

    fn step(&mut self, action: &[f32], observation: &mut [f32], info: &mut [f64]) -> Result<Step> {
        if self.connection.is_none() {
            bail!("socket env on port {}: step before reset", self.port);
        }
        let request = match self.handshake.framing {
            Framing::Json => json!({ "action": action }).to_string().into_bytes(),
            Framing::Binary => {
                let payload: Vec<u8> = action.iter().flat_map(|a| a.to_le_bytes()).collect();
                frame(KIND_ACTION, &payload)
            }
        };
        let reply = if self.write(&request) { self.read("reply to an action")? } else { None };
        let Some(reply) = reply else {
            // Mid-episode disconnect: the episode ends here, truncated, at the last observation we had.
            self.lost_client()?;
            observation.copy_from_slice(&self.last_observation);
            info.fill(0.0);
            return Ok(Step { reward: 0.0, terminated: false, truncated: true });
        };
        let extras = self.handshake.extra_value_names.len();
        let (values, reward, terminated, truncated, extra_values) = match reply {
            Message::Json(value) => {
                let values = json_floats(&value, "observation").map_err(|e| self.problem(e))?;
                let Some(reward) = value.get("reward").and_then(Value::as_f64) else {
                    return Err(self.problem(format!("no numeric `reward` in {}", shorten(&value))));
                };
                let flag = |key: &str| -> Result<bool> {
                    value.get(key).and_then(Value::as_bool).ok_or_else(|| {
                        self.problem(format!("no boolean `{key}` in {}", shorten(&value)))
                    })
                };
                let (terminated, truncated) = (flag("terminated")?, flag("truncated")?);
                let extra_values = match value.get("extraValues") {
                    None => Vec::new(),
                    Some(_) => json_floats(&value, "extraValues").map_err(|e| self.problem(e))?,
                };
                if extras == 0 && !extra_values.is_empty() && !self.warned_unnamed_extras {
                    self.warned_unnamed_extras = true;
                    log_line(&format!(
                        "socket env on port {}: extra values are not logged unless the handshake names them (\"extraValueNames\")",
                        self.port
                    ));
                }
                (values, reward, terminated, truncated, extra_values)
            }
            Message::Frame(KIND_STEP, payload) => {
                let m = self.handshake.observation_count;
                let expected = 4 * m + 8 + 2 + 4 * extras;
                if payload.len() != expected {
                    return Err(self.problem(format!(
                        "a step frame of {} payload bytes; {m} observations and {extras} extra values make {expected}",
                        payload.len()
                    )));
                }
                let reward = f64::from_le_bytes(payload[4 * m..4 * m + 8].try_into().unwrap());
                let flags = &payload[4 * m + 8..4 * m + 10];
                (
                    f32s(&payload[..4 * m]),
                    reward,
                    flags[0] != 0,
                    flags[1] != 0,
                    f32s(&payload[4 * m + 10..]),
                )
            }
            Message::Frame(kind, _) => {
                return Err(self
                    .problem(format!("expected a step frame (kind {KIND_STEP}), got kind {kind}")))
            }
        };
        if !reward.is_finite() {
            return Err(self.problem(format!("reward {reward} (rewards must be finite)")));
        }
        if extras > 0 {
            if extra_values.len() != extras {
                return Err(self.problem(format!(
                    "{} extra values, but the handshake named {extras}",
                    extra_values.len()
                )));
            }
            for (slot, value) in info.iter_mut().zip(&extra_values) {
                *slot = f64::from(*value);
            }
        }
        self.take_observation(&values, observation)?;
        Ok(Step { reward, terminated, truncated })
    }
}

/// Listens on `count` consecutive ports from `options.port` (all bound before any wait, so clients may
/// connect in any order), then waits for each copy's client in turn.
pub fn make_socket_envs(
    options: &SocketOptions,
    first_index: usize,
    count: usize,
) -> Result<Vec<Box<dyn Env>>> {
    let ports: Vec<u16> = (first_index..first_index + count)
        .map(|i| {
            u16::try_from(usize::from(options.port) + i)
                .with_context(|| format!("port {} + {i} is past 65535", options.port))
        })
        .collect::<Result<_>>()?;
    let listeners =
        ports.iter().map(|&port| listen(&options.ip, port)).collect::<Result<Vec<_>>>()?;
    let mut envs: Vec<Box<dyn Env>> = Vec::with_capacity(count);
    for (listener, port) in listeners.into_iter().zip(ports) {
        let env = SocketEnv::accept(listener, port, options)?;
        if let Some(first) = envs.first() {
            let (a, b) = (first.spec(), env.spec());
            if a.observation_space != b.observation_space || a.action_space != b.action_space {
                bail!(
                    "socket env copies must serve one env: port {} has {} observations and {} actions, port {port} has {} and {}",
                    options.port + first_index as u16,
                    a.observation_space.flat_dim(),
                    a.action_space.flat_dim(),
                    b.observation_space.flat_dim(),
                    b.action_space.flat_dim()
                );
            }
        }
        envs.push(Box::new(crate::env::TimeLimit::new(env)));
    }
    Ok(envs)
}
