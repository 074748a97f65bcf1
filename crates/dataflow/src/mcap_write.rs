//! Writing MCAP files whose chunks are compressed on worker threads.
//!
//! The `mcap` crate's writer compresses each chunk on the thread that adds
//! the messages, which makes one zstd thread the recorder's ceiling (about
//! 150 MB/s, 100 frames/s of 640x480 RGB-D). This writer builds a chunk's
//! records on the caller's thread, hands each full chunk to `threads`
//! compression workers, and writes the compressed chunks to the file
//! strictly in the order they were sealed. Chunk boundaries depend only on
//! the messages and zstd at one level is deterministic, so the file is
//! byte-identical for any thread count.
//!
//! The layout is the MCAP spec's (<https://mcap.dev/spec>) as the `mcap`
//! crate writes it: schemas and channels in the first chunk, each chunk
//! followed by its message indexes, metadata records between chunks, then
//! the summary (schemas, channels, statistics, chunk and metadata indexes,
//! summary offsets) and the footer. Every chunk reaches the file whole: a
//! killed process leaves every written chunk readable and loses the chunk
//! being filled and those still being compressed (at most `threads + 1`
//! chunks).

use std::collections::{BTreeMap, VecDeque};
use std::io::{self, Write};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;

use crate::mcap_read::{op, MAGIC};

/// How chunks are cut and compressed.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Uncompressed bytes of records after which a chunk is sealed.
    pub chunk_size: u64,
    /// zstd level (1 fast .. 19 small).
    pub zstd_level: i32,
    /// Compression threads; 0 or 1 compresses on the writing thread.
    pub threads: usize,
    /// The header's `library` field.
    pub library: String,
}

/// Little-endian record bodies, as the spec lays them out.
#[derive(Default)]
struct Body(Vec<u8>);

impl Body {
    fn u16(&mut self, v: u16) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn u64(&mut self, v: u64) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32);
        self.0.extend_from_slice(s.as_bytes());
        self
    }
    fn map(&mut self, m: &BTreeMap<String, String>) -> &mut Self {
        let mut inner = Body::default();
        for (k, v) in m {
            inner.string(k).string(v);
        }
        self.u32(inner.0.len() as u32);
        self.0.extend_from_slice(&inner.0);
        self
    }
    /// Appends the record `opcode` with this body to `out`.
    fn record_into(&self, opcode: u8, out: &mut Vec<u8>) {
        out.push(opcode);
        out.extend_from_slice(&(self.0.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.0);
    }
    fn record(&self, opcode: u8) -> Vec<u8> {
        let mut out = Vec::with_capacity(9 + self.0.len());
        self.record_into(opcode, &mut out);
        out
    }
}

/// Bytes from which a message's room in its chunk is reserved exactly.
const LARGE_MESSAGE: usize = 64 * 1024;

/// A chunk's records before compression, with what its index needs.
#[derive(Default)]
struct OpenChunk {
    records: Vec<u8>,
    /// (start, end) log times of its messages.
    bounds: Option<(u64, u64)>,
    /// Per channel: (log_time, offset of the message in `records`).
    index: BTreeMap<u16, Vec<(u64, u64)>>,
}

/// A chunk ready for the file: its records are freed once compressed, so
/// a chunk waiting for its turn holds only its compressed bytes.
struct Compressed {
    chunk: OpenChunk,
    uncompressed_size: u64,
    crc: u32,
    data: Vec<u8>,
}

fn compress(compressor: &mut zstd::bulk::Compressor<'_>, mut chunk: OpenChunk) -> io::Result<Compressed> {
    let crc = crc32fast::hash(&chunk.records);
    let data = compressor.compress(&chunk.records)?;
    let uncompressed_size = chunk.records.len() as u64;
    chunk.records = Vec::new();
    Ok(Compressed { chunk, uncompressed_size, crc, data })
}

type Job = (OpenChunk, mpsc::Sender<io::Result<Compressed>>);

/// Compression threads taking sealed chunks from one queue.
struct Workers {
    jobs: Option<mpsc::Sender<Job>>,
    handles: Vec<JoinHandle<()>>,
}

impl Workers {
    fn start(threads: usize, level: i32) -> io::Result<Workers> {
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let mut handles = Vec::with_capacity(threads);
        for i in 0..threads {
            let rx = Arc::clone(&rx);
            let mut compressor = zstd::bulk::Compressor::new(level)?;
            let handle = std::thread::Builder::new().name(format!("mcap-zstd-{i}")).spawn(move || loop {
                // The lock is held only to take a job, not while compressing.
                let job = match rx.lock() {
                    Ok(r) => r.recv(),
                    Err(_) => return,
                };
                let Ok((chunk, reply)) = job else { return };
                let _ = reply.send(compress(&mut compressor, chunk));
            })?;
            handles.push(handle);
        }
        Ok(Workers { jobs: Some(tx), handles })
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        self.jobs = None; // the workers' `recv` fails and they return
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

struct ChunkIndex {
    bounds: (u64, u64),
    start: u64,
    length: u64,
    message_index_offsets: BTreeMap<u16, u64>,
    message_index_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
}

/// An MCAP file being written (see the module documentation).
pub struct McapWriter<W: Write> {
    file: W,
    /// Bytes written so far.
    position: u64,
    /// CRC-32 of every byte written before the summary section.
    data_crc: crc32fast::Hasher,
    options: WriterOptions,
    /// Compresses on the writing thread when there are no workers.
    inline: Option<zstd::bulk::Compressor<'static>>,
    workers: Option<Workers>,
    /// Chunks handed to the workers, oldest first.
    in_flight: VecDeque<mpsc::Receiver<io::Result<Compressed>>>,
    open: OpenChunk,
    schemas: BTreeMap<u16, Vec<u8>>,
    channels: BTreeMap<u16, Vec<u8>>,
    chunk_indexes: Vec<ChunkIndex>,
    /// (offset, length, name) of each metadata record.
    metadata_indexes: Vec<(u64, u64, String)>,
    message_counts: BTreeMap<u16, u64>,
    bounds: Option<(u64, u64)>,
}

fn widen(bounds: &mut Option<(u64, u64)>, t: u64) {
    *bounds = Some(match *bounds {
        None => (t, t),
        Some((a, b)) => (a.min(t), b.max(t)),
    });
}

impl<W: Write> McapWriter<W> {
    /// Writes the magic and header to `file`.
    pub fn new(file: W, options: WriterOptions) -> io::Result<McapWriter<W>> {
        let (inline, workers) = if options.threads > 1 {
            (None, Some(Workers::start(options.threads, options.zstd_level)?))
        } else {
            (Some(zstd::bulk::Compressor::new(options.zstd_level)?), None)
        };
        let mut w = McapWriter {
            file,
            position: 0,
            data_crc: crc32fast::Hasher::new(),
            options,
            inline,
            workers,
            in_flight: VecDeque::new(),
            open: OpenChunk::default(),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            chunk_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            message_counts: BTreeMap::new(),
            bounds: None,
        };
        w.put(MAGIC)?;
        let mut header = Body::default();
        header.string("").string(&w.options.library.clone());
        w.put(&header.record(op::HEADER))?;
        Ok(w)
    }

    /// Writes `bytes` to the data section.
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.file.write_all(bytes)?;
        self.data_crc.update(bytes);
        self.position += bytes.len() as u64;
        Ok(())
    }

    /// Registers a schema (written into the open chunk and the summary).
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> u16 {
        let id = self.schemas.len() as u16 + 1;
        let mut b = Body::default();
        b.u16(id).string(name).string(encoding).u32(data.len() as u32);
        b.0.extend_from_slice(data);
        b.record_into(op::SCHEMA, &mut self.open.records);
        self.schemas.insert(id, b.0);
        id
    }

    /// Registers a channel (written into the open chunk and the summary).
    pub fn add_channel(&mut self, schema_id: u16, topic: &str, encoding: &str) -> u16 {
        let id = self.channels.len() as u16 + 1;
        let mut b = Body::default();
        b.u16(id).u16(schema_id).string(topic).string(encoding).map(&BTreeMap::new());
        b.record_into(op::CHANNEL, &mut self.open.records);
        self.channels.insert(id, b.0);
        id
    }

    /// Adds a message on a registered channel; seals the chunk once it
    /// holds `chunk_size` bytes.
    pub fn write_message(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> io::Result<()> {
        if !self.channels.contains_key(&channel_id) {
            return Err(io::Error::new(io::ErrorKind::InvalidInput, format!("unknown channel {channel_id}")));
        }
        let records = &mut self.open.records;
        let offset = records.len() as u64;
        let size = 1 + 8 + 2 + 4 + 8 + 8 + data.len();
        // A large message (a trainer snapshot) gets exactly its room instead
        // of doubling the chunk's buffer; small ones grow it as usual.
        if size >= LARGE_MESSAGE {
            records.reserve_exact(size);
        }
        records.push(op::MESSAGE);
        records.extend_from_slice(&((2 + 4 + 8 + 8 + data.len()) as u64).to_le_bytes());
        records.extend_from_slice(&channel_id.to_le_bytes());
        records.extend_from_slice(&sequence.to_le_bytes());
        records.extend_from_slice(&log_time.to_le_bytes());
        records.extend_from_slice(&publish_time.to_le_bytes());
        records.extend_from_slice(data);
        self.open.index.entry(channel_id).or_default().push((log_time, offset));
        widen(&mut self.open.bounds, log_time);
        widen(&mut self.bounds, log_time);
        *self.message_counts.entry(channel_id).or_default() += 1;
        if self.open.records.len() as u64 >= self.options.chunk_size {
            self.seal()?;
        }
        Ok(())
    }

    /// Writes everything added so far to the file (the open chunk sealed
    /// early), so a reader of the file sees every message.
    pub fn flush(&mut self) -> io::Result<()> {
        self.seal()?;
        self.drain()?;
        self.file.flush()
    }

    /// Writes a metadata record after everything added so far.
    pub fn write_metadata(&mut self, name: &str, metadata: &BTreeMap<String, String>) -> io::Result<()> {
        self.seal()?;
        self.drain()?;
        let mut b = Body::default();
        b.string(name).map(metadata);
        let record = b.record(op::METADATA);
        self.metadata_indexes.push((self.position, record.len() as u64, name.to_string()));
        self.put(&record)
    }

    /// Hands the open chunk to compression (nothing when it is empty), then
    /// writes the compressed chunks that are ready, waiting for the oldest
    /// while more than `threads` are in flight.
    fn seal(&mut self) -> io::Result<()> {
        if self.open.records.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::take(&mut self.open);
        if let Some(compressor) = &mut self.inline {
            let done = compress(compressor, chunk)?;
            return self.write_chunk(done);
        }
        let Some(jobs) = self.workers.as_ref().and_then(|w| w.jobs.as_ref()) else {
            return Err(io::Error::other("compression workers are gone"));
        };
        let (tx, rx) = mpsc::channel();
        jobs.send((chunk, tx)).map_err(|_| io::Error::other("compression workers are gone"))?;
        self.in_flight.push_back(rx);
        loop {
            let Some(front) = self.in_flight.front() else { return Ok(()) };
            let ready = if self.in_flight.len() > self.options.threads {
                front.recv().map_err(|_| io::Error::other("a compression worker stopped"))?
            } else {
                match front.try_recv() {
                    Ok(r) => r,
                    Err(mpsc::TryRecvError::Empty) => return Ok(()),
                    Err(mpsc::TryRecvError::Disconnected) => {
                        return Err(io::Error::other("a compression worker stopped"))
                    }
                }
            };
            self.in_flight.pop_front();
            self.write_chunk(ready?)?;
        }
    }

    /// Waits for every chunk in flight and writes them in order.
    fn drain(&mut self) -> io::Result<()> {
        while let Some(rx) = self.in_flight.pop_front() {
            let done = rx.recv().map_err(|_| io::Error::other("a compression worker stopped"))??;
            self.write_chunk(done)?;
        }
        Ok(())
    }

    /// Writes a chunk record and its message indexes.
    fn write_chunk(&mut self, c: Compressed) -> io::Result<()> {
        let bounds = c.chunk.bounds.unwrap_or((0, 0));
        let uncompressed_size = c.uncompressed_size;
        let mut b = Body::default();
        b.u64(bounds.0).u64(bounds.1).u64(uncompressed_size).u32(c.crc).string("zstd").u64(c.data.len() as u64);
        let start = self.position;
        // The head, then the compressed bytes as they are (no copy).
        let mut head = Vec::with_capacity(9 + b.0.len());
        head.push(op::CHUNK);
        head.extend_from_slice(&((b.0.len() + c.data.len()) as u64).to_le_bytes());
        head.extend_from_slice(&b.0);
        self.put(&head)?;
        self.put(&c.data)?;
        let length = self.position - start;
        let mut indexes = Vec::new();
        let mut message_index_offsets = BTreeMap::new();
        for (&channel, entries) in &c.chunk.index {
            message_index_offsets.insert(channel, self.position + indexes.len() as u64);
            let mut b = Body::default();
            b.u16(channel).u32((entries.len() * 16) as u32);
            for &(t, o) in entries {
                b.u64(t).u64(o);
            }
            b.record_into(op::MESSAGE_INDEX, &mut indexes);
        }
        self.put(&indexes)?;
        self.chunk_indexes.push(ChunkIndex {
            bounds,
            start,
            length,
            message_index_offsets,
            message_index_length: indexes.len() as u64,
            compressed_size: c.data.len() as u64,
            uncompressed_size,
        });
        Ok(())
    }

    /// Writes the last chunk, the summary and the footer; returns the file.
    pub fn finish(mut self) -> io::Result<W> {
        self.seal()?;
        self.drain()?;
        let mut end = Body::default();
        end.u32(self.data_crc.clone().finalize());
        let data_end = end.record(op::DATA_END);
        self.put(&data_end)?;

        let summary_start = self.position;
        let mut summary = Vec::new();
        let mut offsets = Vec::new();
        let mut group = |opcode: u8, summary: &mut Vec<u8>, records: Vec<Vec<u8>>| {
            if records.is_empty() {
                return;
            }
            let group_start = summary_start + summary.len() as u64;
            for r in records {
                summary.extend_from_slice(&r);
            }
            let mut b = Body::default();
            b.0.push(opcode);
            b.u64(group_start).u64(summary_start + summary.len() as u64 - group_start);
            offsets.push(b.record(op::SUMMARY_OFFSET));
        };
        let record_of = |opcode, body: &Vec<u8>| Body(body.clone()).record(opcode);
        group(op::SCHEMA, &mut summary, self.schemas.values().map(|b| record_of(op::SCHEMA, b)).collect());
        group(op::CHANNEL, &mut summary, self.channels.values().map(|b| record_of(op::CHANNEL, b)).collect());
        let (first, last) = self.bounds.unwrap_or((0, 0));
        let mut stats = Body::default();
        stats
            .u64(self.message_counts.values().sum())
            .u16(self.schemas.len() as u16)
            .u32(self.channels.len() as u32)
            .u32(0) // attachments
            .u32(self.metadata_indexes.len() as u32)
            .u32(self.chunk_indexes.len() as u32)
            .u64(first)
            .u64(last);
        let mut counts = Body::default();
        for (&channel, &n) in &self.message_counts {
            counts.u16(channel).u64(n);
        }
        stats.u32(counts.0.len() as u32);
        stats.0.extend_from_slice(&counts.0);
        group(op::STATISTICS, &mut summary, vec![stats.record(op::STATISTICS)]);
        let chunk_records = self
            .chunk_indexes
            .iter()
            .map(|c| {
                let mut b = Body::default();
                b.u64(c.bounds.0).u64(c.bounds.1).u64(c.start).u64(c.length);
                b.u32((c.message_index_offsets.len() * 10) as u32);
                for (&channel, &offset) in &c.message_index_offsets {
                    b.u16(channel).u64(offset);
                }
                b.u64(c.message_index_length).string("zstd").u64(c.compressed_size).u64(c.uncompressed_size);
                b.record(op::CHUNK_INDEX)
            })
            .collect();
        group(op::CHUNK_INDEX, &mut summary, chunk_records);
        let metadata_records = self
            .metadata_indexes
            .iter()
            .map(|(offset, length, name)| {
                let mut b = Body::default();
                b.u64(*offset).u64(*length).string(name);
                b.record(op::METADATA_INDEX)
            })
            .collect();
        group(op::METADATA_INDEX, &mut summary, metadata_records);

        let summary_offset_start = summary_start + summary.len() as u64;
        for o in offsets {
            summary.extend_from_slice(&o);
        }
        summary.push(op::FOOTER);
        summary.extend_from_slice(&20u64.to_le_bytes());
        summary.extend_from_slice(&summary_start.to_le_bytes());
        summary.extend_from_slice(&summary_offset_start.to_le_bytes());
        let crc = crc32fast::hash(&summary);
        summary.extend_from_slice(&crc.to_le_bytes());
        summary.extend_from_slice(MAGIC);
        self.file.write_all(&summary)?;
        self.file.flush()?;
        Ok(self.file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file of three channels over many chunks, with metadata before and
    /// after, written with `threads` compression threads.
    /// (channel, sequence, log time, data) of a message.
    type Sent = (u16, u32, u64, Vec<u8>);

    fn write(threads: usize) -> (Vec<u8>, Vec<Sent>) {
        let options = WriterOptions { chunk_size: 8 << 10, zstd_level: 3, threads, library: "test".into() };
        let mut w = McapWriter::new(Vec::new(), options).unwrap();
        w.write_metadata("first", &BTreeMap::from([("k".to_string(), "v".to_string())])).unwrap();
        let s = w.add_schema("pb.Thing", "protobuf", b"descriptor");
        let channels =
            [w.add_channel(s, "a", "protobuf"), w.add_channel(s, "b", "protobuf"), w.add_channel(0, "c", "raw")];
        let mut sent = Vec::new();
        let mut x = 7u64;
        for i in 0..600u32 {
            let n = 50 + (i as usize * 37) % 900;
            let data: Vec<u8> = (0..n)
                .map(|j| {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    if j % 3 == 0 {
                        (x >> 59) as u8
                    } else {
                        j as u8
                    }
                })
                .collect();
            let ch = channels[i as usize % 3];
            w.write_message(ch, i, 1000 + i as u64, 5 + i as u64, &data).unwrap();
            sent.push((ch, i, 1000 + i as u64, data));
        }
        w.write_metadata("last", &BTreeMap::new()).unwrap();
        (w.finish().unwrap(), sent)
    }

    #[test]
    fn the_mcap_crate_reads_every_message_and_the_summary_indexes_them() {
        let (bytes, sent) = write(2);

        let read: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (m.channel.id, m.sequence, m.log_time, m.data.to_vec())
            })
            .collect();
        assert_eq!(read, sent);

        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!(stats.message_count, 600);
        assert_eq!((stats.channel_count, stats.schema_count, stats.metadata_count), (3, 1, 2));
        assert_eq!((stats.message_start_time, stats.message_end_time), (1000, 1599));
        assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());
        assert!(summary.chunk_indexes.len() > 20, "{} chunks", summary.chunk_indexes.len());
        assert_eq!(summary.channels[&3].topic, "c");
        assert!(summary.channels[&3].schema.is_none());
        // Through the chunk and message indexes, as an indexed reader seeks.
        let mut indexed = Vec::new();
        for ci in &summary.chunk_indexes {
            let per_channel = summary.read_message_indexes(&bytes, ci).unwrap();
            let entries: usize = per_channel.values().map(|v| v.len()).sum();
            let streamed: Vec<_> = summary.stream_chunk(&bytes, ci).unwrap().map(|m| m.unwrap().sequence).collect();
            assert_eq!(entries, streamed.len());
            for entry in per_channel.values().flatten() {
                let m = summary.seek_message(&bytes, ci, entry).unwrap();
                assert_eq!(m.log_time, entry.log_time);
                indexed.push(m.sequence);
            }
        }
        indexed.sort();
        assert_eq!(indexed, (0..600).collect::<Vec<_>>());
        let names: Vec<_> =
            summary.metadata_indexes.iter().map(|i| mcap::read::metadata(&bytes, i).unwrap().name).collect();
        assert_eq!(names, ["first", "last"]);
        // The data section's CRC covers every byte before the DataEnd record.
        let footer = mcap::read::footer(&bytes).unwrap();
        let data_end = footer.summary_start as usize - 13;
        assert_eq!(bytes[data_end], op::DATA_END);
        let crc = u32::from_le_bytes(bytes[data_end + 9..data_end + 13].try_into().unwrap());
        assert_eq!(crc, crc32fast::hash(&bytes[..data_end]));
        // And our own reader finds nothing wrong.
        let contents = crate::mcap_read::read_bytes(&bytes, |_, _| {});
        assert!(contents.damage.is_empty(), "{:?}", contents.damage);
    }

    #[test]
    fn the_file_is_the_same_for_any_number_of_compression_threads() {
        let (one, _) = write(1);
        for threads in [2, 3, 8] {
            assert!(write(threads).0 == one, "{threads} threads wrote other bytes");
        }
    }
}
