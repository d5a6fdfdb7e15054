//! Reading messages off a TCP stream: bare JSON objects with no framing (RL-X's protocol), and
//! length-prefixed binary frames. Both read into a growing buffer, so a message split across reads, several
//! messages in one read, and messages of any size up to the reader's limit all work.
//!
//! Two protections against a broken or hostile client: a byte limit per message (derived from the
//! handshake's counts, so memory stays bounded), and a deadline per whole message (a client that trickles
//! one byte just before each read's timeout still runs out of time).

use std::io::{ErrorKind, Read};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// Largest handshake accepted: room for the counts and about a thousand long extra-value names.
pub const MAX_HANDSHAKE_BYTES: usize = 1 << 20;

/// Why no message came.
#[derive(Debug)]
pub enum ReadError {
    /// The client closed the connection or it broke (reset, broken pipe).
    Disconnected,
    /// No complete message before the deadline.
    TimedOut,
    /// The bytes are not a valid message; the text says what is wrong.
    Malformed(String),
}

/// A byte stream whose reads can be given a timeout (TCP; test readers ignore it).
pub trait Source: Read {
    fn set_timeout(&mut self, _timeout: Option<Duration>) -> std::io::Result<()> {
        Ok(())
    }
}

impl Source for TcpStream {
    fn set_timeout(&mut self, timeout: Option<Duration>) -> std::io::Result<()> {
        self.set_read_timeout(timeout)
    }
}

impl Source for &[u8] {}

/// Where the scan for a JSON object's end stands: it resumes where the last read left it, so a message
/// that arrives in many pieces is scanned once (not once per piece).
#[derive(Default, Clone, Copy)]
struct ObjectScan {
    /// Bytes of the pending object scanned so far.
    scanned: usize,
    depth: usize,
    in_string: bool,
    escaped: bool,
}

impl ObjectScan {
    /// Scans `bytes` (the pending object, which starts with `{`) from where it stopped; the index past
    /// the closing brace once the object is complete. Braces inside strings (with their escapes) do not
    /// count.
    fn find_end(&mut self, bytes: &[u8]) -> Option<usize> {
        while self.scanned < bytes.len() {
            let b = bytes[self.scanned];
            self.scanned += 1;
            if self.in_string {
                match (self.escaped, b) {
                    (true, _) => self.escaped = false,
                    (false, b'\\') => self.escaped = true,
                    (false, b'"') => self.in_string = false,
                    _ => {}
                }
                continue;
            }
            match b {
                b'"' => self.in_string = true,
                b'{' => self.depth += 1,
                // A `}` before any `{` cannot happen: the object starts with `{`.
                b'}' => {
                    self.depth -= 1;
                    if self.depth == 0 {
                        return Some(self.scanned);
                    }
                }
                _ => {}
            }
        }
        None
    }
}

/// The first characters of `bytes`, for error messages.
fn snippet(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(120)]).into_owned();
    if bytes.len() > 120 {
        text + "..."
    } else {
        text
    }
}

/// Bytes read from the stream and not yet consumed, and the limits a message must keep.
pub struct MessageReader {
    buffer: Vec<u8>,
    /// Start of the unconsumed bytes in `buffer`.
    start: usize,
    scan: ObjectScan,
    /// Largest message accepted, in bytes (a binary frame's length prefix not counted).
    pub max_message_bytes: usize,
    /// Time a whole message may take from when the reader starts waiting for it (None: forever).
    pub timeout: Option<Duration>,
}

impl MessageReader {
    pub fn new(max_message_bytes: usize, timeout: Option<Duration>) -> MessageReader {
        MessageReader {
            buffer: Vec::new(),
            start: 0,
            scan: ObjectScan::default(),
            max_message_bytes,
            timeout,
        }
    }

    fn pending(&self) -> &[u8] {
        &self.buffer[self.start..]
    }

    /// Bytes held and not yet consumed (bounded by the message limit plus one read).
    #[cfg(test)]
    pub fn buffered(&self) -> usize {
        self.buffer.len() - self.start
    }

    fn consume(&mut self, n: usize) {
        self.start += n;
        self.scan = ObjectScan::default();
        // Move the rest to the front once the consumed part dominates, so the buffer does not grow forever.
        if self.start > 4096 && self.start * 2 > self.buffer.len() {
            self.buffer.drain(..self.start);
            self.start = 0;
        }
    }

    /// Reads once more from the stream into the buffer, waiting at most until `deadline`.
    fn fill(
        &mut self,
        stream: &mut impl Source,
        deadline: Option<Instant>,
    ) -> Result<(), ReadError> {
        let mut chunk = [0u8; 65536];
        loop {
            if let Some(deadline) = deadline {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Err(ReadError::TimedOut);
                }
                stream.set_timeout(Some(left)).map_err(|_| ReadError::Disconnected)?;
            }
            return match stream.read(&mut chunk) {
                Ok(0) => Err(ReadError::Disconnected),
                Ok(n) => {
                    self.buffer.extend_from_slice(&chunk[..n]);
                    Ok(())
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    Err(ReadError::TimedOut)
                }
                Err(_) => Err(ReadError::Disconnected),
            };
        }
    }

    fn deadline(&self) -> Option<Instant> {
        self.timeout.map(|timeout| Instant::now() + timeout)
    }

    fn too_long(&self) -> ReadError {
        ReadError::Malformed(format!(
            "a message longer than {} bytes, the most this connection's handshake allows (an object that never closes?)",
            self.max_message_bytes
        ))
    }

    /// The next JSON object on the stream.
    pub fn next_json(&mut self, stream: &mut impl Source) -> Result<serde_json::Value, ReadError> {
        let deadline = self.deadline();
        loop {
            let pending = &self.buffer[self.start..];
            let skip = pending.iter().take_while(|b| b.is_ascii_whitespace()).count();
            if skip > 0 {
                self.consume(skip);
                continue;
            }
            if let Some(&first) = pending.first() {
                if first != b'{' {
                    return Err(ReadError::Malformed(format!(
                        "expected a JSON object, got `{}`",
                        snippet(pending)
                    )));
                }
                let mut scan = self.scan;
                let end = scan.find_end(pending);
                self.scan = scan;
                if let Some(end) = end.filter(|&end| end <= self.max_message_bytes) {
                    let object = &pending[..end];
                    let parsed = serde_json::from_slice(object).map_err(|e| {
                        let body = String::from_utf8_lossy(object);
                        ReadError::Malformed(if body.contains("NaN") || body.contains("Infinity") {
                            format!(
                                "a non-finite number (NaN or Infinity) in `{}`",
                                snippet(object)
                            )
                        } else {
                            format!("invalid JSON ({e}) in `{}`", snippet(object))
                        })
                    });
                    self.consume(end);
                    return parsed;
                }
                if self.scan.scanned > self.max_message_bytes {
                    return Err(self.too_long());
                }
            }
            self.fill(stream, deadline)?;
        }
    }

    /// The next binary frame: a little-endian u32 length, then that many bytes (a kind byte and the
    /// payload). Returns (kind, payload).
    pub fn next_frame(&mut self, stream: &mut impl Source) -> Result<(u8, Vec<u8>), ReadError> {
        let deadline = self.deadline();
        loop {
            let pending = self.pending();
            if pending.len() >= 4 {
                let length = u32::from_le_bytes([pending[0], pending[1], pending[2], pending[3]]);
                let length = length as usize;
                if length == 0 || length > self.max_message_bytes {
                    return Err(ReadError::Malformed(format!(
                        "a binary frame of {length} bytes (a frame holds a kind byte and a payload, at most {} bytes for this connection's handshake)",
                        self.max_message_bytes
                    )));
                }
                if pending.len() >= 4 + length {
                    let (kind, payload) = (pending[4], pending[5..4 + length].to_vec());
                    self.consume(4 + length);
                    return Ok((kind, payload));
                }
            }
            self.fill(stream, deadline)?;
        }
    }
}

/// Little-endian f32s of `payload`, or `None` if its length is not a multiple of 4.
pub fn f32s(payload: &[u8]) -> Option<Vec<f32>> {
    if !payload.len().is_multiple_of(4) {
        return None;
    }
    Some(payload.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

/// A binary frame: length, kind, payload.
pub fn frame(kind: u8, payload: &[u8]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(5 + payload.len());
    bytes.extend_from_slice(&(payload.len() as u32 + 1).to_le_bytes());
    bytes.push(kind);
    bytes.extend_from_slice(payload);
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A reader that hands out its bytes in pieces of the given sizes (cycled), as a slow network would.
    struct Trickle<'a> {
        bytes: &'a [u8],
        pieces: Vec<usize>,
        next: usize,
        /// Bytes handed out so far.
        read: usize,
    }

    impl<'a> Trickle<'a> {
        fn new(bytes: &'a [u8], pieces: Vec<usize>) -> Trickle<'a> {
            Trickle { bytes, pieces, next: 0, read: 0 }
        }
    }

    impl Read for Trickle<'_> {
        fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
            let piece = self.pieces[self.next % self.pieces.len()].max(1);
            self.next += 1;
            let n = piece.min(self.bytes.len()).min(out.len());
            out[..n].copy_from_slice(&self.bytes[..n]);
            self.bytes = &self.bytes[n..];
            self.read += n;
            Ok(n)
        }
    }

    impl Source for Trickle<'_> {}

    fn reader() -> MessageReader {
        MessageReader::new(1 << 20, None)
    }

    #[test]
    fn objects_split_and_coalesced_with_braces_in_strings() {
        let text = br#"{"a": "}{\"", "b": [1, {"c": 2}]}  {"d":3}
{"e": 4}"#;
        for piece in [1, 3, 7, 1000] {
            let mut stream = Trickle::new(text, vec![piece]);
            let mut reader = reader();
            let values: Vec<_> = (0..3).map(|_| reader.next_json(&mut stream).unwrap()).collect();
            assert_eq!(values[0]["a"], "}{\"");
            assert_eq!(values[0]["b"][1]["c"], 2);
            assert_eq!(values[1]["d"], 3);
            assert_eq!(values[2]["e"], 4);
            assert!(matches!(reader.next_json(&mut stream), Err(ReadError::Disconnected)));
        }
    }

    #[test]
    fn bad_json_and_non_finite_numbers_are_named() {
        let err = reader().next_json(&mut &b"hello"[..]).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("expected a JSON object")));
        let err = reader().next_json(&mut &br#"{"observation": [NaN]}"#[..]).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("NaN")));
        let err = reader().next_json(&mut &br#"{"a": 1,}"#[..]).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("invalid JSON")));
    }

    #[test]
    fn frames_split_and_coalesced() {
        let mut bytes = frame(1, &[1, 2, 3]);
        bytes.extend(frame(2, &[]));
        let mut stream = Trickle::new(&bytes, vec![2]);
        let mut reader = reader();
        assert_eq!(reader.next_frame(&mut stream).unwrap(), (1, vec![1, 2, 3]));
        assert_eq!(reader.next_frame(&mut stream).unwrap(), (2, vec![]));
    }

    #[test]
    fn a_message_past_the_limit_is_refused_before_it_is_all_read() {
        // An object that never closes, and one that closes just past the limit.
        let endless = [b"{\"a\": [".as_slice(), &[b'1'; 100_000]].concat();
        let mut stream = Trickle::new(&endless, vec![4096]);
        let mut reader = MessageReader::new(10_000, None);
        let err = reader.next_json(&mut stream).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("longer than 10000 bytes")));
        assert!(stream.read < 20_000, "read {} bytes of a message refused at 10000", stream.read);
        let closes_late = format!("{{\"a\": \"{}\"}}", "x".repeat(10_000));
        let err =
            MessageReader::new(10_000, None).next_json(&mut closes_late.as_bytes()).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("longer than")));
        // A frame that declares more than the limit is refused from its length prefix alone.
        let err =
            MessageReader::new(100, None).next_frame(&mut &frame(1, &[0; 200])[..]).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("201 bytes")));
    }

    /// A reader that delivers one byte per read after a pause, so each read returns long before a
    /// per-read timeout would fire.
    struct SlowDrip {
        bytes: Vec<u8>,
        pause: Duration,
    }

    impl Read for SlowDrip {
        fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
            std::thread::sleep(self.pause);
            if self.bytes.is_empty() || out.is_empty() {
                return Ok(0);
            }
            out[0] = self.bytes.remove(0);
            Ok(1)
        }
    }

    impl Source for SlowDrip {}

    #[test]
    fn the_deadline_covers_the_whole_message_not_each_read() {
        let mut stream = SlowDrip {
            bytes: br#"{"observation": [1, 2, 3]}"#.to_vec(),
            pause: Duration::from_millis(10),
        };
        let mut reader = MessageReader::new(1000, Some(Duration::from_millis(100)));
        let started = Instant::now();
        assert!(matches!(reader.next_json(&mut stream), Err(ReadError::TimedOut)));
        assert!(started.elapsed() < Duration::from_millis(250), "{:?}", started.elapsed());
    }

    #[test]
    fn f32_payloads_must_be_whole_values() {
        assert_eq!(f32s(&1.5f32.to_le_bytes()), Some(vec![1.5]));
        for extra in 1..4 {
            assert_eq!(f32s(&vec![0; 8 + extra]), None);
        }
    }

    /// Random JSON values, nested up to a few levels: the messages a property test splits.
    fn json_value() -> impl Strategy<Value = serde_json::Value> {
        let leaf = prop_oneof![
            any::<bool>().prop_map(serde_json::Value::from),
            (-1e6f64..1e6).prop_map(serde_json::Value::from),
            "[ -~]{0,12}".prop_map(serde_json::Value::from),
        ];
        leaf.prop_recursive(4, 32, 6, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..6).prop_map(serde_json::Value::from),
                prop::collection::btree_map("[a-z{}\"\\\\]{1,6}", inner, 0..6)
                    .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
            ]
        })
    }

    proptest! {
        /// Whatever the bytes, the reader returns (a message, a clean error or a disconnect) without
        /// panicking, and never holds more than the limit plus one read.
        #[test]
        fn random_bytes_never_panic_and_stay_bounded(bytes in prop::collection::vec(any::<u8>(), 0..4096),
                                                     pieces in prop::collection::vec(1usize..300, 1..8),
                                                     binary: bool) {
            let mut stream = Trickle::new(&bytes, pieces);
            let mut reader = MessageReader::new(512, None);
            for _ in 0..64 {
                let result = if binary {
                    reader.next_frame(&mut stream).map(|_| ())
                } else {
                    reader.next_json(&mut stream).map(|_| ())
                };
                prop_assert!(reader.buffered() <= 512 + 65536);
                if result.is_err() {
                    break;
                }
            }
        }

        /// Valid messages, concatenated and split at random points, come out whole and in order.
        #[test]
        fn valid_messages_split_anywhere_arrive_whole(objects in prop::collection::vec(
                                                          prop::collection::btree_map("[a-z]{1,4}", json_value(), 0..5), 1..6),
                                                      pieces in prop::collection::vec(1usize..50, 1..6)) {
            let values: Vec<serde_json::Value> =
                objects.into_iter().map(|m| serde_json::Value::Object(m.into_iter().collect())).collect();
            let text: String = values.iter().map(|v| v.to_string() + " ").collect();
            let mut stream = Trickle::new(text.as_bytes(), pieces.clone());
            let mut reader = MessageReader::new(1 << 20, None);
            for value in &values {
                prop_assert_eq!(&reader.next_json(&mut stream).unwrap(), value);
            }
            prop_assert!(matches!(reader.next_json(&mut stream), Err(ReadError::Disconnected)));

            let frames: Vec<u8> = values.iter().flat_map(|v| frame(3, v.to_string().as_bytes())).collect();
            let mut stream = Trickle::new(&frames, pieces);
            let mut reader = MessageReader::new(1 << 20, None);
            for value in &values {
                let (kind, payload) = reader.next_frame(&mut stream).unwrap();
                prop_assert_eq!(kind, 3);
                prop_assert_eq!(payload, value.to_string().into_bytes());
            }
        }

        /// Deep nesting (RL-X's clients never send it; a hostile one might) is a clean error or a value,
        /// never a stack overflow.
        #[test]
        fn deep_nesting_is_a_clean_result(depth in prop_oneof![1usize..300, 1usize..200_000]) {
            let text = format!("{{\"a\": {}{}}}", "[".repeat(depth), "]".repeat(depth));
            let result = MessageReader::new(1 << 20, None).next_json(&mut text.as_bytes());
            prop_assert!(result.is_ok() == (depth <= 126), "depth {}: {:?}", depth, result.map(|_| ()));
        }
    }
}
