//! A small, fast, chunked MCAP writer (https://mcap.dev/spec), generic over channels.
//!
//! Why not `mcap::Writer` (0.26): measured here (`cargo run --release -p bench --example
//! mcap_recording_cost`, one simulated hour = 165,600 frames = 331,200 messages, CPU time of
//! the recording thread, best of 5, shared 2-core Xeon): `mcap::Writer` with zstd 1, 2 MiB
//! chunks costs ~760 ns per frame (the same JSON bytes handed to `write_to_known_channel`);
//! this writer ~390 ns inline at zstd 1, ~310 ns inline at zstd -3, and ~80-100 ns on the
//! recording thread with background compression. It appends each record straight into a
//! reused chunk buffer (the JSON body is written in place, never copied), keeps per-channel
//! message indexes in reused vectors, and compresses each chunk with one call of a reused
//! `zstd::bulk::Compressor`. `mcap::Writer` also takes the zstd level as `u32`, which rules
//! out the fast negative levels. zstd itself is the floor inline: ~150-260 ns per frame
//! (264 uncompressed bytes) at levels -15..1 whatever the hash log / min match, hence the
//! optional background thread ([`McapWriter::with_background_compression`]).
//!
//! Layout written: magic, Header, then (in call order) Schema / Channel / Attachment /
//! Metadata records directly in the data section, and Chunk records each followed by their
//! MessageIndex records (one per channel present in the chunk, in channel-id order). A chunk
//! and its indexes are written completely and the buffered writer flushed to the OS before the
//! next chunk starts, so a crashed file reads back up to its last complete chunk. `finish`
//! writes DataEnd (with the data-section CRC), the summary section (Schemas, Channels,
//! Statistics, ChunkIndexes, AttachmentIndexes, MetadataIndexes), SummaryOffsets, Footer (with
//! the summary CRC) and the closing magic.
//!
//! CRCs: chunk `uncompressed_crc`, attachment `crc`, data-section CRC and summary CRC are all
//! computed (crc32fast); the data-section CRC only hashes the bytes actually written to the
//! file (compressed chunks), which costs well under 1 % of the recording time.

use std::collections::BTreeMap;
use std::io::{self, Write};
use std::sync::mpsc::{Receiver, SyncSender};
use std::thread::JoinHandle;

/// zstd's minimum match length for the chunks. The fast levels' default (4-6 bytes) finds
/// short matches inside numbers that cost more to encode than they save; 7 bytes matches
/// the JSON keys and the repeated records. Measured on the chunks of one simulated hour
/// (`zstd -b -B1048576`, 54 MB): level -4 with 7 gives 6.6 MB at 1,070 MB/s, level -5 with
/// the default 8.1 MB at 1,070 MB/s, the former level -10 10.3 MB at 1,050-1,120 MB/s.
pub const ZSTD_MIN_MATCH: u32 = 7;

/// The MCAP magic bytes that open and close every file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// MCAP record opcodes (spec, "Records").
pub mod op {
    /// Header record.
    pub const HEADER: u8 = 0x01;
    /// Footer record.
    pub const FOOTER: u8 = 0x02;
    /// Schema record.
    pub const SCHEMA: u8 = 0x03;
    /// Channel record.
    pub const CHANNEL: u8 = 0x04;
    /// Message record.
    pub const MESSAGE: u8 = 0x05;
    /// Chunk record.
    pub const CHUNK: u8 = 0x06;
    /// Message index record.
    pub const MESSAGE_INDEX: u8 = 0x07;
    /// Chunk index record.
    pub const CHUNK_INDEX: u8 = 0x08;
    /// Attachment record.
    pub const ATTACHMENT: u8 = 0x09;
    /// Attachment index record.
    pub const ATTACHMENT_INDEX: u8 = 0x0A;
    /// Statistics record.
    pub const STATISTICS: u8 = 0x0B;
    /// Metadata record.
    pub const METADATA: u8 = 0x0C;
    /// Metadata index record.
    pub const METADATA_INDEX: u8 = 0x0D;
    /// Summary offset record.
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    /// Data end record.
    pub const DATA_END: u8 = 0x0F;
}

/// Bytes of a message record before its data: opcode, length, channel, sequence, 2 times.
pub const MESSAGE_HEADER_LEN: usize = 1 + 8 + 2 + 4 + 8 + 8;

/// Why the low-level MCAP writer failed.
#[derive(Debug, thiserror::Error)]
pub enum McapWriteError {
    /// The underlying writer failed.
    #[error("MCAP {what}: {source}")]
    Io {
        /// What was being written.
        what: &'static str,
        /// The I/O error.
        source: io::Error,
    },
    /// A message was written to a channel id that was never added.
    #[error("MCAP message on channel {channel_id}, which was never added")]
    UnknownChannel {
        /// The channel id at fault.
        channel_id: u16,
    },
    /// A channel named a schema id that was never added.
    #[error("MCAP channel {topic:?} refers to schema {schema_id}, which was never added")]
    UnknownSchema {
        /// The channel's topic.
        topic: String,
        /// The schema id at fault.
        schema_id: u16,
    },
    /// More than 65,535 schemas or channels.
    #[error("MCAP {what} ids exhausted (65,535 at most)")]
    TooMany {
        /// "schema" or "channel".
        what: &'static str,
    },
    /// The writer was used after `finish` or after a failed write.
    #[error("MCAP writer used after it was finished or failed")]
    Finished,
}

fn io_err(what: &'static str) -> impl FnOnce(io::Error) -> McapWriteError {
    move |source| McapWriteError::Io { what, source }
}

/// Little-endian appenders for MCAP primitive types.
trait Put {
    fn put_u8(&mut self, v: u8);
    fn put_u16(&mut self, v: u16);
    fn put_u32(&mut self, v: u32);
    fn put_u64(&mut self, v: u64);
    /// `String`: u32 byte length + UTF-8 bytes.
    fn put_str(&mut self, s: &str);
    /// `Bytes` with a u32 length prefix.
    fn put_bytes32(&mut self, b: &[u8]);
    /// `Map<string, string>`: u32 byte length + entries.
    fn put_str_map(&mut self, map: &BTreeMap<String, String>);
    /// Opcode + length of a record whose content is `len` bytes.
    fn put_record_head(&mut self, opcode: u8, len: u64);
}

impl Put for Vec<u8> {
    #[inline(always)]
    fn put_u8(&mut self, v: u8) {
        self.push(v);
    }
    #[inline(always)]
    fn put_u16(&mut self, v: u16) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    #[inline(always)]
    fn put_u32(&mut self, v: u32) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    #[inline(always)]
    fn put_u64(&mut self, v: u64) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn put_str(&mut self, s: &str) {
        self.put_u32(s.len() as u32);
        self.extend_from_slice(s.as_bytes());
    }
    fn put_bytes32(&mut self, b: &[u8]) {
        self.put_u32(b.len() as u32);
        self.extend_from_slice(b);
    }
    fn put_str_map(&mut self, map: &BTreeMap<String, String>) {
        let len: usize = map.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
        self.put_u32(len as u32);
        for (k, v) in map {
            self.put_str(k);
            self.put_str(v);
        }
    }
    #[inline(always)]
    fn put_record_head(&mut self, opcode: u8, len: u64) {
        self.put_u8(opcode);
        self.put_u64(len);
    }
}

/// A schema as kept for the summary section.
#[derive(Clone, Debug)]
struct SchemaRec {
    id: u16,
    name: String,
    encoding: String,
    data: Vec<u8>,
}

/// A channel as kept for the summary section.
#[derive(Clone, Debug)]
struct ChannelRec {
    id: u16,
    schema_id: u16,
    topic: String,
    message_encoding: String,
    metadata: BTreeMap<String, String>,
}

#[derive(Clone, Debug)]
struct ChunkIndexRec {
    message_start_time: u64,
    message_end_time: u64,
    chunk_start_offset: u64,
    chunk_length: u64,
    message_index_offsets: Vec<(u16, u64)>,
    message_index_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
}

#[derive(Clone, Debug)]
struct AttachmentIndexRec {
    offset: u64,
    length: u64,
    log_time: u64,
    create_time: u64,
    data_size: u64,
    name: String,
    media_type: String,
}

#[derive(Clone, Debug)]
struct MetadataIndexRec {
    offset: u64,
    length: u64,
    name: String,
}

/// Byte sink that counts its position and hashes what passes (the data-section CRC).
struct CountingSink<W: Write> {
    inner: W,
    pos: u64,
    crc: crc32fast::Hasher,
}

impl<W: Write> CountingSink<W> {
    fn write_all(&mut self, bytes: &[u8], what: &'static str) -> Result<(), McapWriteError> {
        self.inner.write_all(bytes).map_err(io_err(what))?;
        self.crc.update(bytes);
        self.pos += bytes.len() as u64;
        Ok(())
    }
}

/// Counters of what the writer has written so far.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct McapWriteSummary {
    /// Messages written, all channels.
    pub message_count: u64,
    /// Chunks closed (handed to the file side; with background compression, up to two of
    /// them may not be on disk yet).
    pub chunk_count: u32,
    /// Uncompressed bytes of the chunks closed so far.
    pub uncompressed_bytes: u64,
    /// Compressed bytes of the chunks known to be written (exact after `finish`).
    pub compressed_bytes: u64,
    /// Total bytes written to the file (exact after `finish`, else what is known so far).
    pub file_bytes: u64,
}

/// A closed (or open) chunk: its uncompressed records and message indexes.
struct ChunkJob {
    records: Vec<u8>,
    /// By channel id (index 0 unused): (log_time, offset in `records`).
    msg_index: Vec<Vec<(u64, u64)>>,
    start_time: u64,
    end_time: u64,
    /// Set by the file side once written.
    compressed_len: u64,
    /// File position after the chunk, set by the file side.
    file_pos: u64,
}

impl ChunkJob {
    fn with_capacity(records: usize, channels: usize) -> Self {
        ChunkJob {
            records: Vec::with_capacity(records),
            msg_index: (0..channels).map(|_| Vec::new()).collect(),
            start_time: u64::MAX,
            end_time: 0,
            compressed_len: 0,
            file_pos: 0,
        }
    }

    fn capacity(&self) -> usize {
        self.records.capacity()
            + self
                .msg_index
                .iter()
                .map(|v| v.capacity() * 16)
                .sum::<usize>()
    }
}

/// Everything that touches the file: owned by the caller's thread (inline mode) or by the
/// background worker.
struct FileSide<W: Write> {
    sink: CountingSink<W>,
    compressor: zstd::bulk::Compressor<'static>,
    compressed: Vec<u8>,
    scratch: Vec<u8>,
    chunk_indexes: Vec<ChunkIndexRec>,
    /// File offset of every non-chunk data-section record, in the order written.
    record_offsets: Vec<u64>,
    compressed_bytes: u64,
}

impl<W: Write> FileSide<W> {
    fn write_record(&mut self, bytes: &[u8], what: &'static str) -> Result<(), McapWriteError> {
        self.record_offsets.push(self.sink.pos);
        self.sink.write_all(bytes, what)
    }

    /// Compress and write `job` and its message indexes, flush to the OS, clear `job`.
    fn write_chunk(&mut self, job: &mut ChunkJob) -> Result<(), McapWriteError> {
        let uncompressed_crc = crc32fast::hash(&job.records);
        self.compressed.clear();
        self.compressed
            .reserve(zstd::compress_bound(job.records.len()));
        self.compressor
            .compress_to_buffer(&job.records[..], &mut self.compressed)
            .map_err(|source| McapWriteError::Io {
                what: "zstd chunk compression",
                source,
            })?;
        const COMPRESSION: &str = "zstd";
        let head = &mut self.scratch;
        head.clear();
        let content_len = 8 + 8 + 8 + 4 + 4 + COMPRESSION.len() + 8 + self.compressed.len();
        head.put_record_head(op::CHUNK, content_len as u64);
        head.put_u64(job.start_time);
        head.put_u64(job.end_time);
        head.put_u64(job.records.len() as u64);
        head.put_u32(uncompressed_crc);
        head.put_str(COMPRESSION);
        head.put_u64(self.compressed.len() as u64);
        let chunk_length = (head.len() + self.compressed.len()) as u64;
        let chunk_start_offset = self.sink.pos;
        // Message indexes, in channel-id order.
        let index_start = head.len();
        let mut offsets = Vec::new();
        for (ch, entries) in job.msg_index.iter_mut().enumerate() {
            if entries.is_empty() {
                continue;
            }
            let rel = (head.len() - index_start) as u64;
            offsets.push((ch as u16, chunk_start_offset + chunk_length + rel));
            head.put_record_head(op::MESSAGE_INDEX, (2 + 4 + entries.len() * 16) as u64);
            head.put_u16(ch as u16);
            head.put_u32((entries.len() * 16) as u32);
            for &(t, off) in entries.iter() {
                head.put_u64(t);
                head.put_u64(off);
            }
            entries.clear();
        }
        let message_index_length = (head.len() - index_start) as u64;
        let sink = &mut self.sink;
        sink.write_all(&head[..index_start], "chunk record")?;
        sink.write_all(&self.compressed, "chunk record")?;
        sink.write_all(&head[index_start..], "message index records")?;
        sink.inner.flush().map_err(io_err("flush after chunk"))?;
        self.chunk_indexes.push(ChunkIndexRec {
            message_start_time: job.start_time,
            message_end_time: job.end_time,
            chunk_start_offset,
            chunk_length,
            message_index_offsets: offsets,
            message_index_length,
            compressed_size: self.compressed.len() as u64,
            uncompressed_size: job.records.len() as u64,
        });
        self.compressed_bytes += self.compressed.len() as u64;
        job.compressed_len = self.compressed.len() as u64;
        job.file_pos = self.sink.pos;
        job.records.clear();
        job.start_time = u64::MAX;
        job.end_time = 0;
        Ok(())
    }
}

/// A copy of an error to report on both sides of the worker channel.
fn dup(e: &McapWriteError) -> McapWriteError {
    match e {
        McapWriteError::Io { what, source } => McapWriteError::Io {
            what,
            source: io::Error::new(source.kind(), source.to_string()),
        },
        McapWriteError::UnknownChannel { channel_id } => McapWriteError::UnknownChannel {
            channel_id: *channel_id,
        },
        McapWriteError::UnknownSchema { topic, schema_id } => McapWriteError::UnknownSchema {
            topic: topic.clone(),
            schema_id: *schema_id,
        },
        McapWriteError::TooMany { what } => McapWriteError::TooMany { what },
        McapWriteError::Finished => McapWriteError::Finished,
    }
}

/// Work for the background file side.
enum Job {
    Record { bytes: Vec<u8>, what: &'static str },
    Chunk(ChunkJob),
}

/// Chunk buffers in circulation in background mode: the open one + two in flight.
const MAX_CHUNK_BUFFERS: usize = 3;

enum Backend<W: Write> {
    Inline(Box<FileSide<W>>),
    Worker {
        jobs: Option<SyncSender<Job>>,
        recycled: Receiver<Result<ChunkJob, McapWriteError>>,
        handle: Option<JoinHandle<Result<FileSide<W>, McapWriteError>>>,
        spare: Vec<ChunkJob>,
        /// Chunk buffers handed to the worker and not back yet, and their capacity.
        in_flight: usize,
        in_flight_capacity: usize,
        /// Capacity of the worker's compressor output + scratch (reserved up front).
        worker_capacity: usize,
    },
}

/// A chunked, zstd-compressed MCAP writer over any byte sink.
///
/// Deterministic: same calls, same bytes (also with background compression: one worker,
/// chunks in order). Ids of schemas and channels are assigned 1, 2, 3... in the order they
/// are added.
pub struct McapWriter<W: Write> {
    backend: Option<Backend<W>>,
    chunk_size: usize,
    /// The open chunk; capacity bounded by `chunk_size` + one record.
    cur: ChunkJob,
    /// Per-channel message counts (index = channel id).
    channel_counts: Vec<u64>,
    schemas: Vec<SchemaRec>,
    channels: Vec<ChannelRec>,
    /// Attachment indexes; `offset` holds the record's sequence number until `finish`.
    attachment_indexes: Vec<AttachmentIndexRec>,
    /// Metadata indexes; `offset` holds the record's sequence number until `finish`.
    metadata_indexes: Vec<MetadataIndexRec>,
    /// Non-chunk records sent to the file side so far.
    records_sent: u64,
    message_bounds: Option<(u64, u64)>,
    summary: McapWriteSummary,
}

impl<W: Write> McapWriter<W> {
    /// Start a file, compressing chunks on the caller's thread: writes the magic and the
    /// Header record (`profile` empty, `library` as given). `chunk_size` is the uncompressed
    /// size at which a chunk is closed; `zstd_level` may be negative (fast levels).
    pub fn new(
        out: W,
        library: &str,
        chunk_size: usize,
        zstd_level: i32,
    ) -> Result<Self, McapWriteError> {
        let (mut w, file) = Self::start(out, library, chunk_size, zstd_level)?;
        w.backend = Some(Backend::Inline(Box::new(file)));
        Ok(w)
    }

    fn start(
        out: W,
        library: &str,
        chunk_size: usize,
        zstd_level: i32,
    ) -> Result<(Self, FileSide<W>), McapWriteError> {
        let mut compressor =
            zstd::bulk::Compressor::new(zstd_level).map_err(io_err("zstd init"))?;
        compressor
            .set_parameter(zstd::zstd_safe::CParameter::MinMatch(ZSTD_MIN_MATCH))
            .map_err(io_err("zstd init"))?;
        let chunk_size = chunk_size.max(1024);
        let mut file = FileSide {
            sink: CountingSink {
                inner: out,
                pos: 0,
                crc: crc32fast::Hasher::new(),
            },
            compressor,
            compressed: Vec::with_capacity(zstd::compress_bound(chunk_size + 4096)),
            scratch: Vec::with_capacity(4096),
            chunk_indexes: Vec::new(),
            record_offsets: Vec::new(),
            compressed_bytes: 0,
        };
        let mut rec = Vec::new();
        rec.extend_from_slice(MAGIC);
        rec.put_record_head(op::HEADER, (4 + 4 + library.len()) as u64);
        rec.put_str("");
        rec.put_str(library);
        file.sink.write_all(&rec, "header")?;
        let w = McapWriter {
            backend: None,
            chunk_size,
            cur: ChunkJob::with_capacity(chunk_size + 4096, 1),
            channel_counts: vec![0],
            schemas: Vec::new(),
            channels: Vec::new(),
            attachment_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            records_sent: 0,
            message_bounds: None,
            summary: McapWriteSummary::default(),
        };
        Ok((w, file))
    }

    /// Send a non-chunk data-section record to the file side; returns its sequence number.
    fn send_record(&mut self, bytes: Vec<u8>, what: &'static str) -> Result<u64, McapWriteError> {
        let seq = self.records_sent;
        let r = match self.backend.as_mut() {
            None => Err(McapWriteError::Finished),
            Some(Backend::Inline(file)) => file.write_record(&bytes, what),
            Some(Backend::Worker { jobs, .. }) => match jobs.as_ref() {
                Some(tx) => tx
                    .send(Job::Record { bytes, what })
                    .map_err(|_| McapWriteError::Finished),
                None => Err(McapWriteError::Finished),
            },
        };
        if let Err(e) = r {
            return Err(self.fail(e));
        }
        self.records_sent += 1;
        Ok(seq)
    }

    /// Give up: drop the file side (joining the worker) and return the most telling error.
    fn fail(&mut self, e: McapWriteError) -> McapWriteError {
        match self.backend.take() {
            Some(Backend::Worker { jobs, handle, .. }) => {
                drop(jobs);
                match handle.map(|h| h.join()) {
                    Some(Ok(Err(worker_err))) => worker_err,
                    _ => e,
                }
            }
            _ => e,
        }
    }

    /// Write a Schema record to the data section; returns its id (1, 2, ...).
    pub fn add_schema(
        &mut self,
        name: &str,
        encoding: &str,
        data: &[u8],
    ) -> Result<u16, McapWriteError> {
        let id = u16::try_from(self.schemas.len() + 1)
            .map_err(|_| McapWriteError::TooMany { what: "schema" })?;
        let rec = SchemaRec {
            id,
            name: name.to_owned(),
            encoding: encoding.to_owned(),
            data: data.to_owned(),
        };
        let mut buf = Vec::new();
        encode_schema(&mut buf, &rec);
        self.send_record(buf, "schema record")?;
        self.schemas.push(rec);
        Ok(id)
    }

    /// Write a Channel record to the data section; returns its id (1, 2, ...).
    /// `schema_id` 0 means schemaless.
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16, McapWriteError> {
        if schema_id != 0 && usize::from(schema_id) > self.schemas.len() {
            return Err(McapWriteError::UnknownSchema {
                topic: topic.to_owned(),
                schema_id,
            });
        }
        let id = u16::try_from(self.channels.len() + 1)
            .map_err(|_| McapWriteError::TooMany { what: "channel" })?;
        let rec = ChannelRec {
            id,
            schema_id,
            topic: topic.to_owned(),
            message_encoding: message_encoding.to_owned(),
            metadata: metadata.clone(),
        };
        let mut buf = Vec::new();
        encode_channel(&mut buf, &rec);
        self.send_record(buf, "channel record")?;
        self.channels.push(rec);
        self.channel_counts.push(0);
        self.cur.msg_index.push(Vec::new());
        Ok(id)
    }

    /// Write an Attachment record (with its CRC) to the data section.
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        log_time: u64,
        create_time: u64,
        data: &[u8],
    ) -> Result<(), McapWriteError> {
        let mut buf = Vec::with_capacity(64 + name.len() + media_type.len() + data.len());
        let content_len = 8 + 8 + 4 + name.len() + 4 + media_type.len() + 8 + data.len() + 4;
        buf.put_record_head(op::ATTACHMENT, content_len as u64);
        buf.put_u64(log_time);
        buf.put_u64(create_time);
        buf.put_str(name);
        buf.put_str(media_type);
        buf.put_u64(data.len() as u64);
        buf.extend_from_slice(data);
        let crc = crc32fast::hash(&buf[9..]);
        buf.put_u32(crc);
        let length = buf.len() as u64;
        let seq = self.send_record(buf, "attachment record")?;
        self.attachment_indexes.push(AttachmentIndexRec {
            offset: seq,
            length,
            log_time,
            create_time,
            data_size: data.len() as u64,
            name: name.to_owned(),
            media_type: media_type.to_owned(),
        });
        Ok(())
    }

    /// Write a Metadata record to the data section.
    pub fn write_metadata(
        &mut self,
        name: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<(), McapWriteError> {
        let mut buf = Vec::new();
        let map_len: usize = metadata.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
        buf.put_record_head(op::METADATA, (4 + name.len() + 4 + map_len) as u64);
        buf.put_str(name);
        buf.put_str_map(metadata);
        let length = buf.len() as u64;
        let seq = self.send_record(buf, "metadata record")?;
        self.metadata_indexes.push(MetadataIndexRec {
            offset: seq,
            length,
            name: name.to_owned(),
        });
        Ok(())
    }

    /// Append a Message record to the open chunk; `body` writes the message data straight
    /// into the chunk buffer. If `body` fails, nothing is recorded and its error is returned
    /// inside `Ok(Err(..))`. Closes the chunk when it reaches `chunk_size`.
    #[inline]
    pub fn write_message_with<T, E>(
        &mut self,
        channel_id: u16,
        log_time: u64,
        publish_time: u64,
        body: impl FnOnce(&mut Vec<u8>) -> Result<T, E>,
    ) -> Result<Result<T, E>, McapWriteError> {
        let ch = usize::from(channel_id);
        if ch == 0 || ch >= self.channel_counts.len() {
            return Err(McapWriteError::UnknownChannel { channel_id });
        }
        if self.backend.is_none() {
            return Err(McapWriteError::Finished);
        }
        let records = &mut self.cur.records;
        let start = records.len();
        let seq = self.channel_counts[ch] as u32;
        // Header with a placeholder length, patched once the body is written.
        let mut head = [0u8; MESSAGE_HEADER_LEN];
        head[0] = op::MESSAGE;
        head[9..11].copy_from_slice(&channel_id.to_le_bytes());
        head[11..15].copy_from_slice(&seq.to_le_bytes());
        head[15..23].copy_from_slice(&log_time.to_le_bytes());
        head[23..31].copy_from_slice(&publish_time.to_le_bytes());
        records.extend_from_slice(&head);
        match body(records) {
            Ok(v) => {
                let content_len = (records.len() - start - 9) as u64;
                records[start + 1..start + 9].copy_from_slice(&content_len.to_le_bytes());
                let full = records.len() >= self.chunk_size;
                self.channel_counts[ch] += 1;
                self.cur.msg_index[ch].push((log_time, start as u64));
                self.cur.start_time = self.cur.start_time.min(log_time);
                self.cur.end_time = self.cur.end_time.max(log_time);
                if full {
                    self.flush_chunk()?;
                }
                Ok(Ok(v))
            }
            Err(e) => {
                records.truncate(start);
                Ok(Err(e))
            }
        }
    }

    /// Append a Message record with the given data to the open chunk.
    pub fn write_message(
        &mut self,
        channel_id: u16,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), McapWriteError> {
        self.write_message_with(channel_id, log_time, publish_time, |buf| {
            buf.extend_from_slice(data);
            Ok::<(), std::convert::Infallible>(())
        })
        .map(|_| ())
    }

    fn note_written(summary: &mut McapWriteSummary, job: &ChunkJob) {
        summary.compressed_bytes += job.compressed_len;
        summary.file_bytes = summary.file_bytes.max(job.file_pos);
    }

    /// Close the open chunk (if any): compress and write it with its message indexes, then
    /// flush the file to the OS (inline mode), or hand it to the background worker, which
    /// does the same.
    pub fn flush_chunk(&mut self) -> Result<(), McapWriteError> {
        if self.cur.records.is_empty() {
            return if self.backend.is_some() {
                Ok(())
            } else {
                Err(McapWriteError::Finished)
            };
        }
        let uncompressed = self.cur.records.len() as u64;
        let bounds = self
            .message_bounds
            .get_or_insert((self.cur.start_time, self.cur.end_time));
        bounds.0 = bounds.0.min(self.cur.start_time);
        bounds.1 = bounds.1.max(self.cur.end_time);
        let r = match self.backend.as_mut() {
            None => Err(McapWriteError::Finished),
            Some(Backend::Inline(file)) => {
                let r = file.write_chunk(&mut self.cur);
                Self::note_written(&mut self.summary, &self.cur);
                r
            }
            Some(Backend::Worker {
                jobs,
                recycled,
                spare,
                in_flight,
                in_flight_capacity,
                ..
            }) => (|| {
                // Harvest what the worker has finished, without waiting.
                while let Ok(back) = recycled.try_recv() {
                    let job = back?;
                    *in_flight -= 1;
                    *in_flight_capacity -= job.capacity();
                    Self::note_written(&mut self.summary, &job);
                    spare.push(job);
                }
                let mut next = match spare.pop() {
                    Some(job) => job,
                    None if *in_flight + 1 < MAX_CHUNK_BUFFERS => {
                        ChunkJob::with_capacity(self.chunk_size + 4096, 0)
                    }
                    None => {
                        let job = recycled.recv().map_err(|_| McapWriteError::Finished)??;
                        *in_flight -= 1;
                        *in_flight_capacity -= job.capacity();
                        Self::note_written(&mut self.summary, &job);
                        job
                    }
                };
                next.msg_index
                    .resize_with(self.channel_counts.len(), Vec::new);
                std::mem::swap(&mut self.cur, &mut next);
                *in_flight += 1;
                *in_flight_capacity += next.capacity();
                let tx = jobs.as_ref().ok_or(McapWriteError::Finished)?;
                tx.send(Job::Chunk(next))
                    .map_err(|_| McapWriteError::Finished)
            })(),
        };
        if let Err(e) = r {
            return Err(self.fail(e));
        }
        self.summary.chunk_count += 1;
        self.summary.uncompressed_bytes += uncompressed;
        Ok(())
    }

    /// Capacity of the writer's growable buffers, bytes (for memory-bound checks), in flight
    /// to the background worker included.
    pub fn buffer_capacity(&self) -> usize {
        let file_side = match &self.backend {
            Some(Backend::Inline(file)) => file.compressed.capacity() + file.scratch.capacity(),
            Some(Backend::Worker {
                spare,
                in_flight_capacity,
                worker_capacity,
                ..
            }) => {
                spare.iter().map(ChunkJob::capacity).sum::<usize>()
                    + in_flight_capacity
                    + worker_capacity
            }
            None => 0,
        };
        self.cur.capacity() + file_side
    }

    /// Messages written per channel id so far (index = channel id, index 0 unused).
    pub fn channel_message_counts(&self) -> &[u64] {
        &self.channel_counts
    }

    /// Counters of what has been written so far.
    pub fn summary(&self) -> McapWriteSummary {
        let mut s = self.summary.clone();
        s.message_count = self.channel_counts.iter().sum();
        if let Some(Backend::Inline(file)) = &self.backend {
            s.file_bytes = file.sink.pos;
        }
        s
    }

    /// True once `finish` has run (or a write failed and the writer gave up).
    pub fn is_finished(&self) -> bool {
        self.backend.is_none()
    }

    /// Close the last chunk, wait for the worker (if any), write DataEnd, the summary
    /// section, SummaryOffsets, Footer and magic, flush, and hand back the sink.
    pub fn finish(&mut self) -> Result<(W, McapWriteSummary), McapWriteError> {
        self.flush_chunk()?;
        let mut file = match self.backend.take() {
            None => return Err(McapWriteError::Finished),
            Some(Backend::Inline(file)) => *file,
            Some(Backend::Worker {
                jobs,
                recycled,
                handle,
                ..
            }) => {
                drop(jobs);
                let joined = handle.map(|h| h.join());
                drop(recycled);
                match joined {
                    Some(Ok(Ok(file))) => file,
                    Some(Ok(Err(e))) => return Err(e),
                    _ => return Err(McapWriteError::Finished),
                }
            }
        };
        self.write_summary(&mut file)?;
        let mut summary = self.summary();
        summary.compressed_bytes = file.compressed_bytes;
        summary.chunk_count = file.chunk_indexes.len() as u32;
        summary.file_bytes = file.sink.pos;
        self.summary = summary.clone();
        Ok((file.sink.inner, summary))
    }

    fn write_summary(&mut self, file: &mut FileSide<W>) -> Result<(), McapWriteError> {
        // Resolve record sequence numbers to file offsets.
        let offset_of = |seq: u64| file.record_offsets.get(seq as usize).copied().unwrap_or(0);
        for a in &mut self.attachment_indexes {
            a.offset = offset_of(a.offset);
        }
        for m in &mut self.metadata_indexes {
            m.offset = offset_of(m.offset);
        }
        let sink = &mut file.sink;
        let data_crc = std::mem::replace(&mut sink.crc, crc32fast::Hasher::new()).finalize();
        let mut buf = Vec::with_capacity(
            256 + file.chunk_indexes.len() * 96
                + self
                    .schemas
                    .iter()
                    .map(|s| 64 + s.data.len())
                    .sum::<usize>(),
        );
        buf.put_record_head(op::DATA_END, 4);
        buf.put_u32(data_crc);
        let summary_start = sink.pos + buf.len() as u64;
        let summary_buf_start = buf.len();
        let mut groups: Vec<(u8, u64, u64)> = Vec::new();
        let mut group = |buf: &mut Vec<u8>, opcode: u8, from: usize| {
            if buf.len() > from {
                groups.push((
                    opcode,
                    summary_start + (from - summary_buf_start) as u64,
                    (buf.len() - from) as u64,
                ));
            }
        };
        let from = buf.len();
        for s in &self.schemas {
            encode_schema(&mut buf, s);
        }
        group(&mut buf, op::SCHEMA, from);
        let from = buf.len();
        for c in &self.channels {
            encode_channel(&mut buf, c);
        }
        group(&mut buf, op::CHANNEL, from);
        // Statistics.
        let from = buf.len();
        let counts: Vec<(u16, u64)> = self
            .channel_counts
            .iter()
            .enumerate()
            .skip(1)
            .filter(|(_, n)| **n > 0)
            .map(|(ch, n)| (ch as u16, *n))
            .collect();
        let (t0, t1) = self.message_bounds.unwrap_or((0, 0));
        buf.put_record_head(
            op::STATISTICS,
            (8 + 2 + 4 * 4 + 8 + 8 + 4 + counts.len() * 10) as u64,
        );
        buf.put_u64(counts.iter().map(|c| c.1).sum());
        buf.put_u16(self.schemas.len() as u16);
        buf.put_u32(self.channels.len() as u32);
        buf.put_u32(self.attachment_indexes.len() as u32);
        buf.put_u32(self.metadata_indexes.len() as u32);
        buf.put_u32(file.chunk_indexes.len() as u32);
        buf.put_u64(t0);
        buf.put_u64(t1);
        buf.put_u32((counts.len() * 10) as u32);
        for (ch, n) in &counts {
            buf.put_u16(*ch);
            buf.put_u64(*n);
        }
        group(&mut buf, op::STATISTICS, from);
        let from = buf.len();
        for ci in &file.chunk_indexes {
            const COMPRESSION: &str = "zstd";
            let map_len = ci.message_index_offsets.len() * 10;
            let len = 8 * 4 + 4 + map_len + 8 + 4 + COMPRESSION.len() + 8 + 8;
            buf.put_record_head(op::CHUNK_INDEX, len as u64);
            buf.put_u64(ci.message_start_time);
            buf.put_u64(ci.message_end_time);
            buf.put_u64(ci.chunk_start_offset);
            buf.put_u64(ci.chunk_length);
            buf.put_u32(map_len as u32);
            for (ch, off) in &ci.message_index_offsets {
                buf.put_u16(*ch);
                buf.put_u64(*off);
            }
            buf.put_u64(ci.message_index_length);
            buf.put_str(COMPRESSION);
            buf.put_u64(ci.compressed_size);
            buf.put_u64(ci.uncompressed_size);
        }
        group(&mut buf, op::CHUNK_INDEX, from);
        let from = buf.len();
        for ai in &self.attachment_indexes {
            let len = 8 * 5 + 4 + ai.name.len() + 4 + ai.media_type.len();
            buf.put_record_head(op::ATTACHMENT_INDEX, len as u64);
            buf.put_u64(ai.offset);
            buf.put_u64(ai.length);
            buf.put_u64(ai.log_time);
            buf.put_u64(ai.create_time);
            buf.put_u64(ai.data_size);
            buf.put_str(&ai.name);
            buf.put_str(&ai.media_type);
        }
        group(&mut buf, op::ATTACHMENT_INDEX, from);
        let from = buf.len();
        for mi in &self.metadata_indexes {
            buf.put_record_head(op::METADATA_INDEX, (8 + 8 + 4 + mi.name.len()) as u64);
            buf.put_u64(mi.offset);
            buf.put_u64(mi.length);
            buf.put_str(&mi.name);
        }
        group(&mut buf, op::METADATA_INDEX, from);
        let summary_offset_start = summary_start + (buf.len() - summary_buf_start) as u64;
        for (opcode, start, length) in &groups {
            buf.put_record_head(op::SUMMARY_OFFSET, 17);
            buf.put_u8(*opcode);
            buf.put_u64(*start);
            buf.put_u64(*length);
        }
        let any_summary = buf.len() > summary_buf_start;
        buf.put_record_head(op::FOOTER, 20);
        buf.put_u64(if any_summary { summary_start } else { 0 });
        buf.put_u64(if any_summary { summary_offset_start } else { 0 });
        // Summary CRC: from summary start through the footer's summary_offset_start field.
        let summary_crc = crc32fast::hash(&buf[summary_buf_start..]);
        buf.put_u32(summary_crc);
        buf.extend_from_slice(MAGIC);
        sink.write_all(&buf, "summary section and footer")?;
        sink.inner.flush().map_err(io_err("final flush"))?;
        Ok(())
    }
}

impl<W: Write + Send + 'static> McapWriter<W> {
    /// Like [`McapWriter::new`], but chunks are compressed and written by one background
    /// thread (the caller's thread only encodes messages). At most two closed chunks are in
    /// flight (bounded memory; the caller waits when the worker falls behind), in order, so
    /// the file is byte-identical to the inline writer's.
    pub fn with_background_compression(
        out: W,
        library: &str,
        chunk_size: usize,
        zstd_level: i32,
    ) -> Result<Self, McapWriteError> {
        let (mut w, mut file) = Self::start(out, library, chunk_size, zstd_level)?;
        let worker_capacity = file.compressed.capacity() + file.scratch.capacity();
        let (jobs_tx, jobs_rx) = std::sync::mpsc::sync_channel::<Job>(8);
        let (back_tx, back_rx) = std::sync::mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("mcap-chunk-writer".to_owned())
            .spawn(move || {
                for job in jobs_rx {
                    let r = match job {
                        Job::Record { bytes, what } => file.write_record(&bytes, what),
                        Job::Chunk(mut c) => match file.write_chunk(&mut c) {
                            Ok(()) => {
                                // The caller may be gone (dropped mid-way): not an error.
                                let _ = back_tx.send(Ok(c));
                                Ok(())
                            }
                            Err(e) => Err(e),
                        },
                    };
                    if let Err(e) = r {
                        let _ = back_tx.send(Err(dup(&e)));
                        return Err(e);
                    }
                }
                Ok(file)
            })
            .map_err(io_err("spawning the chunk writer thread"))?;
        w.backend = Some(Backend::Worker {
            jobs: Some(jobs_tx),
            recycled: back_rx,
            handle: Some(handle),
            spare: Vec::new(),
            in_flight: 0,
            in_flight_capacity: 0,
            worker_capacity,
        });
        Ok(w)
    }
}

impl<W: Write> Drop for McapWriter<W> {
    /// Best effort: a writer dropped without `finish` still finalizes the file.
    fn drop(&mut self) {
        if self.backend.is_some() {
            let _ = self.finish();
        }
    }
}

fn encode_schema(buf: &mut Vec<u8>, s: &SchemaRec) {
    let len = 2 + 4 + s.name.len() + 4 + s.encoding.len() + 4 + s.data.len();
    buf.put_record_head(op::SCHEMA, len as u64);
    buf.put_u16(s.id);
    buf.put_str(&s.name);
    buf.put_str(&s.encoding);
    buf.put_bytes32(&s.data);
}

fn encode_channel(buf: &mut Vec<u8>, c: &ChannelRec) {
    let map_len: usize = c.metadata.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
    let len = 2 + 2 + 4 + c.topic.len() + 4 + c.message_encoding.len() + 4 + map_len;
    buf.put_record_head(op::CHANNEL, len as u64);
    buf.put_u16(c.id);
    buf.put_u16(c.schema_id);
    buf.put_str(&c.topic);
    buf.put_str(&c.message_encoding);
    buf.put_str_map(&c.metadata);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_file(chunk_size: usize, n: u64) -> Vec<u8> {
        let mut w = McapWriter::new(Vec::new(), "test", chunk_size, 1).unwrap();
        let s = w.add_schema("s", "jsonschema", b"{}").unwrap();
        let a = w.add_channel(s, "/a", "json", &BTreeMap::new()).unwrap();
        let b = w.add_channel(0, "/b", "json", &BTreeMap::new()).unwrap();
        w.attach("f.txt", "text/plain", 0, 0, b"hello").unwrap();
        let mut md = BTreeMap::new();
        md.insert("k".to_owned(), "v".to_owned());
        w.write_metadata("m", &md).unwrap();
        for i in 0..n {
            let ch = if i % 3 == 0 { b } else { a };
            w.write_message(
                ch,
                1000 + i * 10,
                1000 + i * 10,
                format!("{{\"i\":{i}}}").as_bytes(),
            )
            .unwrap();
        }
        w.finish().unwrap().0
    }

    #[test]
    fn mcap_crate_reads_every_message_in_order_with_summary_and_crcs() {
        let bytes = sample_file(2048, 1000);
        let msgs: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .collect::<Result<Vec<_>, _>>()
            .unwrap();
        assert_eq!(msgs.len(), 1000);
        for (i, m) in msgs.iter().enumerate() {
            assert_eq!(m.log_time, 1000 + i as u64 * 10);
            assert_eq!(m.data.as_ref(), format!("{{\"i\":{i}}}").as_bytes());
            assert_eq!(m.channel.topic, if i % 3 == 0 { "/b" } else { "/a" });
        }
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let stats = summary.stats.clone().unwrap();
        assert_eq!(stats.message_count, 1000);
        assert_eq!(stats.channel_message_counts[&1], 666);
        assert_eq!(stats.channel_message_counts[&2], 334);
        assert!(
            stats.chunk_count > 1,
            "small chunk size must give several chunks"
        );
        assert_eq!(summary.chunk_indexes.len() as u32, stats.chunk_count);
        assert_eq!(summary.attachment_indexes.len(), 1);
        assert_eq!(summary.metadata_indexes.len(), 1);
        // Indexed reads through the chunk indexes and message indexes.
        let mut n = 0;
        for ci in &summary.chunk_indexes {
            let idx = summary.read_message_indexes(&bytes, ci).unwrap();
            for (ch, entries) in &idx {
                for e in entries {
                    let m = summary.seek_message(&bytes, ci, e).unwrap();
                    assert_eq!(m.channel.id, ch.id);
                    assert_eq!(m.log_time, e.log_time);
                    n += 1;
                }
            }
        }
        assert_eq!(n, 1000);
        let att = mcap::read::attachment(&bytes, &summary.attachment_indexes[0]).unwrap();
        assert_eq!(att.data.as_ref(), b"hello");
        let md = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
        assert_eq!(md.metadata["k"], "v");
    }

    #[test]
    fn mcap_crate_sans_io_reader_validates_chunk_data_and_summary_crcs() {
        use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let bytes = sample_file(4096, 500);
        let opts = LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true);
        let mut reader = LinearReader::new_with_options(opts);
        let mut pos = 0;
        let mut messages = 0;
        while let Some(event) = reader.next_event() {
            match event.expect("every CRC must validate") {
                LinearReadEvent::ReadRequest(n) => {
                    let k = n.min(bytes.len() - pos);
                    reader.insert(k).copy_from_slice(&bytes[pos..pos + k]);
                    reader.notify_read(k);
                    pos += k;
                }
                LinearReadEvent::Record { opcode, .. } => {
                    if opcode == op::MESSAGE {
                        messages += 1;
                    }
                }
            }
        }
        assert_eq!(messages, 500);
        let strict: Vec<_> = mcap::MessageStream::new_with_options(
            &bytes,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
        assert_eq!(strict.len(), 500);
    }

    #[test]
    fn failed_body_leaves_no_message_behind() {
        let mut w = McapWriter::new(Vec::new(), "test", 1 << 20, 1).unwrap();
        let a = w.add_channel(0, "/a", "json", &BTreeMap::new()).unwrap();
        let r = w
            .write_message_with(a, 5, 5, |buf| {
                buf.extend_from_slice(b"partial");
                Err::<(), _>("bad")
            })
            .unwrap();
        assert_eq!(r, Err("bad"));
        w.write_message(a, 6, 6, b"ok").unwrap();
        let bytes = w.finish().unwrap().0;
        let msgs: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .collect::<Result<Vec<_>, _>>()
            .unwrap();
        assert_eq!(msgs.len(), 1);
        assert_eq!(msgs[0].data.as_ref(), b"ok");
    }

    #[test]
    fn background_compression_writes_the_same_bytes_as_inline() {
        let build = |background: bool| {
            let mut w = if background {
                McapWriter::with_background_compression(Vec::new(), "test", 2048, -3).unwrap()
            } else {
                McapWriter::new(Vec::new(), "test", 2048, -3).unwrap()
            };
            let a = w.add_channel(0, "/a", "json", &BTreeMap::new()).unwrap();
            w.write_metadata("m", &BTreeMap::new()).unwrap();
            for i in 0..3000u64 {
                if i == 1500 {
                    // A channel added mid-stream, while chunks are in flight.
                    w.add_channel(0, "/late", "json", &BTreeMap::new()).unwrap();
                }
                let ch = if i > 1500 && i % 2 == 0 { 2 } else { a };
                w.write_message(ch, i, i, format!("{{\"i\":{i}}}").as_bytes())
                    .unwrap();
                assert!(
                    w.buffer_capacity()
                        < 4 * (2048 + 4096) + 2 * zstd::compress_bound(6144) + 65536
                );
            }
            let (bytes, summary) = w.finish().unwrap();
            assert_eq!(summary.file_bytes, bytes.len() as u64);
            assert_eq!(summary.message_count, 3000);
            bytes
        };
        let inline = build(false);
        let background = build(true);
        assert!(
            inline == background,
            "background output differs from inline"
        );
        let n = mcap::MessageStream::new(&background)
            .unwrap()
            .collect::<Result<Vec<_>, _>>()
            .unwrap()
            .len();
        assert_eq!(n, 3000);
        let md = mcap::Summary::read(&background).unwrap().unwrap();
        assert_eq!(
            mcap::read::metadata(&background, &md.metadata_indexes[0])
                .unwrap()
                .name,
            "m"
        );
    }

    #[test]
    fn message_on_unknown_channel_is_refused() {
        let mut w = McapWriter::new(Vec::new(), "test", 1 << 20, 1).unwrap();
        assert!(matches!(
            w.write_message(3, 0, 0, b"x"),
            Err(McapWriteError::UnknownChannel { channel_id: 3 })
        ));
    }

    #[test]
    fn empty_file_is_valid_mcap() {
        let mut w = McapWriter::new(Vec::new(), "test", 1 << 20, 1).unwrap();
        let bytes = w.finish().unwrap().0;
        assert_eq!(mcap::MessageStream::new(&bytes).unwrap().count(), 0);
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.stats.unwrap().message_count, 0);
    }
}
