//! `bench dbc check|dump|decode`: what `cantools` does with a DBC, with tankbench's decoder.
//!
//! - `check FILE.dbc`: loads the file and reports what is supported and what is skipped, with
//!   reasons and lines; exit 2 when the file does not load (the error names file and line).
//! - `dump FILE.dbc`: messages and signals, as `cantools dump` lists them.
//! - `decode FILE.dbc LOG`: every frame of a candump `-L` log (classic and CAN FD lines) or of
//!   an MCAP recording (`/can/raw`), one line per frame, JSON (default) or CSV, streamed:
//!   memory stays flat whatever the log's length.
//!
//! JSON line shape: `{"t":1700000000.001,"interface":"can0","id":"0x064","extended":false,
//! "message":"FloatLE","signals":{...}}` where `t` is seconds (exact decimal of the
//! nanosecond time), `signals` is [`Database::write_json`]'s object (with `<Signal>_label`
//! beside each value-table signal unless `--no-labels`), and a frame that does not decode has
//! `"error"` instead of `message`/`signals` (unknown IDs are dropped with `--skip-unknown`).
//!
//! CSV: a header `t,interface,id,extended,message`, one column per signal of every message
//! (`Message.Signal`, and `Message.Signal_label` for signals with a value table), then
//! `error`; one row per frame, the cells of other messages empty. `--message` restricts both
//! the frames and the columns to the named messages.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use clap::Subcommand;
use tankbench_dbc::CanFrame;
use tankbench_dbc::generic::{
    Database, DbcError, DecodeError, JsonStyle, MessageDef, Mux, ParseOptions, SignalDef, ValueType,
};
use tankbench_dbc::json::write_number;

use crate::candump::{CandumpError, LineError, parse_candump_line, parse_timestamp};
use crate::recording::RecordError;
use crate::recording::reader::read_frames_streaming;

/// `bench dbc` subcommands.
#[derive(Debug, Subcommand)]
pub enum DbcCmd {
    /// Load a DBC file and report what is supported and what is skipped: counts of messages
    /// and signals, CAN FD and multiplexed messages, skipped messages with reasons, ignored
    /// records, warnings. Exit 0 when the file loads, 2 when it does not (naming the line).
    Check {
        /// The DBC file.
        dbc: PathBuf,
        /// Skip cantools' strict checks (overlapping signals become warnings, messages with
        /// a signal outside them are skipped), like `cantools --no-strict`.
        #[arg(long)]
        no_strict: bool,
    },
    /// Print the messages and signals of a DBC file, like `cantools dump`: ID, frame format,
    /// length, cycle time, senders, each signal as `start|size@order sign (factor,offset)
    /// [min|max] "unit"`, multiplexing and value tables.
    Dump {
        /// The DBC file.
        dbc: PathBuf,
        /// Skip cantools' strict checks (see `check`).
        #[arg(long)]
        no_strict: bool,
    },
    /// Decode a candump -L log (classic and CAN FD lines) or an MCAP recording (its /can/raw
    /// frames) with a DBC file, like `cantools decode`: one JSON line per frame (default) or
    /// CSV, to stdout, streamed.
    Decode {
        /// The DBC file.
        dbc: PathBuf,
        /// The log: candump -L text, or .mcap (recognised by its magic bytes).
        log: PathBuf,
        /// Write CSV (one column per signal) instead of JSON lines.
        #[arg(long)]
        csv: bool,
        /// Drop frames whose ID the DBC does not have (printed with an "error" otherwise).
        #[arg(long)]
        skip_unknown: bool,
        /// Do not write value-table labels beside the numbers.
        #[arg(long)]
        no_labels: bool,
        /// Decode only these messages (repeatable); with --csv, only their columns.
        #[arg(long, value_name = "NAME")]
        message: Vec<String>,
        /// Skip cantools' strict checks (see `check`).
        #[arg(long)]
        no_strict: bool,
    },
}

/// Why `bench dbc` failed. All but [`DbcToolError::Output`] are bad input (exit 2).
#[derive(Debug, thiserror::Error)]
pub enum DbcToolError {
    /// The DBC file does not load.
    #[error(transparent)]
    Dbc(#[from] DbcError),
    /// The candump log is unreadable or malformed.
    #[error(transparent)]
    Candump(#[from] CandumpError),
    /// The MCAP recording is unreadable, truncated or corrupt.
    #[error(transparent)]
    Recording(#[from] RecordError),
    /// A `--message` names no message of the DBC.
    #[error("{dbc}: no message named {name:?} (--message); close names: {close}")]
    NoSuchMessage {
        dbc: String,
        name: String,
        close: String,
    },
    /// Writing the output failed.
    #[error("writing the output: {0}")]
    Output(std::io::Error),
}

impl DbcToolError {
    /// True for the user's input at fault (exit code 2).
    pub fn is_input(&self) -> bool {
        !matches!(self, DbcToolError::Output(_))
    }
}

/// Runs a `bench dbc` subcommand, writing its report or decoded frames to `out`.
pub fn run(cmd: &DbcCmd, out: &mut dyn Write) -> Result<(), DbcToolError> {
    match cmd {
        DbcCmd::Check { dbc, no_strict } => {
            let db = load(dbc, *no_strict)?;
            check_report(&db, *no_strict, out).map_err(DbcToolError::Output)
        }
        DbcCmd::Dump { dbc, no_strict } => {
            let db = load(dbc, *no_strict)?;
            dump(&db, out).map_err(DbcToolError::Output)
        }
        DbcCmd::Decode {
            dbc,
            log,
            csv,
            skip_unknown,
            no_labels,
            message,
            no_strict,
        } => {
            let db = load(dbc, *no_strict)?;
            let options = DecodeOptions {
                csv: *csv,
                skip_unknown: *skip_unknown,
                style: if *no_labels {
                    JsonStyle::Numbers
                } else {
                    JsonStyle::Labels
                },
                messages: message.clone(),
            };
            decode(&db, log, &options, out)
        }
    }
}

fn load(path: &Path, no_strict: bool) -> Result<Database, DbcError> {
    Database::from_file_with(path, ParseOptions { strict: !no_strict })
}

/// The `check` report.
pub fn check_report(db: &Database, no_strict: bool, out: &mut dyn Write) -> std::io::Result<()> {
    let ms = db.messages();
    let signals: usize = ms.iter().map(|m| m.signals.len()).sum();
    let count = |f: &dyn Fn(&SignalDef) -> bool| -> usize {
        ms.iter().flat_map(|m| &m.signals).filter(|s| f(s)).count()
    };
    let fd: Vec<&MessageDef> = db.fd_messages().collect();
    let muxed = ms.iter().filter(|m| m.is_multiplexed()).count();
    let extended = ms.iter().filter(|m| m.extended).count();
    let report = db.report();
    writeln!(
        out,
        "{}: loads{}",
        db.origin(),
        if no_strict {
            " (strict checks off)"
        } else {
            " (strict checks, as cantools)"
        }
    )?;
    writeln!(
        out,
        "  messages: {} loaded ({} standard ID, {extended} extended ID; {} CAN FD; {muxed} multiplexed), {} skipped, {} ignored",
        ms.len(),
        ms.len() - extended,
        fd.len(),
        report.skipped.len(),
        report.ignored.len()
    )?;
    writeln!(
        out,
        "  signals: {signals} ({} IEEE float, {} of 54-64 bits, {} with a value table, {} multiplexed)",
        count(&|s| s.value_type != ValueType::Integer),
        count(&|s| s.size >= 54),
        count(&|s| !s.values.is_empty()),
        count(&|s| s.mux != Mux::Always),
    )?;
    if !fd.is_empty() {
        writeln!(
            out,
            "  CAN FD messages (decoded here; classic-CAN transports and recorders skip them):"
        )?;
        for m in &fd {
            writeln!(
                out,
                "    line {}: {} ({}, {} bytes)",
                m.line,
                m.name,
                id_text(m.id, m.extended),
                m.dlc
            )?;
        }
    }
    if !report.skipped.is_empty() {
        writeln!(out, "  skipped messages:")?;
        for s in &report.skipped {
            writeln!(
                out,
                "    line {}: {} ({}): {}",
                s.line,
                s.name,
                id_text(s.id, s.extended),
                s.reason
            )?;
        }
    }
    if !report.ignored.is_empty() {
        writeln!(out, "  ignored:")?;
        for i in &report.ignored {
            writeln!(out, "    {i}")?;
        }
    }
    if !report.warnings.is_empty() {
        writeln!(out, "  warnings:")?;
        for w in &report.warnings {
            writeln!(out, "    {w}")?;
        }
    }
    Ok(())
}

fn id_text(id: u32, extended: bool) -> String {
    if extended {
        format!("0x{id:08X}, extended")
    } else {
        format!("0x{id:03X}")
    }
}

/// The DBC multiplexer marker of a signal (`M`, `m3`, `m3M`), resolved: the values it is
/// present for, named by its multiplexor.
fn mux_text(m: &MessageDef, s: &SignalDef) -> String {
    let mut t = String::new();
    if s.is_multiplexor {
        t.push_str(" multiplexor");
    }
    match &s.mux {
        Mux::Always => {}
        Mux::Never => t.push_str(" (never decoded: its multiplexing does not resolve)"),
        Mux::When {
            multiplexor,
            ranges,
        } => {
            let r: Vec<String> = ranges
                .iter()
                .map(|(a, b)| {
                    if a == b {
                        a.to_string()
                    } else {
                        format!("{a}-{b}")
                    }
                })
                .collect();
            t.push_str(&format!(
                " when {} = {}",
                m.signals[*multiplexor].name,
                r.join(", ")
            ));
        }
    }
    t
}

/// The `dump` listing.
pub fn dump(db: &Database, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(
        out,
        "================================= Messages ================================="
    )?;
    for m in db.messages() {
        writeln!(out)?;
        writeln!(
            out,
            "  ------------------------------------------------------------------------"
        )?;
        writeln!(out)?;
        writeln!(out, "  Name:       {}", m.name)?;
        writeln!(
            out,
            "  Id:         0x{:x}{}",
            m.id,
            if m.extended { " (extended)" } else { "" }
        )?;
        writeln!(
            out,
            "  Length:     {} bytes{}",
            m.dlc,
            if m.is_fd() { " (CAN FD)" } else { "" }
        )?;
        writeln!(
            out,
            "  Cycle time: {} ms",
            m.cycle_time_ms
                .map_or_else(|| "-".to_string(), |c| c.to_string())
        )?;
        writeln!(out, "  Senders:    {}", m.senders.join(", "))?;
        if !m.comment.is_empty() {
            writeln!(out, "  Comment:    {}", m.comment.replace('\n', " "))?;
        }
        writeln!(out, "  Signals:")?;
        for s in &m.signals {
            let float = match s.value_type {
                ValueType::Integer => "",
                ValueType::Float32 => " float32",
                ValueType::Float64 => " float64",
            };
            writeln!(
                out,
                "    {} : {}|{}@{}{} ({},{}) [{}|{}] {:?}{float}{}{}",
                s.name,
                s.start_bit,
                s.size,
                if s.little_endian { 1 } else { 0 },
                if s.signed { '-' } else { '+' },
                s.factor,
                s.offset,
                s.min,
                s.max,
                s.unit,
                mux_text(m, s),
                if s.receivers.is_empty() {
                    String::new()
                } else {
                    format!(" -> {}", s.receivers.join(", "))
                }
            )?;
            for (v, l) in &s.values {
                writeln!(out, "        {v} {l}")?;
            }
        }
    }
    writeln!(out)?;
    writeln!(
        out,
        "  ------------------------------------------------------------------------"
    )?;
    Ok(())
}

/// How `decode` writes.
#[derive(Clone, Debug)]
pub struct DecodeOptions {
    /// CSV instead of JSON lines.
    pub csv: bool,
    /// Drop frames with an ID the DBC does not have.
    pub skip_unknown: bool,
    /// Labels beside numbers or numbers only.
    pub style: JsonStyle,
    /// Only these messages (all when empty).
    pub messages: Vec<String>,
}

/// One frame of a log: classic, or a CAN FD payload.
enum LogFrame {
    Classic(CanFrame),
    Fd {
        id: u32,
        extended: bool,
        data: [u8; 64],
        len: usize,
    },
}

impl LogFrame {
    fn id(&self) -> (u32, bool) {
        match self {
            LogFrame::Classic(f) => (f.id, f.extended),
            LogFrame::Fd { id, extended, .. } => (*id, *extended),
        }
    }
}

const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Decodes every frame of `log` (candump -L or MCAP) to `out`.
pub fn decode(
    db: &Database,
    log: &Path,
    options: &DecodeOptions,
    out: &mut dyn Write,
) -> Result<(), DbcToolError> {
    let mut only: Vec<usize> = Vec::new();
    for name in &options.messages {
        match db.messages().iter().position(|m| &m.name == name) {
            Some(i) => only.push(i),
            None => {
                return Err(DbcToolError::NoSuchMessage {
                    dbc: db.origin().to_string(),
                    name: name.clone(),
                    close: close_names(name, db),
                });
            }
        }
    }
    let mut w = BufWriter::with_capacity(256 * 1024, out);
    let mut sink = Sink::new(db, options, &only);
    if options.csv {
        sink.csv_header(&mut w).map_err(DbcToolError::Output)?;
    }
    let mut magic = [0u8; 8];
    let is_mcap = File::open(log)
        .and_then(|mut f| f.read(&mut magic))
        .map(|n| n == 8 && &magic == MCAP_MAGIC)
        .unwrap_or(false);
    if is_mcap {
        for tf in read_frames_streaming(log) {
            let tf = tf?;
            sink.frame(tf.t_ns, "", &LogFrame::Classic(tf.frame), &mut w)
                .map_err(DbcToolError::Output)?;
        }
    } else {
        read_candump(log, |t_ns, iface, frame| {
            sink.frame(t_ns, iface, &frame, &mut w)
        })?;
    }
    w.flush().map_err(DbcToolError::Output)
}

fn close_names(name: &str, db: &Database) -> String {
    let mut v: Vec<(usize, &str)> = db
        .messages()
        .iter()
        .map(|m| {
            let common = name
                .to_lowercase()
                .chars()
                .zip(m.name.to_lowercase().chars())
                .take_while(|(a, b)| a == b)
                .count();
            (usize::MAX - common, m.name.as_str())
        })
        .collect();
    v.sort();
    let names: Vec<&str> = v.iter().take(5).map(|(_, n)| *n).collect();
    if names.is_empty() {
        "(none)".to_string()
    } else {
        names.join(", ")
    }
}

/// Streams a candump -L log: classic lines through [`parse_candump_line`], CAN FD lines
/// (`ID##F<data>`) through [`parse_fd_token`].
fn read_candump(
    path: &Path,
    mut each: impl FnMut(u64, &str, LogFrame) -> std::io::Result<()>,
) -> Result<(), DbcToolError> {
    let read_err = |source| CandumpError::Read {
        path: path.to_owned(),
        source,
    };
    let file = File::open(path).map_err(read_err)?;
    let mut reader = BufReader::with_capacity(256 * 1024, file);
    let mut buf = Vec::with_capacity(256);
    let mut line_no = 0u64;
    loop {
        buf.clear();
        if reader.read_until(b'\n', &mut buf).map_err(read_err)? == 0 {
            return Ok(());
        }
        line_no += 1;
        let line_err = |reason| CandumpError::Line {
            path: path.to_owned(),
            line: line_no,
            reason,
        };
        let text = std::str::from_utf8(&buf).map_err(|_| CandumpError::NotText {
            path: path.to_owned(),
            line: line_no,
        })?;
        let (t_ns, iface, frame) = match parse_candump_line(text) {
            Ok(None) => continue,
            Ok(Some((t, iface, f))) => (t, iface, LogFrame::Classic(f)),
            Err(LineError::CanFd(_)) => {
                let (t, iface, f) = parse_fd_line(text).map_err(line_err)?;
                (t, iface, f)
            }
            Err(e) => return Err(line_err(e).into()),
        };
        each(t_ns, iface, frame).map_err(DbcToolError::Output)?;
    }
}

/// A candump -L line carrying a CAN FD frame: `(t) iface ID##F<data>` (and an optional
/// direction flag, as for classic lines).
fn parse_fd_line(text: &str) -> Result<(u64, &str, LogFrame), LineError> {
    let trimmed = text.trim();
    let mut toks = trimmed.split_ascii_whitespace();
    let (Some(ts), Some(iface), Some(tok)) = (toks.next(), toks.next(), toks.next()) else {
        return Err(LineError::Shape(trimmed.to_owned()));
    };
    match (toks.next(), toks.next()) {
        (None, _) | (Some("R" | "T"), None) => {}
        (Some(extra), _) => return Err(LineError::Trailing(extra.to_owned())),
    }
    let t_ns = parse_timestamp(ts)?;
    Ok((t_ns, iface, parse_fd_token(tok)?))
}

/// The CAN FD payload lengths.
const FD_LENGTHS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// Parses a CAN FD frame token as can-utils writes it: `123##1DEADBEEF` (3 hex digits for a
/// standard ID, 8 for an extended one, `##`, one hex digit of flags, the data in hex with
/// optional `.` separators, 0 to 64 bytes of a valid FD length).
fn parse_fd_token(tok: &str) -> Result<LogFrame, LineError> {
    let bad = |reason: String| LineError::Frame {
        text: tok.to_owned(),
        reason,
    };
    let (id_txt, rest) = tok
        .split_once("##")
        .ok_or_else(|| bad("no '##' after the identifier".into()))?;
    if id_txt.is_empty() || !id_txt.bytes().all(|c| c.is_ascii_hexdigit()) {
        return Err(bad("the identifier is not hex digits".into()));
    }
    let id = u32::from_str_radix(id_txt, 16).map_err(|_| bad("identifier out of range".into()))?;
    let extended = match id_txt.len() {
        3 if id <= 0x7FF => false,
        8 if id <= 0x1FFF_FFFF => true,
        3 | 8 => return Err(bad(format!("identifier 0x{id:X} out of range"))),
        n => {
            return Err(bad(format!(
                "the identifier has {n} hex digits: 3 (standard) or 8 (extended) expected"
            )));
        }
    };
    let mut chars = rest.bytes();
    match chars.next() {
        Some(c) if c.is_ascii_hexdigit() => {}
        _ => return Err(bad("a flags digit must follow '##'".into())),
    }
    let hex: Vec<u8> = chars.filter(|&c| c != b'.').collect();
    if !hex.len().is_multiple_of(2) || !hex.iter().all(u8::is_ascii_hexdigit) {
        return Err(bad("the data is not pairs of hex digits".into()));
    }
    let len = hex.len() / 2;
    if !FD_LENGTHS.contains(&len) {
        return Err(bad(format!("{len} data bytes is not a CAN FD length")));
    }
    let mut data = [0u8; 64];
    for (i, pair) in hex.chunks(2).enumerate() {
        let s = std::str::from_utf8(pair).unwrap_or("00");
        data[i] = u8::from_str_radix(s, 16).map_err(|_| bad("bad hex".into()))?;
    }
    Ok(LogFrame::Fd {
        id,
        extended,
        data,
        len,
    })
}

/// Writes decoded frames as JSON lines or CSV rows.
struct Sink<'a> {
    db: &'a Database,
    options: &'a DecodeOptions,
    /// Message indices to decode (all when empty).
    only: &'a [usize],
    line: Vec<u8>,
    /// CSV: first column (after the fixed ones) of each message, by message index; `None`
    /// when the message has no columns.
    columns: Vec<Option<usize>>,
    /// CSV: the signal cells of the current row.
    row: Vec<Vec<u8>>,
    scratch: Vec<u8>,
}

/// The fixed CSV columns before the signal columns.
const CSV_FIXED: [&str; 5] = ["t", "interface", "id", "extended", "message"];

impl<'a> Sink<'a> {
    fn new(db: &'a Database, options: &'a DecodeOptions, only: &'a [usize]) -> Sink<'a> {
        let mut columns = vec![None; db.messages().len()];
        let mut cells = 0;
        for (i, m) in db.messages().iter().enumerate() {
            if !only.is_empty() && !only.contains(&i) {
                continue;
            }
            columns[i] = Some(cells);
            for s in &m.signals {
                cells += 1;
                if label_column(s, options.style) {
                    cells += 1;
                }
            }
        }
        Sink {
            db,
            options,
            only,
            line: Vec::with_capacity(1024),
            columns,
            row: vec![Vec::new(); cells],
            scratch: Vec::new(),
        }
    }

    fn csv_header(&self, w: &mut dyn Write) -> std::io::Result<()> {
        let mut cols: Vec<String> = CSV_FIXED.iter().map(|s| s.to_string()).collect();
        for (i, m) in self.db.messages().iter().enumerate() {
            if self.columns[i].is_none() {
                continue;
            }
            for s in &m.signals {
                cols.push(format!("{}.{}", m.name, s.name));
                if label_column(s, self.options.style) {
                    cols.push(format!("{}.{}_label", m.name, s.name));
                }
            }
        }
        cols.push("error".into());
        let quoted: Vec<String> = cols.iter().map(|c| csv_quote(c)).collect();
        writeln!(w, "{}", quoted.join(","))
    }

    fn frame(
        &mut self,
        t_ns: u64,
        iface: &str,
        frame: &LogFrame,
        w: &mut dyn Write,
    ) -> std::io::Result<()> {
        let (id, extended) = frame.id();
        if !self.only.is_empty() {
            let wanted = self.db.message_by_id(id, extended).is_some_and(|m| {
                self.only
                    .iter()
                    .any(|&i| std::ptr::eq(&self.db.messages()[i], m))
            });
            if !wanted {
                return Ok(());
            }
        }
        if self.options.csv {
            self.csv_row(t_ns, iface, frame, w)
        } else {
            self.json_line(t_ns, iface, frame, w)
        }
    }

    fn json_line(
        &mut self,
        t_ns: u64,
        iface: &str,
        frame: &LogFrame,
        w: &mut dyn Write,
    ) -> std::io::Result<()> {
        let (id, extended) = frame.id();
        self.scratch.clear();
        let decoded = match frame {
            LogFrame::Classic(f) => self.db.write_json(f, &mut self.scratch, self.options.style),
            LogFrame::Fd { data, len, .. } => self.db.write_json_data(
                id,
                extended,
                &data[..*len],
                &mut self.scratch,
                self.options.style,
            ),
        };
        if self.options.skip_unknown && matches!(decoded, Err(DecodeError::UnknownId { .. })) {
            return Ok(());
        }
        let l = &mut self.line;
        l.clear();
        l.extend_from_slice(b"{\"t\":");
        push_seconds(l, t_ns);
        if !iface.is_empty() {
            l.extend_from_slice(b",\"interface\":");
            push_json_string(l, iface);
        }
        l.extend_from_slice(b",\"id\":\"");
        l.extend_from_slice(id_hex(id, extended).as_bytes());
        l.extend_from_slice(b"\",\"extended\":");
        l.extend_from_slice(if extended { b"true" } else { b"false" });
        match decoded {
            Ok(m) => {
                l.extend_from_slice(b",\"message\":");
                push_json_string(l, &m.name);
                l.extend_from_slice(b",\"signals\":");
                l.extend_from_slice(&self.scratch);
            }
            Err(e) => {
                l.extend_from_slice(b",\"error\":");
                push_json_string(l, &e.to_string());
            }
        }
        l.extend_from_slice(b"}\n");
        w.write_all(l)
    }

    fn csv_row(
        &mut self,
        t_ns: u64,
        iface: &str,
        frame: &LogFrame,
        w: &mut dyn Write,
    ) -> std::io::Result<()> {
        let (id, extended) = frame.id();
        let decoded = match frame {
            LogFrame::Classic(f) => self.db.decode(f),
            LogFrame::Fd { data, len, .. } => self.db.decode_data(id, extended, &data[..*len]),
        };
        if self.options.skip_unknown && matches!(decoded, Err(DecodeError::UnknownId { .. })) {
            return Ok(());
        }
        for c in &mut self.row {
            c.clear();
        }
        let l = &mut self.line;
        l.clear();
        push_seconds(l, t_ns);
        l.push(b',');
        l.extend_from_slice(csv_quote(iface).as_bytes());
        l.push(b',');
        l.extend_from_slice(id_hex(id, extended).as_bytes());
        l.extend_from_slice(if extended { b",true," } else { b",false," });
        let mut error = String::new();
        match &decoded {
            Ok(d) => {
                l.extend_from_slice(csv_quote(d.name()).as_bytes());
                let index = self
                    .db
                    .messages()
                    .iter()
                    .position(|m| std::ptr::eq(m, d.message));
                if let Some(mut col) = index.and_then(|i| self.columns[i]) {
                    for s in &d.message.signals {
                        let v = d.values.iter().find(|v| std::ptr::eq(v.signal, s));
                        if let Some(v) = v {
                            write_number(s, v.bits, &mut self.row[col]);
                        }
                        col += 1;
                        if label_column(s, self.options.style) {
                            if let Some(label) = v.and_then(|v| v.label) {
                                self.row[col].extend_from_slice(csv_quote(label).as_bytes());
                            }
                            col += 1;
                        }
                    }
                }
            }
            Err(e) => error = e.to_string(),
        }
        for c in &self.row {
            l.push(b',');
            l.extend_from_slice(c);
        }
        l.push(b',');
        l.extend_from_slice(csv_quote(&error).as_bytes());
        l.push(b'\n');
        w.write_all(l)
    }
}

fn label_column(s: &SignalDef, style: JsonStyle) -> bool {
    style == JsonStyle::Labels && !s.values.is_empty()
}

/// `0x123` for a standard ID, `0x1FFFFFFF` (8 digits) for an extended one.
fn id_hex(id: u32, extended: bool) -> String {
    if extended {
        format!("0x{id:08X}")
    } else {
        format!("0x{id:03X}")
    }
}

/// Appends nanoseconds as seconds, the exact decimal without trailing zeros.
fn push_seconds(out: &mut Vec<u8>, t_ns: u64) {
    let secs = t_ns / 1_000_000_000;
    let mut frac = t_ns % 1_000_000_000;
    out.extend_from_slice(itoa::Buffer::new().format(secs).as_bytes());
    if frac == 0 {
        return;
    }
    let mut digits = 9;
    while frac.is_multiple_of(10) {
        frac /= 10;
        digits -= 1;
    }
    out.push(b'.');
    let s = itoa::Buffer::new().format(frac).to_string();
    for _ in s.len()..digits {
        out.push(b'0');
    }
    out.extend_from_slice(s.as_bytes());
}

fn push_json_string(out: &mut Vec<u8>, s: &str) {
    // serde_json's escaping; strings here are names and error messages.
    out.extend_from_slice(
        serde_json::to_string(s)
            .unwrap_or_else(|_| "\"\"".to_string())
            .as_bytes(),
    );
}

/// A CSV cell: as is, or in double quotes (quotes doubled) when it holds a comma, quote or
/// line break (RFC 4180).
fn csv_quote(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../dbc/tests/fixtures")
            .join(name)
    }

    fn features() -> Database {
        Database::from_file(&fixture("features.dbc")).unwrap_or_else(|e| panic!("{e}"))
    }

    fn run_to_string(cmd: &DbcCmd) -> Result<String, DbcToolError> {
        let mut out = Vec::new();
        run(cmd, &mut out)?;
        Ok(String::from_utf8(out).unwrap_or_default())
    }

    #[test]
    fn check_reports_counts_can_fd_messages_and_ignored_records() {
        let text = run_to_string(&DbcCmd::Check {
            dbc: fixture("features.dbc"),
            no_strict: false,
        })
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(
            text.contains("features.dbc: loads (strict checks, as cantools)"),
            "{text}"
        );
        assert!(
            text.contains("13 loaded (11 standard ID, 2 extended ID; 2 CAN FD; 2 multiplexed)"),
            "{text}"
        );
        assert!(text.contains("6 IEEE float"), "{text}");
        assert!(text.contains("line 63: FdMsg (0x06D, 64 bytes)"), "{text}");
        assert!(
            text.contains("VECTOR__INDEPENDENT_SIG_MSG (line 74)"),
            "{text}"
        );
    }

    #[test]
    fn check_of_a_file_that_does_not_load_is_an_input_error_naming_file_and_line() {
        let e = run_to_string(&DbcCmd::Check {
            dbc: fixture("chrysler_cusw.dbc"),
            no_strict: false,
        })
        .unwrap_err();
        assert!(e.is_input());
        assert!(
            e.to_string()
                .contains("chrysler_cusw.dbc:182: message BSM_LEFT"),
            "{e}"
        );
        let e = run_to_string(&DbcCmd::Check {
            dbc: fixture("no-such.dbc"),
            no_strict: false,
        })
        .unwrap_err();
        assert!(e.is_input() && e.to_string().contains("no-such.dbc"), "{e}");
    }

    #[test]
    fn dump_lists_ids_lengths_signals_multiplexing_and_value_tables() {
        let mut out = Vec::new();
        dump(&features(), &mut out).unwrap_or_else(|e| panic!("{e}"));
        let text = String::from_utf8(out).unwrap_or_default();
        for want in [
            "Name:       ExtMuxed",
            "Id:         0x15f (extended)",
            "Length:     64 bytes (CAN FD)",
            "Cycle time: 50 ms",
            "    Sel : 0|8@1+ (1,0) [0|0] \"\" multiplexor -> GW",
            "    LeafB : 8|8@1- (0.25,0) [0|0] \"\" when Mid = 3-5 -> GW",
            "    F32M2 : 39|32@0- (2,-1) [0|0] \"\" float32 -> GW",
            "        255 not_available",
        ] {
            assert!(text.contains(want), "missing {want:?} in\n{text}");
        }
    }

    #[test]
    fn can_fd_tokens_parse_as_can_utils_writes_them() {
        let Ok(LogFrame::Fd {
            id,
            extended,
            data,
            len,
        }) = parse_fd_token("06D##1DEADBEEF00000000.0102030405060708")
        else {
            panic!("token")
        };
        assert_eq!((id, extended, len), (0x6D, false, 16));
        assert_eq!(&data[..5], &[0xDE, 0xAD, 0xBE, 0xEF, 0]);
        let Ok(LogFrame::Fd {
            extended: true,
            len: 0,
            ..
        }) = parse_fd_token("1FFFFFFF##0")
        else {
            panic!("empty extended")
        };
        for (bad, why) in [
            ("123#00", "no '##'"),
            ("123##", "flags"),
            ("123##1ABC", "pairs"),
            ("123##100000000000000000000", "not a CAN FD length"),
            ("800##100", "out of range"),
            ("12##100", "3 (standard) or 8 (extended)"),
        ] {
            let e = parse_fd_token(bad).map(|_| ()).unwrap_err().to_string();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn times_print_as_exact_seconds() {
        for (ns, want) in [
            (0, "0"),
            (1_700_000_000_001_000_000, "1700000000.001"),
            (5, "0.000000005"),
            (1_500_000_000, "1.5"),
        ] {
            let mut out = Vec::new();
            push_seconds(&mut out, ns);
            assert_eq!(String::from_utf8(out).unwrap_or_default(), want);
        }
        assert_eq!(csv_quote("a,b"), "\"a,b\"");
        assert_eq!(csv_quote("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_quote("plain"), "plain");
    }

    fn decode_log(log: &str, options: DecodeOptions) -> Result<String, DbcToolError> {
        let dir = std::env::temp_dir().join(format!("tankbench-dbc-tool-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(DbcToolError::Output)?;
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let path = dir.join(format!("{n}.log"));
        std::fs::write(&path, log).map_err(DbcToolError::Output)?;
        let mut out = Vec::new();
        let r = decode(&features(), &path, &options, &mut out);
        let _ = std::fs::remove_file(&path);
        // Removed by the last test to finish (it fails while other files remain).
        let _ = std::fs::remove_dir(&dir);
        r.map(|()| String::from_utf8(out).unwrap_or_default())
    }

    fn options() -> DecodeOptions {
        DecodeOptions {
            csv: false,
            skip_unknown: false,
            style: JsonStyle::Labels,
            messages: Vec::new(),
        }
    }

    const LOG: &str = "(1700000000.000100) can0 0000015F#0100000000000000\n\
        (1700000000.000200) can1 123#01\n\
        # a comment\n\
        (1700000000.000300) can0 06D##0000102030405060708090A0B0C0D0E0F101112131415161718191A1B1C1D1E1F202122232425262728292A2B2C2D2E2F303132333435363738393A3B3C3D3E3F\n\
        (1700000000.000400) can0 06A#0A\n";

    #[test]
    fn decode_writes_one_json_line_per_frame_with_labels_and_errors() {
        let text = decode_log(LOG, options()).unwrap_or_else(|e| panic!("{e}"));
        let lines: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
            .collect();
        assert_eq!(lines.len(), 4, "{text}");
        assert_eq!(lines[0]["message"], "ExtMuxed");
        assert_eq!(lines[0]["id"], "0x0000015F");
        assert_eq!(lines[0]["extended"], true);
        assert_eq!(lines[0]["signals"]["Sel"], 1);
        assert_eq!(lines[0]["signals"]["Sel_label"], "beta");
        assert_eq!(lines[0]["signals"]["Switch_label"], "off");
        assert!(
            lines[0]["t"]
                .as_f64()
                .is_some_and(|t| (t - 1_700_000_000.000_1).abs() < 1e-6)
        );
        assert_eq!(lines[1]["interface"], "can1");
        assert!(
            lines[1]["error"]
                .as_str()
                .is_some_and(|e| e.contains("no such message")),
            "{text}"
        );
        assert_eq!(lines[2]["message"], "FdMsg");
        assert_eq!(lines[2]["signals"]["Head"], 0x0100);
        assert!(
            lines[3]["error"]
                .as_str()
                .is_some_and(|e| e.contains("DLC 1, the DBC says 8")),
            "{text}"
        );
        // --skip-unknown drops the unknown ID only; --message keeps the named messages.
        let skipped = decode_log(
            LOG,
            DecodeOptions {
                skip_unknown: true,
                ..options()
            },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(skipped.lines().count(), 3);
        let only = decode_log(
            LOG,
            DecodeOptions {
                messages: vec!["FdMsg".into()],
                ..options()
            },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(only.lines().count(), 1);
        assert!(only.contains("\"FdMsg\""));
        let numbers = decode_log(
            LOG,
            DecodeOptions {
                style: JsonStyle::Numbers,
                ..options()
            },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(!numbers.contains("_label"));
    }

    #[test]
    fn decode_writes_csv_with_a_column_per_signal_and_label() {
        let text = decode_log(
            LOG,
            DecodeOptions {
                csv: true,
                messages: vec!["ExtMuxed".into(), "IntScaled".into()],
                ..options()
            },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let rows: Vec<&str> = text.lines().collect();
        assert_eq!(
            rows[0],
            "t,interface,id,extended,message,IntScaled.Temp,IntScaled.Temp_label,IntScaled.Twice,IntScaled.Big,ExtMuxed.Sel,ExtMuxed.Sel_label,ExtMuxed.A,ExtMuxed.B,ExtMuxed.Switch,ExtMuxed.Switch_label,ExtMuxed.Common,error"
        );
        assert_eq!(
            rows[1],
            "1700000000.0001,can0,0x0000015F,true,ExtMuxed,,,,,1,beta,,0,0,off,0,"
        );
        assert_eq!(
            rows[2],
            "1700000000.0004,can0,0x06A,false,,,,,,,,,,,,,\"frame 0x6A (IntScaled): DLC 1, the DBC says 8\""
        );
        assert_eq!(rows.len(), 3, "{text}");
    }

    #[test]
    fn a_bad_log_line_or_message_name_is_an_input_error_naming_it() {
        let e = decode_log("(1.0) can0 123#0\n", options()).unwrap_err();
        assert!(e.is_input() && e.to_string().contains(":1:"), "{e}");
        let e = decode_log("(1.0) can0 06D##0ABC\n", options()).unwrap_err();
        assert!(e.to_string().contains("pairs of hex digits"), "{e}");
        let e = decode_log(
            LOG,
            DecodeOptions {
                messages: vec!["FdMgs".into()],
                ..options()
            },
        )
        .unwrap_err();
        assert!(e.is_input() && e.to_string().contains("\"FdMgs\""), "{e}");
    }
}
