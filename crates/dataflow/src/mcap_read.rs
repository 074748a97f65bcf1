//! A forgiving MCAP reader: reads every intact message of a file, whoever
//! wrote it, and reports what is damaged with its byte offset and topics.
//!
//! It walks the data section record by record (it does not trust the
//! summary for data), decompresses chunks (zstd, lz4 or none) and checks
//! their CRCs. A chunk that fails is skipped and reported; a truncated last
//! chunk, or the chunk a killed writer never closed, is decompressed as far
//! as its bytes go, so the messages before the cut are kept; a record whose framing is broken makes the reader search
//! forward for the next chunk that checks out. It never panics on input.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// The file's first and last 8 bytes (MCAP spec).
pub(crate) const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Record opcodes (MCAP spec).
pub(crate) mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const ATTACHMENT: u8 = 0x09;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schema {
    pub id: u16,
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
    /// Byte offset of the record (or of the chunk holding it).
    pub offset: u64,
}

/// A damaged region of the file.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Damage {
    pub offset: u64,
    pub reason: String,
    /// Topics whose messages were lost there, when they can be known.
    pub topics: Vec<String>,
}

#[derive(Debug, Default)]
pub struct Contents {
    pub profile: String,
    pub library: String,
    pub schemas: BTreeMap<u16, Schema>,
    pub channels: BTreeMap<u16, Channel>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    pub attachments: usize,
    pub chunks: usize,
    pub damage: Vec<Damage>,
    /// True when the file ends with a footer and a summary whose CRC holds.
    pub summary_ok: bool,
    pub file_len: u64,
}

impl Contents {
    pub fn topic_of(&self, channel_id: u16) -> Option<&str> {
        self.channels.get(&channel_id).map(|c| c.topic.as_str())
    }
}

/// Little-endian cursor over a record body; every read is checked.
struct Cur<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Cur<'a> {
    fn new(b: &'a [u8]) -> Self {
        Cur { b, at: 0 }
    }
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.at.checked_add(n)?;
        let s = self.b.get(self.at..end)?;
        self.at = end;
        Some(s)
    }
    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.take(2)?.try_into().ok()?))
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    fn string(&mut self) -> Option<String> {
        let n = self.u32()? as usize;
        String::from_utf8(self.take(n)?.to_vec()).ok()
    }
    fn bytes32(&mut self) -> Option<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n)
    }
    fn map(&mut self) -> Option<BTreeMap<String, String>> {
        let n = self.u32()? as usize;
        let mut inner = Cur::new(self.take(n)?);
        let mut m = BTreeMap::new();
        while inner.at < inner.b.len() {
            let k = inner.string()?;
            let v = inner.string()?;
            m.insert(k, v);
        }
        Some(m)
    }
    fn rest(&mut self) -> &'a [u8] {
        let s = &self.b[self.at.min(self.b.len())..];
        self.at = self.b.len();
        s
    }
}

fn parse_schema(body: &[u8]) -> Option<Schema> {
    let mut c = Cur::new(body);
    Some(Schema { id: c.u16()?, name: c.string()?, encoding: c.string()?, data: c.bytes32()?.to_vec() })
}

fn parse_channel(body: &[u8]) -> Option<Channel> {
    let mut c = Cur::new(body);
    Some(Channel {
        id: c.u16()?,
        schema_id: c.u16()?,
        topic: c.string()?,
        message_encoding: c.string()?,
        metadata: c.map()?,
    })
}

fn parse_message(body: &[u8], offset: u64) -> Option<Message> {
    let mut c = Cur::new(body);
    Some(Message {
        channel_id: c.u16()?,
        sequence: c.u32()?,
        log_time: c.u64()?,
        publish_time: c.u64()?,
        data: c.rest().to_vec(),
        offset,
    })
}

struct ChunkHead<'a> {
    uncompressed_size: u64,
    crc: u32,
    compression: String,
    records: &'a [u8],
}

fn parse_chunk_head(body: &[u8]) -> Option<ChunkHead<'_>> {
    let mut c = Cur::new(body);
    let _start = c.u64()?;
    let _end = c.u64()?;
    let uncompressed_size = c.u64()?;
    let crc = c.u32()?;
    let compression = c.string()?;
    let n = c.u64()? as usize;
    let records = c.take(n)?;
    Some(ChunkHead { uncompressed_size, crc, compression, records })
}

/// The largest uncompressed chunk this reader accepts.
const MAX_CHUNK_BYTES: u64 = 1 << 34;

/// Decompresses a chunk's records; `Err` holds what could be recovered.
fn decompress(head: &ChunkHead) -> Result<Vec<u8>, (Vec<u8>, String)> {
    // Refuse absurd sizes before allocating (a flipped bit in the size).
    if head.uncompressed_size > MAX_CHUNK_BYTES {
        return Err((Vec::new(), format!("implausible uncompressed size {}", head.uncompressed_size)));
    }
    // The size is untrusted: reserve what the compressed bytes plausibly
    // expand to, let real output grow the buffer, and stop one byte past
    // the size (a mismatch either way is reported below).
    let mut out = Vec::with_capacity((head.uncompressed_size as usize).min(16 * head.records.len() + (64 << 10)));
    let limit = head.uncompressed_size + 1;
    let result = match head.compression.as_str() {
        "" => {
            out.extend_from_slice(head.records);
            Ok(())
        }
        "zstd" => {
            zstd::stream::read::Decoder::new(head.records).and_then(|d| d.take(limit).read_to_end(&mut out)).map(|_| ())
        }
        "lz4" => lz4_flex::frame::FrameDecoder::new(head.records).take(limit).read_to_end(&mut out).map(|_| ()),
        other => return Err((Vec::new(), format!("unsupported chunk compression `{other}`"))),
    };
    match result {
        Err(e) => Err((out, format!("{} data does not decompress: {e}", head.compression))),
        Ok(()) if out.len() as u64 != head.uncompressed_size => {
            let n = out.len();
            Err((out, format!("decompressed to {n} bytes, header says {}", head.uncompressed_size)))
        }
        Ok(()) if head.crc != 0 && crc32fast::hash(&out) != head.crc => Err((out, "CRC mismatch".into())),
        Ok(()) => Ok(out),
    }
}

/// Reads the file at `path`, calling `on_message` for every intact message
/// in file order.
pub fn read(path: &Path, on_message: impl FnMut(&Contents, Message)) -> std::io::Result<Contents> {
    let file = std::fs::File::open(path)?;
    // SAFETY: the map is read-only; if another process truncates the file
    // while we read, reads past the end fault, as for any mmap reader.
    let map = unsafe { memmap2::Mmap::map(&file)? };
    let mut released = 0;
    Ok(read_bytes_releasing(&map, on_message, |done| {
        // The pages read so far leave this process as it goes, so reading a
        // recording of any length keeps about RELEASE_EVERY of it resident.
        if done >= released + RELEASE_EVERY {
            #[cfg(unix)]
            // SAFETY: a read-only file mapping never written to: a dropped
            // page touched again is read again from the file.
            let _ =
                unsafe { map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, released, done - released) };
            released = done;
        }
    }))
}

/// How many bytes [`read`] reads between releasing what it read.
const RELEASE_EVERY: usize = 16 << 20;

/// Reads an MCAP held in memory (see [`read`]).
pub fn read_bytes(d: &[u8], on_message: impl FnMut(&Contents, Message)) -> Contents {
    read_bytes_releasing(d, on_message, |_| {})
}

/// [`read_bytes`], calling `read_up_to` with the offset below which the
/// data section has been read.
fn read_bytes_releasing(
    d: &[u8],
    mut on_message: impl FnMut(&Contents, Message),
    mut read_up_to: impl FnMut(usize),
) -> Contents {
    let mut c = Contents { file_len: d.len() as u64, ..Default::default() };
    if d.len() < 8 || &d[..8] != MAGIC {
        c.damage.push(Damage { offset: 0, reason: "not an MCAP file (bad leading magic)".into(), topics: vec![] });
        return c;
    }
    let (data_end, chunk_topics) = read_summary(d, &mut c);
    let mut pos = 8usize;
    while pos < data_end {
        if pos + 9 > d.len() {
            c.damage.push(Damage {
                offset: pos as u64,
                reason: format!("file ends inside a record header at byte {}", d.len()),
                topics: vec![],
            });
            break;
        }
        let opcode = d[pos];
        let len = u64::from_le_bytes(d[pos + 1..pos + 9].try_into().unwrap_or([0; 8]));
        let known = (op::HEADER..=op::DATA_END).contains(&opcode) || opcode >= 0x80;
        let end = (pos as u64 + 9).checked_add(len).filter(|&e| e <= d.len() as u64);
        let Some(end) = end.filter(|_| known).map(|e| e as usize) else {
            if known && opcode == op::CHUNK && !c.summary_ok {
                // A chunk cut short by the end of the file: recover its head.
                recover_truncated_chunk(d, pos, &mut c, &mut on_message);
                break;
            }
            let reason = if known {
                format!("record 0x{opcode:02x} of {len} bytes runs past the end of the file ({} bytes)", d.len())
            } else {
                format!("unknown record opcode 0x{opcode:02x}")
            };
            match resync(d, pos + 1, data_end) {
                Some(next) => {
                    c.damage.push(Damage {
                        offset: pos as u64,
                        reason: format!("{reason}; skipped {} bytes to the next valid chunk", next - pos),
                        topics: vec![],
                    });
                    pos = next;
                    continue;
                }
                None => {
                    c.damage.push(Damage {
                        offset: pos as u64,
                        reason: format!("{reason}; no valid chunk after it"),
                        topics: vec![],
                    });
                    break;
                }
            }
        };
        let body = &d[pos + 9..end];
        match opcode {
            op::HEADER => {
                let mut cur = Cur::new(body);
                c.profile = cur.string().unwrap_or_default();
                c.library = cur.string().unwrap_or_default();
            }
            op::FOOTER | op::DATA_END => break,
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                if let Err(reason) = handle_record(opcode, body, pos as u64, &mut c, &mut on_message) {
                    c.damage.push(Damage { offset: pos as u64, reason, topics: vec![] });
                }
            }
            op::CHUNK => {
                c.chunks += 1;
                read_chunk(body, pos, chunk_topics.get(&(pos as u64)), &mut c, &mut on_message);
            }
            op::ATTACHMENT => c.attachments += 1,
            op::METADATA => {
                let mut cur = Cur::new(body);
                match (cur.string(), cur.map()) {
                    (Some(name), Some(map)) => c.metadata.push((name, map)),
                    _ => c.damage.push(Damage {
                        offset: pos as u64,
                        reason: "unreadable metadata record".into(),
                        topics: vec![],
                    }),
                }
            }
            _ => {} // indexes, statistics, private records
        }
        pos = end;
        read_up_to(pos);
    }
    c
}

fn handle_record(
    opcode: u8,
    body: &[u8],
    offset: u64,
    c: &mut Contents,
    on_message: &mut impl FnMut(&Contents, Message),
) -> Result<(), String> {
    match opcode {
        op::SCHEMA => {
            let s = parse_schema(body).ok_or("unreadable schema record")?;
            c.schemas.insert(s.id, s);
        }
        op::CHANNEL => {
            let ch = parse_channel(body).ok_or("unreadable channel record")?;
            c.channels.insert(ch.id, ch);
        }
        op::MESSAGE => {
            let m = parse_message(body, offset).ok_or("unreadable message record")?;
            if !c.channels.contains_key(&m.channel_id) {
                return Err(format!("message on unknown channel {}", m.channel_id));
            }
            on_message(c, m);
        }
        _ => {}
    }
    Ok(())
}

/// Walks the records inside a decompressed chunk; returns the topics seen
/// and the number of bytes of whole records.
fn walk_records(
    recs: &[u8],
    offset: u64,
    c: &mut Contents,
    on_message: &mut impl FnMut(&Contents, Message),
    deliver: bool,
) -> (Vec<String>, Result<(), String>) {
    let mut topics = Vec::new();
    let mut at = 0usize;
    while at < recs.len() {
        let mut cur = Cur::new(&recs[at..]);
        let (Some(opc), Some(len)) = (cur.take(1).map(|b| b[0]), cur.u64()) else {
            return (topics, Err("chunk ends inside a record header".into()));
        };
        let Some(body) = cur.take(len as usize) else {
            return (topics, Err("chunk ends inside a record".into()));
        };
        if opc == op::MESSAGE {
            if let Some(t) = parse_message(body, offset).and_then(|m| c.topic_of(m.channel_id).map(str::to_string)) {
                if !topics.contains(&t) {
                    topics.push(t);
                }
            }
        }
        if deliver || opc != op::MESSAGE {
            if let Err(e) = handle_record(opc, body, offset, c, on_message) {
                return (topics, Err(e));
            }
        }
        at += 9 + len as usize;
    }
    (topics, Ok(()))
}

fn read_chunk(
    body: &[u8],
    pos: usize,
    indexed: Option<&Vec<String>>,
    c: &mut Contents,
    on_message: &mut impl FnMut(&Contents, Message),
) {
    let Some(head) = parse_chunk_head(body) else {
        c.damage.push(Damage {
            offset: pos as u64,
            reason: "unreadable chunk header".into(),
            topics: indexed.cloned().unwrap_or_default(),
        });
        return;
    };
    match decompress(&head) {
        Ok(recs) => {
            let (topics, res) = walk_records(&recs, pos as u64, c, on_message, true);
            if let Err(reason) = res {
                c.damage.push(Damage { offset: pos as u64, reason: format!("chunk: {reason}"), topics });
            }
        }
        Err((partial, reason)) => {
            // The content cannot be trusted: deliver nothing, name what is lost.
            let (seen, _) = walk_records(&partial, pos as u64, c, on_message, false);
            let topics = indexed.cloned().unwrap_or(seen);
            c.damage.push(Damage { offset: pos as u64, reason: format!("chunk skipped: {reason}"), topics });
        }
    }
}

fn recover_truncated_chunk(d: &[u8], pos: usize, c: &mut Contents, on_message: &mut impl FnMut(&Contents, Message)) {
    c.chunks += 1;
    let body = &d[pos + 9..];
    let mut cur = Cur::new(body);
    let head = (|| {
        let _ = (cur.u64()?, cur.u64()?);
        let size = cur.u64()?;
        let _crc = cur.u32()?;
        let compression = cur.string()?;
        let _n = cur.u64()?;
        Some((size, compression, cur.rest()))
    })();
    let reason = format!("file truncated at byte {} inside the chunk starting here", d.len());
    let Some((size, compression, records)) = head else {
        c.damage.push(Damage { offset: pos as u64, reason, topics: vec![] });
        return;
    };
    // The mcap writer streams a chunk to the file and writes its sizes when
    // it closes it; a writer that was killed leaves them all ones. Such a
    // chunk's records decompress as far as the written bytes go.
    // Its size is then unknown: decompress what is there, up to the limit.
    let unclosed = size == u64::MAX;
    let size = if unclosed { MAX_CHUNK_BYTES } else { size };
    let partial =
        decompress(&ChunkHead { uncompressed_size: size, crc: 0, compression, records }).unwrap_or_else(|(p, _)| p);
    // Deliver the whole records at the head of what decompressed.
    let mut kept = 0usize;
    let mut count = |c: &Contents, m: Message| {
        kept += 1;
        on_message(c, m)
    };
    let (_, _) = walk_records(&partial, pos as u64, c, &mut count, true);
    let (lost, _) = lost_topics_after_cut(&partial, c);
    let reason = if unclosed {
        format!("file ends at byte {} inside a chunk its writer never closed (the recorder was stopped); its {kept} messages that decompress were kept", d.len())
    } else {
        format!("{reason}; its {kept} messages before the cut were kept")
    };
    c.damage.push(Damage { offset: pos as u64, reason, topics: lost });
}

/// Topics of the record the truncation cut in half (if it can be parsed).
fn lost_topics_after_cut(partial: &[u8], c: &Contents) -> (Vec<String>, ()) {
    let mut at = 0usize;
    while at + 9 <= partial.len() {
        let len = u64::from_le_bytes(partial[at + 1..at + 9].try_into().unwrap_or([0; 8])) as usize;
        if at + 9 + len > partial.len() {
            let mut cur = Cur::new(&partial[at + 9..]);
            if partial[at] == op::MESSAGE {
                if let Some(t) = cur.u16().and_then(|id| c.topic_of(id)) {
                    return (vec![t.to_string()], ());
                }
            }
            break;
        }
        at += 9 + len;
    }
    (vec![], ())
}

/// The next offset after `from` where a chunk record parses and checks out.
fn resync(d: &[u8], from: usize, data_end: usize) -> Option<usize> {
    (from..data_end.saturating_sub(9)).find(|&p| {
        if d[p] == op::DATA_END {
            return d.get(p + 1..p + 9) == Some(&4u64.to_le_bytes()[..]);
        }
        if d[p] != op::CHUNK {
            return false;
        }
        let len = u64::from_le_bytes(d[p + 1..p + 9].try_into().unwrap_or([0; 8]));
        let Some(end) = (p as u64 + 9).checked_add(len).filter(|&e| e <= d.len() as u64) else { return false };
        parse_chunk_head(&d[p + 9..end as usize]).is_some_and(|h| h.crc != 0 && decompress(&h).is_ok())
    })
}

/// Reads the summary (when the footer and its CRC are intact): schemas,
/// channels, and for each chunk offset the topics it holds. Returns where
/// the data section ends.
fn read_summary(d: &[u8], c: &mut Contents) -> (usize, BTreeMap<u64, Vec<String>>) {
    let mut chunk_topics = BTreeMap::new();
    let n = d.len();
    let footer_len = 1 + 8 + 20;
    if n < 8 + footer_len + 8 || &d[n - 8..] != MAGIC {
        c.damage.push(Damage {
            offset: n as u64,
            reason: "no footer: the file was not closed (truncated or still being written)".into(),
            topics: vec![],
        });
        return (n, chunk_topics);
    }
    let f = n - 8 - footer_len;
    let mut cur = Cur::new(&d[f..n - 8]);
    let (Some(op::FOOTER), Some(_), Some(summary_start), Some(_), Some(crc)) =
        (cur.take(1).map(|b| b[0]), cur.u64(), cur.u64(), cur.u64(), cur.u32())
    else {
        c.damage.push(Damage { offset: f as u64, reason: "unreadable footer".into(), topics: vec![] });
        return (n, chunk_topics);
    };
    if summary_start == 0 {
        return (f, chunk_topics);
    }
    let s = summary_start as usize;
    if s >= f || s < 8 {
        c.damage.push(Damage {
            offset: f as u64,
            reason: format!("footer points to summary at {s}, outside the file"),
            topics: vec![],
        });
        return (f, chunk_topics);
    }
    if crc != 0 && crc32fast::hash(&d[s..n - 8 - 4]) != crc {
        c.damage.push(Damage {
            offset: s as u64,
            reason: "summary section CRC mismatch: summary ignored".into(),
            topics: vec![],
        });
        return (s, chunk_topics);
    }
    let mut at = s;
    let mut indexes = Vec::new();
    while at + 9 <= f {
        let opc = d[at];
        let len = u64::from_le_bytes(d[at + 1..at + 9].try_into().unwrap_or([0; 8])) as usize;
        let Some(body) = d.get(at + 9..at + 9 + len) else { break };
        match opc {
            op::SCHEMA => {
                if let Some(x) = parse_schema(body) {
                    c.schemas.insert(x.id, x);
                }
            }
            op::CHANNEL => {
                if let Some(x) = parse_channel(body) {
                    c.channels.insert(x.id, x);
                }
            }
            op::CHUNK_INDEX => {
                let mut cur = Cur::new(body);
                let parsed = (|| {
                    let _ = (cur.u64()?, cur.u64()?);
                    let start = cur.u64()?;
                    let _len = cur.u64()?;
                    let map_len = cur.u32()? as usize;
                    let mut m = Cur::new(cur.take(map_len)?);
                    let mut ids = Vec::new();
                    while m.at < m.b.len() {
                        ids.push(m.u16()?);
                        m.u64()?;
                    }
                    Some((start, ids))
                })();
                indexes.extend(parsed);
            }
            _ => {}
        }
        at += 9 + len;
    }
    for (start, ids) in indexes {
        let topics = ids.iter().filter_map(|id| c.topic_of(*id).map(str::to_string)).collect();
        chunk_topics.insert(start, topics);
    }
    c.summary_ok = true;
    (s, chunk_topics)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Cursor, Seek, SeekFrom, Write};
    use std::sync::{Arc, Mutex};

    /// A file that can be copied while its writer holds it.
    #[derive(Clone, Default)]
    struct SharedFile(Arc<Mutex<Cursor<Vec<u8>>>>);

    impl Write for SharedFile {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().write(b)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    impl Seek for SharedFile {
        fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
            self.0.lock().unwrap().seek(to)
        }
    }

    /// The bytes of a recorder stopped mid-chunk (SIGKILL): the open
    /// chunk's records that reached the file are read, and reported.
    #[test]
    fn an_unclosed_chunk_gives_up_the_messages_that_reached_the_file() {
        let file = SharedFile::default();
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0) // streams each compressed block to the file as it goes
            .chunk_size(Some(64 << 20));
        let mut w = mcap::Writer::with_options(file.clone(), opts).unwrap();
        let ch = w.add_channel(0, "t", "raw", &BTreeMap::new()).unwrap();
        // Incompressible payloads, so the compressor writes its blocks out.
        let mut x = 1u64;
        for i in 0..64u32 {
            let data: Vec<u8> = (0..16 << 10)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    x as u8
                })
                .collect();
            let h = mcap::records::MessageHeader { channel_id: ch, sequence: i, log_time: i as u64, publish_time: 0 };
            w.write_to_known_channel(&h, &data).unwrap();
        }
        let killed = file.0.lock().unwrap().get_ref().clone();
        let mut seqs = Vec::new();
        let c = read_bytes(&killed, |_, m| seqs.push(m.sequence));
        assert!(
            seqs.len() > 32 && seqs.len() < 64,
            "recovered {} of 64 from {} bytes: {:?}",
            seqs.len(),
            killed.len(),
            c.damage
        );
        assert_eq!(seqs, (0..seqs.len() as u32).collect::<Vec<_>>(), "in order, none skipped");
        let why = &c.damage.last().unwrap().reason;
        assert!(why.contains("never closed") && why.contains(&format!("its {} messages", seqs.len())), "{why}");
        drop(w);
    }
}
