//! candump `-L` log format: export a recording, import a log.
//!
//! One frame per line, exactly as `candump -L` (can-utils) writes it and `canplayer` reads it:
//!
//! ```text
//! (1436509052.249713) vcan0 123#DEADBEEF
//! (1436509052.349713) vcan0 12345678#0102
//! (1436509052.449713) vcan0 123#R
//! (1436509052.549713) vcan0 7FF#R4
//! (1436509052.649713) vcan0 20000004#0000080000000000
//! ```
//!
//! - the timestamp is `(%010lu.%06lu)`: seconds (zero-padded to 10 digits) and microseconds;
//!   a lockstep recording's simulated time starts at 0, so its log starts at
//!   `(0000000000.000000)`. Exporting truncates to the microsecond, as candump does;
//! - the identifier is 3 hex digits (standard) or 8 (extended); an error frame is written as
//!   8 hex digits of `class | CAN_ERR_FLAG` (0x20000000) followed by its data, as
//!   `sprint_canframe` (can-utils lib.c) prints it;
//! - the payload is uppercase hex without separators; a remote request is `#R`, followed by
//!   its DLC digit when the DLC is not 0.
//!
//! Reading also accepts what `canplayer`/`cansend` accept for classic CAN: lowercase hex,
//! `.` between data bytes, `r` for `R`, a trailing direction flag (` R`/` T`, written by
//! `candump -L -x` and `asc2log`), any fraction width from 1 to 9 digits, trailing
//! whitespace, blank lines and `#` comment lines. CAN FD (`##`) frames and raw DLCs above 8
//! (`_X`) are refused, naming the file and line.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use tankbench_dbc::{CanFrame, TimedFrame};

use crate::interrupt::Interrupt;
use crate::recording::{RecordError, read_session};

/// Longest line read, bytes. The longest valid line (a 9-digit fraction, a 15-character
/// interface name, an extended ID, 8 data bytes with `.` separators and a direction flag) is
/// under 100 bytes; interface names and comments may be longer, so this leaves room.
pub const MAX_LINE_LEN: usize = 4096;

/// Kernel `CAN_ERR_FLAG`: bit 29 of the identifier word marks an error frame.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// Largest extended (29-bit) identifier.
const EFF_MASK: u32 = 0x1FFF_FFFF;
/// Largest standard (11-bit) identifier.
const SFF_MASK: u32 = 0x7FF;

/// Interface written when a recording names none and no override is given.
pub const DEFAULT_INTERFACE: &str = "can0";

/// Why one line of a candump log is not a classic CAN frame.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LineError {
    /// Not `(timestamp) interface frame`.
    #[error("expected `(seconds.fraction) interface frame`, got {0:?}")]
    Shape(String),
    /// The timestamp is not `(digits.digits)` or does not fit 64-bit nanoseconds.
    #[error("bad timestamp {text:?}: {reason}")]
    Timestamp {
        /// The timestamp token.
        text: String,
        /// What is wrong.
        reason: &'static str,
    },
    /// A CAN FD frame (`ID##flags data`); tankbench is classic CAN only.
    #[error("CAN FD frame {0:?} (`##`): tankbench handles classic CAN only")]
    CanFd(String),
    /// The frame token is malformed.
    #[error("bad frame {text:?}: {reason}")]
    Frame {
        /// The frame token.
        text: String,
        /// What is wrong.
        reason: String,
    },
    /// Extra tokens after the frame (other than a direction flag `R`/`T`).
    #[error("unexpected text after the frame: {0:?}")]
    Trailing(String),
}

/// Why a candump log could not be read or written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum CandumpError {
    /// The log could not be opened or read.
    #[error("cannot read candump log {path}: {source}")]
    Read {
        /// The file at fault.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The output could not be written.
    #[error("cannot write candump log {path}: {source}")]
    Write {
        /// The file at fault (`-` for stdout).
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A line is not a classic CAN frame in candump -L format.
    #[error("{path}:{line}: {reason}")]
    Line {
        /// The file at fault.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
        /// What is wrong.
        reason: LineError,
    },
    /// A line is not UTF-8.
    #[error("{path}:{line}: not UTF-8 text")]
    NotText {
        /// The file at fault.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
    },
    /// A line longer than [`MAX_LINE_LEN`]: not a candump log (a binary file, or a log
    /// without newlines).
    #[error("{path}:{line}: a line longer than {MAX_LINE_LEN} bytes: not a candump -L log")]
    LineTooLong {
        /// The file at fault.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
    },
    /// A directory, FIFO or device given as a log.
    #[error("{path} is not a regular file (a directory, FIFO or device cannot be a candump log)")]
    NotAFile {
        /// The path at fault.
        path: PathBuf,
    },
    /// The recording holds no frame: an empty export is refused, never written.
    #[error("{path} holds no /can/raw frames{}: nothing to export", .note.as_deref().map(|n| format!(" ({n})")).unwrap_or_default())]
    NoFrames {
        /// The recording.
        path: PathBuf,
        /// Why, when known (e.g. the file is cut before its first chunk).
        note: Option<String>,
    },
    /// The recording to export could not be read.
    #[error(transparent)]
    Recording(#[from] RecordError),
}

impl CandumpError {
    /// True when the log or recording given is at fault (exit code 2), false for a failure
    /// of this machine (writing the output, an I/O error while reading).
    pub fn is_input(&self) -> bool {
        match self {
            CandumpError::Line { .. } | CandumpError::NotText { .. } => true,
            CandumpError::LineTooLong { .. } | CandumpError::NotAFile { .. } => true,
            CandumpError::Read { source, .. } => matches!(
                source.kind(),
                std::io::ErrorKind::NotFound
                    | std::io::ErrorKind::PermissionDenied
                    | std::io::ErrorKind::IsADirectory
            ),
            CandumpError::Write { .. } => false,
            CandumpError::Recording(e) => e.is_input(),
            CandumpError::NoFrames { .. } => true,
        }
    }
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

#[inline]
fn push_hex(out: &mut Vec<u8>, v: u32, digits: u32) {
    for i in (0..digits).rev() {
        out.push(HEX[((v >> (4 * i)) & 0xF) as usize]);
    }
}

#[inline]
fn push_padded(out: &mut Vec<u8>, v: u64, width: usize) {
    let mut b = itoa::Buffer::new();
    let s = b.format(v);
    for _ in s.len()..width {
        out.push(b'0');
    }
    out.extend_from_slice(s.as_bytes());
}

/// Append the frame token of `frame` as can-utils' `sprint_canframe` prints a classic frame:
/// `123#DEADBEEF`, `12345678#01`, `123#R`, `123#R4`, `20000004#00000800...`.
#[inline]
pub fn push_frame_token(out: &mut Vec<u8>, frame: &CanFrame) {
    let dlc = frame.dlc.min(8);
    if frame.error {
        push_hex(out, (frame.id & EFF_MASK) | CAN_ERR_FLAG, 8);
    } else if frame.extended {
        push_hex(out, frame.id & EFF_MASK, 8);
    } else {
        push_hex(out, frame.id & SFF_MASK, 3);
    }
    out.push(b'#');
    if frame.rtr && !frame.error {
        out.push(b'R');
        if dlc > 0 {
            out.push(HEX[usize::from(dlc)]);
        }
        return;
    }
    for &b in &frame.data[..usize::from(dlc)] {
        out.push(HEX[usize::from(b >> 4)]);
        out.push(HEX[usize::from(b & 0xF)]);
    }
}

/// Append one candump `-L` line (with its `\n`): `(SSSSSSSSSS.UUUUUU) iface frame`.
/// Sub-microsecond digits of `t_ns` are dropped, as candump does with `tv_usec`.
#[inline]
pub fn push_candump_line(out: &mut Vec<u8>, t_ns: u64, interface: &str, frame: &CanFrame) {
    out.push(b'(');
    push_padded(out, t_ns / 1_000_000_000, 10);
    out.push(b'.');
    push_padded(out, (t_ns % 1_000_000_000) / 1_000, 6);
    out.extend_from_slice(b") ");
    out.extend_from_slice(interface.as_bytes());
    out.push(b' ');
    push_frame_token(out, frame);
    out.push(b'\n');
}

fn hex_val(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

/// Parse `(seconds.fraction)` to nanoseconds.
pub fn parse_timestamp(tok: &str) -> Result<u64, LineError> {
    let bad = |reason| LineError::Timestamp {
        text: tok.to_owned(),
        reason,
    };
    let inner = tok
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .ok_or_else(|| bad("not in parentheses"))?;
    let (secs, frac) = inner
        .split_once('.')
        .ok_or_else(|| bad("no '.' between seconds and fraction"))?;
    if secs.is_empty() || !secs.bytes().all(|c| c.is_ascii_digit()) {
        return Err(bad("seconds are not decimal digits"));
    }
    if frac.is_empty() || frac.len() > 9 || !frac.bytes().all(|c| c.is_ascii_digit()) {
        return Err(bad("the fraction must be 1 to 9 decimal digits"));
    }
    let s: u64 = secs.parse().map_err(|_| bad("seconds out of range"))?;
    let mut f: u64 = frac.parse().map_err(|_| bad("fraction out of range"))?;
    for _ in frac.len()..9 {
        f *= 10;
    }
    s.checked_mul(1_000_000_000)
        .and_then(|ns| ns.checked_add(f))
        .ok_or_else(|| bad("does not fit 64-bit nanoseconds"))
}

/// Parse a frame token (`123#DEADBEEF`, `12345678#R`, `123#11.22.33`, ...) to a classic
/// CAN frame. CAN FD (`##`) is refused.
pub fn parse_frame_token(tok: &str) -> Result<CanFrame, LineError> {
    let bad = |reason: String| LineError::Frame {
        text: tok.to_owned(),
        reason,
    };
    let (id_txt, rest) = tok
        .split_once('#')
        .ok_or_else(|| bad("no '#' after the identifier".into()))?;
    if rest.starts_with('#') {
        return Err(LineError::CanFd(tok.to_owned()));
    }
    if id_txt.is_empty() || !id_txt.bytes().all(|c| hex_val(c).is_some()) {
        return Err(bad("the identifier is not hex digits".into()));
    }
    let value =
        u32::from_str_radix(id_txt, 16).map_err(|_| bad("identifier out of range".into()))?;
    let mut frame = CanFrame {
        id: 0,
        extended: false,
        rtr: false,
        error: false,
        dlc: 0,
        data: [0; 8],
    };
    match id_txt.len() {
        3 => {
            if value > SFF_MASK {
                return Err(bad(format!(
                    "standard identifier 0x{value:03X} exceeds 0x7FF"
                )));
            }
            frame.id = value;
        }
        8 => {
            if value & !(EFF_MASK | CAN_ERR_FLAG) != 0 {
                return Err(bad(format!(
                    "identifier 0x{value:08X} has bits above CAN_ERR_FLAG (0x20000000) set"
                )));
            }
            if value & CAN_ERR_FLAG != 0 {
                frame.error = true;
                frame.id = value & EFF_MASK;
            } else {
                frame.extended = true;
                frame.id = value;
            }
        }
        n => {
            return Err(bad(format!(
                "the identifier has {n} hex digits: 3 (standard) or 8 (extended) expected"
            )));
        }
    }
    let bytes = rest.as_bytes();
    if matches!(bytes.first(), Some(b'R' | b'r')) {
        if frame.error {
            return Err(bad("an error frame cannot be a remote request".into()));
        }
        frame.rtr = true;
        match &bytes[1..] {
            [] => {}
            [d] => match hex_val(*d) {
                Some(dlc @ 0..=8) => frame.dlc = dlc,
                _ => {
                    return Err(bad(format!(
                        "remote request DLC {:?} is not 0-8",
                        char::from(*d)
                    )));
                }
            },
            _ => {
                return Err(bad(
                    "a remote request carries at most one DLC digit after 'R'".into(),
                ));
            }
        }
        return Ok(frame);
    }
    let mut i = 0;
    let mut n = 0usize;
    while i < bytes.len() {
        match bytes[i] {
            b'.' => {
                i += 1;
                continue;
            }
            b'_' => return Err(bad("raw DLC suffix `_X` (len8_dlc) is not supported".into())),
            _ => {}
        }
        let hi = hex_val(bytes[i])
            .ok_or_else(|| bad(format!("{:?} is not a hex digit", char::from(bytes[i]))))?;
        let lo = match bytes.get(i + 1) {
            Some(&c) => {
                hex_val(c).ok_or_else(|| bad(format!("{:?} is not a hex digit", char::from(c))))?
            }
            None => return Err(bad("odd number of data hex digits".into())),
        };
        if n == 8 {
            return Err(bad(
                "more than 8 data bytes (classic CAN carries at most 8; CAN FD is not supported)"
                    .into(),
            ));
        }
        frame.data[n] = (hi << 4) | lo;
        n += 1;
        i += 2;
    }
    frame.dlc = n as u8;
    Ok(frame)
}

/// Parse one line of a candump `-L` log. `Ok(None)` for a blank line or a `#` comment;
/// otherwise the frame with its time (ns) and the interface name.
pub fn parse_candump_line(line: &str) -> Result<Option<(u64, &str, CanFrame)>, LineError> {
    let trimmed = line.trim();
    if trimmed.is_empty() || trimmed.starts_with('#') {
        return Ok(None);
    }
    let mut toks = trimmed.split_ascii_whitespace();
    let (Some(ts), Some(iface), Some(frame)) = (toks.next(), toks.next(), toks.next()) else {
        return Err(LineError::Shape(trimmed.to_owned()));
    };
    match (toks.next(), toks.next()) {
        (None, _) | (Some("R" | "T"), None) => {}
        (Some(extra), _) => {
            let at = trimmed.find(extra).unwrap_or(0);
            return Err(LineError::Trailing(trimmed[at..].to_owned()));
        }
    }
    let t_ns = parse_timestamp(ts)?;
    let frame = parse_frame_token(frame)?;
    Ok(Some((t_ns, iface, frame)))
}

/// One frame of a candump log.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CandumpRecord {
    /// The frame, `t_ns` in ns as in the log (since the epoch for a live capture).
    pub frame: TimedFrame,
    /// Index of its interface in [`CandumpReader::interfaces`].
    pub interface: usize,
}

/// Streams the frames of a candump `-L` log from disk, in constant memory.
pub struct CandumpReader {
    path: PathBuf,
    /// Bytes read and the file's length at open.
    bytes: u64,
    len: u64,
    reader: Box<dyn BufRead + Send>,
    buf: Vec<u8>,
    line: u64,
    interfaces: Vec<String>,
    done: bool,
}

impl CandumpReader {
    /// Open a log.
    pub fn open(path: &Path) -> Result<CandumpReader, CandumpError> {
        let rerr = |source| CandumpError::Read {
            path: path.to_owned(),
            source,
        };
        // A FIFO would block the open until a writer comes; a directory is no log.
        if !std::fs::metadata(path).map_err(rerr)?.is_file() {
            return Err(CandumpError::NotAFile {
                path: path.to_owned(),
            });
        }
        let file = File::open(path).map_err(rerr)?;
        let len = file.metadata().map_err(rerr)?.len();
        Ok(CandumpReader::from_reader(
            path,
            BufReader::with_capacity(256 * 1024, file),
            len,
        ))
    }

    /// A log read from `reader` (of `len` bytes, for progress), named `path` in messages.
    pub fn from_reader(path: &Path, reader: impl BufRead + Send + 'static, len: u64) -> Self {
        CandumpReader {
            path: path.to_owned(),
            bytes: 0,
            len,
            reader: Box::new(reader),
            buf: Vec::with_capacity(128),
            line: 0,
            interfaces: Vec::new(),
            done: false,
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes read so far and the file's length (for a progress bar).
    pub fn progress(&self) -> (u64, u64) {
        (self.bytes, self.len.max(self.bytes))
    }

    /// Interface names seen so far, in order of first appearance.
    pub fn interfaces(&self) -> &[String] {
        &self.interfaces
    }

    fn next_record(&mut self) -> Result<Option<CandumpRecord>, CandumpError> {
        loop {
            self.buf.clear();
            // At most MAX_LINE_LEN + 1 bytes: a file without newlines is refused after 4 kB,
            // never read whole into memory.
            let n = (&mut self.reader)
                .take(MAX_LINE_LEN as u64 + 1)
                .read_until(b'\n', &mut self.buf)
                .map_err(|source| CandumpError::Read {
                    path: self.path.clone(),
                    source,
                })?;
            if n == 0 {
                return Ok(None);
            }
            self.bytes += n as u64;
            self.line += 1;
            if self.buf.len() > MAX_LINE_LEN {
                return Err(CandumpError::LineTooLong {
                    path: self.path.clone(),
                    line: self.line,
                });
            }
            let text = std::str::from_utf8(&self.buf).map_err(|_| CandumpError::NotText {
                path: self.path.clone(),
                line: self.line,
            })?;
            let parsed = parse_candump_line(text).map_err(|reason| CandumpError::Line {
                path: self.path.clone(),
                line: self.line,
                reason,
            })?;
            let Some((t_ns, iface, frame)) = parsed else {
                continue;
            };
            let interface = match self.interfaces.iter().position(|i| i == iface) {
                Some(i) => i,
                None => {
                    self.interfaces.push(iface.to_owned());
                    self.interfaces.len() - 1
                }
            };
            return Ok(Some(CandumpRecord {
                frame: TimedFrame { t_ns, frame },
                interface,
            }));
        }
    }
}

impl Iterator for CandumpReader {
    type Item = Result<CandumpRecord, CandumpError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.next_record() {
            Ok(Some(r)) => Some(Ok(r)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                // One error, then the stream ends.
                self.done = true;
                Some(Err(e))
            }
        }
    }
}

/// The interface a recording names: metadata `tankbench`, key `interface`.
pub fn recorded_interface(mcap: &Path) -> Result<Option<String>, RecordError> {
    let reader = read_session(mcap)?;
    Ok(reader
        .metadata_record("tankbench")
        .and_then(|m| m.get("interface"))
        .cloned())
}

/// Write every `/can/raw` frame of `mcap`, in file order, as candump `-L` lines to `w`.
/// A truncated recording (crashed recorder) yields the frames of its complete chunks and a
/// warning. Returns the number of frames written.
pub fn write_candump<W: Write>(
    mcap: &Path,
    w: &mut W,
    interface: &str,
    out_name: &Path,
    interrupt: Option<&Interrupt>,
) -> Result<u64, CandumpError> {
    let werr = |source| CandumpError::Write {
        path: out_name.to_owned(),
        source,
    };
    let mut line = Vec::with_capacity(64 * 1024);
    let mut n = 0u64;
    let mut frames = crate::recording::read_frames_streaming(mcap);
    let mut bar = crate::progress::Progress::bytes(
        frames.progress().1,
        format!("exporting {}", mcap.display()),
        true,
    );
    let mut cut = None;
    while let Some(item) = frames.next() {
        if n.is_multiple_of(4096) && interrupt.is_some_and(Interrupt::is_set) {
            break;
        }
        let tf = match item {
            Ok(tf) => tf,
            Err(e @ RecordError::Truncated { .. }) => {
                tracing::warn!("{e}; exported the {n} frames before it");
                cut = Some(e.to_string());
                break;
            }
            Err(e) => return Err(e.into()),
        };
        push_candump_line(&mut line, tf.t_ns, interface, &tf.frame);
        n += 1;
        if line.len() >= 60 * 1024 {
            w.write_all(&line).map_err(werr)?;
            line.clear();
            bar.set_position(frames.progress().0);
        }
    }
    bar.finish();
    if n == 0 && !interrupt.is_some_and(Interrupt::is_set) {
        return Err(CandumpError::NoFrames {
            path: mcap.to_owned(),
            note: cut,
        });
    }
    w.write_all(&line).map_err(werr)?;
    w.flush().map_err(werr)?;
    Ok(n)
}

/// Write the frames of `mcap` in candump `-L` format to `out` (stdout when `None`); returns
/// the number of frames written. The interface is `iface_override`, else the recorded one
/// (metadata `tankbench.interface`), else [`DEFAULT_INTERFACE`]. A file is written atomically
/// (temporary file in the same directory, then rename); the recording is streamed, so memory
/// stays flat however long it is.
pub fn export_candump(
    mcap: &Path,
    out: Option<&Path>,
    iface_override: Option<&str>,
) -> anyhow::Result<u64> {
    export_candump_with(mcap, out, iface_override, None)
}

/// As [`export_candump`], stopping at `interrupt`: a file output is then not written (its
/// temporary is removed), stdout keeps the lines written so far; the frames exported are
/// returned.
pub fn export_candump_with(
    mcap: &Path,
    out: Option<&Path>,
    iface_override: Option<&str>,
    interrupt: Option<&Interrupt>,
) -> anyhow::Result<u64> {
    let interface = match iface_override {
        Some(i) => i.to_owned(),
        None => recorded_interface(mcap)
            .map_err(CandumpError::from)?
            .filter(|i| !i.is_empty())
            .unwrap_or_else(|| DEFAULT_INTERFACE.to_owned()),
    };
    if interface.is_empty() || interface.bytes().any(|c| c.is_ascii_whitespace()) {
        return Err(crate::session::InputError::Other(format!(
            "bench export: interface name {interface:?} must be non-empty and without whitespace"
        ))
        .into());
    }
    match out {
        None => {
            let stdout = std::io::stdout();
            let mut w = BufWriter::with_capacity(64 * 1024, stdout.lock());
            match write_candump(mcap, &mut w, &interface, Path::new("-"), interrupt) {
                Ok(n) => Ok(n),
                // `bench export ... | head`: the reader went away, not an error of ours.
                Err(CandumpError::Write { source, .. })
                    if source.kind() == std::io::ErrorKind::BrokenPipe =>
                {
                    Ok(0)
                }
                Err(e) => Err(e.into()),
            }
        }
        Some(path) => {
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "candump.log".into());
            let dir = path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
            let result = (|| -> Result<u64, CandumpError> {
                let file = File::create(&tmp).map_err(|source| CandumpError::Write {
                    path: tmp.clone(),
                    source,
                })?;
                let mut w = BufWriter::with_capacity(64 * 1024, file);
                let n = write_candump(mcap, &mut w, &interface, &tmp, interrupt)?;
                if interrupt.is_some_and(Interrupt::is_set) {
                    drop(w);
                    let _ = std::fs::remove_file(&tmp);
                    return Ok(n);
                }
                let file = w.into_inner().map_err(|e| CandumpError::Write {
                    path: tmp.clone(),
                    source: e.into_error(),
                })?;
                file.sync_all().map_err(|source| CandumpError::Write {
                    path: tmp.clone(),
                    source,
                })?;
                std::fs::rename(&tmp, path).map_err(|source| CandumpError::Write {
                    path: path.to_owned(),
                    source,
                })?;
                Ok(n)
            })();
            if result.is_err() {
                let _ = std::fs::remove_file(&tmp);
            }
            Ok(result?)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Read a candump `-L` log: frames with their timestamps (ns since the epoch) and interface.
    /// Malformed lines and CAN FD frames are errors naming `file:line`.
    fn read_candump(path: &Path) -> anyhow::Result<Vec<(TimedFrame, String)>> {
        let mut reader = CandumpReader::open(path)?;
        let mut out = Vec::new();
        while let Some(item) = reader.next() {
            let r = item?;
            out.push((r.frame, reader.interfaces()[r.interface].clone()));
        }
        Ok(out)
    }

    fn tmp_path(tag: &str) -> PathBuf {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        std::env::temp_dir().join(format!(
            "tankbench-candump-{}-{}-{tag}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ))
    }

    fn line_of(t_ns: u64, iface: &str, f: &CanFrame) -> String {
        let mut v = Vec::new();
        push_candump_line(&mut v, t_ns, iface, f);
        String::from_utf8(v).unwrap()
    }

    #[test]
    fn export_lines_match_candump_log_format() {
        let f = CanFrame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]);
        assert_eq!(
            line_of(1_436_509_052_249_713_000, "vcan0", &f),
            "(1436509052.249713) vcan0 123#DEADBEEF\n"
        );
        // Simulated time from 0: zero-padded like candump's %010lu.%06lu; ns below 1 us dropped.
        assert_eq!(
            line_of(100_000_999, "lockstep", &f),
            "(0000000000.100000) lockstep 123#DEADBEEF\n"
        );
        let ext = CanFrame::try_new(0x0234_5678, true, &[1, 2]).unwrap();
        assert_eq!(
            line_of(0, "vcan0", &ext),
            "(0000000000.000000) vcan0 02345678#0102\n"
        );
        let small_ext = CanFrame::try_new(0x5, true, &[]).unwrap();
        assert_eq!(
            line_of(0, "vcan0", &small_ext),
            "(0000000000.000000) vcan0 00000005#\n"
        );
        let mut rtr = CanFrame::new(0x7FF, &[]);
        rtr.rtr = true;
        assert_eq!(line_of(0, "c", &rtr), "(0000000000.000000) c 7FF#R\n");
        rtr.dlc = 4;
        assert_eq!(line_of(0, "c", &rtr), "(0000000000.000000) c 7FF#R4\n");
        let err = CanFrame {
            id: 0x4,
            extended: false,
            rtr: false,
            error: true,
            dlc: 8,
            data: [0, 0, 8, 0, 0, 0, 0, 0],
        };
        assert_eq!(
            line_of(0, "c", &err),
            "(0000000000.000000) c 20000004#0000080000000000\n"
        );
        let empty = CanFrame::new(0x1, &[]);
        assert_eq!(line_of(0, "c", &empty), "(0000000000.000000) c 001#\n");
    }

    #[test]
    fn cansend_style_frames_in_canplayer_lines_parse() {
        // Frame strings as given to `cansend` (can-utils README and lib.c examples).
        let cases: &[(&str, CanFrame)] = &[
            (
                "123#DEADBEEF",
                CanFrame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]),
            ),
            (
                "5A1#11.2233.44556677.88",
                CanFrame::new(0x5A1, &[0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77, 0x88]),
            ),
            ("123#", CanFrame::new(0x123, &[])),
            (
                "1F334455#1122334455667788",
                CanFrame::try_new(
                    0x1F33_4455,
                    true,
                    &[0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77, 0x88],
                )
                .unwrap(),
            ),
            ("00000123#", CanFrame::try_new(0x123, true, &[]).unwrap()),
            (
                "123#deadbeef",
                CanFrame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]),
            ),
            (
                "123#R",
                CanFrame {
                    rtr: true,
                    ..CanFrame::new(0x123, &[])
                },
            ),
            (
                "123#r",
                CanFrame {
                    rtr: true,
                    ..CanFrame::new(0x123, &[])
                },
            ),
            (
                "1F334455#R3",
                CanFrame {
                    rtr: true,
                    dlc: 3,
                    ..CanFrame::try_new(0x1F33_4455, true, &[]).unwrap()
                },
            ),
            (
                "20000080#0000000000000000",
                CanFrame {
                    id: 0x80,
                    extended: false,
                    rtr: false,
                    error: true,
                    dlc: 8,
                    data: [0; 8],
                },
            ),
        ];
        for (tok, want) in cases {
            let line = format!("(1436509052.249713) vcan0 {tok}");
            let (t, iface, f) = parse_candump_line(&line).unwrap().unwrap();
            assert_eq!(
                (t, iface, &f),
                (1_436_509_052_249_713_000, "vcan0", want),
                "{tok}"
            );
        }
        // canplayer input as candump -L -x / asc2log write it: direction flag, CRLF, comments.
        let log =
            "# a comment\n\n(1436509052.249713) vcan0 123#DEADBEEF R  \r\n(1.5) can1 7FF#01 T\n";
        let p = tmp_path("canplayer.log");
        std::fs::write(&p, log).unwrap();
        let got = read_candump(&p).unwrap();
        std::fs::remove_file(&p).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0.t_ns, 1_436_509_052_249_713_000);
        assert_eq!(got[0].1, "vcan0");
        assert_eq!(
            got[1].0,
            TimedFrame {
                t_ns: 1_500_000_000,
                frame: CanFrame::new(0x7FF, &[1])
            }
        );
        assert_eq!(got[1].1, "can1");
    }

    #[test]
    fn malformed_lines_are_refused_with_file_and_line() {
        let cases: &[(&str, &str)] = &[
            ("(1.000000) vcan0 123##1DEADBEEF", "CAN FD"),
            ("(1.000000) vcan0 123#DEADBEE", "odd number"),
            ("(1.000000) vcan0 123#112233445566778899", "more than 8"),
            ("(1.000000) vcan0 800#", "exceeds 0x7FF"),
            ("(1.000000) vcan0 12#00", "2 hex digits"),
            ("(1.000000) vcan0 40000000#", "bits above"),
            ("(1.000000) vcan0 123", "no '#'"),
            ("(1.000000) vcan0 123#R9", "not 0-8"),
            ("(1.000000) vcan0 20000001#R", "error frame cannot"),
            ("(1.000000) vcan0 123#1122334455667788_9", "len8_dlc"),
            ("(1.000000) vcan0 123#XY", "not a hex digit"),
            ("(1) vcan0 123#", "no '.'"),
            ("1.0 vcan0 123#", "parentheses"),
            ("(1.0000000000) vcan0 123#", "1 to 9"),
            ("(99999999999999.0) vcan0 123#", "64-bit"),
            ("(1.0) vcan0", "expected"),
            ("(1.0) vcan0 123# extra words", "after the frame"),
        ];
        for (i, (line, want)) in cases.iter().enumerate() {
            let p = tmp_path("bad.log");
            std::fs::write(&p, format!("(0.000000) vcan0 123#00\n\n{line}\n")).unwrap();
            let err = read_candump(&p).unwrap_err().to_string();
            std::fs::remove_file(&p).unwrap();
            let loc = format!("{}:3:", p.display());
            assert!(err.starts_with(&loc), "case {i}: {err}");
            assert!(err.contains(want), "case {i}: {err:?} lacks {want:?}");
        }
        let p = tmp_path("binary.log");
        std::fs::write(&p, b"(0.0) vcan0 123#\n\xff\xfe\n").unwrap();
        let err = read_candump(&p).unwrap_err().to_string();
        std::fs::remove_file(&p).unwrap();
        assert!(err.contains(":2: not UTF-8"), "{err}");
        let missing = tmp_path("missing.log");
        let err = read_candump(&missing).unwrap_err().to_string();
        assert!(err.contains(&missing.display().to_string()), "{err}");
    }

    fn arb_frame() -> impl Strategy<Value = CanFrame> {
        (
            any::<u32>(),
            0u8..3,
            any::<bool>(),
            0u8..=8,
            any::<[u8; 8]>(),
        )
            .prop_map(|(id, kind, rtr, dlc, mut data)| {
                for b in &mut data[usize::from(dlc)..] {
                    *b = 0;
                }
                let (extended, error) = match kind {
                    0 => (false, false),
                    1 => (true, false),
                    _ => (false, true),
                };
                let rtr = rtr && !error;
                if rtr {
                    data = [0; 8];
                }
                let id = if extended || error {
                    id & EFF_MASK
                } else {
                    id & SFF_MASK
                };
                CanFrame {
                    id,
                    extended,
                    rtr,
                    error,
                    dlc,
                    data,
                }
            })
    }

    proptest! {
        #[test]
        fn candump_line_round_trips_every_classic_frame(
            f in arb_frame(),
            t_us in 0u64..=18_000_000_000_000_000,
            iface in "[a-z][a-z0-9_-]{0,14}",
        ) {
            let line = line_of(t_us * 1000, &iface, &f);
            let parsed = parse_candump_line(&line).unwrap().unwrap();
            prop_assert_eq!(parsed, (t_us * 1000, iface.as_str(), f));
        }

        #[test]
        fn parse_candump_line_never_panics(s in "\\PC{0,60}") {
            let _ = parse_candump_line(&s);
        }

        #[test]
        fn parse_frame_token_never_panics(s in "[0-9A-Fa-f#R._]{0,30}") {
            let _ = parse_frame_token(&s);
        }
    }

    /// A small finished lockstep-shaped recording with the given frames.
    fn write_mcap(path: &Path, frames: &[TimedFrame], iface: &str) {
        use crate::recording::{RecorderOptions, RecordingMode, SessionRecorder};
        let mut rec = SessionRecorder::create(
            path,
            RecorderOptions::for_rig(
                &tankbench_rig::RigProfile::bundled(),
                RecordingMode::SocketCan,
                iface,
            ),
        )
        .unwrap();
        for tf in frames {
            rec.record(tf.t_ns, &tf.frame).unwrap();
        }
        rec.finish().unwrap();
    }

    fn sample_frames(n: usize, t0_ns: u64) -> Vec<TimedFrame> {
        use proptest::strategy::ValueTree;
        let mut runner = proptest::test_runner::TestRunner::deterministic();
        let strat = (arb_frame(), 0u64..3_000);
        let mut t = t0_ns;
        (0..n)
            .map(|_| {
                let (frame, dt_us) = strat.new_tree(&mut runner).unwrap().current();
                t += dt_us * 1_000;
                TimedFrame { t_ns: t, frame }
            })
            .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        #[test]
        fn export_then_import_round_trips_a_recording(frames in proptest::collection::vec((arb_frame(), 0u64..1_000_000), 1..60)) {
            let mut t = 1_436_509_052_000_000_000u64;
            let frames: Vec<TimedFrame> = frames.into_iter().map(|(frame, dt_us)| { t += dt_us * 1000; TimedFrame { t_ns: t, frame } }).collect();
            let mcap = tmp_path("rt.mcap");
            let log = tmp_path("rt.log");
            write_mcap(&mcap, &frames, "vcan0");
            let n = export_candump(&mcap, Some(&log), None).unwrap();
            prop_assert_eq!(n, frames.len() as u64);
            let back = read_candump(&log).unwrap();
            std::fs::remove_file(&mcap).unwrap();
            std::fs::remove_file(&log).unwrap();
            prop_assert_eq!(back.len(), frames.len());
            for ((got, iface), want) in back.iter().zip(&frames) {
                prop_assert_eq!(got, want);
                prop_assert_eq!(iface.as_str(), "vcan0");
            }
        }
    }

    #[test]
    fn export_uses_the_override_interface_and_leaves_no_temp_file() {
        let dir = tmp_path("dir");
        std::fs::create_dir_all(&dir).unwrap();
        let mcap = dir.join("s.mcap");
        write_mcap(&mcap, &sample_frames(10, 0), "vcan3");
        let log = dir.join("s.log");
        assert_eq!(export_candump(&mcap, Some(&log), Some("can7")).unwrap(), 10);
        let back = read_candump(&log).unwrap();
        assert!(back.iter().all(|(_, i)| i == "can7"));
        export_candump(&mcap, Some(&log), None).unwrap();
        assert!(
            read_candump(&log)
                .unwrap()
                .iter()
                .all(|(_, i)| i == "vcan3")
        );
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
        let err = export_candump(&dir.join("missing.mcap"), Some(&log), None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing.mcap"), "{err}");
        let err = export_candump(&mcap, Some(&dir.join("no/such/dir/x.log")), None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no/such/dir"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Issue 9: the reader used `read_until` on unbounded lines, so a file without newlines
    /// (a binary, a 1 GB line) was read whole into memory. A line is now at most
    /// MAX_LINE_LEN bytes, and a longer one is refused naming the file and line.
    #[test]
    fn a_line_longer_than_the_bound_is_refused_without_reading_it_whole() {
        let p = tmp_path("long-line");
        let mut text = String::from("(1.000000) vcan0 100#00\n");
        text.push_str(&"A".repeat(10 * MAX_LINE_LEN));
        std::fs::write(&p, &text).unwrap();
        let mut r = CandumpReader::open(&p).unwrap();
        assert!(r.next().unwrap().is_ok());
        let e = r.next().unwrap().unwrap_err();
        assert!(
            matches!(e, CandumpError::LineTooLong { line: 2, .. }),
            "{e}"
        );
        assert!(e.is_input());
        assert!(r.buf.capacity() <= 2 * MAX_LINE_LEN, "{}", r.buf.capacity());
        assert!(r.next().is_none());
        let _ = std::fs::remove_file(&p);
        let e = CandumpReader::open(&std::env::temp_dir()).err().unwrap();
        assert!(matches!(e, CandumpError::NotAFile { .. }), "{e}");
    }

    /// Issue 9: exporting a recording without frames exited 0 with an empty log. It is an
    /// error, and no file is written.
    #[test]
    fn exporting_zero_frames_is_an_error_and_writes_nothing() {
        use crate::recording::{RecorderOptions, RecordingMode, SessionRecorder};
        let mcap = tmp_path("empty.mcap");
        let rec = SessionRecorder::create(
            &mcap,
            RecorderOptions::for_rig(
                &tankbench_rig::RigProfile::bundled(),
                RecordingMode::SocketCan,
                "vcan0",
            ),
        )
        .unwrap();
        rec.finish().unwrap();
        let log = tmp_path("empty.log");
        let e = export_candump(&mcap, Some(&log), None).unwrap_err();
        let ce = e.downcast_ref::<CandumpError>().unwrap();
        assert!(matches!(ce, CandumpError::NoFrames { .. }), "{ce}");
        assert!(ce.is_input());
        assert!(e.to_string().contains("nothing to export"), "{e}");
        assert!(!log.exists());
        let _ = std::fs::remove_file(&mcap);
    }
}
