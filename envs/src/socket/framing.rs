//! Reading messages off a TCP stream: bare JSON objects with no framing (RL-X's protocol), and
//! length-prefixed binary frames. Both read into a growing buffer, so a message split across reads, several
//! messages in one read, and messages of any size all work.

use std::io::{ErrorKind, Read};

/// Largest message accepted (a protection against a client that never closes its object).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Why no message came.
#[derive(Debug)]
pub enum ReadError {
    /// The client closed the connection or it broke (reset, broken pipe).
    Disconnected,
    /// No complete message within the read timeout.
    TimedOut,
    /// The bytes are not a valid message; the text says what is wrong.
    Malformed(String),
}

/// Bytes read from the stream and not yet consumed.
#[derive(Default)]
pub struct MessageReader {
    buffer: Vec<u8>,
    /// Start of the unconsumed bytes in `buffer`.
    start: usize,
}

/// Where a JSON object that starts at `bytes[0]` (a `{`) ends, if it is complete: the index past its
/// closing brace. Braces inside strings (with their escapes) do not count.
fn object_end(bytes: &[u8]) -> Option<usize> {
    let (mut depth, mut in_string, mut escaped) = (0usize, false, false);
    for (i, &b) in bytes.iter().enumerate() {
        if in_string {
            match (escaped, b) {
                (true, _) => escaped = false,
                (false, b'\\') => escaped = true,
                (false, b'"') => in_string = false,
                _ => {}
            }
            continue;
        }
        match b {
            b'"' => in_string = true,
            b'{' => depth += 1,
            b'}' => {
                depth -= 1;
                if depth == 0 {
                    return Some(i + 1);
                }
            }
            _ => {}
        }
    }
    None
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

impl MessageReader {
    fn pending(&self) -> &[u8] {
        &self.buffer[self.start..]
    }

    fn consume(&mut self, n: usize) {
        self.start += n;
        // Move the rest to the front once the consumed part dominates, so the buffer does not grow forever.
        if self.start > 4096 && self.start * 2 > self.buffer.len() {
            self.buffer.drain(..self.start);
            self.start = 0;
        }
    }

    /// Reads once more from the stream into the buffer.
    fn fill(&mut self, stream: &mut impl Read) -> Result<(), ReadError> {
        if self.pending().len() > MAX_MESSAGE_BYTES {
            return Err(ReadError::Malformed(format!(
                "a message longer than {} MiB (an object that never closes?)",
                MAX_MESSAGE_BYTES >> 20
            )));
        }
        let mut chunk = [0u8; 65536];
        loop {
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

    /// The next JSON object on the stream.
    pub fn next_json(&mut self, stream: &mut impl Read) -> Result<serde_json::Value, ReadError> {
        loop {
            let pending = self.pending();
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
                if let Some(end) = object_end(pending) {
                    let parsed = serde_json::from_slice(&pending[..end]);
                    let text = snippet(&pending[..end]);
                    let non_finite = {
                        let body = String::from_utf8_lossy(&pending[..end]);
                        body.contains("NaN") || body.contains("Infinity")
                    };
                    self.consume(end);
                    return parsed.map_err(|e| {
                        ReadError::Malformed(if non_finite {
                            format!("a non-finite number (NaN or Infinity) in `{text}`")
                        } else {
                            format!("invalid JSON ({e}) in `{text}`")
                        })
                    });
                }
            }
            self.fill(stream)?;
        }
    }

    /// The next binary frame: a little-endian u32 length, then that many bytes (a kind byte and the
    /// payload). Returns (kind, payload).
    pub fn next_frame(&mut self, stream: &mut impl Read) -> Result<(u8, Vec<u8>), ReadError> {
        loop {
            let pending = self.pending();
            if pending.len() >= 4 {
                let length = u32::from_le_bytes([pending[0], pending[1], pending[2], pending[3]]);
                let length = length as usize;
                if length == 0 || length > MAX_MESSAGE_BYTES {
                    return Err(ReadError::Malformed(format!(
                        "a binary frame of {length} bytes (a frame holds a kind byte and at most {} MiB)",
                        MAX_MESSAGE_BYTES >> 20
                    )));
                }
                if pending.len() >= 4 + length {
                    let (kind, payload) = (pending[4], pending[5..4 + length].to_vec());
                    self.consume(4 + length);
                    return Ok((kind, payload));
                }
            }
            self.fill(stream)?;
        }
    }
}

/// Little-endian f32s of `payload`.
pub fn f32s(payload: &[u8]) -> Vec<f32> {
    payload.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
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

    /// A reader that hands out its bytes in fixed-size pieces, as a slow network would.
    struct Trickle<'a> {
        bytes: &'a [u8],
        piece: usize,
    }

    impl Read for Trickle<'_> {
        fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
            let n = self.piece.min(self.bytes.len()).min(out.len());
            out[..n].copy_from_slice(&self.bytes[..n]);
            self.bytes = &self.bytes[n..];
            Ok(n)
        }
    }

    #[test]
    fn objects_split_and_coalesced_with_braces_in_strings() {
        let text = br#"{"a": "}{\"", "b": [1, {"c": 2}]}  {"d":3}
{"e": 4}"#;
        for piece in [1, 3, 7, 1000] {
            let mut stream = Trickle { bytes: text, piece };
            let mut reader = MessageReader::default();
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
        let mut reader = MessageReader::default();
        let err = reader.next_json(&mut &b"hello"[..]).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("expected a JSON object")));
        let mut reader = MessageReader::default();
        let err = reader.next_json(&mut &br#"{"observation": [NaN]}"#[..]).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("NaN")));
        let mut reader = MessageReader::default();
        let err = reader.next_json(&mut &br#"{"a": 1,}"#[..]).unwrap_err();
        assert!(matches!(err, ReadError::Malformed(m) if m.contains("invalid JSON")));
    }

    #[test]
    fn frames_split_and_coalesced() {
        let mut bytes = frame(1, &[1, 2, 3]);
        bytes.extend(frame(2, &[]));
        let mut stream = Trickle { bytes: &bytes, piece: 2 };
        let mut reader = MessageReader::default();
        assert_eq!(reader.next_frame(&mut stream).unwrap(), (1, vec![1, 2, 3]));
        assert_eq!(reader.next_frame(&mut stream).unwrap(), (2, vec![]));
    }
}
