//! TensorBoard event files, written and read without TensorFlow.
//!
//! An event file (`events.out.tfevents.<seconds>.<host>.<pid>`) is a sequence of TFRecords,
//! each `u64 length | u32 masked CRC-32C of the length | data | u32 masked CRC-32C of the data`
//! (little-endian), whose data is one serialised `tensorflow.Event` protobuf. The first event
//! holds `file_version = "brain.Event:2"`; each later one a `Summary` of scalar values or an
//! encoded image at a step. TensorBoard reads every file whose name contains `tfevents` in a
//! folder, and names the run by the folder's path under `--logdir`.
//!
//! The four messages are written with a hand-rolled protobuf encoder (varints and
//! length-delimited fields, the fields below only), so no protobuf code generator enters the
//! build; [`read_events`] decodes the same subset and checks every CRC.
//!
//! The fields used (tensorflow/core/util/event.proto, summary.proto):
//! - `Event`: `double wall_time = 1`, `int64 step = 2`, `string file_version = 3`,
//!   `Summary summary = 5`;
//! - `Summary`: `repeated Value value = 1`;
//! - `Summary.Value`: `string tag = 1`, `float simple_value = 2`, `Image image = 4`;
//! - `Summary.Image`: `int32 height = 1`, `int32 width = 2`, `int32 colorspace = 3`,
//!   `bytes encoded_image_string = 4`.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as TFRecord uses.
pub fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    !data.iter().fold(!0u32, |c, &b| {
        TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8)
    })
}

/// TFRecord's masked CRC: rotate right by 15 and add a constant.
pub fn masked_crc(data: &[u8]) -> u32 {
    crc32c(data).rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field (wire type 2).
fn bytes_field(out: &mut Vec<u8>, field: u32, b: &[u8]) {
    varint(out, ((field << 3) | 2) as u64);
    varint(out, b.len() as u64);
    out.extend_from_slice(b);
}

/// A varint field (wire type 0).
fn varint_field(out: &mut Vec<u8>, field: u32, v: u64) {
    varint(out, (field << 3) as u64);
    varint(out, v);
}

/// One summary value of an event.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Scalar(f32),
    /// An encoded image (PNG or GIF bytes) of `height` x `width` with `colorspace` channels.
    Image {
        height: u32,
        width: u32,
        colorspace: u32,
        encoded: Vec<u8>,
    },
}

/// One event as [`read_events`] decodes it.
#[derive(Clone, Debug, PartialEq)]
pub struct Event {
    pub wall_time: f64,
    pub step: i64,
    pub file_version: Option<String>,
    pub values: Vec<(String, Value)>,
}

fn encode_event(e: &Event) -> Vec<u8> {
    let mut out = Vec::new();
    out.push(0x09); // field 1, 64-bit
    out.extend_from_slice(&e.wall_time.to_le_bytes());
    varint_field(&mut out, 2, e.step as u64);
    if let Some(v) = &e.file_version {
        bytes_field(&mut out, 3, v.as_bytes());
    }
    if !e.values.is_empty() {
        let mut summary = Vec::new();
        for (tag, v) in &e.values {
            let mut val = Vec::new();
            bytes_field(&mut val, 1, tag.as_bytes());
            match v {
                Value::Scalar(x) => {
                    val.push(0x15); // field 2, 32-bit
                    val.extend_from_slice(&x.to_le_bytes());
                }
                Value::Image {
                    height,
                    width,
                    colorspace,
                    encoded,
                } => {
                    let mut img = Vec::new();
                    varint_field(&mut img, 1, *height as u64);
                    varint_field(&mut img, 2, *width as u64);
                    varint_field(&mut img, 3, *colorspace as u64);
                    bytes_field(&mut img, 4, encoded);
                    bytes_field(&mut val, 4, &img);
                }
            }
            bytes_field(&mut summary, 1, &val);
        }
        bytes_field(&mut out, 5, &summary);
    }
    out
}

/// One TFRecord around `data`.
fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// An event file being written; every event is flushed to the file as it is added (events
/// are small and few: one per log row and evaluation point).
pub struct EventWriter {
    file: std::fs::File,
    path: PathBuf,
}

impl EventWriter {
    /// A new event file in `dir` (created if needed), starting with the file-version event.
    pub fn create(dir: &Path) -> Result<Self> {
        crate::io::ensure_dir(dir)?;
        let host = std::fs::read_to_string("/etc/hostname")
            .map(|h| h.trim().to_string())
            .ok()
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "localhost".into());
        let t = now();
        let path = dir.join(format!(
            "events.out.tfevents.{}.{host}.{}",
            t as u64,
            std::process::id()
        ));
        let file = std::fs::File::create(&path).map_err(|e| Error::io(&path, e))?;
        let mut w = EventWriter { file, path };
        w.write(&Event {
            wall_time: t,
            step: 0,
            file_version: Some("brain.Event:2".into()),
            values: Vec::new(),
        })?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, e: &Event) -> Result<()> {
        self.file
            .write_all(&record(&encode_event(e)))
            .map_err(|err| Error::io(&self.path, err))
    }

    /// Scalars at `step`, in one event.
    pub fn scalars(&mut self, step: u64, values: &[(String, f32)]) -> Result<()> {
        self.write(&Event {
            wall_time: now(),
            step: step as i64,
            file_version: None,
            values: values
                .iter()
                .map(|(t, v)| (t.clone(), Value::Scalar(*v)))
                .collect(),
        })
    }

    /// An encoded image (PNG or GIF bytes; RGB: `colorspace` 3) at `step`.
    pub fn image(
        &mut self,
        tag: &str,
        step: u64,
        (height, width): (u32, u32),
        encoded: Vec<u8>,
    ) -> Result<()> {
        self.write(&Event {
            wall_time: now(),
            step: step as i64,
            file_version: None,
            values: vec![(
                tag.to_string(),
                Value::Image {
                    height,
                    width,
                    colorspace: 3,
                    encoded,
                },
            )],
        })
    }

    /// The train-log row `row` of a CSV with `header` as scalars `train/<column>` at the
    /// row's first column (the iteration); rows that do not parse are skipped.
    pub fn csv_row(&mut self, header: &str, row: &str) -> Result<()> {
        let cols: Vec<&str> = header.split(',').collect();
        let vals: Vec<&str> = row.split(',').collect();
        let Some(step) = vals.first().and_then(|v| v.parse::<u64>().ok()) else {
            return Ok(());
        };
        let scalars: Vec<(String, f32)> = cols
            .iter()
            .zip(&vals)
            .skip(1)
            .filter_map(|(c, v)| Some((format!("train/{c}"), v.parse::<f32>().ok()?)))
            .collect();
        self.scalars(step, &scalars)
    }
}

/// Decode the fields of one protobuf message: (field number, wire type, payload). Varints and
/// fixed-width payloads come back as their little-endian bytes.
fn fields(mut b: &[u8]) -> Option<Vec<(u32, u8, Vec<u8>)>> {
    fn read_varint(b: &mut &[u8]) -> Option<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&byte, rest) = b.split_first()?;
            *b = rest;
            v |= ((byte & 0x7f) as u64) << shift;
            if byte & 0x80 == 0 {
                return Some(v);
            }
        }
        None
    }
    let mut out = Vec::new();
    while !b.is_empty() {
        let key = read_varint(&mut b)?;
        let (field, wire) = ((key >> 3) as u32, (key & 7) as u8);
        let payload = match wire {
            0 => read_varint(&mut b)?.to_le_bytes().to_vec(),
            1 | 5 => {
                let n = if wire == 1 { 8 } else { 4 };
                let (p, rest) = (b.get(..n)?, b.get(n..)?);
                b = rest;
                p.to_vec()
            }
            2 => {
                let n = read_varint(&mut b)? as usize;
                let (p, rest) = (b.get(..n)?, b.get(n..)?);
                b = rest;
                p.to_vec()
            }
            _ => return None,
        };
        out.push((field, wire, payload));
    }
    Some(out)
}

fn u64_of(p: &[u8]) -> u64 {
    let mut a = [0u8; 8];
    a[..p.len().min(8)].copy_from_slice(&p[..p.len().min(8)]);
    u64::from_le_bytes(a)
}

fn decode_value(b: &[u8]) -> Option<(String, Value)> {
    let (mut tag, mut value) = (String::new(), None);
    for (f, _, p) in fields(b)? {
        match f {
            1 => tag = String::from_utf8(p).ok()?,
            2 => {
                value = Some(Value::Scalar(f32::from_le_bytes(
                    p.get(..4)?.try_into().ok()?,
                )))
            }
            4 => {
                let (mut h, mut w, mut c, mut enc) = (0, 0, 0, Vec::new());
                for (g, _, q) in fields(&p)? {
                    match g {
                        1 => h = u64_of(&q) as u32,
                        2 => w = u64_of(&q) as u32,
                        3 => c = u64_of(&q) as u32,
                        4 => enc = q,
                        _ => {}
                    }
                }
                value = Some(Value::Image {
                    height: h,
                    width: w,
                    colorspace: c,
                    encoded: enc,
                });
            }
            _ => {}
        }
    }
    Some((tag, value?))
}

fn decode_event(b: &[u8]) -> Option<Event> {
    let mut e = Event {
        wall_time: 0.0,
        step: 0,
        file_version: None,
        values: Vec::new(),
    };
    for (f, _, p) in fields(b)? {
        match f {
            1 => e.wall_time = f64::from_le_bytes(p.get(..8)?.try_into().ok()?),
            2 => e.step = u64_of(&p) as i64,
            3 => e.file_version = Some(String::from_utf8(p).ok()?),
            5 => {
                for (g, _, v) in fields(&p)? {
                    if g == 1 {
                        e.values.push(decode_value(&v)?);
                    }
                }
            }
            _ => {}
        }
    }
    Some(e)
}

/// Every event of an event file, checking each record's CRCs.
pub fn read_events(path: &Path) -> Result<Vec<Event>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |what: &str, at: usize| Error::Dataset {
        path: path.to_path_buf(),
        message: format!("not a TensorBoard event file: {what} at byte {at}"),
    };
    let mut events = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        let head = bytes
            .get(at..at + 12)
            .ok_or_else(|| bad("truncated record", at))?;
        let len_bytes = &head[..8];
        if masked_crc(len_bytes).to_le_bytes() != head[8..12] {
            return Err(bad("length CRC mismatch", at));
        }
        let n = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let data = bytes
            .get(at + 12..at + 12 + n)
            .ok_or_else(|| bad("truncated data", at))?;
        let crc = bytes
            .get(at + 12 + n..at + 16 + n)
            .ok_or_else(|| bad("truncated data CRC", at))?;
        if masked_crc(data).to_le_bytes() != crc {
            return Err(bad("data CRC mismatch", at));
        }
        events.push(decode_event(data).ok_or_else(|| bad("undecodable event", at))?);
        at += 16 + n;
    }
    Ok(events)
}

/// The event files of a folder, oldest first (by name: their names start with the time).
pub fn event_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().contains("tfevents"))
        })
        .collect();
    v.sort();
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_known_answers() {
        // the check value of CRC-32C (RFC 3720, B.4) and its iSCSI test vectors
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62A8_AB43);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn an_event_round_trips_and_a_corrupt_byte_is_caught() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(7, &[("train/loss".into(), 0.25), ("eval/gsr".into(), -1.5)])
            .unwrap();
        w.image("video", 300, (2, 3), vec![1, 2, 3]).unwrap();
        w.csv_row("iteration,loss,lr", "9,0.5,0.0003").unwrap();
        let p = w.path().to_path_buf();
        drop(w);
        assert_eq!(event_files(dir.path()), vec![p.clone()]);
        let ev = read_events(&p).unwrap();
        assert_eq!(ev.len(), 4);
        assert_eq!(ev[0].file_version.as_deref(), Some("brain.Event:2"));
        assert_eq!(ev[1].step, 7);
        assert_eq!(
            ev[1].values,
            vec![
                ("train/loss".into(), Value::Scalar(0.25)),
                ("eval/gsr".into(), Value::Scalar(-1.5))
            ]
        );
        assert_eq!(
            ev[2].values[0].1,
            Value::Image {
                height: 2,
                width: 3,
                colorspace: 3,
                encoded: vec![1, 2, 3]
            }
        );
        assert_eq!(ev[3].step, 9);
        assert_eq!(ev[3].values[1], ("train/lr".into(), Value::Scalar(0.0003)));
        let mut bytes = std::fs::read(&p).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 1;
        std::fs::write(&p, &bytes).unwrap();
        let e = read_events(&p).unwrap_err().to_string();
        assert!(e.contains("CRC mismatch"), "{e}");
    }
}
