//! Environments that live in another process: a TCP server per env copy that speaks RL-X's socket protocol
//! (bare JSON objects), or its opt-in binary framing. The simulator (a RoboCup agent, a Python Gymnasium
//! env, anything) is the client. `envs/PROTOCOL.md` documents both modes byte by byte, and every limit and
//! refusal.
//!
//! Copy `i` listens on `port + i`. A copy's constructor waits for its client and reads the handshake, which
//! fixes the spaces: `actionCount` actions in [-1, 1] and `observationCount` unbounded observations. Faults
//! are errors naming the port and what was wrong, never zeros in place of data; a client that disconnects
//! mid-episode ends that episode as truncated (a step that learners must not store: see
//! [`Env::step_interrupted`]) and, with `reconnect`, the port waits for it to come back.
//!
//! A broken or hostile client must not be able to take the trainer down: the handshake's counts are capped
//! before anything is sized from them, every message's length is capped by what the counts allow, a whole
//! message has `step_timeout` to arrive, a shared secret (`token`) can be required, and while a copy has a
//! client every other connection to its port is refused at once.

mod framing;

use crate::env::{Env, EnvSpec, ObservationIndices, Step};
use crate::logging::log_line;
use crate::spaces::Space;
use anyhow::{bail, Context, Result};
use framing::{f32s, frame, MessageReader, ReadError, MAX_HANDSHAKE_BYTES};
use serde_json::{json, Value};
use std::io::Write;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The env id every socket copy reports.
pub const SOCKET_ENV_ID: &str = "socket";
/// The binary framing version this server speaks (`binaryVersion` in the handshake).
pub const BINARY_VERSION: u64 = 1;
/// Default cap on `actionCount` and `observationCount` (`--socket-max-values`): covers real robots and
/// images (a 84x84x4 Atari stack is 28,224 values, a 640x480 RGB camera 921,600).
pub const DEFAULT_MAX_VALUES: usize = 1_000_000;
/// Most `extraValueNames` a handshake may have, and the longest name in bytes.
pub const MAX_EXTRA_VALUES: usize = 1024;
pub const MAX_NAME_BYTES: usize = 256;
/// The environment variable that holds the shared secret (so it stays out of `ps` and config.json).
pub const TOKEN_VARIABLE: &str = "RLX_SOCKET_TOKEN";

/// Binary frame kinds.
const KIND_OBSERVATION: u8 = 1;
const KIND_ACTION: u8 = 2;
const KIND_STEP: u8 = 3;

/// How a socket env copy listens and what it tolerates.
#[derive(Clone, Debug)]
pub struct SocketOptions {
    pub ip: String,
    pub port: u16,
    /// After a disconnect, wait for the client to reconnect (otherwise the disconnect is an error). Also
    /// decides whether a bad handshake ends training (off) or only drops that client (on).
    pub reconnect: bool,
    /// Longest a connected client may take for any whole message (None: forever).
    pub step_timeout: Option<Duration>,
    /// Most values `actionCount` and `observationCount` may each declare.
    pub max_values: usize,
    /// The shared secret a client must send as `"token"` in its handshake (None: any client is served).
    pub token: Option<String>,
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
    /// `policyObservationIndices` and `criticObservationIndices`, if the client sent them.
    observation_indices: ObservationIndices,
    framing: Framing,
}

impl Handshake {
    /// The longest message this client may send after its handshake. A JSON number takes at most ~25
    /// characters; 64 per value leaves room for any whitespace, and RL-X's clients repeat the extra
    /// names (escaped, at most 6 bytes per byte) in every reply.
    fn max_message_bytes(&self) -> usize {
        let (m, e) = (self.observation_count, self.extra_value_names.len());
        match self.framing {
            Framing::Json => {
                let names: usize = self.extra_value_names.iter().map(|n| 6 * n.len() + 8).sum();
                4096 + 64 * (m + e) + names
            }
            Framing::Binary => 1 + 4 * m + 10 + 4 * e,
        }
    }

    /// A short description for logs and errors.
    fn describe(&self) -> String {
        format!(
            "{} actions, {} observations, extra values {:?}{}",
            self.action_count,
            self.observation_count,
            self.extra_value_names,
            match self.observation_indices.any() {
                true => format!(
                    ", policy observation indices {:?}, critic observation indices {:?}",
                    self.observation_indices.policy, self.observation_indices.critic
                ),
                false => String::new(),
            }
        )
    }
}

struct Connection {
    stream: TcpStream,
    reader: MessageReader,
}

/// Who holds a port right now, shared between its acceptor thread and its env copy.
enum Slot {
    /// No client: the next connection is handed to the env copy.
    Free,
    /// A connection was handed over and is in its handshake.
    Handshaking,
    /// A client is attached; the clone lets the acceptor see whether it has gone.
    Attached(TcpStream),
}

/// A copy's listening port. A thread accepts every connection as it arrives: while the port has no client
/// it hands it to the env copy, which takes them one at a time; once a client is attached, every other
/// connection is refused at once with a logged reason, so none waits to take over the port after a
/// disconnect.
struct Port {
    port: u16,
    incoming: Receiver<(TcpStream, SocketAddr)>,
    slot: Arc<Mutex<Slot>>,
    stop: Arc<AtomicBool>,
}

impl Port {
    fn open(listener: TcpListener, port: u16) -> Result<Port> {
        listener
            .set_nonblocking(true)
            .with_context(|| format!("socket env on port {port}: configuring the listener"))?;
        let (sender, incoming) = channel();
        let slot = Arc::new(Mutex::new(Slot::Free));
        let stop = Arc::new(AtomicBool::new(false));
        let (thread_slot, thread_stop) = (slot.clone(), stop.clone());
        std::thread::Builder::new()
            .name(format!("socket-accept-{port}"))
            .spawn(move || {
                // Polls (a blocking accept could not be told to stop when the env copy is dropped).
                while !thread_stop.load(Ordering::Relaxed) {
                    let (stream, peer) = match listener.accept() {
                        Ok(accepted) => accepted,
                        Err(_) => {
                            std::thread::sleep(Duration::from_millis(10));
                            continue;
                        }
                    };
                    let mut slot = thread_slot.lock().unwrap_or_else(|e| e.into_inner());
                    // While a handshake runs, later connections queue behind it: if it fails, the next one
                    // gets its turn; if it succeeds, the env copy refuses the queue (see `attach`).
                    let busy = match &*slot {
                        Slot::Free | Slot::Handshaking => None,
                        Slot::Attached(client) if peer_has_gone(client) => None,
                        Slot::Attached(_) => Some("the port already has a client"),
                    };
                    match busy {
                        None => {
                            *slot = Slot::Handshaking;
                            if sender.send((stream, peer)).is_err() {
                                return;
                            }
                        }
                        Some(reason) => {
                            drop(slot);
                            refuse(stream, port, peer, reason);
                        }
                    }
                }
            })
            .with_context(|| format!("socket env on port {port}: starting its acceptor thread"))?;
        Ok(Port { port, incoming, slot, stop })
    }

    fn set(&self, slot: Slot) {
        *self.slot.lock().unwrap_or_else(|e| e.into_inner()) = slot;
    }

    /// Marks `client` as the port's client and refuses every connection that queued during its
    /// handshake (under the slot's lock, so none slips in between).
    fn attach(&self, client: TcpStream) {
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        *slot = Slot::Attached(client);
        while let Ok((stream, peer)) = self.incoming.try_recv() {
            refuse(stream, self.port, peer, "the port already has a client");
        }
    }

    /// The next connection still waiting after a failed handshake, or the next to arrive.
    fn next_connection(&self) -> Result<(TcpStream, SocketAddr)> {
        let next = self.incoming.recv().with_context(|| {
            format!("socket env on port {}: the acceptor thread stopped", self.port)
        })?;
        self.set(Slot::Handshaking);
        Ok(next)
    }

    /// The attached client has gone: the port is free again unless the acceptor already handed a new
    /// connection over (it saw the old one had gone).
    fn release(&self) {
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        if matches!(*slot, Slot::Attached(_)) {
            *slot = Slot::Free;
        }
    }
}

impl Drop for Port {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Whether the peer of `stream` has closed it (a look at the socket that neither blocks nor consumes).
fn peer_has_gone(stream: &TcpStream) -> bool {
    use std::os::fd::AsRawFd;
    let mut byte = 0u8;
    // SAFETY: a one-byte peek into a valid local buffer on an open socket.
    let received = unsafe {
        libc::recv(
            stream.as_raw_fd(),
            (&mut byte as *mut u8).cast(),
            1,
            libc::MSG_PEEK | libc::MSG_DONTWAIT,
        )
    };
    match received {
        0 => true,
        n if n > 0 => false,
        _ => {
            let error = std::io::Error::last_os_error().kind();
            !matches!(error, std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted)
        }
    }
}

/// Tells a connection why it is refused (`{"error": ...}`, which the reference clients print) and closes
/// it; the reason is logged. Closing a socket with unread bytes (the client's handshake, its first
/// observation) makes the kernel send a reset that can destroy the reason before the client reads it, so
/// the connection is half-closed and its bytes read away for a moment first, on a short-lived thread (at
/// most a few at a time: under a flood of connections the rest are just closed).
fn refuse(mut stream: TcpStream, port: u16, peer: SocketAddr, reason: &str) {
    static CLOSING: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    log_line(&format!("socket env on port {port}: refused the connection from {peer}: {reason}"));
    stream.set_nonblocking(false).ok();
    stream.set_write_timeout(Some(Duration::from_secs(1))).ok();
    let _ = stream.write_all(json!({ "error": reason }).to_string().as_bytes());
    let _ = stream.shutdown(std::net::Shutdown::Write);
    if CLOSING.fetch_add(1, Ordering::Relaxed) >= 8 {
        CLOSING.fetch_sub(1, Ordering::Relaxed);
        return;
    }
    let drained = std::thread::Builder::new().name("socket-refuse".into()).spawn(move || {
        use std::io::Read;
        stream.set_read_timeout(Some(Duration::from_millis(200))).ok();
        let mut sink = [0u8; 4096];
        let mut left = 1 << 20;
        while left > 0 {
            match stream.read(&mut sink) {
                Ok(n) if n > 0 => left -= n.min(left),
                _ => break,
            }
        }
        CLOSING.fetch_sub(1, Ordering::Relaxed);
    });
    if drained.is_err() {
        CLOSING.fetch_sub(1, Ordering::Relaxed);
    }
}

/// One env copy served by a client over TCP.
pub struct SocketEnv {
    spec: EnvSpec,
    handshake: Handshake,
    port: Port,
    options: SocketOptions,
    connection: Option<Connection>,
    /// The latest observation, returned as the final one if the client disconnects mid-episode.
    last_observation: Vec<f32>,
    /// The last step was cut off by a disconnect (its reward and observation are placeholders).
    interrupted: bool,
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
        let port = Port::open(listener, port)?;
        let (connection, handshake) = wait_for_client(&port, options, None)?;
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
            observation_indices: handshake.observation_indices.clone(),
        };
        Ok(SocketEnv {
            spec,
            last_observation: vec![0.0; handshake.observation_count],
            handshake,
            port,
            options: options.clone(),
            connection: Some(connection),
            interrupted: false,
            warned_unnamed_extras: false,
        })
    }

    pub fn port(&self) -> u16 {
        self.port.port
    }

    fn problem(&self, what: impl std::fmt::Display) -> anyhow::Error {
        anyhow::anyhow!("socket env on port {}: {what}", self.port.port)
    }

    /// Reads the next message, JSON or binary as the handshake chose.
    fn read(&mut self, waiting_for: &str) -> Result<Option<Message>> {
        let port = self.port.port;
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
                self.options.step_timeout.unwrap_or_default().as_secs_f64()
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
                "observation value {i} is {} as a 32-bit float (values must be finite)",
                values[i]
            )));
        }
        observation.copy_from_slice(values);
        self.last_observation.copy_from_slice(values);
        Ok(())
    }

    /// The observation of a binary frame's payload, which must be exactly `observationCount` f32s.
    fn frame_observation(&self, payload: &[u8]) -> Result<Vec<f32>> {
        let m = self.handshake.observation_count;
        match f32s(payload) {
            Some(values) if values.len() == m => Ok(values),
            _ => Err(self.problem(format!(
                "an observation frame of {} payload bytes; observationCount {m} makes {}",
                payload.len(),
                4 * m
            ))),
        }
    }

    fn lost_client(&mut self) -> Result<()> {
        self.connection = None;
        self.port.release();
        if !self.options.reconnect {
            return Err(
                self.problem("the client disconnected (start with --reconnect to wait for it)")
            );
        }
        log_line(&format!(
            "socket env on port {}: client disconnected; its episode ends as truncated and the port waits for a reconnect",
            self.port.port
        ));
        Ok(())
    }
}

enum Message {
    Json(Value),
    Frame(u8, Vec<u8>),
}

/// Why a connection was not taken as the port's client.
struct Refusal {
    reason: String,
    /// A wrong or missing token never ends training (it is someone else); anything else does unless the
    /// port reconnects.
    intruder: bool,
}

impl Refusal {
    fn new(reason: impl Into<String>) -> Refusal {
        Refusal { reason: reason.into(), intruder: false }
    }
}

/// Waits for the next connection that passes its handshake (with `expected`, it must describe the same env:
/// a reconnecting client serves the same env). A refused connection is logged and told why; with
/// `reconnect` off, a refusal other than a wrong token is an error.
fn wait_for_client(
    port: &Port,
    options: &SocketOptions,
    expected: Option<&Handshake>,
) -> Result<(Connection, Handshake)> {
    let number = port.port;
    log_line(&format!(
        "socket env: waiting for client on port {number}{}",
        if expected.is_some() { " to reconnect" } else { "" }
    ));
    loop {
        let (stream, peer) = port.next_connection()?;
        match handshake(stream, options, expected) {
            Ok((connection, handshake)) => {
                let clone = connection.stream.try_clone().with_context(|| {
                    format!("socket env on port {number}: cloning the client's socket")
                })?;
                port.attach(clone);
                log_line(&format!(
                    "socket env on port {number}: client {peer} connected ({}, {})",
                    handshake.describe(),
                    match handshake.framing {
                        Framing::Json => "JSON messages",
                        Framing::Binary => "binary frames",
                    }
                ));
                return Ok((connection, handshake));
            }
            Err((stream, refusal)) => {
                port.set(Slot::Free);
                if let Some(stream) = stream {
                    refuse(stream, number, peer, &refusal.reason);
                } else {
                    log_line(&format!(
                        "socket env on port {number}: dropped the connection from {peer}: {}",
                        refusal.reason
                    ));
                }
                if !refusal.intruder && !options.reconnect {
                    bail!("socket env on port {number}: {} (client {peer})", refusal.reason);
                }
                log_line(&format!("socket env: waiting for another client on port {number}"));
            }
        }
    }
}

/// Reads and checks one connection's handshake. On a refusal, the stream comes back (to be told why)
/// unless it is already gone.
#[allow(clippy::result_large_err)]
fn handshake(
    stream: TcpStream,
    options: &SocketOptions,
    expected: Option<&Handshake>,
) -> Result<(Connection, Handshake), (Option<TcpStream>, Refusal)> {
    // A listener in non-blocking mode may hand out non-blocking sockets on some systems.
    stream.set_nonblocking(false).ok();
    stream.set_nodelay(true).ok();
    // A client that stops reading would block the server's writes forever; past the timeout a write fails
    // and counts as a disconnect.
    stream.set_write_timeout(options.step_timeout).ok();
    // The handshake is JSON in both framings, and short.
    let mut connection = Connection {
        stream,
        reader: MessageReader::new(MAX_HANDSHAKE_BYTES, options.step_timeout),
    };
    let value = match connection.reader.next_json(&mut connection.stream) {
        Ok(value) => value,
        Err(ReadError::Disconnected) => {
            return Err((None, Refusal::new("the connection closed before its handshake")))
        }
        Err(ReadError::TimedOut) => {
            let reason = format!(
                "no handshake within {:.1} s (--step-timeout)",
                options.step_timeout.unwrap_or_default().as_secs_f64()
            );
            return Err((Some(connection.stream), Refusal::new(reason)));
        }
        Err(ReadError::Malformed(what)) => {
            return Err((
                Some(connection.stream),
                Refusal::new(format!("malformed handshake: {what}")),
            ))
        }
    };
    let handshake = match check_handshake(&value, options, expected) {
        Ok(handshake) => handshake,
        Err(refusal) => return Err((Some(connection.stream), refusal)),
    };
    connection.reader.max_message_bytes = handshake.max_message_bytes();
    Ok((connection, handshake))
}

/// The token, the limits and (on a reconnect) the match with the first handshake.
fn check_handshake(
    value: &Value,
    options: &SocketOptions,
    expected: Option<&Handshake>,
) -> Result<Handshake, Refusal> {
    if let Some(token) = &options.token {
        let presented = value.get("token").and_then(Value::as_str);
        if !presented.is_some_and(|p| same_secret(p, token)) {
            let what = if presented.is_some() { "a wrong token" } else { "no token" };
            let reason = format!("the handshake has {what} (this server needs the shared secret: --socket-token or {TOKEN_VARIABLE})");
            return Err(Refusal { reason, intruder: true });
        }
    }
    let handshake = parse_handshake(value, options.max_values).map_err(|error| {
        Refusal::new(format!("bad handshake {}: {error:#}", shorten(&without_token(value))))
    })?;
    if let Some(expected) = expected.filter(|expected| !handshake.same_env(expected)) {
        return Err(Refusal::new(format!(
            "the reconnecting client's handshake ({}) differs from the first one ({})",
            handshake.describe(),
            expected.describe()
        )));
    }
    Ok(handshake)
}

/// Compares two secrets in time that does not depend on where they first differ.
fn same_secret(presented: &str, expected: &str) -> bool {
    let (a, b) = (presented.as_bytes(), expected.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |diff, (x, y)| diff | (x ^ y)) == 0
}

/// The handshake with its token (if any) hidden, for logs.
fn without_token(value: &Value) -> Value {
    let mut value = value.clone();
    if let Some(token) = value.get_mut("token") {
        *token = Value::from("(hidden)");
    }
    value
}

impl Handshake {
    /// Whether two handshakes describe the same env (spaces and extra values; the framing may differ).
    fn same_env(&self, other: &Handshake) -> bool {
        self.action_count == other.action_count
            && self.observation_count == other.observation_count
            && self.extra_value_names == other.extra_value_names
            && self.observation_indices == other.observation_indices
    }
}

fn parse_handshake(value: &Value, max_values: usize) -> Result<Handshake> {
    let count = |key: &str| -> Result<usize> {
        let Some(n) = value.get(key).and_then(Value::as_u64).filter(|&n| n >= 1) else {
            bail!("`{key}` must be a positive integer");
        };
        if n > max_values as u64 {
            bail!("`{key}` {n} is over the limit of {max_values} values (--socket-max-values raises it)");
        }
        Ok(n as usize)
    };
    let extra_value_names = match value.get("extraValueNames") {
        None => Vec::new(),
        Some(names) => serde_json::from_value::<Vec<String>>(names.clone())
            .context("`extraValueNames` must be an array of strings")?,
    };
    if extra_value_names.len() > MAX_EXTRA_VALUES {
        bail!(
            "{} `extraValueNames`, over the limit of {MAX_EXTRA_VALUES}",
            extra_value_names.len()
        );
    }
    for (i, name) in extra_value_names.iter().enumerate() {
        if name.is_empty() || name.len() > MAX_NAME_BYTES || name.chars().any(char::is_control) {
            bail!("`extraValueNames` {i} must be 1 to {MAX_NAME_BYTES} bytes without control characters, got {name:?}");
        }
        if extra_value_names[..i].contains(name) {
            bail!("`extraValueNames` names {name:?} twice");
        }
    }
    let framing = match value.get("binaryVersion") {
        None => Framing::Json,
        Some(v) if v.as_u64() == Some(BINARY_VERSION) => Framing::Binary,
        Some(v) => {
            bail!("binaryVersion {v} is not supported; this server speaks version {BINARY_VERSION}")
        }
    };
    // Actions before observations: a handshake over both limits is refused naming `actionCount`.
    let action_count = count("actionCount")?;
    let observation_count = count("observationCount")?;
    let indices = |key: &str| -> Result<Option<Vec<usize>>> {
        match value.get(key) {
            None => Ok(None),
            Some(list) => serde_json::from_value::<Vec<usize>>(list.clone())
                .map(Some)
                .with_context(|| format!("`{key}` must be an array of non-negative integers")),
        }
    };
    let observation_indices = ObservationIndices {
        policy: indices("policyObservationIndices")?,
        critic: indices("criticObservationIndices")?,
    };
    observation_indices.check(observation_count)?;
    Ok(Handshake {
        action_count,
        observation_count,
        extra_value_names,
        observation_indices,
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
        self.interrupted = false;
        loop {
            if self.connection.is_none() {
                let (connection, _) =
                    wait_for_client(&self.port, &self.options, Some(&self.handshake))?;
                self.connection = Some(connection);
            }
            match self.read("first observation of an episode")? {
                None => self.lost_client()?,
                Some(Message::Json(value)) => {
                    let values = json_floats(&value, "observation").map_err(|e| self.problem(e))?;
                    return self.take_observation(&values, observation);
                }
                Some(Message::Frame(KIND_OBSERVATION, payload)) => {
                    let values = self.frame_observation(&payload)?;
                    return self.take_observation(&values, observation);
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
        self.interrupted = false;
        if self.connection.is_none() {
            bail!("socket env on port {}: step before reset", self.port.port);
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
            // Mid-episode disconnect: the episode ends here, truncated, at the last observation we had. No
            // transition happened: the step is marked so learners store nothing from it.
            self.lost_client()?;
            self.interrupted = true;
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
                        self.port.port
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
                let floats = |bytes: &[u8]| f32s(bytes).expect("a multiple of 4 bytes");
                let reward = f64::from_le_bytes(payload[4 * m..4 * m + 8].try_into().unwrap());
                let flags = &payload[4 * m + 8..4 * m + 10];
                (
                    floats(&payload[..4 * m]),
                    reward,
                    flags[0] != 0,
                    flags[1] != 0,
                    floats(&payload[4 * m + 10..]),
                )
            }
            Message::Frame(kind, _) => {
                return Err(self
                    .problem(format!("expected a step frame (kind {KIND_STEP}), got kind {kind}")))
            }
        };
        // Rewards are stored as f32: 1e39 passes as an f64 but is infinite once stored.
        if !(reward as f32).is_finite() {
            return Err(self
                .problem(format!("reward {reward:e} (rewards must be finite as 32-bit floats)")));
        }
        if extras > 0 {
            if extra_values.len() != extras {
                return Err(self.problem(format!(
                    "{} extra values, but the handshake named {extras}",
                    extra_values.len()
                )));
            }
            if let Some(i) = extra_values.iter().position(|v| !v.is_finite()) {
                return Err(self.problem(format!(
                    "extra value {i} (`{}`) is {} as a 32-bit float (values must be finite)",
                    self.handshake.extra_value_names[i], extra_values[i]
                )));
            }
            for (slot, value) in info.iter_mut().zip(&extra_values) {
                *slot = f64::from(*value);
            }
        }
        self.take_observation(&values, observation)?;
        Ok(Step { reward, terminated, truncated })
    }

    fn step_interrupted(&self) -> bool {
        self.interrupted
    }
}

/// Whether `ip` only accepts connections from this machine.
fn is_loopback(ip: &str) -> bool {
    ip == "localhost" || ip.parse::<std::net::IpAddr>().is_ok_and(|a| a.is_loopback())
}

/// Listens on `count` consecutive ports from `options.port` (all bound before any wait, so clients may
/// connect in any order), then waits for each copy's client in turn. All copies must serve one env: the
/// same counts and extra-value names.
pub fn make_socket_envs(
    options: &SocketOptions,
    first_index: usize,
    count: usize,
) -> Result<Vec<Box<dyn Env>>> {
    if options.token.is_none() && !is_loopback(&options.ip) {
        log_line(&format!(
            "socket env: warning: listening on {} without a token, so any machine that reaches it can connect and feed transitions; set {TOKEN_VARIABLE} (or --socket-token) and give the clients the same token",
            options.ip
        ));
    }
    let ports: Vec<u16> = (first_index..first_index + count)
        .map(|i| {
            u16::try_from(usize::from(options.port) + i)
                .with_context(|| format!("port {} + {i} is past 65535", options.port))
        })
        .collect::<Result<_>>()?;
    let listeners =
        ports.iter().map(|&port| listen(&options.ip, port)).collect::<Result<Vec<_>>>()?;
    let mut envs: Vec<SocketEnv> = Vec::with_capacity(count);
    for (listener, port) in listeners.into_iter().zip(ports) {
        let env = SocketEnv::accept(listener, port, options)?;
        if let Some(first) = envs.first() {
            if !env.handshake.same_env(&first.handshake) {
                bail!(
                    "socket env copies must serve one env: port {} has {}, port {port} has {}",
                    first.port(),
                    first.handshake.describe(),
                    env.handshake.describe()
                );
            }
        }
        envs.push(env);
    }
    Ok(envs
        .into_iter()
        .map(|env| Box::new(crate::env::TimeLimit::new(env)) as Box<dyn Env>)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn counts_are_capped_before_anything_is_sized() {
        let value = json!({"actionCount": 100_000_000u64, "observationCount": 3});
        let error = format!("{:#}", parse_handshake(&value, DEFAULT_MAX_VALUES).unwrap_err());
        assert!(
            error.contains("`actionCount` 100000000 is over the limit of 1000000 values"),
            "{error}"
        );
        assert!(error.contains("--socket-max-values"), "{error}");
        let value = json!({"actionCount": 1, "observationCount": 1_000_001u64});
        assert!(parse_handshake(&value, 2_000_000).is_ok());
        let names: Vec<String> = (0..MAX_EXTRA_VALUES + 1).map(|i| format!("n{i}")).collect();
        let value = json!({"actionCount": 1, "observationCount": 1, "extraValueNames": names});
        assert!(
            format!("{:#}", parse_handshake(&value, 10).unwrap_err()).contains("over the limit")
        );
        let value = json!({"actionCount": 1, "observationCount": 1, "extraValueNames": ["a", "a"]});
        assert!(format!("{:#}", parse_handshake(&value, 10).unwrap_err()).contains("twice"));
    }

    #[test]
    fn message_limits_follow_the_counts() {
        let value = json!({"actionCount": 2, "observationCount": 10, "extraValueNames": ["speed"]});
        let mut handshake = parse_handshake(&value, 100).unwrap();
        assert_eq!(handshake.max_message_bytes(), 4096 + 64 * 11 + 6 * 5 + 8);
        handshake.framing = Framing::Binary;
        assert_eq!(handshake.max_message_bytes(), 1 + 40 + 10 + 4);
    }

    #[test]
    fn secrets_compare_whole() {
        assert!(same_secret("s3cret", "s3cret"));
        assert!(!same_secret("s3cres", "s3cret"));
        assert!(!same_secret("s3cre", "s3cret"));
        assert!(!same_secret("", "s3cret"));
    }

    proptest! {
        /// Any JSON value is a handshake or a clean error, and an accepted one keeps every limit.
        #[test]
        fn random_handshakes_are_parsed_or_refused_cleanly(
            actions in prop_oneof![Just(json!(null)), any::<i64>().prop_map(Value::from), (0u64..20).prop_map(Value::from), "[a-z]{0,3}".prop_map(Value::from)],
            observations in prop_oneof![any::<u64>().prop_map(Value::from), (0u64..20).prop_map(Value::from), any::<f64>().prop_map(|x| json!(x))],
            names in prop::option::of(prop::collection::vec("[ -~\n]{0,8}", 0..5)),
            binary in prop::option::of(0u64..3),
        ) {
            let mut value = json!({"actionCount": actions, "observationCount": observations});
            if let Some(names) = names {
                value["extraValueNames"] = json!(names);
            }
            if let Some(version) = binary {
                value["binaryVersion"] = json!(version);
            }
            if let Ok(handshake) = parse_handshake(&value, 1000) {
                prop_assert!((1..=1000).contains(&handshake.action_count));
                prop_assert!((1..=1000).contains(&handshake.observation_count));
                prop_assert!(handshake.max_message_bytes() < 1 << 20);
            }
        }
    }
}
