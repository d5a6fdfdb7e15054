//! TensorBoard event files, written directly: TFRecord framing around protobuf `Event` messages.
//!
//! A record is `u64 length (LE) | u32 masked CRC-32C of the length bytes | data | u32 masked CRC-32C of data`.
//! The first event carries `file_version = "brain.Event:2"`; each scalar is an `Event { wall_time, step,
//! summary: Summary { value: [Value { tag, simple_value }] } }` (tensorboard's `event.proto`, `summary.proto`).

use anyhow::{Context, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), bitwise: event files are small, speed is moot.
fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in data {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0x82F6_3B78 } else { crc >> 1 };
        }
    }
    !crc
}

/// TFRecord's masking, so that CRCs of data that itself contains CRCs stay well distributed.
fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn put_varint(out: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        out.push((value as u8) | 0x80);
        value >>= 7;
    }
    out.push(value as u8);
}

/// Appends a length-delimited field (wire type 2).
fn put_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_varint(out, u64::from(field << 3 | 2));
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn wall_time() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// `Event` with `wall_time` (field 1, double) and `step` (field 2, varint), then `rest` (already encoded).
fn event(step: i64, rest: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + rest.len());
    out.push(0x09);
    out.extend_from_slice(&wall_time().to_le_bytes());
    out.push(0x10);
    put_varint(&mut out, step as u64);
    out.extend_from_slice(rest);
    out
}

pub struct EventWriter {
    path: PathBuf,
    file: BufWriter<File>,
    scratch: Vec<u8>,
}

impl EventWriter {
    /// Creates `events.out.tfevents.<unix seconds>.<hostname>` in `dir` (with `.<n>` appended when a file of
    /// that name exists: a resume in the same second; the names still sort in the order written).
    pub fn create(dir: &Path) -> Result<EventWriter> {
        let seconds = wall_time() as u64;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "localhost".into());
        let base = format!("events.out.tfevents.{seconds:010}.{host}");
        let (mut path, mut n) = (dir.join(&base), 0);
        let file = loop {
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(file) => break file,
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    n += 1;
                    path = dir.join(format!("{base}.{n}"));
                }
                Err(e) => return Err(e).with_context(|| format!("creating {}", path.display())),
            }
        };
        let mut writer = EventWriter { path, file: BufWriter::new(file), scratch: Vec::new() };
        let mut version = Vec::new();
        put_bytes(&mut version, 3, b"brain.Event:2");
        writer.write_record(&event(0, &version))?;
        writer.flush()?;
        Ok(writer)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes all `(tag, value)` scalars of one step as one event.
    pub fn write_scalars<'a>(
        &mut self,
        step: u64,
        scalars: impl IntoIterator<Item = (&'a str, f64)>,
    ) -> Result<()> {
        let mut summary = Vec::new();
        for (tag, value) in scalars {
            let mut entry = Vec::with_capacity(tag.len() + 8);
            put_bytes(&mut entry, 1, tag.as_bytes());
            entry.push(0x15); // simple_value, field 2, fixed32
            entry.extend_from_slice(&(value as f32).to_le_bytes());
            put_bytes(&mut summary, 1, &entry);
        }
        let mut rest = Vec::with_capacity(summary.len() + 4);
        put_bytes(&mut rest, 5, &summary);
        self.write_record(&event(step as i64, &rest))
    }

    /// Writes `SessionLog { status: START }` at `step` (Event field 7, SessionLog's status field 1): on
    /// reading it, TensorBoard discards the events of earlier files at this step or later, which a resumed
    /// run logs again.
    pub fn write_session_start(&mut self, step: u64) -> Result<()> {
        const START: u8 = 1;
        let mut rest = Vec::with_capacity(4);
        put_bytes(&mut rest, 7, &[0x08, START]);
        self.write_record(&event(step as i64, &rest))
    }

    fn write_record(&mut self, data: &[u8]) -> Result<()> {
        let header = (data.len() as u64).to_le_bytes();
        self.scratch.clear();
        self.scratch.extend_from_slice(&header);
        self.scratch.extend_from_slice(&masked_crc32c(&header).to_le_bytes());
        self.scratch.extend_from_slice(data);
        self.scratch.extend_from_slice(&masked_crc32c(data).to_le_bytes());
        self.file
            .write_all(&self.scratch)
            .with_context(|| format!("writing {}", self.path.display()))
    }

    pub fn flush(&mut self) -> Result<()> {
        self.file.flush().with_context(|| format!("writing {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_castagnoli_check_value() {
        // The standard check value of CRC-32C for the ASCII digits 1..9.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn varints_use_seven_bits_per_byte() {
        let mut out = Vec::new();
        put_varint(&mut out, 300);
        assert_eq!(out, [0xAC, 0x02]);
    }
}
