//! A check of an MCAP file's record framing before the `mcap` crate parses it.
//!
//! The `mcap` crate trusts the lengths and offsets it reads: a damaged chunk that claims
//! 4e17 uncompressed bytes makes it allocate them (an abort, not a panic), and a chunk
//! index that points past the file makes it slice out of bounds. This walk reads only the
//! fixed-layout fields of each top-level record (the MCAP specification's framing: opcode,
//! `u64` length, content) and checks that every length, offset and size fits in the file,
//! and that no chunk claims more than [`MAX_CHUNK_UNCOMPRESSED_BYTES`]. It decompresses
//! nothing. Every string, byte array and map a record holds is checked to fit inside the
//! record too ([`check_record_fields`]): `mcap` reserves a length prefix's bytes before it
//! reads them, so one damaged prefix in a channel record made it allocate 4 GiB (found by
//! the coverage-guided fuzzer, `fuzz/`). Inside a chunk, [`chunk_messages`] applies the
//! same checks to every record it decompresses. What is left is read under [`no_panic`].

use std::collections::{HashMap, HashSet};
use std::panic::{AssertUnwindSafe, catch_unwind};

/// The most bytes one chunk may claim uncompressed. The writers occ knows keep chunks far
/// smaller (MCAP's default chunk is 768 KiB; a 128-beam sweep is about 4 MiB).
pub const MAX_CHUNK_UNCOMPRESSED_BYTES: u64 = 1 << 30;

const MAGIC_LEN: usize = 8;
const OP_HEADER: u8 = 0x01;
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_MESSAGE_INDEX: u8 = 0x07;
const OP_CHUNK_INDEX: u8 = 0x08;
const OP_ATTACHMENT: u8 = 0x09;
const OP_ATTACHMENT_INDEX: u8 = 0x0A;
const OP_STATISTICS: u8 = 0x0B;
const OP_METADATA: u8 = 0x0C;
const OP_METADATA_INDEX: u8 = 0x0D;
const OP_SUMMARY_OFFSET: u8 = 0x0E;

/// Where the framing is broken, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FramingError {
    /// "record at byte N (opcode 0xNN)", or "footer".
    pub where_: String,
    /// What does not fit.
    pub reason: String,
}

/// A little-endian cursor over one record's content that fails instead of panicking.
struct Fields<'a> {
    content: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    fn take(&mut self, n: u64, what: &str) -> Result<&'a [u8], String> {
        let left = (self.content.len() - self.pos) as u64;
        if n > left {
            return Err(format!(
                "{what} needs {n} bytes, the record has {left} left"
            ));
        }
        let n = n as usize; // n <= left, which fits in usize
        let out = &self.content[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let b = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A `u32`-length-prefixed byte string (MCAP's `String` and `Map` framing).
    fn prefixed32(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)?;
        self.take(u64::from(n), what)
    }

    /// A `Map<String, String>`: its byte length, then whole (key, value) strings.
    fn string_map(&mut self, what: &str) -> Result<(), String> {
        let mut entries = Fields {
            content: self.prefixed32(what)?,
            pos: 0,
        };
        while entries.pos < entries.content.len() {
            entries.prefixed32(what)?;
            entries.prefixed32(what)?;
        }
        Ok(())
    }
}

/// Checks that every length-prefixed field of a record (`op`, `content` without the opcode
/// and length) fits inside it, and that arrays and maps hold whole entries (the MCAP
/// specification's record layouts). Records of other opcodes are not looked into.
pub fn check_record_fields(op: u8, content: &[u8]) -> Result<(), String> {
    let mut f = Fields { content, pos: 0 };
    match op {
        OP_HEADER => {
            f.prefixed32("profile")?;
            f.prefixed32("library")?;
        }
        OP_SCHEMA => {
            f.take(2, "schema id")?;
            f.prefixed32("schema name")?;
            f.prefixed32("schema encoding")?;
            f.prefixed32("schema data")?;
        }
        OP_CHANNEL => {
            f.take(4, "channel and schema ids")?;
            f.prefixed32("topic")?;
            f.prefixed32("message encoding")?;
            f.string_map("channel metadata")?;
        }
        OP_MESSAGE => {
            f.take(2 + 4 + 8 + 8, "message header")?;
        }
        OP_MESSAGE_INDEX => {
            f.take(2, "channel id")?;
            let entries = f.prefixed32("message index entries")?;
            if !entries.len().is_multiple_of(16) {
                return Err(format!(
                    "message index entries of {} bytes are not whole (time u64, offset u64) pairs",
                    entries.len()
                ));
            }
        }
        OP_ATTACHMENT => {
            f.take(16, "attachment times")?;
            f.prefixed32("attachment name")?;
            f.prefixed32("attachment media type")?;
            let n = f.u64("attachment data length")?;
            f.take(n, "attachment data")?;
            f.u32("attachment crc")?;
        }
        OP_ATTACHMENT_INDEX => {
            f.take(40, "attachment index fields")?;
            f.prefixed32("attachment name")?;
            f.prefixed32("attachment media type")?;
        }
        OP_STATISTICS => {
            f.take(8 + 2 + 4 * 4 + 16, "statistics counts")?;
            let counts = f.prefixed32("channel message counts")?;
            if !counts.len().is_multiple_of(10) {
                return Err(format!(
                    "channel message counts of {} bytes are not whole (channel u16, count u64) pairs",
                    counts.len()
                ));
            }
        }
        OP_METADATA => {
            f.prefixed32("metadata name")?;
            f.string_map("metadata")?;
        }
        OP_METADATA_INDEX => {
            f.take(16, "metadata offset and length")?;
            f.prefixed32("metadata name")?;
        }
        _ => {}
    }
    Ok(())
}

/// Checks that `[offset, offset + len)` lies in a file of `file_len` bytes.
fn in_file(offset: u64, len: u64, file_len: u64, what: &str) -> Result<(), String> {
    match offset.checked_add(len) {
        Some(end) if end <= file_len => Ok(()),
        _ => Err(format!(
            "{what} spans bytes {offset}..+{len}, past the end of the {file_len}-byte file"
        )),
    }
}

fn check_uncompressed(size: u64) -> Result<(), String> {
    if size > MAX_CHUNK_UNCOMPRESSED_BYTES {
        return Err(format!(
            "a chunk claims {size} uncompressed bytes, more than occ reads ({MAX_CHUNK_UNCOMPRESSED_BYTES})"
        ));
    }
    Ok(())
}

/// The fields of a chunk record that occ needs, each length checked.
struct ChunkHeader<'a> {
    /// Claimed uncompressed size, at most [`MAX_CHUNK_UNCOMPRESSED_BYTES`].
    uncompressed: u64,
    uncompressed_crc: u32,
    compression: &'a [u8],
    /// The (compressed) records.
    records: &'a [u8],
}

fn chunk_header<'a>(f: &mut Fields<'a>) -> Result<ChunkHeader<'a>, String> {
    f.u64("message start time")?;
    f.u64("message end time")?;
    let uncompressed = f.u64("uncompressed size")?;
    check_uncompressed(uncompressed)?;
    let uncompressed_crc = f.u32("uncompressed crc")?;
    let compression = f.prefixed32("compression")?;
    let n = f.u64("records length")?;
    let records = f.take(n, "records")?;
    if compression.is_empty() && n != uncompressed {
        return Err(format!(
            "an uncompressed chunk of {n} bytes claims {uncompressed} uncompressed"
        ));
    }
    Ok(ChunkHeader {
        uncompressed,
        uncompressed_crc,
        compression,
        records,
    })
}

/// The top-level record at byte `pos` of `buf`, whose records end at `end`: its opcode
/// and content, or why its length does not fit.
fn record_at(buf: &[u8], pos: usize, end: usize) -> Result<(u8, &[u8]), String> {
    if pos.saturating_add(9) > end {
        return Err(format!(
            "{} bytes are left, too few for a record",
            end.saturating_sub(pos)
        ));
    }
    let op = buf[pos];
    let mut a = [0u8; 8];
    a.copy_from_slice(&buf[pos + 1..pos + 9]);
    let len = u64::from_le_bytes(a);
    let left = (end - pos - 9) as u64;
    if len > left {
        return Err(format!("it claims {len} bytes, {left} remain"));
    }
    // len <= left, which fits in usize
    Ok((op, &buf[pos + 9..pos + 9 + len as usize]))
}

/// What a chunk index points at, checked against the records once the walk is done.
struct IndexedChunk {
    where_: String,
    start: u64,
    length: u64,
    message_indexes: Vec<u64>,
}

fn check_chunk_index(f: &mut Fields<'_>, file_len: u64) -> Result<(u64, u64, Vec<u64>), String> {
    f.u64("message start time")?;
    f.u64("message end time")?;
    let start = f.u64("chunk start offset")?;
    let length = f.u64("chunk length")?;
    in_file(start, length, file_len, "the indexed chunk")?;
    let map = f.prefixed32("message index offsets")?;
    if !map.len().is_multiple_of(10) {
        return Err(format!(
            "message index offsets of {} bytes are not whole (channel u16, offset u64) pairs",
            map.len()
        ));
    }
    let index_length = f.u64("message index length")?;
    let offsets: Vec<u64> = map
        .chunks_exact(10)
        .map(|pair| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&pair[2..]);
            u64::from_le_bytes(a)
        })
        .collect();
    if let Some(&first) = offsets.iter().min() {
        in_file(first, index_length, file_len, "the message indexes")?;
    }
    f.prefixed32("compression")?;
    let compressed = f.u64("compressed size")?;
    let uncompressed = f.u64("uncompressed size")?;
    check_uncompressed(uncompressed)?;
    if compressed > length {
        return Err(format!(
            "the index says {compressed} compressed bytes in a chunk record of {length}"
        ));
    }
    Ok((start, length, offsets))
}

/// Walks the records of `buf` (a whole MCAP file: it starts and ends with the magic,
/// which the caller has checked) up to the footer and checks their framing.
pub fn check_framing(buf: &[u8]) -> Result<(), FramingError> {
    let file_len = buf.len() as u64;
    let mut pos = MAGIC_LEN;
    // record start -> full length (opcode and length prefix included), by kind
    let mut chunks: HashMap<u64, u64> = HashMap::new();
    let mut message_indexes: HashSet<u64> = HashSet::new();
    let mut indexed: Vec<IndexedChunk> = Vec::new();
    let end = buf.len().saturating_sub(MAGIC_LEN);
    loop {
        let at = |op: u8| format!("record at byte {pos} (opcode 0x{op:02x})");
        if pos + 9 > end {
            return Err(FramingError {
                where_: format!("byte {pos}"),
                reason: "the records end without a footer".into(),
            });
        }
        let (op, content) = record_at(buf, pos, end).map_err(|reason| FramingError {
            where_: at(buf[pos]),
            reason: format!("{reason} before the end magic"),
        })?;
        let len = content.len() as u64;
        let mut f = Fields { content, pos: 0 };
        let checked = check_record_fields(op, content).and_then(|()| match op {
            OP_CHUNK => chunk_header(&mut f).map(|_| {
                chunks.insert(pos as u64, 9 + len);
            }),
            OP_MESSAGE_INDEX => {
                message_indexes.insert(pos as u64);
                Ok(())
            }
            OP_CHUNK_INDEX => {
                check_chunk_index(&mut f, file_len).map(|(start, length, message_indexes)| {
                    indexed.push(IndexedChunk {
                        where_: at(op),
                        start,
                        length,
                        message_indexes,
                    });
                })
            }
            OP_METADATA_INDEX => (|| {
                let offset = f.u64("metadata offset")?;
                let length = f.u64("metadata length")?;
                in_file(offset, length, file_len, "the indexed metadata")
            })(),
            OP_SUMMARY_OFFSET => (|| {
                f.take(1, "group opcode")?;
                let start = f.u64("group start")?;
                let length = f.u64("group length")?;
                in_file(start, length, file_len, "the summary group")
            })(),
            OP_FOOTER => (|| {
                let summary = f.u64("summary start")?;
                let offsets = f.u64("summary offset start")?;
                in_file(summary, 0, file_len, "the summary")?;
                in_file(offsets, 0, file_len, "the summary offsets")
            })(),
            _ => Ok(()),
        });
        checked.map_err(|reason| FramingError {
            where_: at(op),
            reason,
        })?;
        pos += 9 + len as usize;
        if op == OP_FOOTER {
            if pos != end {
                return Err(FramingError {
                    where_: "footer".into(),
                    reason: format!("{} bytes between the footer and the end magic", end - pos),
                });
            }
            return check_indexed(&indexed, &chunks, &message_indexes);
        }
    }
}

/// Every chunk index points at a chunk record of its length, and every message index
/// offset at a message index record.
fn check_indexed(
    indexed: &[IndexedChunk],
    chunks: &HashMap<u64, u64>,
    message_indexes: &HashSet<u64>,
) -> Result<(), FramingError> {
    for c in indexed {
        let fail = |reason: String| FramingError {
            where_: c.where_.clone(),
            reason,
        };
        match chunks.get(&c.start) {
            Some(&len) if len == c.length => {}
            Some(&len) => {
                return Err(fail(format!(
                    "it gives the chunk at byte {} {} bytes, the record has {len}",
                    c.start, c.length
                )));
            }
            None => {
                return Err(fail(format!("no chunk record starts at byte {}", c.start)));
            }
        }
        if let Some(bad) = c
            .message_indexes
            .iter()
            .find(|o| !message_indexes.contains(o))
        {
            return Err(fail(format!(
                "no message index record starts at byte {bad}"
            )));
        }
    }
    Ok(())
}

/// Runs `f`, turning a panic inside it (in the `mcap` crate, on damage the framing check
/// cannot see) into `Err` with the panic's message.
pub fn no_panic<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    catch_unwind(AssertUnwindSafe(f)).map_err(|payload| {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        format!("the MCAP parser failed on damaged data ({message})")
    })
}

/// The part of an MCAP file that can be read safely, for a file that may be cut short (a
/// recorder killed) or damaged: `bytes` up to [`first_bad_record`], and why it ends there
/// (`None`: the whole file).
pub fn readable_part(bytes: &[u8]) -> (&[u8], Option<(usize, String)>) {
    match first_bad_record(bytes) {
        Some((at, reason)) => (&bytes[..at], Some((at, reason))),
        None => (bytes, None),
    }
}

/// Calls `f` on every message of `readable` (a [`readable_part`]) in file order, ignoring
/// a missing end, with mcap's parser under [`no_panic`]. Returns why it stopped before the
/// end (`Some`: a message that could not be read), or the first error of `f`.
pub fn for_each_message<E>(
    readable: &[u8],
    mut f: impl FnMut(&mcap::Message<'_>) -> Result<(), E>,
) -> Result<Option<String>, E> {
    let options = mcap::read::Options::IgnoreEndMagic.into();
    let walked = no_panic(|| -> Result<Option<String>, E> {
        let stream = match mcap::MessageStream::new_with_options(readable, options) {
            Ok(s) => s,
            Err(e) => return Ok(Some(e.to_string())),
        };
        for message in stream {
            match message {
                Ok(m) => f(&m)?,
                Err(e) => return Ok(Some(e.to_string())),
            }
        }
        Ok(None)
    });
    walked.unwrap_or_else(|panicked| Ok(Some(panicked)))
}

/// One message of a chunk: its channel, log time and where its data lies in
/// [`ChunkMessages::records`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkMessage {
    /// Channel id.
    pub channel_id: u16,
    /// Log time, nanoseconds.
    pub log_time: u64,
    /// The message data's byte range in the decompressed records.
    pub data: std::ops::Range<usize>,
}

/// The decompressed records of one chunk and the messages among them, in file order.
#[derive(Debug, Clone, Default)]
pub struct ChunkMessages {
    /// The chunk's records, decompressed.
    pub records: Vec<u8>,
    /// Its messages.
    pub messages: Vec<ChunkMessage>,
}

impl ChunkMessages {
    /// The data of message `m`.
    pub fn data(&self, m: &ChunkMessage) -> &[u8] {
        self.records.get(m.data.clone()).unwrap_or_default()
    }
}

/// Decompresses the chunk record at byte `start` of `buf` (`length` bytes, opcode and
/// length prefix included, as its chunk index says) and lists its messages. Every length
/// is checked before it is trusted: the chunk's claimed uncompressed size against
/// [`MAX_CHUNK_UNCOMPRESSED_BYTES`] and against what the decompressor produced, its CRC
/// (when not 0), and each inner record's length against the records that remain. Codecs:
/// none, `zstd`, `lz4` (frame format), as MCAP defines them.
pub fn chunk_messages(buf: &[u8], start: u64, length: u64) -> Result<ChunkMessages, String> {
    in_file(start, length, buf.len() as u64, "the chunk")?;
    // in_file bounds both by the buffer's length, a usize
    let (start, end) = (start as usize, (start + length) as usize);
    let (op, content) = record_at(buf, start, end)?;
    if op != OP_CHUNK {
        return Err(format!("byte {start} holds opcode 0x{op:02x}, not a chunk"));
    }
    if 9 + content.len() != end - start {
        return Err(format!(
            "the chunk record holds {} bytes, its index says {}",
            content.len(),
            (end - start).saturating_sub(9)
        ));
    }
    let ChunkHeader {
        uncompressed,
        uncompressed_crc: crc,
        compression,
        records: data,
    } = chunk_header(&mut Fields { content, pos: 0 })?;
    let size = uncompressed as usize; // at most MAX_CHUNK_UNCOMPRESSED_BYTES
    let records = match compression {
        b"" => data.to_vec(),
        b"zstd" => zstd::bulk::decompress(data, size).map_err(|e| format!("zstd: {e}"))?,
        b"lz4" => {
            use std::io::Read as _;
            let mut out = Vec::with_capacity(size);
            lz4::Decoder::new(data)
                .map_err(|e| format!("lz4: {e}"))?
                .take(uncompressed + 1)
                .read_to_end(&mut out)
                .map_err(|e| format!("lz4: {e}"))?;
            out
        }
        other => {
            return Err(format!(
                "compression {:?} is not one occ reads (none, zstd, lz4)",
                String::from_utf8_lossy(other)
            ));
        }
    };
    if records.len() as u64 != uncompressed {
        return Err(format!(
            "the chunk decompresses to {} bytes, its header says {uncompressed}",
            records.len()
        ));
    }
    if crc != 0 && crc32fast::hash(&records) != crc {
        return Err("the chunk's records do not match its CRC".into());
    }
    let mut messages = Vec::new();
    let mut pos = 0usize;
    while pos < records.len() {
        let mut r = Fields {
            content: &records,
            pos,
        };
        let op = r.take(1, "inner opcode")?[0];
        let len = r.u64("inner record length")?;
        let body_start = r.pos;
        let body = r.take(len, "inner record")?;
        check_record_fields(op, body)
            .map_err(|reason| format!("record at byte {pos} of the chunk: {reason}"))?;
        if op == OP_MESSAGE {
            let mut m = Fields {
                content: &records[body_start..r.pos],
                pos: 0,
            };
            let channel = m.take(2, "channel id")?;
            m.u32("sequence")?;
            let log_time = m.u64("log time")?;
            m.u64("publish time")?;
            messages.push(ChunkMessage {
                channel_id: u16::from_le_bytes([channel[0], channel[1]]),
                log_time,
                data: body_start + m.pos..r.pos,
            });
        }
        pos = r.pos;
    }
    Ok(ChunkMessages { records, messages })
}

/// The first top-level record of `buf` (an MCAP file, its end magic not required) that
/// cannot be read safely: a record whose length runs past the file (where a cut file ends)
/// or a chunk that [`chunk_messages`] refuses. `None` when every record up to the footer,
/// or to the end, is sound. Decompresses every chunk, so it is for the paths that then
/// stream the whole file (a log without a chunk index, a recording, a recovery).
pub fn first_bad_record(buf: &[u8]) -> Option<(usize, String)> {
    let mut pos = MAGIC_LEN;
    while pos + 9 <= buf.len() {
        let (op, content) = match record_at(buf, pos, buf.len()) {
            Ok(r) => r,
            Err(reason) => return Some((pos, reason)),
        };
        let full = 9 + content.len();
        if op == OP_CHUNK
            && let Err(reason) = chunk_messages(buf, pos as u64, full as u64)
        {
            return Some((pos, reason));
        }
        if op == OP_FOOTER {
            return None;
        }
        pos += full;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(op: u8, content: &[u8]) -> Vec<u8> {
        let mut r = vec![op];
        r.extend_from_slice(&(content.len() as u64).to_le_bytes());
        r.extend_from_slice(content);
        r
    }

    fn file(records: &[Vec<u8>]) -> Vec<u8> {
        let mut b = b"\x89MCAP0\r\n".to_vec();
        for r in records {
            b.extend_from_slice(r);
        }
        b.extend_from_slice(b"\x89MCAP0\r\n");
        b
    }

    fn footer() -> Vec<u8> {
        record(OP_FOOTER, &[0u8; 20])
    }

    fn chunk(uncompressed: u64, compression: &[u8], records: &[u8]) -> Vec<u8> {
        let mut c = Vec::new();
        c.extend_from_slice(&[0u8; 16]);
        c.extend_from_slice(&uncompressed.to_le_bytes());
        c.extend_from_slice(&[0u8; 4]);
        c.extend_from_slice(&(compression.len() as u32).to_le_bytes());
        c.extend_from_slice(compression);
        c.extend_from_slice(&(records.len() as u64).to_le_bytes());
        c.extend_from_slice(records);
        record(OP_CHUNK, &c)
    }

    #[test]
    fn framing_accepts_whole_records_and_names_the_first_broken_one() {
        assert_eq!(
            check_framing(&file(&[chunk(3, b"", b"abc"), footer()])),
            Ok(())
        );
        assert_eq!(
            check_framing(&file(&[chunk(1 << 40, b"zstd", b"abc"), footer()])),
            Err(FramingError {
                where_: "record at byte 8 (opcode 0x06)".into(),
                reason: format!(
                    "a chunk claims {} uncompressed bytes, more than occ reads ({MAX_CHUNK_UNCOMPRESSED_BYTES})",
                    1u64 << 40
                ),
            })
        );
        let e = check_framing(&file(&[chunk(4, b"", b"abc"), footer()])).unwrap_err();
        assert!(e.reason.contains("uncompressed chunk of 3 bytes"), "{e:?}");
        // a record longer than the file, and records that never reach a footer
        // (0x80: a custom opcode, whose content the walk does not look into)
        let mut long = record(0x80, b"xyz");
        long[1] = 200;
        let e = check_framing(&file(&[long, footer()])).unwrap_err();
        assert!(e.reason.contains("claims 200 bytes"), "{e:?}");
        let e = check_framing(&file(&[record(0x80, b"xyz")])).unwrap_err();
        assert!(e.reason.contains("without a footer"), "{e:?}");
        // a chunk index that points past the file
        let mut ci = vec![0u8; 16];
        ci.extend_from_slice(&8u64.to_le_bytes());
        ci.extend_from_slice(&u64::MAX.to_le_bytes());
        ci.extend_from_slice(&[0u8; 4 + 8 + 4 + 16]);
        let e = check_framing(&file(&[record(OP_CHUNK_INDEX, &ci), footer()])).unwrap_err();
        assert!(e.reason.contains("the indexed chunk"), "{e:?}");
    }

    /// `s` as an MCAP string.
    fn string(s: &[u8]) -> Vec<u8> {
        let mut out = (s.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(s);
        out
    }

    #[test]
    fn length_prefixes_must_fit_their_record() {
        // A channel record: ids, topic, encoding, an empty metadata map.
        let mut channel = vec![1, 0, 1, 0];
        channel.extend(string(b"/lidar/points"));
        channel.extend(string(b"protobuf"));
        channel.extend(0u32.to_le_bytes());
        assert_eq!(check_record_fields(OP_CHANNEL, &channel), Ok(()));
        assert_eq!(
            check_framing(&file(&[record(OP_CHANNEL, &channel), footer()])),
            Ok(())
        );
        // The fuzzer's find: a topic length of 0xfc000003 in a 40-byte record, which made
        // the mcap crate reserve 4 GiB before reading it.
        let mut huge = channel.clone();
        huge[4..8].copy_from_slice(&0xfc00_0003u32.to_le_bytes());
        let e = check_framing(&file(&[record(OP_CHANNEL, &huge), footer()])).unwrap_err();
        assert_eq!(e.where_, "record at byte 8 (opcode 0x04)");
        assert!(e.reason.contains("topic needs 4227858435 bytes"), "{e:?}");
        // A metadata map whose value runs past the map.
        let mut meta = string(b"occ.seed");
        let mut entries = string(b"purpose");
        entries.extend(20u32.to_le_bytes());
        entries.extend_from_slice(b"fuzz");
        meta.extend(string(&entries));
        let e = check_record_fields(OP_METADATA, &meta).unwrap_err();
        assert!(e.contains("metadata needs 20 bytes"), "{e}");
        // Schema data, attachment data and whole index entries.
        let mut schema = vec![1, 0];
        schema.extend(string(b"foxglove.PointCloud"));
        schema.extend(string(b"protobuf"));
        schema.extend(100u32.to_le_bytes());
        assert!(check_record_fields(OP_SCHEMA, &schema).is_err());
        let mut attachment = vec![0u8; 16];
        attachment.extend(string(b"a"));
        attachment.extend(string(b"b"));
        attachment.extend(u64::MAX.to_le_bytes());
        assert!(check_record_fields(OP_ATTACHMENT, &attachment).is_err());
        let mut index = vec![1, 0];
        index.extend(string(&[0u8; 15]));
        let e = check_record_fields(OP_MESSAGE_INDEX, &index).unwrap_err();
        assert!(e.contains("not whole"), "{e}");
        assert!(check_record_fields(OP_MESSAGE, &[0u8; 21]).is_err());
        assert!(check_record_fields(OP_STATISTICS, &[0u8; 45]).is_err());
        assert_eq!(check_record_fields(OP_STATISTICS, &[0u8; 46]), Ok(()));
    }

    #[test]
    fn chunks_of_every_codec_decode_to_the_messages_written() {
        use std::collections::BTreeMap;
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let mut w = mcap::WriteOptions::new()
                .compression(compression)
                .create(std::io::Cursor::new(Vec::new()))
                .unwrap();
            let ch = w.add_channel(0, "/t", "raw", &BTreeMap::new()).unwrap();
            for k in 0..50u64 {
                let header = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: k as u32,
                    log_time: 1000 + k,
                    publish_time: 1000 + k,
                };
                w.write_to_known_channel(&header, &vec![k as u8; 300])
                    .unwrap();
            }
            w.finish().unwrap();
            let bytes = w.into_inner().into_inner();
            assert_eq!(check_framing(&bytes), Ok(()), "{compression:?}");
            assert_eq!(first_bad_record(&bytes), None, "{compression:?}");
            let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
            let mut seen = 0u64;
            for index in &summary.chunk_indexes {
                let chunk =
                    chunk_messages(&bytes, index.chunk_start_offset, index.chunk_length).unwrap();
                for m in &chunk.messages {
                    assert_eq!(m.channel_id, ch);
                    assert_eq!(m.log_time, 1000 + seen);
                    assert_eq!(chunk.data(m), &vec![seen as u8; 300][..]);
                    seen += 1;
                }
            }
            assert_eq!(seen, 50, "{compression:?}");
        }
    }

    #[test]
    fn no_panic_returns_the_message() {
        assert_eq!(no_panic(|| 3), Ok(3));
        let e = no_panic(|| -> u8 { panic!("index 9 out of range") }).unwrap_err();
        assert!(e.contains("index 9 out of range"), "{e}");
    }
}
