//! # MCAP session recording and reading
//!
//! Every frame that crosses the bus is recorded in order, `log_time = publish_time = t_ns`:
//! - `/can/raw` (schema `tankbench.CanFrame`, `jsonschema`; messages `json`): id, extended,
//!   rtr, error, dlc, data (base64), interface. Every frame, decodable or not.
//! - `/can/<MessageName>` (schema `tankbench.<MessageName>`, JSON Schema from the DBC;
//!   messages `json`): the decoded physical values of every message of the bus's DBC (the
//!   bundled tank.dbc, or a rig's own through the generic decoder), value-table labels beside
//!   the numbers. Registered lazily, the first time the message decodes; a frame with an
//!   unknown ID, a wrong DLC, an RTR or an error frame goes to `/can/raw` only and is counted.
//! - the bus's DBC files as attachments (`text/x-dbc`), metadata `tankbench` (version, mode,
//!   interface) then the caller's metadata records (e.g. `scenario` with name, toml, ...), all
//!   written at the start of the data section, so even a crashed file carries them.
//!
//! Chunks are zstd-compressed and written (with their message indexes) as soon as they reach
//! [`RecorderOptions::chunk_size`] uncompressed bytes, then the file is flushed to the OS:
//! memory stays flat and a killed process leaves a file that streams back up to its last
//! complete chunk ([`read_frames_streaming`]). [`SessionRecorder::finish`] (or, best effort,
//! dropping the recorder) writes the summary section and footer. Same input, same bytes.
//!
//! The file format is written by [`mcap_writer::McapWriter`], not `mcap::Writer`; why, and
//! the figures, are in that module and in `bench/examples/mcap_recording_cost.rs`.

pub mod mcap_writer;
pub mod reader;
pub mod thread;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use tankbench_dbc::CanFrame;
use tankbench_dbc::channels::{self, write_decoded_json};
use tankbench_dbc::generic::{Database, DecodeError};

use mcap_writer::{McapWriteError, McapWriter};

pub use reader::{
    Attachment, FrameStream, SessionReader, SessionStatistics, read_frames_streaming, read_session,
};

/// The channels' encoding, shared with the live server ([`tankbench_dbc::channels`]).
pub use tankbench_dbc::channels::{RAW_TOPIC, raw_json};
/// Media type of the DBC attachment.
pub const DBC_MEDIA_TYPE: &str = "text/x-dbc";
/// Default uncompressed chunk size, bytes: 1 MiB compresses as well as 2 or 4 MiB here
/// (73.1 vs 72.9 B/frame at zstd -3), costs no more, and loses less on a crash.
pub const DEFAULT_CHUNK_SIZE: usize = 1024 * 1024;
/// Default zstd level: -4, with a minimum match of 7 bytes
/// ([`mcap_writer::ZSTD_MIN_MATCH`]). On the chunks of one simulated hour of the bundled
/// bus it compresses as fast as the former -10 (about 1 GB/s here) and 1.6x smaller; the
/// file is 70 B per recorded frame against 90.9, 32 B of which are the uncompressed message
/// indexes (62.1 against 78.4 on the lab rig's DBC). Level 1 would give 59 B at about 25 %
/// more compression time. Per-frame costs: `bench/examples/mcap_recording_cost.rs`.
pub const DEFAULT_ZSTD_LEVEL: i32 = -4;

/// Why recording or reading a session failed. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The recording file could not be created.
    #[error("cannot create recording {path}: {source}")]
    Create {
        /// The file at fault.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Writing the recording failed.
    #[error("writing recording {path}: {source}")]
    Write {
        /// The file at fault.
        path: PathBuf,
        /// The writer's error.
        source: McapWriteError,
    },
    /// The recording file could not be opened or read.
    #[error("cannot read recording {path}: {source}")]
    Read {
        /// The file at fault.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A directory, FIFO or device given as a recording.
    #[error("{path} is not a regular file (a directory, FIFO or device cannot be a recording)")]
    NotAFile {
        /// The path at fault.
        path: PathBuf,
    },
    /// Not an MCAP file (bad magic).
    #[error("{path} is not an MCAP file (bad magic)")]
    NotMcap {
        /// The file at fault.
        path: PathBuf,
    },
    /// The file ends inside a record: the frames of every complete chunk before
    /// `offset` were delivered; the rest is lost (a crashed or still-running recorder).
    #[error(
        "{path} is truncated at byte {offset} (inside a record or before the summary): frames up to the last complete chunk were read"
    )]
    Truncated {
        /// The file at fault.
        path: PathBuf,
        /// Where the incomplete record (or the missing data end) starts.
        offset: u64,
    },
    /// A record is malformed.
    #[error("{path}: bad {record} record at byte {offset}: {reason}")]
    Corrupt {
        /// The file at fault.
        path: PathBuf,
        /// Record kind (e.g. "chunk").
        record: &'static str,
        /// Byte offset of the record.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
}

impl RecordError {
    /// True when the recording given is at fault (exit code 2): not a regular file, not
    /// MCAP, cut, corrupt, or a path that does not exist or cannot be read; false for a
    /// failure of this machine (writing, or an I/O error while reading).
    pub fn is_input(&self) -> bool {
        match self {
            RecordError::NotAFile { .. }
            | RecordError::NotMcap { .. }
            | RecordError::Truncated { .. }
            | RecordError::Corrupt { .. } => true,
            RecordError::Read { source, .. } => matches!(
                source.kind(),
                std::io::ErrorKind::NotFound
                    | std::io::ErrorKind::PermissionDenied
                    | std::io::ErrorKind::IsADirectory
                    | std::io::ErrorKind::InvalidInput
                    | std::io::ErrorKind::InvalidData
            ),
            RecordError::Create { .. } | RecordError::Write { .. } => false,
        }
    }
}

/// How the session was run (metadata record `tankbench`, key `mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecordingMode {
    /// In-process lockstep run: `t_ns` is simulated time.
    Lockstep,
    /// Separate processes over SocketCAN: `t_ns` is the kernel receive time.
    SocketCan,
}

impl RecordingMode {
    /// The metadata value: `lockstep` or `socketcan`.
    pub fn as_str(self) -> &'static str {
        match self {
            RecordingMode::Lockstep => "lockstep",
            RecordingMode::SocketCan => "socketcan",
        }
    }
}

/// What to record besides the frames, and how.
#[derive(Clone, Debug)]
pub struct RecorderOptions {
    /// Run mode, written to the `tankbench` metadata record.
    pub mode: RecordingMode,
    /// CAN interface name (`vcan0`, or e.g. `lockstep`), in every raw message and metadata.
    pub interface: String,
    /// The bus's messages: every frame of one of them is decoded on its own channel.
    pub bus: Database,
    /// DBC files attached verbatim: (file name, text).
    pub attachments: Vec<(String, String)>,
    /// Extra metadata records, written in this order after `tankbench` (e.g. `scenario`
    /// with keys name, toml, ...).
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Uncompressed bytes at which a chunk is closed and written.
    pub chunk_size: usize,
    /// zstd level of the chunks (negative levels are the fast ones).
    pub zstd_level: i32,
    /// Compress and write chunks on a background thread (at most two chunks in flight), so
    /// the recording thread only encodes JSON. Same bytes either way.
    pub background_compression: bool,
}

impl RecorderOptions {
    /// Options for a rig's bus: decoded channels for every message of the bus (the rig's DBC
    /// and the tank.dbc messages on it), the rig's DBC attached (and tank.dbc when some of its
    /// messages are on a rig's own bus).
    pub fn for_rig(rig: &tankbench_rig::RigProfile, mode: RecordingMode, interface: &str) -> Self {
        let mut o = RecorderOptions::new(mode, interface, rig.bus.clone());
        o.attachments = vec![(rig.dbc_name.clone(), rig.dbc_text.clone())];
        if !rig.is_bundled_bus() && rig.bus.messages().len() > rig.rig_dbc.messages().len() {
            o.attachments
                .push(("tank.dbc".to_string(), tankbench_dbc::TANK_DBC.to_string()));
        }
        o
    }

    /// Options for the bus `bus` (nothing attached), default chunk size and zstd level, no
    /// extra metadata. [`crate::session::recorder_options`] fills in a rig's attachments.
    pub fn new(mode: RecordingMode, interface: &str, bus: Database) -> Self {
        RecorderOptions {
            mode,
            interface: interface.to_owned(),
            bus,
            attachments: Vec::new(),
            metadata: Vec::new(),
            chunk_size: DEFAULT_CHUNK_SIZE,
            zstd_level: DEFAULT_ZSTD_LEVEL,
            background_compression: true,
        }
    }
}

/// Frames recorded per DBC message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MessageCount {
    /// DBC message name (the channel is `/can/<name>`).
    pub name: String,
    /// Frames decoded and recorded on that channel.
    pub count: u64,
}

/// What a recorder has recorded so far.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RecordStats {
    /// Frames recorded on `/can/raw` (every frame).
    pub raw_frames: u64,
    /// Decoded frames per DBC message, in the order the messages were first seen.
    pub per_message: Vec<MessageCount>,
    /// Frames whose ID is not in the DBC (raw only).
    pub unknown_id: u64,
    /// Frames with a DBC ID but the wrong DLC (raw only).
    pub bad_dlc: u64,
    /// Remote-request frames with a DBC ID (raw only).
    pub rtr: u64,
    /// Error frames (raw only).
    pub error_frames: u64,
    /// Chunks closed so far (with background compression up to two of them may still be on
    /// their way to the file; exact after `finish`).
    pub chunks: u32,
    /// Uncompressed bytes of the chunks closed so far.
    pub uncompressed_bytes: u64,
    /// Compressed bytes of the chunks known to be written (exact after `finish`).
    pub compressed_bytes: u64,
    /// File size, bytes (after `finish`: the final size).
    pub file_bytes: u64,
}

impl RecordStats {
    /// Frames that went to `/can/raw` only: unknown ID, bad DLC, RTR or error frame.
    pub fn undecodable(&self) -> u64 {
        self.unknown_id + self.bad_dlc + self.rtr + self.error_frames
    }

    /// Frames decoded as message `name` (0 if never seen).
    pub fn count(&self, name: &str) -> u64 {
        self.per_message
            .iter()
            .find(|m| m.name == name)
            .map_or(0, |m| m.count)
    }
}

/// Records a session to an MCAP file, frame by frame.
pub struct SessionRecorder {
    path: PathBuf,
    bus: Database,
    writer: McapWriter<BufWriter<File>>,
    raw_channel: u16,
    /// Standard IDs: slot + 1 of the message's decoded channel (0 = not registered yet).
    std_slots: Box<[u16; 2048]>,
    /// Extended IDs: (id, slot).
    ext_slots: Vec<(u32, u16)>,
    /// Channel id of each slot (same order as `stats.per_message`).
    slot_channels: Vec<u16>,
    /// Scratch for the first decode of a message (before its channel exists).
    scratch: Vec<u8>,
    stats: RecordStats,
}

impl SessionRecorder {
    /// Create (truncate) `path` and write the header, the `/can/raw` schema and channel, the
    /// DBC attachment and the metadata records.
    pub fn create(path: &Path, opts: RecorderOptions) -> Result<SessionRecorder, RecordError> {
        let file = File::create(path).map_err(|source| RecordError::Create {
            path: path.to_owned(),
            source,
        })?;
        let werr = |source| RecordError::Write {
            path: path.to_owned(),
            source,
        };
        let library = concat!("tankbench ", env!("CARGO_PKG_VERSION"));
        let out = BufWriter::with_capacity(256 * 1024, file);
        let mut writer = if opts.background_compression {
            McapWriter::with_background_compression(out, library, opts.chunk_size, opts.zstd_level)
        } else {
            McapWriter::new(out, library, opts.chunk_size, opts.zstd_level)
        }
        .map_err(werr)?;
        let schema = writer
            .add_schema(
                raw_json::RAW_SCHEMA_NAME,
                "jsonschema",
                raw_json::RAW_SCHEMA.as_bytes(),
            )
            .map_err(werr)?;
        // The interface the frames were seen on: the raw channel's metadata (and the
        // recording's `tankbench` metadata below), not repeated in every message.
        let raw_meta = BTreeMap::from([("interface".to_owned(), opts.interface.clone())]);
        let raw_channel = writer
            .add_channel(schema, RAW_TOPIC, "json", &raw_meta)
            .map_err(werr)?;
        for (name, text) in &opts.attachments {
            writer
                .attach(name, DBC_MEDIA_TYPE, 0, 0, text.as_bytes())
                .map_err(werr)?;
        }
        let mut tb = BTreeMap::new();
        tb.insert("version".to_owned(), env!("CARGO_PKG_VERSION").to_owned());
        tb.insert("mode".to_owned(), opts.mode.as_str().to_owned());
        tb.insert("interface".to_owned(), opts.interface.clone());
        writer.write_metadata("tankbench", &tb).map_err(werr)?;
        for (name, map) in &opts.metadata {
            writer.write_metadata(name, map).map_err(werr)?;
        }
        Ok(SessionRecorder {
            path: path.to_owned(),
            bus: opts.bus,
            writer,
            raw_channel,
            std_slots: Box::new([0; 2048]),
            ext_slots: Vec::new(),
            slot_channels: Vec::new(),
            scratch: Vec::with_capacity(1024),
            stats: RecordStats::default(),
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Record one frame that crossed the bus at `t_ns`: always on `/can/raw`, and decoded on
    /// `/can/<MessageName>` when it is a valid data frame of the bus's DBC.
    #[inline]
    pub fn record(&mut self, t_ns: u64, frame: &CanFrame) -> Result<(), RecordError> {
        let r = self
            .writer
            .write_message_with(self.raw_channel, t_ns, t_ns, |buf| {
                raw_json::write_raw_json(buf, frame);
                Ok::<(), std::convert::Infallible>(())
            });
        if let Err(source) = r {
            return Err(RecordError::Write {
                path: self.path.clone(),
                source,
            });
        }
        self.stats.raw_frames += 1;

        let slot = self.slot_of(frame);
        let outcome = match slot {
            Some(slot) => {
                let channel = self.slot_channels[usize::from(slot)];
                let bus = &self.bus;
                match self.writer.write_message_with(channel, t_ns, t_ns, |buf| {
                    write_decoded_json(bus, frame, buf)
                }) {
                    Ok(Ok(_)) => Ok(slot),
                    Ok(Err(e)) => Err(e),
                    Err(source) => {
                        return Err(RecordError::Write {
                            path: self.path.clone(),
                            source,
                        });
                    }
                }
            }
            None => self.first_decode(t_ns, frame)?,
        };
        match outcome {
            Ok(slot) => self.stats.per_message[usize::from(slot)].count += 1,
            Err(DecodeError::UnknownId { .. }) => self.stats.unknown_id += 1,
            Err(DecodeError::Rtr { .. }) => self.stats.rtr += 1,
            Err(DecodeError::ErrorFrame { .. }) => self.stats.error_frames += 1,
            Err(_) => self.stats.bad_dlc += 1,
        }
        Ok(())
    }

    #[inline]
    fn slot_of(&self, frame: &CanFrame) -> Option<u16> {
        if frame.error {
            return None;
        }
        if !frame.extended {
            let s = *self.std_slots.get(frame.id as usize)?;
            s.checked_sub(1)
        } else {
            self.ext_slots
                .iter()
                .find(|(id, _)| *id == frame.id)
                .map(|(_, s)| *s)
        }
    }

    /// A frame whose message has no channel yet: decode into scratch; on success register
    /// the schema and channel, then record.
    #[cold]
    fn first_decode(
        &mut self,
        t_ns: u64,
        frame: &CanFrame,
    ) -> Result<Result<u16, DecodeError>, RecordError> {
        self.scratch.clear();
        let (name, schema_json) = match write_decoded_json(&self.bus, frame, &mut self.scratch) {
            Ok(m) => (m.name.clone(), channels::decoded_schema(m)),
            Err(e) => return Ok(Err(e)),
        };
        let registered = (|| -> Result<u16, McapWriteError> {
            let schema = self.writer.add_schema(
                &channels::decoded_schema_name(&name),
                channels::SCHEMA_ENCODING,
                schema_json.as_bytes(),
            )?;
            let channel = self.writer.add_channel(
                schema,
                &channels::decoded_topic(&name),
                channels::MESSAGE_ENCODING,
                &BTreeMap::new(),
            )?;
            self.writer
                .write_message(channel, t_ns, t_ns, &self.scratch)?;
            Ok(channel)
        })();
        let channel = registered.map_err(|source| RecordError::Write {
            path: self.path.clone(),
            source,
        })?;
        let slot = self.slot_channels.len() as u16;
        self.slot_channels.push(channel);
        self.stats.per_message.push(MessageCount { name, count: 0 });
        if frame.extended {
            self.ext_slots.push((frame.id, slot));
        } else if let Some(s) = self.std_slots.get_mut(frame.id as usize) {
            *s = slot + 1;
        }
        Ok(Ok(slot))
    }

    /// What has been recorded so far.
    pub fn stats(&self) -> &RecordStats {
        &self.stats
    }

    fn refresh_stats(&mut self) {
        let s = self.writer.summary();
        self.stats.chunks = s.chunk_count;
        self.stats.uncompressed_bytes = s.uncompressed_bytes;
        self.stats.compressed_bytes = s.compressed_bytes;
        self.stats.file_bytes = s.file_bytes;
    }

    /// Write the open chunk now (e.g. on a timer in a live run, so a crash loses little).
    pub fn flush_chunk(&mut self) -> Result<(), RecordError> {
        self.writer
            .flush_chunk()
            .map_err(|source| RecordError::Write {
                path: self.path.clone(),
                source,
            })?;
        self.refresh_stats();
        Ok(())
    }

    /// Capacity of the recorder's growable buffers, bytes: bounded by about
    /// 2 x chunk size + the message indexes of one chunk, however long the session.
    pub fn buffer_capacity(&self) -> usize {
        self.writer.buffer_capacity() + self.scratch.capacity()
    }

    /// Write the last chunk, the summary section and the footer; close the file.
    pub fn finish(mut self) -> Result<RecordStats, RecordError> {
        let (out, _) = self.writer.finish().map_err(|source| RecordError::Write {
            path: self.path.clone(),
            source,
        })?;
        drop(out);
        self.refresh_stats();
        let s = self.writer.summary();
        self.stats.file_bytes = s.file_bytes;
        Ok(std::mem::take(&mut self.stats))
    }
}

#[cfg(test)]
mod session_tests;
