//! A damage-tolerant MCAP message reader, record by record and chunk by chunk under our
//! own control (the `mcap` crate parses each record; we frame, bound and decompress).
//!
//! Why not `mcap::MessageStream`: on one damaged field it can loop forever (a chunk's
//! `uncompressed_size` in the zstd path) or abort the process on a multi-exabyte
//! allocation (a bit flip in a compressed chunk), losing the views already integrated,
//! and it stops at the first damage. Here:
//! - every record's length is checked against the bytes that remain before it is read;
//! - a chunk's `uncompressed_size` is checked against [`MAX_CHUNK_BYTES`] and, for zstd,
//!   against the size its frame header records, before anything is allocated; it is
//!   decompressed into exactly that many bytes (more is an error, never a reallocation)
//!   and its CRC checked when it has one;
//! - a damaged chunk is skipped and reading goes on with the next record; a damaged
//!   record frame (a length that does not fit) resynchronises on the next record that
//!   parses (what MCAP's own recovery tooling does), so damage in view 2 loses view 2 only.

use mcap::records::Record;
use std::collections::HashMap;
use std::io::Read;

/// The MCAP magic at the start (and end) of a file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// The most bytes one chunk may decompress to: above the largest valid input (a 64 MP
/// view with RGB and depth is 448 MB; a scene of 8M Gaussians about 2 GB).
pub const MAX_CHUNK_BYTES: u64 = 2 << 30;

const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_FOOTER: u8 = 0x02;
const OP_DATA_END: u8 = 0x0F;

/// One message as read: its channel's topic, MCAP sequence and payload.
#[derive(Debug)]
pub struct RawMessage<'a> {
    pub topic: &'a str,
    pub sequence: u32,
    pub data: std::borrow::Cow<'a, [u8]>,
}

/// What the reader found besides messages.
#[derive(Debug, Default, Clone)]
pub struct ReadReport {
    /// Damaged spots, each with its byte offset, in file order.
    pub damage: Vec<String>,
    /// Whether the file ended without its data-end record / footer (cut off mid-write).
    pub truncated: bool,
}

/// Reads every message of `bytes` (a whole MCAP file) in file order, calling `on` for
/// each; stops early when `on` returns false. Damage is collected in the report, never a
/// panic or an unbounded allocation. `Err` only when the file does not start with the
/// MCAP magic.
pub fn read_messages(bytes: &[u8], mut on: impl FnMut(RawMessage<'_>) -> bool) -> Result<ReadReport, String> {
    if !bytes.starts_with(MAGIC) {
        return Err("not an MCAP file (it does not start with the MCAP magic)".into());
    }
    let mut topics: HashMap<u16, String> = HashMap::new();
    let mut report = ReadReport::default();
    let mut pos = MAGIC.len();
    loop {
        if pos >= bytes.len() {
            report.truncated = true;
            break;
        }
        match frame(bytes, pos) {
            Frame::Record { op, body, next } => {
                pos = next;
                match op {
                    OP_FOOTER | OP_DATA_END => return Ok(report),
                    OP_CHANNEL | OP_SCHEMA | OP_MESSAGE => {
                        if let Err(e) = handle(op, body, &mut topics, &mut on) {
                            match e {
                                Handled::Stop => return Ok(report),
                                Handled::Damage(m) => report.damage.push(format!("record at byte offset {}: {m}", pos - body.len() - 9)),
                            }
                        }
                    }
                    OP_CHUNK => {
                        let offset = pos - body.len() - 9;
                        match chunk_records(body) {
                            Ok(records) => {
                                if let Err(e) = each_record(&records, |op, body| handle(op, body, &mut topics, &mut on)) {
                                    match e {
                                        Handled::Stop => return Ok(report),
                                        Handled::Damage(m) => report.damage.push(format!("chunk at byte offset {offset}: {m} (the rest of the chunk skipped)")),
                                    }
                                }
                            }
                            Err(m) => report.damage.push(format!("chunk at byte offset {offset}: {m} (chunk skipped)")),
                        }
                    }
                    _ => {} // indexes, attachments, metadata, summary records
                }
            }
            Frame::Truncated => {
                report.truncated = true;
                break;
            }
            Frame::Damaged(m) => {
                let at = pos;
                match resync(bytes, pos + 1) {
                    Some(p) => {
                        report.damage.push(format!("record at byte offset {at}: {m}; resumed at byte offset {p}"));
                        pos = p;
                    }
                    None => {
                        // Nothing intact after it: the file was cut off inside this record.
                        report.truncated = true;
                        report.damage.push(format!("the file ends inside the record at byte offset {at} ({m})"));
                        break;
                    }
                }
            }
        }
    }
    Ok(report)
}

enum Frame<'a> {
    Record {
        op: u8,
        body: &'a [u8],
        next: usize,
    },
    /// The file ends inside this record's header or body.
    Truncated,
    Damaged(String),
}

/// The record framed at `pos`: opcode, u64 length, body.
fn frame(bytes: &[u8], pos: usize) -> Frame<'_> {
    let Some(head) = bytes.get(pos..pos + 9) else { return Frame::Truncated };
    let op = head[0];
    let len = u64::from_le_bytes(head[1..9].try_into().unwrap());
    let remaining = (bytes.len() - pos - 9) as u64;
    if op == 0 || (op > 0x10 && op < 0x80) {
        return Frame::Damaged(format!("unknown opcode 0x{op:02x}"));
    }
    if len > remaining {
        return Frame::Damaged(format!("opcode 0x{op:02x} claims {len} bytes, only {remaining} remain"));
    }
    let start = pos + 9;
    Frame::Record { op, body: &bytes[start..start + len as usize], next: start + len as usize }
}

/// The first offset at or after `from` where a record frames and parses: a schema,
/// channel or chunk (bare messages are not trusted here: almost any bytes parse as one).
fn resync(bytes: &[u8], from: usize) -> Option<usize> {
    (from..bytes.len().saturating_sub(9)).find(|&p| {
        let op = bytes[p];
        if !matches!(op, OP_SCHEMA | OP_CHANNEL | OP_CHUNK) {
            return false;
        }
        match frame(bytes, p) {
            Frame::Record { op, body, .. } => mcap::parse_record(op, body).is_ok(),
            _ => false,
        }
    })
}

enum Handled {
    Stop,
    Damage(String),
}

/// One schema/channel/message record (outside or inside a chunk).
fn handle(op: u8, body: &[u8], topics: &mut HashMap<u16, String>, on: &mut impl FnMut(RawMessage<'_>) -> bool) -> Result<(), Handled> {
    match mcap::parse_record(op, body).map_err(|e| Handled::Damage(format!("opcode 0x{op:02x}: {e}")))? {
        Record::Channel(c) => {
            topics.insert(c.id, c.topic);
        }
        Record::Message { header, data } => {
            let Some(topic) = topics.get(&header.channel_id) else {
                return Err(Handled::Damage(format!("message on unknown channel {}", header.channel_id)));
            };
            if !on(RawMessage { topic, sequence: header.sequence, data }) {
                return Err(Handled::Stop);
            }
        }
        _ => {}
    }
    Ok(())
}

/// Calls `f` for each record framed in `records` (a chunk's decompressed body).
fn each_record(records: &[u8], mut f: impl FnMut(u8, &[u8]) -> Result<(), Handled>) -> Result<(), Handled> {
    let mut pos = 0;
    while pos < records.len() {
        match frame(records, pos) {
            Frame::Record { op, body, next } => {
                f(op, body)?;
                pos = next;
            }
            Frame::Truncated | Frame::Damaged(_) => return Err(Handled::Damage(format!("inner record at chunk offset {pos} does not fit"))),
        }
    }
    Ok(())
}

/// A chunk's records, decompressed under the bounds above.
fn chunk_records(body: &[u8]) -> Result<Vec<u8>, String> {
    let (header, data) = match mcap::parse_record(OP_CHUNK, body).map_err(|e| format!("unreadable chunk header: {e}"))? {
        Record::Chunk { header, data } => (header, data),
        _ => return Err("not a chunk".into()),
    };
    let size = header.uncompressed_size;
    if size > MAX_CHUNK_BYTES {
        return Err(format!("uncompressed_size {size} is above the {MAX_CHUNK_BYTES}-byte limit"));
    }
    let out = match header.compression.as_str() {
        "" => {
            if data.len() as u64 != size {
                return Err(format!("uncompressed chunk holds {} bytes, its header says {size}", data.len()));
            }
            data.to_vec()
        }
        "zstd" => {
            match zstd::zstd_safe::get_frame_content_size(&data) {
                Ok(Some(n)) if n != size => return Err(format!("uncompressed_size {size} disagrees with the zstd frame ({n} bytes)")),
                Err(_) => return Err("the zstd frame header is damaged".into()),
                _ => {}
            }
            let out = zstd::bulk::decompress(&data, size as usize).map_err(|e| format!("zstd: {e}"))?;
            if out.len() as u64 != size {
                return Err(format!("decompressed to {} bytes, the header says {size}", out.len()));
            }
            out
        }
        "lz4" => {
            let mut out = Vec::new();
            let dec = lz4::Decoder::new(&data[..]).map_err(|e| format!("lz4: {e}"))?;
            // At most one byte more than claimed is read: more is damage, not a reallocation.
            dec.take(size + 1).read_to_end(&mut out).map_err(|e| format!("lz4: {e}"))?;
            if out.len() as u64 != size {
                return Err(format!("decompressed to {} bytes, the header says {size}", out.len()));
            }
            out
        }
        other => return Err(format!("unknown compression '{other}'")),
    };
    if header.uncompressed_crc != 0 && crc32fast::hash(&out) != header.uncompressed_crc {
        return Err("CRC mismatch in the decompressed records".into());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small MCAP file: one channel, `n` messages, each in its own zstd chunk.
    fn file(n: usize) -> Vec<u8> {
        let mut w = mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).chunk_size(None).create(std::io::Cursor::new(Vec::new())).unwrap();
        let ch = w.add_channel(0, "/t", "raw", &Default::default()).unwrap();
        for i in 0..n {
            let header = mcap::records::MessageHeader { channel_id: ch, sequence: i as u32, log_time: i as u64, publish_time: i as u64 };
            w.write_to_known_channel(&header, &vec![i as u8; 1000 + i]).unwrap();
            w.flush().unwrap();
        }
        w.finish().unwrap();
        w.into_inner().into_inner()
    }

    fn read(bytes: &[u8]) -> (Vec<u32>, ReadReport) {
        let mut seen = vec![];
        let r = read_messages(bytes, |m| {
            assert_eq!(m.data.len(), 1000 + m.sequence as usize);
            seen.push(m.sequence);
            true
        })
        .unwrap();
        (seen, r)
    }

    /// Byte offsets of the chunk records.
    fn chunks(bytes: &[u8]) -> Vec<usize> {
        let mut out = vec![];
        let mut pos = MAGIC.len();
        while let Frame::Record { op, next, .. } = frame(bytes, pos) {
            if op == OP_CHUNK {
                out.push(pos);
            }
            pos = next;
        }
        out
    }

    #[test]
    fn intact_files_read_completely() {
        let b = file(6);
        let (seen, r) = read(&b);
        assert_eq!(seen, (0..6).collect::<Vec<_>>());
        assert!(r.damage.is_empty() && !r.truncated, "{r:?}");
        assert!(read_messages(b"hello", |_| true).is_err());
    }

    #[test]
    fn a_damaged_chunk_loses_only_its_own_messages() {
        let b = file(6);
        let c = chunks(&b);
        assert_eq!(c.len(), 6);
        // 1. A bit flip inside chunk 2's compressed data.
        let mut d = b.clone();
        let at = c[2] + (c[3] - c[2]) * 2 / 3;
        d[at] ^= 0x10;
        let (seen, r) = read(&d);
        assert_eq!(seen, vec![0, 1, 3, 4, 5], "{r:?}");
        assert!(r.damage[0].contains(&format!("byte offset {}", c[2])), "{r:?}");
        // 2. Chunk 1 claims an absurd uncompressed size: bounded, skipped, no allocation.
        let mut d = b.clone();
        // Chunk body: start, end (2 x u64), then uncompressed_size.
        let field = c[1] + 9 + 16;
        d[field..field + 8].copy_from_slice(&(u64::MAX / 3).to_le_bytes());
        let (seen, r) = read(&d);
        assert_eq!(seen, vec![0, 2, 3, 4, 5], "{r:?}");
        assert!(r.damage[0].contains("uncompressed_size"), "{r:?}");
        // A size that is plausible but wrong disagrees with the zstd frame.
        d[field..field + 8].copy_from_slice(&12345u64.to_le_bytes());
        let (seen, r) = read(&d);
        assert_eq!(seen, vec![0, 2, 3, 4, 5], "{r:?}");
        // 3. A record length that does not fit: resynchronised on the next chunk.
        let mut d = b.clone();
        d[c[3] + 1..c[3] + 9].copy_from_slice(&(1u64 << 60).to_le_bytes());
        let (seen, r) = read(&d);
        assert_eq!(seen, vec![0, 1, 2, 4, 5], "{r:?}");
        assert!(r.damage[0].contains("resumed at byte offset"), "{r:?}");
    }

    #[test]
    fn a_cut_off_file_keeps_what_came_before() {
        let b = file(6);
        let c = chunks(&b);
        let (seen, r) = read(&b[..c[4] + 20]);
        assert_eq!(seen, vec![0, 1, 2, 3]);
        assert!(r.truncated, "{r:?}");
        let (seen, r) = read(&b[..c[4]]);
        assert_eq!(seen, vec![0, 1, 2, 3]);
        assert!(r.truncated && r.damage.is_empty(), "{r:?}");
    }
}
