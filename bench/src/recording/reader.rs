//! Reading a session back: a streaming frame reader that survives crashed files, and a
//! session reader that adds metadata, attachments and statistics.
//!
//! The streaming reader reads each record whole before using it; a chunk is decompressed
//! and its CRC checked before any of its frames is delivered. So a file cut anywhere yields
//! exactly the frames of the complete chunks before the cut, then one
//! [`RecordError::Truncated`].

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use tankbench_dbc::TimedFrame;

use super::mcap_writer::{MAGIC, op};
use super::{RAW_TOPIC, RecordError, raw_json};

/// Largest record the reader accepts (a guard against corrupt lengths), bytes. A record's
/// length is also checked against what the file holds before anything is allocated.
const MAX_RECORD_LEN: u64 = 1 << 30;

/// Largest uncompressed chunk accepted, bytes (tankbench writes 1 MiB chunks; other writers
/// use a few MiB). The chunk is held whole while its frames are delivered.
pub const MAX_CHUNK_LEN: u64 = 256 << 20;

/// Up to this size a chunk is decompressed into a buffer reserved from its header's claim;
/// above it the buffer grows with the bytes that really come out, so a header that lies
/// (a small record claiming 256 MiB) costs what its data decompress to, not what it claims.
const RESERVE_CHUNK_LEN: u64 = 16 << 20;

/// Largest summary section read, bytes (a 10-hour recording's is about 100 kB). A larger one
/// is treated as damaged: the data section is read instead.
const MAX_SUMMARY_LEN: u64 = 64 << 20;

/// An attachment of a recording (e.g. `tank.dbc`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Attachment {
    /// Attachment name.
    pub name: String,
    /// Media type, e.g. `text/x-dbc`.
    pub media_type: String,
    /// Log time, ns.
    pub log_time: u64,
    /// Creation time, ns.
    pub create_time: u64,
    /// Content.
    pub data: Vec<u8>,
}

/// The Statistics record of a finished recording, with channel ids resolved to topics.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SessionStatistics {
    /// Messages, all channels.
    pub message_count: u64,
    /// Chunks.
    pub chunk_count: u32,
    /// Earliest log time, ns.
    pub message_start_ns: u64,
    /// Latest log time, ns.
    pub message_end_ns: u64,
    /// Messages per topic.
    pub per_topic: BTreeMap<String, u64>,
}

/// Little-endian field parser over one record's content.
struct Fields<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Fields { buf, at: 0 }
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                format!(
                    "field of {n} bytes at {} overruns the record ({} bytes)",
                    self.at,
                    self.buf.len()
                )
            })?;
        let s = &self.buf[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, String> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, String> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
    fn string(&mut self) -> Result<String, String> {
        let n = self.u32()? as usize;
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| "string field is not UTF-8".to_owned())
    }
    fn str_map(&mut self) -> Result<BTreeMap<String, String>, String> {
        let n = self.u32()? as usize;
        let mut inner = Fields::new(self.take(n)?);
        let mut map = BTreeMap::new();
        while inner.at < inner.buf.len() {
            let k = inner.string()?;
            let v = inner.string()?;
            map.insert(k, v);
        }
        Ok(map)
    }
    fn rest(&mut self) -> &'a [u8] {
        let s = &self.buf[self.at..];
        self.at = self.buf.len();
        s
    }
}

/// Sequential record reader over a file.
struct RecordCursor {
    file: BufReader<File>,
    pos: u64,
    /// The file's length when last looked at (it grows while a recorder writes it).
    len: u64,
    path: PathBuf,
}

/// Opens a recording for reading; a directory, FIFO or device is refused before it is opened
/// (opening a FIFO would block until a writer comes).
fn open_regular(path: &Path) -> Result<(File, u64), RecordError> {
    let rerr = |source| RecordError::Read {
        path: path.to_owned(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(rerr)?;
    if !meta.is_file() {
        return Err(RecordError::NotAFile {
            path: path.to_owned(),
        });
    }
    let file = File::open(path).map_err(rerr)?;
    let len = file.metadata().map_err(rerr)?.len();
    Ok((file, len))
}

impl RecordCursor {
    fn open(path: &Path) -> Result<Self, RecordError> {
        let (file, len) = open_regular(path)?;
        let mut c = RecordCursor {
            file: BufReader::with_capacity(256 * 1024, file),
            pos: 0,
            len,
            path: path.to_owned(),
        };
        let mut magic = [0u8; 8];
        let n = c.read_full(&mut magic)?;
        if n < 8 && MAGIC.starts_with(&magic[..n]) {
            return Err(RecordError::Truncated {
                path: path.to_owned(),
                offset: 0,
            });
        }
        if &magic != MAGIC {
            return Err(RecordError::NotMcap {
                path: path.to_owned(),
            });
        }
        c.pos = 8;
        Ok(c)
    }

    /// Read until `buf` is full or EOF; returns the bytes read.
    fn read_full(&mut self, buf: &mut [u8]) -> Result<usize, RecordError> {
        let mut n = 0;
        while n < buf.len() {
            match self.file.read(&mut buf[n..]) {
                Ok(0) => break,
                Ok(k) => n += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(RecordError::Read {
                        path: self.path.clone(),
                        source,
                    });
                }
            }
        }
        Ok(n)
    }

    /// The next record: `(opcode, file offset)` with its content in `body`; `None` at a clean
    /// end of file (between records).
    fn next_record(&mut self, body: &mut Vec<u8>) -> Result<Option<(u8, u64)>, RecordError> {
        let offset = self.pos;
        let mut head = [0u8; 9];
        let n = self.read_full(&mut head)?;
        if n == 0 {
            return Ok(None);
        }
        if n < 9 {
            return Err(RecordError::Truncated {
                path: self.path.clone(),
                offset,
            });
        }
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&head[1..9]);
        let len = u64::from_le_bytes(len_bytes);
        if len > MAX_RECORD_LEN {
            return Err(RecordError::Corrupt {
                path: self.path.clone(),
                record: "any",
                offset,
                reason: format!(
                    "record length {len} exceeds the 1 GiB limit (opcode 0x{:02X})",
                    head[0]
                ),
            });
        }
        // The record must fit in what the file holds: a corrupt or cut length is found here,
        // before its buffer is allocated.
        let mut holds = self.len.saturating_sub(offset + 9);
        if len > holds {
            if let Ok(m) = self.file.get_ref().metadata() {
                self.len = m.len();
                holds = self.len.saturating_sub(offset + 9);
            }
            if len > holds {
                return Err(RecordError::Truncated {
                    path: self.path.clone(),
                    offset,
                });
            }
        }
        body.clear();
        body.resize(len as usize, 0);
        let got = self.read_full(body)?;
        if got < body.len() {
            return Err(RecordError::Truncated {
                path: self.path.clone(),
                offset,
            });
        }
        self.pos += 9 + len;
        Ok(Some((head[0], offset)))
    }
}

fn corrupt(path: &Path, record: &'static str, offset: u64, reason: String) -> RecordError {
    RecordError::Corrupt {
        path: path.to_owned(),
        record,
        offset,
        reason,
    }
}

fn parse_attachment(path: &Path, offset: u64, body: &[u8]) -> Result<Attachment, RecordError> {
    let err = |r| corrupt(path, "attachment", offset, r);
    let mut f = Fields::new(body);
    let log_time = f.u64().map_err(err)?;
    let create_time = f.u64().map_err(err)?;
    let name = f.string().map_err(err)?;
    let media_type = f.string().map_err(err)?;
    let n = f.u64().map_err(err)?;
    let data = f.take(n as usize).map_err(err)?.to_vec();
    let crc_at = f.at;
    let crc = f.u32().map_err(err)?;
    if crc != 0 && crc != crc32fast::hash(&body[..crc_at]) {
        return Err(err(format!("attachment {name:?}: CRC mismatch")));
    }
    Ok(Attachment {
        name,
        media_type,
        log_time,
        create_time,
        data,
    })
}

fn parse_metadata(
    path: &Path,
    offset: u64,
    body: &[u8],
) -> Result<(String, BTreeMap<String, String>), RecordError> {
    let err = |r| corrupt(path, "metadata", offset, r);
    let mut f = Fields::new(body);
    let name = f.string().map_err(err)?;
    let map = f.str_map().map_err(err)?;
    Ok((name, map))
}

/// `(id, topic, message_encoding)` of a Channel record.
fn parse_channel(
    path: &Path,
    offset: u64,
    body: &[u8],
) -> Result<(u16, String, String), RecordError> {
    let err = |r| corrupt(path, "channel", offset, r);
    let mut f = Fields::new(body);
    let id = f.u16().map_err(err)?;
    let _schema = f.u16().map_err(err)?;
    let topic = f.string().map_err(err)?;
    let encoding = f.string().map_err(err)?;
    Ok((id, topic, encoding))
}

/// Frames of `/can/raw` in file order, streamed from disk; see the module docs for the
/// behaviour on a truncated file. Also collects the metadata and attachment records it
/// passes.
pub struct FrameStream {
    cursor: Option<RecordCursor>,
    path: PathBuf,
    /// An error to yield next (e.g. opening failed).
    pending: Option<RecordError>,
    raw_channels: Vec<u16>,
    body: Vec<u8>,
    chunk: Vec<u8>,
    chunk_pos: usize,
    chunk_offset: u64,
    decompressor: Option<zstd::bulk::Decompressor<'static>>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    attachments: Vec<Attachment>,
    complete: bool,
    /// Stop at the first chunk (prelude scan for metadata/attachments).
    prelude_only: bool,
    /// The file's length at open.
    file_len: u64,
}

impl FrameStream {
    fn open(path: &Path, prelude_only: bool) -> FrameStream {
        let (cursor, pending) = match RecordCursor::open(path) {
            Ok(c) => (Some(c), None),
            Err(e) => (None, Some(e)),
        };
        FrameStream {
            file_len: cursor.as_ref().map_or(0, |c| c.len),
            cursor,
            path: path.to_owned(),
            pending,
            raw_channels: Vec::new(),
            body: Vec::new(),
            chunk: Vec::new(),
            chunk_pos: 0,
            chunk_offset: 0,
            decompressor: None,
            metadata: Vec::new(),
            attachments: Vec::new(),
            complete: false,
            prelude_only,
        }
    }

    /// Bytes of the file passed so far and the file's length (for a progress bar).
    pub fn progress(&self) -> (u64, u64) {
        match &self.cursor {
            Some(c) => (c.pos, c.len),
            None => (self.file_len, self.file_len),
        }
    }

    /// True once the data section's end (DataEnd record) was reached: the file was finished.
    pub fn is_complete(&self) -> bool {
        self.complete
    }

    /// Metadata records passed so far, in file order.
    pub fn metadata(&self) -> &[(String, BTreeMap<String, String>)] {
        &self.metadata
    }

    /// Attachments passed so far, in file order.
    pub fn attachments(&self) -> &[Attachment] {
        &self.attachments
    }

    fn on_channel(&mut self, offset: u64, body: &[u8]) -> Result<(), RecordError> {
        let (id, topic, encoding) = parse_channel(&self.path, offset, body)?;
        if topic == RAW_TOPIC && encoding == "json" && !self.raw_channels.contains(&id) {
            self.raw_channels.push(id);
        }
        Ok(())
    }

    /// A Message record's content: the frame if it is on `/can/raw`.
    fn on_message(&self, offset: u64, body: &[u8]) -> Result<Option<TimedFrame>, RecordError> {
        let err = |r| corrupt(&self.path, "message", offset, r);
        let mut f = Fields::new(body);
        let channel = f.u16().map_err(err)?;
        if !self.raw_channels.contains(&channel) {
            return Ok(None);
        }
        let _seq = f.u32().map_err(err)?;
        let log_time = f.u64().map_err(err)?;
        let _publish = f.u64().map_err(err)?;
        let frame = raw_json::parse_raw_json(f.rest()).map_err(|e| err(e.to_string()))?;
        Ok(Some(TimedFrame {
            t_ns: log_time,
            frame,
        }))
    }

    fn load_chunk(&mut self, offset: u64) -> Result<(), RecordError> {
        let body = std::mem::take(&mut self.body);
        let r = self.load_chunk_from(offset, &body);
        self.body = body;
        r
    }

    fn load_chunk_from(&mut self, offset: u64, body: &[u8]) -> Result<(), RecordError> {
        let path = self.path.clone();
        let err = |r| corrupt(&path, "chunk", offset, r);
        let mut f = Fields::new(body);
        let _start = f.u64().map_err(err)?;
        let _end = f.u64().map_err(err)?;
        let uncompressed_size = f.u64().map_err(err)?;
        let crc = f.u32().map_err(err)?;
        let compression = f.string().map_err(err)?;
        let n = f.u64().map_err(err)?;
        let records = f
            .take(usize::try_from(n).unwrap_or(usize::MAX))
            .map_err(err)?;
        if uncompressed_size > MAX_CHUNK_LEN {
            return Err(err(format!(
                "uncompressed size {uncompressed_size} exceeds the {} MiB limit of a chunk",
                MAX_CHUNK_LEN >> 20
            )));
        }
        self.chunk.clear();
        match compression.as_str() {
            "" => self.chunk.extend_from_slice(records),
            "zstd" => {
                if self.decompressor.is_none() {
                    self.decompressor = Some(
                        zstd::bulk::Decompressor::new()
                            .map_err(|e| err(format!("zstd init: {e}")))?,
                    );
                }
                if uncompressed_size <= RESERVE_CHUNK_LEN {
                    let d = self
                        .decompressor
                        .as_mut()
                        .ok_or_else(|| err("zstd init".to_owned()))?;
                    self.chunk.reserve(uncompressed_size as usize);
                    d.decompress_to_buffer(records, &mut self.chunk)
                        .map_err(|e| err(format!("zstd: {e}")))?;
                } else {
                    // Grow with the real output, one byte past the claim to catch a lie.
                    let dec = zstd::stream::read::Decoder::with_buffer(records)
                        .map_err(|e| err(format!("zstd init: {e}")))?;
                    dec.take(uncompressed_size + 1)
                        .read_to_end(&mut self.chunk)
                        .map_err(|e| err(format!("zstd: {e}")))?;
                }
            }
            other => return Err(err(format!("unsupported compression {other:?}"))),
        }
        if self.chunk.len() as u64 != uncompressed_size {
            return Err(err(format!(
                "decompressed to {} bytes, header says {uncompressed_size}",
                self.chunk.len()
            )));
        }
        if crc != 0 && crc32fast::hash(&self.chunk) != crc {
            return Err(err("uncompressed CRC mismatch".to_owned()));
        }
        self.chunk_pos = 0;
        self.chunk_offset = offset;
        Ok(())
    }

    /// Next record inside the loaded chunk: handles channels, returns raw frames.
    fn next_in_chunk(&mut self) -> Result<Option<TimedFrame>, RecordError> {
        while self.chunk_pos < self.chunk.len() {
            let at = self.chunk_pos;
            let rest = &self.chunk[at..];
            if rest.len() < 9 {
                return Err(corrupt(
                    &self.path,
                    "chunk",
                    self.chunk_offset,
                    format!("record header cut at chunk byte {at}"),
                ));
            }
            let opcode = rest[0];
            let mut lb = [0u8; 8];
            lb.copy_from_slice(&rest[1..9]);
            let len = u64::from_le_bytes(lb);
            let end = 9usize.saturating_add(usize::try_from(len).unwrap_or(usize::MAX));
            if end > rest.len() {
                return Err(corrupt(
                    &self.path,
                    "chunk",
                    self.chunk_offset,
                    format!("record at chunk byte {at} overruns the chunk"),
                ));
            }
            self.chunk_pos = at + end;
            let content = &self.chunk[at + 9..at + end];
            match opcode {
                op::MESSAGE => {
                    if let Some(tf) = self.on_message(self.chunk_offset, content)? {
                        return Ok(Some(tf));
                    }
                }
                op::CHANNEL => {
                    let content = content.to_vec();
                    self.on_channel(self.chunk_offset, &content)?;
                }
                _ => {}
            }
        }
        Ok(None)
    }

    fn advance(&mut self) -> Result<Option<TimedFrame>, RecordError> {
        loop {
            if let Some(tf) = self.next_in_chunk()? {
                return Ok(Some(tf));
            }
            let Some(cursor) = self.cursor.as_mut() else {
                return Ok(None);
            };
            let Some((opcode, offset)) = cursor.next_record(&mut self.body)? else {
                // End of file without DataEnd: the recorder never finished.
                let offset = cursor.pos;
                self.cursor = None;
                if self.prelude_only {
                    return Ok(None);
                }
                return Err(RecordError::Truncated {
                    path: self.path.clone(),
                    offset,
                });
            };
            match opcode {
                op::CHUNK => {
                    if self.prelude_only {
                        self.cursor = None;
                        return Ok(None);
                    }
                    self.load_chunk(offset)?;
                }
                op::MESSAGE => {
                    if self.prelude_only {
                        self.cursor = None;
                        return Ok(None);
                    }
                    if let Some(tf) = self.on_message(offset, &self.body)? {
                        return Ok(Some(tf));
                    }
                }
                op::CHANNEL => {
                    let body = std::mem::take(&mut self.body);
                    let r = self.on_channel(offset, &body);
                    self.body = body;
                    r?;
                }
                op::METADATA => {
                    let m = parse_metadata(&self.path, offset, &self.body)?;
                    self.metadata.push(m);
                }
                op::ATTACHMENT => {
                    let a = parse_attachment(&self.path, offset, &self.body)?;
                    self.attachments.push(a);
                }
                op::DATA_END | op::FOOTER => {
                    self.complete = true;
                    self.cursor = None;
                    return Ok(None);
                }
                _ => {}
            }
        }
    }
}

impl Iterator for FrameStream {
    type Item = Result<TimedFrame, RecordError>;

    fn next(&mut self) -> Option<Self::Item> {
        if let Some(e) = self.pending.take() {
            return Some(Err(e));
        }
        match self.advance() {
            Ok(Some(tf)) => Some(Ok(tf)),
            Ok(None) => None,
            Err(e) => {
                // One error, then the stream ends.
                self.cursor = None;
                self.chunk.clear();
                self.chunk_pos = 0;
                Some(Err(e))
            }
        }
    }
}

/// Stream the `/can/raw` frames of a recording in file order, from disk, in constant memory.
///
/// Works on a crashed recording: yields the frames of every complete chunk, then one
/// `Err(RecordError::Truncated)` (also when the file just lacks its summary). An opening
/// error is the first item.
pub fn read_frames_streaming(path: &Path) -> FrameStream {
    FrameStream::open(path, false)
}

/// A recording opened for reading: metadata, attachments, statistics, and its frames.
#[derive(Debug)]
pub struct SessionReader {
    path: PathBuf,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    attachments: Vec<Attachment>,
    statistics: Option<SessionStatistics>,
    summary_damage: Option<String>,
}

impl SessionReader {
    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Metadata records in file order (e.g. `tankbench`, `scenario`).
    pub fn metadata(&self) -> &[(String, BTreeMap<String, String>)] {
        &self.metadata
    }

    /// The first metadata record named `name`.
    pub fn metadata_record(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, m)| m)
    }

    /// Attachments in file order (e.g. `tank.dbc`).
    pub fn attachments(&self) -> &[Attachment] {
        &self.attachments
    }

    /// The summary's statistics; `None` when the file has no summary (crashed recording).
    pub fn statistics(&self) -> Option<&SessionStatistics> {
        self.statistics.as_ref()
    }

    /// True when the file was finished (has its summary section and footer).
    pub fn has_summary(&self) -> bool {
        self.statistics.is_some()
    }

    /// Why the summary section was not used although the file has a footer (e.g. its CRC
    /// does not match): the metadata and attachments then come from the data section,
    /// whose chunks carry their own CRCs.
    pub fn summary_damage(&self) -> Option<&str> {
        self.summary_damage.as_deref()
    }

    /// Stream the `/can/raw` frames (see [`read_frames_streaming`]).
    pub fn frames(&self) -> FrameStream {
        read_frames_streaming(&self.path)
    }
}

/// Read the summary section through the footer; `Ok(None)` when there is no valid footer.
fn read_summary(path: &Path) -> Result<Option<SessionReader>, RecordError> {
    let rerr = |source| RecordError::Read {
        path: path.to_owned(),
        source,
    };
    let (mut file, len) = open_regular(path)?;
    const FOOTER_LEN: u64 = 9 + 20 + 8;
    if len < 8 + FOOTER_LEN {
        return Ok(None);
    }
    let mut tail = [0u8; FOOTER_LEN as usize];
    file.seek(SeekFrom::Start(len - FOOTER_LEN)).map_err(rerr)?;
    file.read_exact(&mut tail).map_err(rerr)?;
    if &tail[29..] != MAGIC || tail[0] != op::FOOTER {
        return Ok(None);
    }
    let mut f = Fields::new(&tail[9..29]);
    let footer_at = len - FOOTER_LEN;
    let err = |r| corrupt(path, "footer", footer_at, r);
    let summary_start = f.u64().map_err(err)?;
    let _summary_offset_start = f.u64().map_err(err)?;
    let summary_crc = f.u32().map_err(err)?;
    if summary_start == 0 || summary_start > footer_at {
        return Err(err(format!(
            "summary start {summary_start} is not before the footer"
        )));
    }
    if footer_at - summary_start > MAX_SUMMARY_LEN {
        return Err(err(format!(
            "a summary section of {} bytes (at most {MAX_SUMMARY_LEN} read)",
            footer_at - summary_start
        )));
    }
    let mut summary = vec![0u8; (footer_at - summary_start) as usize];
    file.seek(SeekFrom::Start(summary_start)).map_err(rerr)?;
    file.read_exact(&mut summary).map_err(rerr)?;
    if summary_crc != 0 {
        let mut h = crc32fast::Hasher::new();
        h.update(&summary);
        h.update(&tail[..9 + 16]);
        if h.finalize() != summary_crc {
            return Err(err("summary CRC mismatch".to_owned()));
        }
    }
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    // Statistics with per-channel counts, channel ids resolved to topics at the end.
    let mut stats_counts: Option<(SessionStatistics, Vec<(u16, u64)>)> = None;
    let mut attachment_at: Vec<(u64, u64)> = Vec::new();
    let mut metadata_at: Vec<(u64, u64)> = Vec::new();
    let mut at = 0usize;
    while at < summary.len() {
        let rec_offset = summary_start + at as u64;
        let serr = |r| corrupt(path, "summary", rec_offset, r);
        let mut h = Fields::new(&summary[at..]);
        let opcode = h.u8().map_err(serr)?;
        let n = h.u64().map_err(serr)?;
        let content = h
            .take(usize::try_from(n).unwrap_or(usize::MAX))
            .map_err(serr)?;
        at += 9 + content.len();
        let mut f = Fields::new(content);
        match opcode {
            op::CHANNEL => {
                let (id, topic, _) = parse_channel(path, rec_offset, content)?;
                topics.insert(id, topic);
            }
            op::STATISTICS => {
                let message_count = f.u64().map_err(serr)?;
                let _schemas = f.u16().map_err(serr)?;
                let _channels = f.u32().map_err(serr)?;
                let _attachments = f.u32().map_err(serr)?;
                let _metadata = f.u32().map_err(serr)?;
                let chunk_count = f.u32().map_err(serr)?;
                let t0 = f.u64().map_err(serr)?;
                let t1 = f.u64().map_err(serr)?;
                let map_len = f.u32().map_err(serr)? as usize;
                let mut m = Fields::new(f.take(map_len).map_err(serr)?);
                let mut counts = Vec::new();
                while m.at < m.buf.len() {
                    counts.push((m.u16().map_err(serr)?, m.u64().map_err(serr)?));
                }
                let stats = SessionStatistics {
                    message_count,
                    chunk_count,
                    message_start_ns: t0,
                    message_end_ns: t1,
                    per_topic: BTreeMap::new(),
                };
                stats_counts = Some((stats, counts));
            }
            op::ATTACHMENT_INDEX => {
                attachment_at.push((f.u64().map_err(serr)?, f.u64().map_err(serr)?));
            }
            op::METADATA_INDEX => {
                metadata_at.push((f.u64().map_err(serr)?, f.u64().map_err(serr)?));
            }
            _ => {}
        }
    }
    let mut read_record = |offset: u64, length: u64, want: u8, what: &'static str| {
        if length < 9 || offset.saturating_add(length) > summary_start {
            return Err(corrupt(
                path,
                what,
                offset,
                format!("index points outside the data section (length {length})"),
            ));
        }
        let mut buf = vec![0u8; length as usize];
        file.seek(SeekFrom::Start(offset)).map_err(rerr)?;
        file.read_exact(&mut buf).map_err(rerr)?;
        if buf[0] != want {
            return Err(corrupt(
                path,
                what,
                offset,
                format!("index points at opcode 0x{:02X}", buf[0]),
            ));
        }
        buf.drain(..9);
        Ok(buf)
    };
    let mut attachments = Vec::new();
    for (offset, length) in attachment_at {
        let body = read_record(offset, length, op::ATTACHMENT, "attachment")?;
        attachments.push(parse_attachment(path, offset, &body)?);
    }
    let mut metadata = Vec::new();
    for (offset, length) in metadata_at {
        let body = read_record(offset, length, op::METADATA, "metadata")?;
        metadata.push(parse_metadata(path, offset, &body)?);
    }
    let statistics = stats_counts.map(|(mut stats, counts)| {
        for (ch, n) in counts {
            let topic = topics
                .get(&ch)
                .cloned()
                .unwrap_or_else(|| format!("channel {ch}"));
            *stats.per_topic.entry(topic).or_insert(0) += n;
        }
        stats
    });
    Ok(Some(SessionReader {
        path: path.to_owned(),
        metadata,
        attachments,
        statistics,
        summary_damage: None,
    }))
}

/// Open a recording: metadata, attachments and statistics from the summary section when
/// the file was finished; from the records before the first chunk when it was not (a
/// crashed recording; statistics are then `None`). A finished file whose summary section is
/// damaged (a bit flip: CRC mismatch, an index pointing astray) is read the same way, with
/// a warning ([`SessionReader::summary_damage`]): its chunks are checked by their own CRCs.
/// Frames via [`SessionReader::frames`].
pub fn read_session(path: &Path) -> Result<SessionReader, RecordError> {
    let summary_damage = match read_summary(path) {
        Ok(Some(r)) => return Ok(r),
        Ok(None) => None,
        Err(e @ RecordError::Corrupt { .. }) => {
            let why = format!("{e}; read the data section instead (its chunks are CRC-checked)");
            tracing::warn!("{why}");
            Some(why)
        }
        Err(e) => return Err(e),
    };
    let mut prelude = FrameStream::open(path, true);
    if let Some(e) = prelude.pending.take() {
        return Err(e);
    }
    for item in prelude.by_ref() {
        match item {
            Ok(_) | Err(RecordError::Truncated { .. }) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(SessionReader {
        path: path.to_owned(),
        metadata: std::mem::take(&mut prelude.metadata),
        attachments: std::mem::take(&mut prelude.attachments),
        statistics: None,
        summary_damage,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str, bytes: &[u8]) -> PathBuf {
        let p = std::env::temp_dir().join(format!(
            "tankbench-reader-{}-{name}.mcap",
            std::process::id()
        ));
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn record(opcode: u8, body: &[u8], claimed_len: u64) -> Vec<u8> {
        let mut v = vec![opcode];
        v.extend_from_slice(&claimed_len.to_le_bytes());
        v.extend_from_slice(body);
        v
    }

    /// Issue 9: a 117-byte MCAP claiming a 1 GiB record allocated 1 GB before saying
    /// "truncated". The length is checked against the file first: nothing is allocated.
    #[test]
    fn a_117_byte_file_claiming_a_1_gib_record_is_truncated_without_allocating_it() {
        let mut bytes = MAGIC.to_vec();
        bytes.extend(record(op::CHUNK, &[0u8; 100], 1 << 30));
        assert_eq!(bytes.len(), 117);
        let p = tmp("1gib", &bytes);
        let mut s = read_frames_streaming(&p);
        match s.next() {
            Some(Err(RecordError::Truncated { offset: 8, .. })) => {}
            other => panic!("{other:?}"),
        }
        assert!(
            s.body.capacity() < 4096,
            "{} bytes allocated",
            s.body.capacity()
        );
        assert!(matches!(
            read_session(&p),
            Ok(r) if r.statistics().is_none()
        ));
        let _ = std::fs::remove_file(&p);
    }

    /// A chunk whose header claims 200 MiB of records but whose zstd data are a few bytes is
    /// refused, and the buffer grows only with what really decompresses.
    #[test]
    fn a_chunk_lying_about_its_size_costs_what_it_decompresses_to() {
        let records = zstd::bulk::compress(&[0u8; 64], 3).unwrap();
        let claimed: u64 = 200 << 20;
        let mut body = Vec::new();
        body.extend_from_slice(&0u64.to_le_bytes());
        body.extend_from_slice(&0u64.to_le_bytes());
        body.extend_from_slice(&claimed.to_le_bytes());
        body.extend_from_slice(&0u32.to_le_bytes());
        body.extend_from_slice(&4u32.to_le_bytes());
        body.extend_from_slice(b"zstd");
        body.extend_from_slice(&(records.len() as u64).to_le_bytes());
        body.extend_from_slice(&records);
        let mut bytes = MAGIC.to_vec();
        bytes.extend(record(op::CHUNK, &body, body.len() as u64));
        let p = tmp("chunk-lie", &bytes);
        let mut s = read_frames_streaming(&p);
        match s.next() {
            Some(Err(RecordError::Corrupt { reason, .. })) => {
                assert!(reason.contains("header says"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
        assert!(s.chunk.capacity() < 1 << 20, "{}", s.chunk.capacity());
        let _ = std::fs::remove_file(&p);
    }
}
