//! Run-time decoder for any DBC file: recordings and rigs that bring their own DBC.
//!
//! The model ([`MessageDef`], [`SignalDef`]) and its validation are shared with the code
//! generator of [`crate::msg`], so for tank.dbc both decode, encode and print JSON
//! bit-identically (tested). The JSON shape is documented in [`crate::json`].
//!
//! ## What is loaded, as cantools 45 does (`strict=True` unless [`ParseOptions::strict`] is off)
//!
//! - **IDs**: bit 31 of the DBC ID marks an extended ID. A standard ID above 0x7FF (without bit
//!   31) and an extended ID above 0x1FFF_FFFF refuse the file, naming the message and its line
//!   (cantools: "Standard frame id ... is more than 11 bits").
//! - **Byte orders**: Intel (`@1`) and Motorola (`@0`, start bit = MSB in sawtooth numbering).
//! - **Widths** 1..=64 bits. A signal must lie within its message's length; in strict mode two
//!   signals that can be present in the same frame must not share a bit (signals under
//!   different values of the same multiplexor may). Both refuse the file in strict mode, as
//!   cantools does; in non-strict mode an overlap is a warning and a message with a signal
//!   outside it is skipped.
//! - **Multiplexing**: simple (`M` / `mN`) and extended (`SG_MUL_VAL_`, `mNM`), resolved the
//!   way cantools resolves them ([`Mux`]).
//! - **IEEE floats** (`SIG_VALTYPE_` 1 = float32, 2 = float64) ([`ValueType`]).
//! - **CAN FD**: messages up to 64 bytes are loaded; [`MessageDef::is_fd`] is true for a
//!   length above 8 or a `VFrameFormat` of `StandardCAN_FD`/`ExtendedCAN_FD` (cantools only
//!   looks at `VFrameFormat`).
//! - `VECTOR__INDEPENDENT_SIG_MSG` (Vector's holder of unassigned signals) is not a message
//!   and is ignored.
//! - `SystemMessageLongSymbol` / `SystemSignalLongSymbol` attributes rename, as in cantools.
//! - Duplicate message IDs or names: a warning; lookups find the last one, as cantools does.
//!
//! Differences from cantools, on purpose: a message this crate cannot represent (a signal
//! wider than 64 bits, a float signal that is not 32/64 bits wide, a length above 64 bytes, a
//! non-finite factor or offset) is skipped with a reason instead of loaded; `VAL_` and
//! `SIG_VALTYPE_` entries naming no signal are warnings (cantools refuses the file); two
//! signals of one message with the same name refuse the file (cantools keeps the last); a
//! multiplexor value no signal is defined for decodes the multiplexor and the unmultiplexed
//! signals (cantools raises "expected multiplexer id ..."); with strict checks off, a message
//! whose signals overlap decodes (cantools loads it but cannot decode it).
//!
//! ## Values (cantools `decode(scaling=True)` semantics)
//!
//! A raw value is exact to 64 bits. The physical [`Value`] is an integer when the signal is an
//! integer signal and both factor and offset are whole numbers (cantools' identity and
//! `LinearIntegerConversion`), computed exactly; otherwise a float `raw * factor + offset`
//! (floats: the IEEE value, scaled the same way).
//!
//! ## Encoding
//!
//! Rounds to the nearest raw value (half away from zero) and saturates to the raw range and
//! to `[min|max]`; `[min|max]` with `min == max` (the usual `[0|0]`) means "no physical
//! range", and a physical range that does not overlap the raw range is ignored. NaN encodes
//! as raw 0 (clamped into the allowed range). Float signals store `(physical - offset) /
//! factor` clamped to `[min|max]` (NaN stays NaN).
//!
//! ## API
//!
//! - [`Database::decode`] / [`Database::decode_data`]: typed values ([`Value`]) with labels.
//! - [`Database::write_json`] / [`Database::write_json_data`]: the recorder's hot path, one
//!   compact JSON object per frame from per-message plans built at load time, no allocation
//!   per frame.
//! - [`Database::signal`]: a [`SignalBinding`] to read one signal repeatedly (the diag node).
//! - Classic CAN users: [`CanFrame`] is classic (8 bytes), so the `CanFrame` methods never
//!   match a CAN FD message ([`MessageDef::is_fd`]); [`Database::classic_only`] drops them
//!   with a warning naming each, [`Database::fd_messages`] lists them.

use std::collections::HashMap;
use std::path::Path;

pub use crate::codegen_shared::{
    DbcError, LoadReport, LoadWarning, MessageDef, Mux, NamedValueTable, ParseOptions, RawBounds,
    SignalDef, SkippedMessage, Value, ValueType,
};
use crate::codegen_shared::{close_names, parse_dbc};
use crate::frame::CanFrame;
pub use crate::json::JsonStyle;
use crate::json::MessagePlan;

/// Why a frame could not be decoded against a run-time [`Database`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The database has no message with this identifier.
    #[error("frame 0x{id:X}{}: no such message in {origin}", if *extended { " (extended)" } else { "" })]
    UnknownId {
        origin: String,
        id: u32,
        extended: bool,
    },
    /// The frame's DLC differs from the DBC's.
    #[error("frame 0x{id:X} ({name}): DLC {got}, the DBC says {expected}")]
    WrongDlc {
        name: String,
        id: u32,
        expected: u8,
        got: u8,
    },
    /// A payload shorter than the message.
    #[error("frame 0x{id:X} ({name}): {got} data bytes, the DBC says {expected}")]
    ShortData {
        name: String,
        id: u32,
        expected: u8,
        got: usize,
    },
    /// A classic frame with the identifier of a CAN FD message.
    #[error(
        "frame 0x{id:X}: {name} is a CAN FD message ({dlc} bytes); a classic CAN frame cannot carry it"
    )]
    FdMessage { name: String, id: u32, dlc: u8 },
    /// A remote-request frame carries no signals.
    #[error("frame 0x{id:X} ({name}): remote request (RTR) frame, carries no signals")]
    Rtr { name: String, id: u32 },
    /// An error frame (CAN_ERR_FLAG).
    #[error("error frame (class bits 0x{class:X}), not a data frame")]
    ErrorFrame { class: u32 },
    /// A [`SignalBinding`] was given a frame of another message.
    #[error("signal {message}.{signal} lives in frame 0x{expected:X}, got frame 0x{got:X}")]
    OtherFrame {
        message: String,
        signal: String,
        expected: u32,
        got: u32,
    },
    /// A [`SignalBinding`] of a multiplexed signal was given a frame its multiplexor does not
    /// select it in.
    #[error("signal {message}.{signal} is not in this frame (its multiplexor selects others)")]
    MuxInactive { message: String, signal: String },
}

/// No entry in the standard-ID table.
const NO_MESSAGE: u32 = u32::MAX;

/// A parsed, validated DBC with lookups by (id, extended) and by name, and JSON plans.
/// Clone copies the built plans and indexes (rebuilding them costs more than the parse).
#[derive(Clone)]
pub struct Database {
    origin: String,
    messages: Vec<MessageDef>,
    value_tables: Vec<NamedValueTable>,
    report: LoadReport,
    /// Message index by standard ID, classic messages only (2048 entries).
    std_index: Box<[u32]>,
    /// (ID, message index) of extended classic messages, sorted by ID.
    ext_index: Vec<(u32, u32)>,
    /// Every message by (ID, extended); the last one of a duplicated ID.
    by_id: HashMap<(u32, bool), usize>,
    by_name: HashMap<String, usize>,
    plans: Vec<MessagePlan>,
}

impl std::fmt::Debug for Database {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Database")
            .field("origin", &self.origin)
            .field("messages", &self.messages.len())
            .field("report", &self.report)
            .finish_non_exhaustive()
    }
}

/// One signal of a decoded frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SignalValue<'a> {
    /// The signal's definition.
    pub signal: &'a SignalDef,
    /// The raw bits (unsigned, not sign-extended; IEEE bits for float signals).
    pub bits: u64,
    /// The physical value.
    pub value: Value,
    /// The value-table label of the raw value, if it has one.
    pub label: Option<&'a str>,
}

impl SignalValue<'_> {
    /// The signal name.
    pub fn name(&self) -> &str {
        &self.signal.name
    }
}

/// The signals present in one decoded frame, in DBC signal order.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodedMessage<'a> {
    /// The message definition the frame matched.
    pub message: &'a MessageDef,
    /// The signals present (all of them unless the message is multiplexed), in DBC order.
    pub values: Vec<SignalValue<'a>>,
}

impl<'a> DecodedMessage<'a> {
    /// The message name.
    pub fn name(&self) -> &str {
        &self.message.name
    }

    /// The named signal, if present in the frame.
    pub fn signal(&self, name: &str) -> Option<&SignalValue<'a>> {
        self.values.iter().find(|v| v.signal.name == name)
    }

    /// The physical value of the named signal as f64.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.signal(name).map(|v| v.value.as_f64())
    }

    /// The typed physical value of the named signal.
    pub fn value(&self, name: &str) -> Option<Value> {
        self.signal(name).map(|v| v.value)
    }

    /// The value-table label of the named signal's raw value.
    pub fn label(&self, name: &str) -> Option<&'a str> {
        self.signal(name).and_then(|v| v.label)
    }
}

impl Database {
    /// Parses and validates DBC text with cantools' default strictness; `origin` (a file name)
    /// is named in every error.
    pub fn parse(text: &str, origin: &str) -> Result<Database, DbcError> {
        Database::parse_with(text, origin, ParseOptions::default())
    }

    /// A database of `messages` (e.g. a rig's DBC plus messages of another); IDs and names
    /// must be unique.
    pub fn from_messages(messages: Vec<MessageDef>, origin: &str) -> Result<Database, DbcError> {
        for (i, m) in messages.iter().enumerate() {
            if let Some(o) = messages[..i]
                .iter()
                .find(|o| (o.id, o.extended) == (m.id, m.extended) || o.name == m.name)
            {
                return Err(DbcError::Invalid {
                    origin: origin.to_string(),
                    line: None,
                    what: format!("message {} (0x{:X})", m.name, m.id),
                    why: format!("same ID or name as message {} (0x{:X})", o.name, o.id),
                });
            }
        }
        Ok(Database::assemble(
            origin.to_string(),
            messages,
            Vec::new(),
            LoadReport::default(),
        ))
    }

    /// Parses and validates DBC text.
    pub fn parse_with(
        text: &str,
        origin: &str,
        options: ParseOptions,
    ) -> Result<Database, DbcError> {
        let parsed = parse_dbc(text, origin, options)?;
        Ok(Database::assemble(
            origin.to_string(),
            parsed.messages,
            parsed.value_tables,
            parsed.report,
        ))
    }

    fn assemble(
        origin: String,
        messages: Vec<MessageDef>,
        value_tables: Vec<NamedValueTable>,
        report: LoadReport,
    ) -> Database {
        let mut std_index = vec![NO_MESSAGE; 0x800].into_boxed_slice();
        let mut ext: HashMap<u32, u32> = HashMap::new();
        let mut by_id = HashMap::new();
        let mut by_name = HashMap::new();
        for (i, m) in messages.iter().enumerate() {
            by_id.insert((m.id, m.extended), i);
            by_name.insert(m.name.clone(), i);
            if m.is_fd() {
                continue;
            }
            if m.extended {
                ext.insert(m.id, i as u32);
            } else if let Some(slot) = std_index.get_mut(m.id as usize) {
                *slot = i as u32;
            }
        }
        let mut ext_index: Vec<(u32, u32)> = ext.into_iter().collect();
        ext_index.sort_unstable();
        // A duplicated ID in both lists keeps the later message, as cantools' lookups do; an FD
        // message declared after a classic one with its ID hides the classic one.
        for (&(id, extended), &i) in &by_id {
            if messages[i].is_fd() {
                if extended {
                    ext_index.retain(|e| e.0 != id);
                } else if let Some(slot) = std_index.get_mut(id as usize) {
                    *slot = NO_MESSAGE;
                }
            }
        }
        let mut budget = crate::json::TABLE_BUDGET_BYTES;
        let plans = messages
            .iter()
            .map(|m| MessagePlan::new(m, &mut budget))
            .collect();
        Database {
            origin,
            messages,
            value_tables,
            report,
            std_index,
            ext_index,
            by_id,
            by_name,
            plans,
        }
    }

    /// Reads and parses a DBC file with cantools' default strictness; errors name the path.
    /// DBC files are often CP-1252: bytes that are not UTF-8 are decoded as CP-1252.
    pub fn from_file(path: &Path) -> Result<Database, DbcError> {
        Database::from_file_with(path, ParseOptions::default())
    }

    /// Reads and parses a DBC file.
    pub fn from_file_with(path: &Path, options: ParseOptions) -> Result<Database, DbcError> {
        let bytes = std::fs::read(path).map_err(|source| DbcError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let text = match String::from_utf8(bytes) {
            Ok(t) => t,
            Err(e) => match can_dbc::decode_cp1252(e.as_bytes()) {
                Some(t) => t.into_owned(),
                None => {
                    return Err(DbcError::Parse {
                        origin: path.display().to_string(),
                        line: None,
                        record: None,
                        detail: "the file is neither UTF-8 nor CP-1252 text".to_string(),
                    });
                }
            },
        };
        Database::parse_with(&text, &path.display().to_string(), options)
    }

    /// The bundled tank.dbc ([`crate::TANK_DBC`]).
    pub fn bundled() -> Database {
        // Parsed once per process (a few ms), then cloned.
        static BUNDLED: std::sync::OnceLock<Database> = std::sync::OnceLock::new();
        // The committed generated code was produced from this very text by the same parser, and
        // the test `generated_code_is_up_to_date` parses it on every test run, so a DBC that
        // does not parse cannot be committed.
        BUNDLED
            .get_or_init(|| {
                Database::parse(crate::TANK_DBC, "dbc/tank.dbc")
                    .expect("tank.dbc parses (checked by generated_code_is_up_to_date)")
            })
            .clone()
    }

    /// Where the DBC came from (file name), as named in errors.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// All loaded messages in DBC order (classic and CAN FD).
    pub fn messages(&self) -> &[MessageDef] {
        &self.messages
    }

    /// The named value tables (`VAL_TABLE_`) in DBC order.
    pub fn value_tables(&self) -> &[NamedValueTable] {
        &self.value_tables
    }

    /// What loading skipped (with reasons), ignored and noticed.
    pub fn report(&self) -> &LoadReport {
        &self.report
    }

    /// The CAN FD messages ([`MessageDef::is_fd`]).
    pub fn fd_messages(&self) -> impl Iterator<Item = &MessageDef> {
        self.messages.iter().filter(|m| m.is_fd())
    }

    /// The database without its CAN FD messages, for a classic-CAN-only user (transport, diag
    /// node, recorder), and the names of the messages dropped. Each is logged (`tracing`
    /// warning) and added to [`Database::report`]'s skipped list.
    pub fn classic_only(self) -> (Database, Vec<String>) {
        let mut dropped = Vec::new();
        let mut report = self.report;
        let mut kept = Vec::with_capacity(self.messages.len());
        for m in self.messages {
            if m.is_fd() {
                tracing::warn!(
                    dbc = %self.origin,
                    message = %m.name,
                    id = format_args!("0x{:X}", m.id),
                    bytes = m.dlc,
                    "skipping CAN FD message: classic CAN only"
                );
                report.skipped.push(SkippedMessage {
                    name: m.name.clone(),
                    id: m.id,
                    extended: m.extended,
                    line: m.line,
                    reason: format!("CAN FD message ({} bytes); classic CAN only", m.dlc),
                });
                dropped.push(m.name);
            } else {
                kept.push(m);
            }
        }
        (
            Database::assemble(self.origin, kept, self.value_tables, report),
            dropped,
        )
    }

    /// The message with this name (the last one of a duplicated name).
    pub fn message_by_name(&self, name: &str) -> Option<&MessageDef> {
        self.by_name.get(name).map(|&i| &self.messages[i])
    }

    /// The message with this identifier, classic or FD (the last one of a duplicated ID).
    #[inline]
    pub fn message_by_id(&self, id: u32, extended: bool) -> Option<&MessageDef> {
        // The classic index first (no hashing: the nodes look up every frame), then FD ones.
        match self.classic_index(id, extended) {
            Some(i) => Some(&self.messages[i]),
            None => self.by_id.get(&(id, extended)).map(|&i| &self.messages[i]),
        }
    }

    /// Index of the classic message a classic frame with this ID is.
    #[inline]
    fn classic_index(&self, id: u32, extended: bool) -> Option<usize> {
        if extended {
            self.ext_index
                .binary_search_by_key(&id, |e| e.0)
                .ok()
                .map(|i| self.ext_index[i].1 as usize)
        } else {
            match self.std_index.get(id as usize) {
                Some(&i) if i != NO_MESSAGE => Some(i as usize),
                _ => None,
            }
        }
    }

    /// The classic message of `frame`, after the flag and DLC checks.
    #[inline]
    fn classic_message(&self, frame: &CanFrame) -> Result<usize, DecodeError> {
        if frame.error {
            return Err(DecodeError::ErrorFrame { class: frame.id });
        }
        let Some(i) = self.classic_index(frame.id, frame.extended) else {
            return Err(self.unknown(frame.id, frame.extended));
        };
        let m = &self.messages[i];
        if frame.rtr {
            return Err(DecodeError::Rtr {
                name: m.name.clone(),
                id: m.id,
            });
        }
        if frame.dlc != m.dlc {
            return Err(DecodeError::WrongDlc {
                name: m.name.clone(),
                id: m.id,
                expected: m.dlc,
                got: frame.dlc,
            });
        }
        Ok(i)
    }

    #[cold]
    fn unknown(&self, id: u32, extended: bool) -> DecodeError {
        match self.message_by_id(id, extended) {
            Some(m) if m.is_fd() => DecodeError::FdMessage {
                name: m.name.clone(),
                id,
                dlc: m.dlc,
            },
            _ => DecodeError::UnknownId {
                origin: self.origin.clone(),
                id,
                extended,
            },
        }
    }

    /// Decodes a classic frame into its message's values. Checks ID, DLC, RTR and error flags.
    pub fn decode(&self, frame: &CanFrame) -> Result<DecodedMessage<'_>, DecodeError> {
        let i = self.classic_message(frame)?;
        Ok(self.messages[i].decode_payload(frame.payload()))
    }

    /// Decodes a payload of any length (CAN FD included) of the message with this ID. A
    /// payload longer than the message is cut (cantools' default); a shorter one is an error.
    pub fn decode_data(
        &self,
        id: u32,
        extended: bool,
        data: &[u8],
    ) -> Result<DecodedMessage<'_>, DecodeError> {
        let m = self.data_message(id, extended, data)?;
        Ok(m.decode_payload(&data[..m.dlc as usize]))
    }

    fn data_message(
        &self,
        id: u32,
        extended: bool,
        data: &[u8],
    ) -> Result<&MessageDef, DecodeError> {
        let m = self
            .message_by_id(id, extended)
            .ok_or_else(|| DecodeError::UnknownId {
                origin: self.origin.clone(),
                id,
                extended,
            })?;
        if data.len() < m.dlc as usize {
            return Err(DecodeError::ShortData {
                name: m.name.clone(),
                id,
                expected: m.dlc,
                got: data.len(),
            });
        }
        Ok(m)
    }

    /// Appends the values of a classic frame as one compact JSON object (shape in
    /// [`crate::json`]) and returns its message. Nothing is appended on error. For tank.dbc with
    /// [`JsonStyle::Numbers`] the bytes equal [`crate::msg::write_json`]'s.
    #[inline]
    pub fn write_json(
        &self,
        frame: &CanFrame,
        out: &mut Vec<u8>,
        style: JsonStyle,
    ) -> Result<&MessageDef, DecodeError> {
        let i = self.classic_message(frame)?;
        let m = &self.messages[i];
        self.plans[i].write_classic(m, &frame.data, style, out);
        Ok(m)
    }

    /// Appends the values of a payload of any length (CAN FD included) as one JSON object;
    /// length rules as [`Database::decode_data`].
    pub fn write_json_data(
        &self,
        id: u32,
        extended: bool,
        data: &[u8],
        out: &mut Vec<u8>,
        style: JsonStyle,
    ) -> Result<&MessageDef, DecodeError> {
        let m = self.data_message(id, extended, data)?;
        let i = self.by_id[&(id, extended)];
        self.plans[i].write(m, &data[..m.dlc as usize], style, out);
        Ok(m)
    }

    /// A resolved binding to one signal of a classic message, for repeated decoding without
    /// lookups. The error names the message or signal and lists close names; a CAN FD
    /// message is refused ([`DbcError::FdMessage`]).
    pub fn signal(&self, message: &str, signal: &str) -> Result<SignalBinding, DbcError> {
        let m = self
            .message_by_name(message)
            .ok_or_else(|| DbcError::UnknownMessage {
                origin: self.origin.clone(),
                message: message.to_string(),
                close: close_names(message, self.messages.iter().map(|m| m.name.as_str())),
            })?;
        let si = m
            .signals
            .iter()
            .position(|s| s.name == signal)
            .ok_or_else(|| DbcError::UnknownSignal {
                origin: self.origin.clone(),
                message: m.name.clone(),
                signal: signal.to_string(),
                close: close_names(signal, m.signals.iter().map(|s| s.name.as_str())),
            })?;
        if m.is_fd() {
            return Err(DbcError::FdMessage {
                origin: self.origin.clone(),
                message: m.name.clone(),
                dlc: m.dlc,
            });
        }
        Ok(SignalBinding::new(m, si))
    }
}

impl MessageDef {
    /// Checks RTR, error flag, ID and DLC of a classic `frame` against this message.
    pub fn check(&self, frame: &CanFrame) -> Result<(), DecodeError> {
        if frame.error {
            return Err(DecodeError::ErrorFrame { class: frame.id });
        }
        if frame.id != self.id || frame.extended != self.extended {
            return Err(DecodeError::UnknownId {
                origin: self.name.clone(),
                id: frame.id,
                extended: frame.extended,
            });
        }
        if frame.rtr {
            return Err(DecodeError::Rtr {
                name: self.name.clone(),
                id: self.id,
            });
        }
        if frame.dlc != self.dlc {
            return Err(DecodeError::WrongDlc {
                name: self.name.clone(),
                id: self.id,
                expected: self.dlc,
                got: frame.dlc,
            });
        }
        Ok(())
    }

    /// The values of the signals present in `data` (bytes past `data.len()` read as zero).
    pub fn decode_payload(&self, data: &[u8]) -> DecodedMessage<'_> {
        let active = if self.is_multiplexed() {
            self.active_signals(data)
        } else {
            Vec::new()
        };
        let values = self
            .signals
            .iter()
            .enumerate()
            .filter(|(i, _)| active.is_empty() || active[*i])
            .map(|(_, s)| {
                let bits = s.raw_bits(data);
                SignalValue {
                    signal: s,
                    bits,
                    value: s.value_of_bits(bits),
                    label: s.label_of_bits(bits),
                }
            })
            .collect();
        DecodedMessage {
            message: self,
            values,
        }
    }

    /// Encodes physical values (one per signal, DBC order; missing ones encode as 0.0) into a
    /// classic frame of this message (the first 8 bytes of an FD message).
    pub fn encode(&self, physical: &[f64]) -> CanFrame {
        let mut data = [0u8; 8];
        let n = (self.dlc as usize).min(8);
        for (i, s) in self.signals.iter().enumerate() {
            s.encode(physical.get(i).copied().unwrap_or(0.0), &mut data[..n]);
        }
        CanFrame {
            id: self.id,
            extended: self.extended,
            rtr: false,
            error: false,
            dlc: n as u8,
            data,
        }
    }

    /// Encodes physical values into a payload of the message's full length (CAN FD
    /// included).
    pub fn encode_data(&self, physical: &[f64]) -> Vec<u8> {
        let mut data = vec![0u8; self.dlc as usize];
        for (i, s) in self.signals.iter().enumerate() {
            s.encode(physical.get(i).copied().unwrap_or(0.0), &mut data);
        }
        data
    }

    /// A JSON Schema (draft 2020-12) of the object [`Database::write_json`] writes for this
    /// message in `style` (for an MCAP channel, encoding `jsonschema`).
    pub fn json_schema(&self, style: JsonStyle) -> String {
        crate::json::json_schema(self, style)
    }
}

/// One signal resolved against its (classic) message: decodes a frame's value with no
/// lookups.
#[derive(Clone, Debug, PartialEq)]
pub struct SignalBinding {
    message: String,
    id: u32,
    extended: bool,
    dlc: u8,
    signal: SignalDef,
    shift: u32,
    mask: u64,
    /// The whole message, for a multiplexed signal's condition.
    muxed: Option<Box<MessageDef>>,
    index: usize,
    /// Encoding of an integer signal of at most 52 bits (every raw value and bound exact in
    /// f64): the saturation bounds and NaN's raw value precomputed, so [`Self::encode_into`]
    /// costs a division, a round and a clamp (the emulator encodes every sensor sample).
    fast: Option<FastEncode>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct FastEncode {
    lo: f64,
    hi: f64,
    nan_raw: f64,
}

impl SignalBinding {
    fn new(m: &MessageDef, index: usize) -> SignalBinding {
        let s = &m.signals[index];
        SignalBinding {
            message: m.name.clone(),
            id: m.id,
            extended: m.extended,
            dlc: m.dlc,
            signal: s.clone(),
            // Classic messages lie within 8 bytes (validated at load).
            shift: s.shift().unwrap_or(0),
            mask: s.mask(),
            muxed: (s.mux != Mux::Always).then(|| Box::new(m.clone())),
            index,
            fast: (s.value_type == ValueType::Integer
                && s.size <= 52
                && s.factor != 0.0
                && s.shift().is_some())
            .then(|| {
                let b = s.raw_bounds();
                FastEncode {
                    lo: b.lo as f64,
                    hi: b.hi as f64,
                    nan_raw: 0i128.clamp(b.lo, b.hi) as f64,
                }
            }),
        }
    }

    /// True when `frame` is a data frame of this signal's message (ID and extended flag) that
    /// carries the signal (for a multiplexed signal: its multiplexor selects it).
    pub fn matches(&self, frame: &CanFrame) -> bool {
        frame.id == self.id
            && frame.extended == self.extended
            && !frame.rtr
            && !frame.error
            && self.present(frame)
    }

    fn present(&self, frame: &CanFrame) -> bool {
        match &self.muxed {
            None => true,
            Some(m) => m
                .active_signals(frame.payload())
                .get(self.index)
                .copied()
                .unwrap_or(false),
        }
    }

    /// The signal's raw value in `frame` (no checks), sign-extended.
    #[inline]
    pub fn raw(&self, frame: &CanFrame) -> i64 {
        let word = if self.signal.little_endian {
            u64::from_le_bytes(frame.data)
        } else {
            u64::from_be_bytes(frame.data)
        };
        self.signal.sign_extend((word >> self.shift) & self.mask)
    }

    /// The signal's physical value in `frame`, after checking ID, flags, DLC and (for a
    /// multiplexed signal) its multiplexor.
    #[inline]
    pub fn decode(&self, frame: &CanFrame) -> Result<f64, DecodeError> {
        if frame.id != self.id || frame.extended != self.extended || frame.rtr || frame.error {
            if frame.error {
                return Err(DecodeError::ErrorFrame { class: frame.id });
            }
            if frame.rtr && frame.id == self.id {
                return Err(DecodeError::Rtr {
                    name: self.message.clone(),
                    id: self.id,
                });
            }
            return Err(DecodeError::OtherFrame {
                message: self.message.clone(),
                signal: self.signal.name.clone(),
                expected: self.id,
                got: frame.id,
            });
        }
        if frame.dlc != self.dlc {
            return Err(DecodeError::WrongDlc {
                name: self.message.clone(),
                id: self.id,
                expected: self.dlc,
                got: frame.dlc,
            });
        }
        if !self.present(frame) {
            return Err(DecodeError::MuxInactive {
                message: self.message.clone(),
                signal: self.signal.name.clone(),
            });
        }
        let word = if self.signal.little_endian {
            u64::from_le_bytes(frame.data)
        } else {
            u64::from_be_bytes(frame.data)
        };
        let bits = (word >> self.shift) & self.mask;
        Ok(match self.signal.value_type {
            ValueType::Integer => {
                let raw = self.signal.sign_extend(bits);
                let raw_f = if self.signal.signed {
                    raw as f64
                } else {
                    raw as u64 as f64
                };
                raw_f * self.signal.factor + self.signal.offset
            }
            _ => self.signal.value_of_bits(bits).as_f64(),
        })
    }

    /// Writes `physical` into `data` (round to nearest, saturate, NaN as raw 0).
    #[inline]
    pub fn encode_into(&self, physical: f64, data: &mut [u8; 8]) {
        let Some(f) = &self.fast else {
            self.signal
                .encode(physical, &mut data[..(self.dlc as usize).min(8)]);
            return;
        };
        // The same arithmetic as SignalDef::physical_to_raw, in f64 (exact for <= 52 bits).
        let raw = if physical.is_nan() {
            f.nan_raw
        } else {
            ((physical - self.signal.offset) / self.signal.factor)
                .round()
                .clamp(f.lo, f.hi)
        };
        let bits = ((raw as i64) as u64 & self.mask) << self.shift;
        let clear = !(self.mask << self.shift);
        // Bytes past the DLC stay zero: the signal lies within it (validated at load).
        *data = if self.signal.little_endian {
            ((u64::from_le_bytes(*data) & clear) | bits).to_le_bytes()
        } else {
            ((u64::from_be_bytes(*data) & clear) | bits).to_be_bytes()
        };
    }

    /// The message name.
    pub fn message(&self) -> &str {
        &self.message
    }

    /// The message identifier.
    pub fn id(&self) -> u32 {
        self.id
    }

    /// True for a 29-bit identifier.
    pub fn extended(&self) -> bool {
        self.extended
    }

    /// The message's DLC.
    pub fn dlc(&self) -> u8 {
        self.dlc
    }

    /// The signal definition.
    pub fn signal(&self) -> &SignalDef {
        &self.signal
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg;
    use proptest::prelude::*;

    /// Reference DBC with Motorola, mixed and extended messages; vectors below were produced
    /// with cantools 45.1 (`db.get_message_by_name(..).encode(..)`, strict=True).
    const MOTO_DBC: &str = include_str!("testdata/moto.dbc");

    /// Found by the fuzz target (tankbench-fuzz, dbc): a start bit near u32::MAX overflowed
    /// the byte-span arithmetic (a panic in debug builds); now the file is refused naming the
    /// signal.
    #[test]
    fn a_start_bit_near_u32_max_is_refused_not_an_overflow() {
        for order in ["1", "0"] {
            let text = format!(
                "VERSION \"\"\nBU_: A\nBO_ 256 M: 8 A\n SG_ S : 4294967295|8@{order}+ (1,0) [0|255] \"\" A\n"
            );
            let e = Database::parse(&text, "huge.dbc").expect_err("refused");
            assert!(e.to_string().contains("huge.dbc"), "{e}");
        }
    }

    fn approx(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-9 * (1.0 + b.abs())
    }

    #[test]
    fn motorola_and_mixed_encoding_matches_cantools_reference_vectors() {
        let db = Database::parse(MOTO_DBC, "moto.dbc").unwrap_or_else(|e| panic!("{e}"));
        let moto = db.message_by_name("MotoExt").map(|m| (m.id, m.extended));
        assert_eq!(
            moto,
            Some((0x400, true)),
            "bit 31 of the DBC ID marks an extended ID"
        );
        let cases: &[(&str, &[f64], [u8; 8])] = &[
            (
                "MotoExt",
                &[123.45, -12.3, 1.0, 5.0, -1234.0, 9.0],
                [48, 57, 17, 93, 0, 59, 46, 9],
            ),
            (
                "MotoExt",
                &[655.35, 164.7, 0.0, 7.0, 8191.0, 15.0],
                [255, 255, 127, 247, 0, 31, 255, 15],
            ),
            (
                "MotoExt",
                &[0.01, -244.8, 1.0, 0.0, -8192.0, 0.0],
                [0, 1, 128, 8, 0, 32, 0, 0],
            ),
            (
                "Mixed",
                &[1000.0, -100.5, -1.234],
                [15, 160, 53, 3, 251, 46, 0, 0],
            ),
            (
                "Mixed",
                &[3.0, 256.5, 32.767],
                [0, 12, 255, 1, 127, 255, 0, 0],
            ),
            (
                "Mixed",
                &[517.0, 0.0, -32.768],
                [8, 20, 254, 3, 128, 0, 0, 0],
            ),
        ];
        for (name, values, bytes) in cases {
            let m = db.message_by_name(name).unwrap_or_else(|| panic!("{name}"));
            let f = m.encode(values);
            assert_eq!(f.data, *bytes, "{name} {values:?}");
            let d = db.decode(&f).unwrap_or_else(|e| panic!("{e}"));
            for (v, want) in d.values.iter().zip(values.iter()) {
                let got = v.value.as_f64();
                assert!(approx(got, *want), "{name}.{}: {got} vs {want}", v.name());
            }
        }
        // cantools decode of arbitrary bytes.
        let f = CanFrame::try_new(
            0x400,
            true,
            &[0xde, 0xad, 0xbe, 0xef, 0x01, 0x23, 0x45, 0x67],
        )
        .unwrap_or(CanFrame::new(0, &[]));
        let d = db.decode(&f).unwrap_or_else(|e| panic!("{e}"));
        let want = [
            ("Speed", 570.05),
            ("Temp", -144.2),
            ("Flag", 1.0),
            ("Nib", 7.0),
            ("Cross", -7355.0),
            ("Low", 7.0),
        ];
        for (n, v) in want {
            assert!(
                d.get(n).is_some_and(|x| approx(x, v)),
                "{n}: {:?} vs {v}",
                d.get(n)
            );
        }
        let f = CanFrame::new(300, &[0xde, 0xad, 0xbe, 0xef, 0x01, 0x23]);
        let d = db.decode(&f).unwrap_or_else(|e| panic!("{e}"));
        for (n, v) in [("M1", 939.0), ("I1", -32.0), ("M2", 0.291)] {
            assert!(
                d.get(n).is_some_and(|x| approx(x, v)),
                "{n}: {:?} vs {v}",
                d.get(n)
            );
        }
        assert_eq!(
            db.message_by_name("Mixed").and_then(|m| m.cycle_time_ms),
            Some(20)
        );
        assert_eq!(
            db.message_by_name("MotoExt").and_then(|m| m.cycle_time_ms),
            None
        );
    }

    #[test]
    fn bundled_database_has_tank_dbc_metadata() {
        let db = Database::bundled();
        assert_eq!(db.messages().len(), msg::MESSAGES.len());
        let m = db.message_by_id(0x100, false).map(|m| m.name.as_str());
        assert_eq!(m, Some("PlantLevels"));
        let inflow = db
            .message_by_name("PlantInflow")
            .unwrap_or_else(|| panic!("PlantInflow"));
        assert_eq!((inflow.dlc, inflow.cycle_time_ms), (5, Some(100)));
        assert_eq!(inflow.senders, vec!["PlantEmulator".to_string()]);
        assert!(inflow.comment.contains("Inflow sensor"));
        let fs = inflow.signal("FlowStatus").map(|s| s.values.len());
        assert_eq!(fs, Some(4));
        assert_eq!(
            db.message_by_name("BenchFaultCmd")
                .and_then(|m| m.cycle_time_ms),
            None
        );
    }

    #[test]
    fn generic_saturates_outside_the_range_and_encodes_nan_as_raw_0() {
        let db = Database::bundled();
        let b = db
            .signal("PumpCmd", "PumpCmd_pct")
            .unwrap_or_else(|e| panic!("{e}"));
        let mut data = [0u8; 8];
        b.encode_into(1e6, &mut data);
        let f = CanFrame {
            data,
            ..msg::PumpCmd::default().encode()
        };
        assert!(approx(b.decode(&f).unwrap_or(f64::NAN), 100.0));
        b.encode_into(-5.0, &mut data);
        let f = CanFrame { data, ..f };
        assert_eq!(b.decode(&f), Ok(0.0));
        let h = db
            .signal("PlantLevels", "H1_cm")
            .unwrap_or_else(|e| panic!("{e}"));
        let mut data = [0xAAu8; 8];
        h.encode_into(f64::NAN, &mut data);
        assert_eq!(
            data,
            [0, 0, 0xAA, 0xAA, 0xAA, 0xAA, 0xAA, 0xAA],
            "NaN is raw 0, other bits untouched"
        );
        h.encode_into(-1e9, &mut data);
        assert_eq!(&data[..2], &[0x00, 0x80]);
    }

    #[test]
    fn decode_errors_name_the_frame_wrong_dlc_and_unknown_id() {
        let db = Database::bundled();
        let mut f = msg::PlantInflow::default().encode();
        f.dlc = 3;
        let e = db.decode(&f).unwrap_err();
        assert_eq!(
            e.to_string(),
            "frame 0x101 (PlantInflow): DLC 3, the DBC says 5"
        );
        let e = db.decode(&CanFrame::new(0x123, &[])).unwrap_err();
        assert!(
            matches!(
                e,
                DecodeError::UnknownId {
                    id: 0x123,
                    extended: false,
                    ..
                }
            ),
            "{e}"
        );
        assert!(
            e.to_string().contains("0x123") && e.to_string().contains("tank.dbc"),
            "{e}"
        );
        let b = db
            .signal("PlantInflow", "Qi_cm3s")
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(matches!(
            b.decode(&f),
            Err(DecodeError::WrongDlc {
                expected: 5,
                got: 3,
                ..
            })
        ));
        let other = msg::PlantLevels::default().encode();
        assert!(!b.matches(&other));
        assert!(
            b.decode(&other)
                .unwrap_err()
                .to_string()
                .contains("PlantInflow.Qi_cm3s")
        );
        assert_eq!(
            (b.id(), b.extended(), b.dlc(), b.message()),
            (0x101, false, 5, "PlantInflow")
        );
    }

    #[test]
    fn lookup_errors_name_the_message_or_signal_and_list_close_names() {
        let db = Database::bundled();
        let e = db.signal("PlantLevel", "H1_cm").unwrap_err().to_string();
        assert!(
            e.contains("\"PlantLevel\"") && e.contains("PlantLevels"),
            "{e}"
        );
        let e = db.signal("PlantLevels", "H1cm").unwrap_err().to_string();
        assert!(
            e.contains("\"H1cm\"") && e.contains("H1_cm") && e.contains("PlantLevels"),
            "{e}"
        );
    }

    #[test]
    fn parse_errors_name_the_origin_and_the_fault() {
        let e = Database::parse("VERSION \"\"\nBO_ x y z\n", "rig.dbc").unwrap_err();
        assert!(matches!(e, DbcError::Parse { .. }), "{e}");
        assert!(
            e.to_string().starts_with("rig.dbc:2: DBC parse error"),
            "{e}"
        );
        let e = Database::from_file(Path::new("/nonexistent/tbnope.dbc"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/tbnope.dbc"), "{e}");

        let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n";
        let syntax =
            format!("{head}BO_ 10 Ok: 1 A\n SG_ S : 0|8@1+ (1,0) [0|0] \"\" A\nBO_ 11 Bad 8 A\n");
        let e = Database::parse(&syntax, "syn.dbc").unwrap_err();
        assert!(matches!(e, DbcError::Parse { line: Some(11), .. }), "{e}");
        assert!(
            e.to_string().starts_with("syn.dbc:11: DBC parse error"),
            "{e}"
        );
        // Accepted by the grammar, refused by can-dbc (an ID beyond 32 bits): line and record.
        let record = format!(
            "{head}BO_ 10 Ok: 1 A\n SG_ S : 0|8@1+ (1,0) [0|0] \"\" A\n\nBO_ 99999999999 Huge: 1 A\n"
        );
        let e = Database::parse(&record, "rec.dbc").unwrap_err().to_string();
        assert!(
            e.starts_with("rec.dbc:12: DBC parse error in `BO_ 99999999999 Huge: 1 A`"),
            "{e}"
        );
        let wide = format!("{head}BO_ 11 Short: 2 A\n SG_ Wide : 8|16@1+ (1,0) [0|0] \"\" A\n");
        let e = Database::parse(&wide, "short.dbc").unwrap_err().to_string();
        assert!(
            e.contains("short.dbc") && e.contains("Short.Wide") && e.contains("2 data bytes"),
            "{e}"
        );
        let moto = format!("{head}BO_ 12 MotoShort: 1 A\n SG_ M : 7|16@0+ (1,0) [0|0] \"\" A\n");
        let e = Database::parse(&moto, "m.dbc").unwrap_err().to_string();
        assert!(e.contains("MotoShort.M") && e.contains("Motorola"), "{e}");
    }

    /// Physical value for a fraction `u` of a signal's range (raw range if the DBC has none).
    fn pick(s: &SignalDef, u: f64) -> f64 {
        let b = s.raw_bounds();
        let raw = b.lo as f64 + u * (b.hi - b.lo) as f64;
        let x = raw * s.factor + s.offset;
        if s.is_integer() { x.round() } else { x }
    }

    proptest! {
        /// The binding's fast encoder writes the bits SignalDef::encode writes, whatever the
        /// width (up to 52 bits), byte order, sign, scaling, range and value (NaN, huge).
        #[test]
        fn binding_fast_encode_equals_the_signal_encoder(
            size in 1u32..=52,
            start in 0u32..64,
            intel in any::<bool>(),
            signed in any::<bool>(),
            factor in prop_oneof![Just(1.0), Just(0.01), Just(0.1), Just(-0.5), 1e-4f64..10.0],
            offset in prop_oneof![Just(0.0), -100.0f64..100.0],
            range in prop_oneof![Just((0.0, 0.0)), (-1e4f64..0.0, 0.0f64..1e4)],
            value in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(-1e300), -1e7f64..1e7],
            fill in any::<u64>(),
        ) {
            let order = if intel { 1 } else { 0 };
            let sign = if signed { "-" } else { "+" };
            let text = format!(
                "VERSION \"\"\nNS_ :\nBS_:\nBU_: A\nBO_ 100 M: 8 A\n SG_ S : {start}|{size}@{order}{sign} ({factor:?},{offset:?}) [{:?}|{:?}] \"\" A\n",
                range.0, range.1
            );
            // Layouts that do not fit 8 bytes are refused at load: nothing to compare.
            if let Ok(db) = Database::parse(&text, "p.dbc") {
                let b = db.signal("M", "S").expect("the one signal");
                let mut fast = fill.to_le_bytes();
                let mut slow = fast;
                b.encode_into(value, &mut fast);
                b.signal().encode(value, &mut slow);
                prop_assert_eq!(fast, slow, "{}", text);
            }
        }

        #[test]
        fn generic_and_generated_codecs_agree_on_every_tank_dbc_message(
            bytes in prop::array::uniform8(any::<u8>()),
            u in prop::collection::vec(0.0f64..=1.0, 16),
            outside in -1e6f64..1e6,
        ) {
            let db = Database::bundled();
            for (i, m) in db.messages().iter().enumerate() {
                // Decoding arbitrary payloads: bit-identical values.
                let f = CanFrame::try_new(m.id, m.extended, &bytes[..m.dlc as usize]);
                prop_assert!(f.is_ok());
                let f = f.unwrap_or(CanFrame::new(0, &[]));
                let generated = msg::test_decode(&f);
                prop_assert!(generated.is_ok());
                let generated = generated.unwrap_or_default();
                let d = db.decode(&f);
                prop_assert!(d.is_ok());
                let generic: Vec<f64> = d.map(|d| d.values.iter().map(|v| v.value.as_f64()).collect()).unwrap_or_default();
                prop_assert_eq!(&generated, &generic, "{}", m.name);
                for (k, s) in m.signals.iter().enumerate() {
                    let b = db.signal(&m.name, &s.name);
                    prop_assert!(b.is_ok());
                    let b = b.unwrap_or_else(|_| SignalBinding::new(m, k));
                    prop_assert_eq!(b.decode(&f).ok(), d_value(&db, &f, &s.name));
                }
                // JSON: the generic writer prints the generated writer's bytes.
                let mut generated_json = Vec::new();
                let mut generic_json = Vec::new();
                prop_assert_eq!(msg::write_json(&f, &mut generated_json), Ok(m.name.as_str()));
                prop_assert!(db.write_json(&f, &mut generic_json, JsonStyle::Numbers).is_ok());
                prop_assert_eq!(&generic_json, &generated_json, "{}", m.name);
                // Encoding in-range values and one arbitrary (mostly out-of-range) value:
                // identical frames (integer fields get integer values, as the typed API does).
                let mut x: Vec<f64> = m.signals.iter().enumerate().map(|(k, s)| pick(s, u[k])).collect();
                if let Some(s) = m.signals.get(i % m.signals.len().max(1)) {
                    let k = i % m.signals.len().max(1);
                    let o = if s.is_integer() { outside.round().clamp(-128.0, 255.0).abs() } else { outside };
                    x[k] = o;
                }
                let gen_frame = msg::test_encode(i, &x);
                prop_assert_eq!(gen_frame, Some(m.encode(&x)), "{} {:?}", m.name, x);
            }
        }
    }

    const HEAD: &str = "VERSION \"\"\nNS_ :\nBS_:\nBU_: A B\n";

    fn db(body: &str) -> Database {
        Database::parse(&format!("{HEAD}{body}"), "t.dbc").unwrap_or_else(|e| panic!("{e}"))
    }

    fn json(db: &Database, id: u32, ext: bool, data: &[u8], style: JsonStyle) -> String {
        let mut out = Vec::new();
        db.write_json_data(id, ext, data, &mut out, style)
            .unwrap_or_else(|e| panic!("{e}"));
        String::from_utf8(out).unwrap_or_default()
    }

    fn names<'a>(d: &'a DecodedMessage<'_>) -> Vec<&'a str> {
        d.values.iter().map(|v| v.name()).collect()
    }

    #[test]
    fn simple_multiplexing_decodes_the_multiplexor_and_the_signals_of_its_value() {
        let db = db(
            "BO_ 10 Muxed: 4 A\n SG_ Sel M : 0|8@1+ (1,0) [0|0] \"\" B\n SG_ V0 m0 : 8|16@1+ (0.5,0) [0|0] \"\" B\n SG_ V1 m1 : 8|16@1- (1,0) [0|0] \"\" B\n SG_ Tail : 24|8@1+ (1,0) [0|0] \"\" B\n",
        );
        let m = db
            .message_by_name("Muxed")
            .unwrap_or_else(|| panic!("Muxed"));
        assert!(m.is_multiplexed() && m.signals[0].is_multiplexor);
        assert_eq!(
            m.signals[1].mux,
            Mux::When {
                multiplexor: 0,
                ranges: vec![(0, 0)]
            }
        );
        let f0 = CanFrame::new(10, &[0, 0x10, 0x00, 7]);
        let d = db.decode(&f0).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(names(&d), ["Sel", "V0", "Tail"]);
        assert_eq!(d.value("V0"), Some(Value::Float(8.0)));
        let f1 = CanFrame::new(10, &[1, 0xFF, 0xFF, 7]);
        let d = db.decode(&f1).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(names(&d), ["Sel", "V1", "Tail"]);
        assert_eq!(d.value("V1"), Some(Value::Int(-1)));
        assert_eq!(
            json(&db, 10, false, f1.payload(), JsonStyle::Labels),
            r#"{"Sel":1,"V1":-1,"Tail":7}"#
        );
        // A value no signal is defined for (cantools raises "expected multiplexer id"): the
        // multiplexor and the unmultiplexed signals.
        let f9 = CanFrame::new(10, &[9, 1, 2, 3]);
        let d = db.decode(&f9).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(names(&d), ["Sel", "Tail"]);
        // A binding to a multiplexed signal matches only frames that carry it.
        let b = db.signal("Muxed", "V1").unwrap_or_else(|e| panic!("{e}"));
        assert!(b.matches(&f1) && !b.matches(&f0));
        assert_eq!(b.decode(&f1), Ok(-1.0));
        assert!(matches!(
            b.decode(&f0),
            Err(DecodeError::MuxInactive { .. })
        ));
    }

    #[test]
    fn extended_multiplexing_follows_sg_mul_val_ranges_and_cascades() {
        let db = db(
            "BO_ 20 Ext: 3 A\n SG_ Top M : 0|4@1+ (1,0) [0|0] \"\" B\n SG_ Mid m1M : 4|4@1+ (1,0) [0|0] \"\" B\n SG_ LeafA m2 : 8|8@1+ (1,0) [0|0] \"\" B\n SG_ LeafB m3 : 8|8@1+ (1,0) [0|0] \"\" B\n SG_ Zero m0 : 4|12@1+ (1,0) [0|0] \"\" B\n SG_ Plain : 16|8@1+ (1,0) [0|0] \"\" B\n\
            SG_MUL_VAL_ 20 Mid Top 1-1;\nSG_MUL_VAL_ 20 LeafA Mid 2-2;\nSG_MUL_VAL_ 20 LeafB Mid 3-5, 9-9;\nSG_MUL_VAL_ 20 Zero Top 0-0;\n",
        );
        let present = |data: &[u8]| -> Vec<String> {
            let d = db
                .decode_data(20, false, data)
                .unwrap_or_else(|e| panic!("{e}"));
            d.values.iter().map(|v| v.name().to_string()).collect()
        };
        assert_eq!(present(&[0x00, 0xAB, 1]), ["Top", "Zero", "Plain"]);
        assert_eq!(present(&[0x21, 0xAB, 1]), ["Top", "Mid", "LeafA", "Plain"]);
        assert_eq!(present(&[0x41, 0xAB, 1]), ["Top", "Mid", "LeafB", "Plain"]);
        assert_eq!(present(&[0x91, 0xAB, 1]), ["Top", "Mid", "LeafB", "Plain"]);
        assert_eq!(present(&[0x71, 0xAB, 1]), ["Top", "Mid", "Plain"]);
        assert_eq!(present(&[0x02, 0xAB, 1]), ["Top", "Plain"]);
        // Zero (under Top = 0) overlaps Mid and the leaves (under Top = 1): exclusive, so the
        // strict overlap check accepts it, as cantools does.
        assert!(db.report().warnings.is_empty(), "{:?}", db.report());
        assert_eq!(
            json(&db, 20, false, &[0x41, 0xAB, 1], JsonStyle::Numbers),
            r#"{"Top":1,"Mid":4,"LeafB":171,"Plain":1}"#
        );
    }

    #[test]
    fn overlapping_signals_refuse_the_file_in_strict_mode_and_warn_otherwise() {
        let body = "BO_ 30 Clash: 2 A\n SG_ Wide : 0|12@1+ (1,0) [0|0] \"\" B\n SG_ High : 8|8@1+ (1,0) [0|0] \"\" B\n";
        let e = Database::parse(&format!("{HEAD}{body}"), "o.dbc").unwrap_err();
        assert!(
            matches!(&e, DbcError::Overlap { a, b, bit: 8, .. } if a == "Wide" && b == "High"),
            "{e}"
        );
        assert!(
            e.to_string()
                .starts_with("o.dbc:5: message Clash: signals Wide and High overlap"),
            "{e}"
        );
        let lax = Database::parse_with(
            &format!("{HEAD}{body}"),
            "o.dbc",
            ParseOptions { strict: false },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(
            lax.report().warnings[0]
                .text
                .contains("Wide and High overlap")
        );
        let d = lax
            .decode(&CanFrame::new(30, &[0x34, 0x12]))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (d.value("Wide"), d.value("High")),
            (Some(Value::Int(0x234)), Some(Value::Int(0x12)))
        );
    }

    #[test]
    fn float32_and_float64_signals_decode_and_encode_in_both_byte_orders() {
        let db = db(
            "BO_ 40 F: 8 A\n SG_ A : 0|32@1- (1,0) [0|0] \"\" B\n SG_ M : 39|32@0- (0.5,1) [0|0] \"\" B\n\
            BO_ 41 D: 8 A\n SG_ X : 7|64@0- (1,0) [0|0] \"\" B\nBO_ 42 L: 8 A\n SG_ Y : 0|64@1- (2,0) [0|0] \"\" B\n\
            SIG_VALTYPE_ 40 A : 1;\nSIG_VALTYPE_ 40 M : 1;\nSIG_VALTYPE_ 41 X : 2;\nSIG_VALTYPE_ 42 Y : 2;\n",
        );
        let f = db.message_by_name("F").unwrap_or_else(|| panic!("F"));
        assert_eq!(
            (f.signals[0].value_type, f.signals[1].value_type),
            (ValueType::Float32, ValueType::Float32)
        );
        let mut data = [0u8; 8];
        data[..4].copy_from_slice(&1.5f32.to_le_bytes());
        data[4..].copy_from_slice(&(-3.25f32).to_be_bytes());
        let d = db
            .decode(&CanFrame::new(40, &data))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(d.value("A"), Some(Value::Float(1.5)));
        assert_eq!(d.value("M"), Some(Value::Float(-3.25 * 0.5 + 1.0)));
        assert_eq!(
            json(&db, 40, false, &data, JsonStyle::Numbers),
            r#"{"A":1.5,"M":-0.625}"#
        );
        assert_eq!(f.encode(&[1.5, -0.625]).data, data, "encode is the inverse");
        let x = db.message_by_name("D").unwrap_or_else(|| panic!("D"));
        let fx = x.encode(&[std::f64::consts::PI]);
        assert_eq!(fx.data, std::f64::consts::PI.to_be_bytes());
        assert_eq!(
            db.decode(&fx).ok().and_then(|d| d.value("X")),
            Some(Value::Float(std::f64::consts::PI))
        );
        // 0.1f32 prints as the f64 it is (cantools' value), and NaN as null.
        let mut nan = [0u8; 8];
        nan[..4].copy_from_slice(&0.1f32.to_le_bytes());
        nan[4..].copy_from_slice(&f32::NAN.to_be_bytes());
        assert_eq!(
            json(&db, 40, false, &nan, JsonStyle::Numbers),
            r#"{"A":0.10000000149011612,"M":null}"#
        );
        let y = db.message_by_name("L").unwrap_or_else(|| panic!("L"));
        assert_eq!(
            db.decode(&y.encode(&[-7.0]))
                .ok()
                .and_then(|d| d.value("Y")),
            Some(Value::Float(-7.0))
        );
    }

    #[test]
    fn raw_values_are_exact_to_64_bits_and_integers_stay_integers() {
        let db = db(
            "BO_ 50 U: 8 A\n SG_ U64 : 0|64@1+ (1,0) [0|0] \"\" B\nBO_ 51 I: 8 A\n SG_ I64 : 7|64@0- (1,0) [0|0] \"\" B\n\
            BO_ 52 S: 8 A\n SG_ Temp : 0|8@1+ (1,-40) [0|0] \"\" B\n SG_ Twice : 8|16@1- (2,0) [0|0] \"\" B\n SG_ Big : 24|40@1+ (1000,-5) [0|0] \"\" B\n",
        );
        let u = db
            .decode_data(50, false, &[0xFF; 8])
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(u.value("U64"), Some(Value::UInt(u64::MAX)));
        let odd = (1u64 << 53) + 1; // not representable in f64
        let u = db
            .decode_data(50, false, &odd.to_le_bytes())
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(u.value("U64"), Some(Value::Int(odd as i64)));
        assert_eq!(
            json(&db, 50, false, &odd.to_le_bytes(), JsonStyle::Numbers),
            r#"{"U64":9007199254740993}"#
        );
        assert_eq!(
            json(&db, 50, false, &[0xFF; 8], JsonStyle::Numbers),
            r#"{"U64":18446744073709551615}"#
        );
        let i = db
            .decode_data(51, false, &i64::MIN.to_be_bytes())
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(i.value("I64"), Some(Value::Int(i64::MIN)));
        // Whole factor and offset (cantools' LinearIntegerConversion): integers, exactly.
        let mut data = [0u8; 8];
        data[0] = 10;
        data[1..3].copy_from_slice(&(-3i16).to_le_bytes());
        data[3..8].copy_from_slice(&[0xFF; 5]);
        let s = db
            .decode_data(52, false, &data)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s.value("Temp"), Some(Value::Int(-30)));
        assert_eq!(s.value("Twice"), Some(Value::Int(-6)));
        assert_eq!(
            s.value("Big"),
            Some(Value::Int(((1i64 << 40) - 1) * 1000 - 5))
        );
        assert_eq!(
            json(&db, 52, false, &data, JsonStyle::Numbers),
            r#"{"Temp":-30,"Twice":-6,"Big":1099511627774995}"#
        );
    }

    #[test]
    fn value_tables_give_labels_beside_the_numbers() {
        let db = db(
            "BO_ 60 St: 2 A\n SG_ State : 0|3@1+ (1,0) [0|0] \"\" B\n SG_ Code : 8|8@1+ (1,0) [0|0] \"\" B\n\
            VAL_ 60 State 0 \"normal\" 2 \"leak_detected\" ;\nVAL_ 60 Code 255 \"C:\\dir\" ;\n",
        );
        let d = db
            .decode_data(60, false, &[2, 255])
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (d.value("State"), d.label("State")),
            (Some(Value::Int(2)), Some("leak_detected"))
        );
        assert_eq!(d.label("Code"), Some("C:\\dir"));
        assert_eq!(
            json(&db, 60, false, &[2, 255], JsonStyle::Labels),
            r#"{"State":2,"State_label":"leak_detected","Code":255,"Code_label":"C:\\dir"}"#
        );
        assert_eq!(
            json(&db, 60, false, &[2, 255], JsonStyle::Numbers),
            r#"{"State":2,"Code":255}"#
        );
        // A raw value outside the table: the number alone.
        assert_eq!(
            json(&db, 60, false, &[5, 1], JsonStyle::Labels),
            r#"{"State":5,"Code":1}"#
        );
        let m = db.message_by_name("St").unwrap_or_else(|| panic!("St"));
        let schema: serde_json::Value =
            serde_json::from_str(&m.json_schema(JsonStyle::Labels)).unwrap_or_default();
        assert_eq!(schema["properties"]["State"]["type"], "integer");
        assert_eq!(
            schema["properties"]["State_label"]["enum"],
            serde_json::json!(["normal", "leak_detected"])
        );
        assert_eq!(schema["required"], serde_json::json!(["State", "Code"]));
        let plain: serde_json::Value =
            serde_json::from_str(&m.json_schema(JsonStyle::Numbers)).unwrap_or_default();
        assert!(plain["properties"].get("State_label").is_none());
    }

    #[test]
    fn a_signal_named_like_a_label_field_keeps_its_name_and_the_label_is_not_written() {
        let db = db(
            "BO_ 61 X: 2 A\n SG_ Mode : 0|8@1+ (1,0) [0|0] \"\" B\n SG_ Mode_label : 8|8@1+ (1,0) [0|0] \"\" B\nVAL_ 61 Mode 1 \"on\" ;\n",
        );
        assert_eq!(
            json(&db, 61, false, &[1, 7], JsonStyle::Labels),
            r#"{"Mode":1,"Mode_label":7}"#
        );
    }

    #[test]
    fn can_fd_messages_load_and_a_classic_only_user_skips_them_by_name() {
        let body = "BO_ 70 Classic: 8 A\n SG_ C : 0|8@1+ (1,0) [0|0] \"\" B\n\
            BO_ 71 Long: 64 A\n SG_ Head : 0|8@1+ (1,0) [0|0] \"\" B\n SG_ Far : 500|12@1- (0.5,0) [0|0] \"\" B\n SG_ MotoFar : 263|24@0+ (1,0) [0|0] \"\" B\n\
            BO_ 72 FdShort: 8 A\n SG_ S : 0|8@1+ (1,0) [0|0] \"\" B\n\
            BA_DEF_ BO_ \"VFrameFormat\" ENUM \"StandardCAN\",\"ExtendedCAN\",\"reserved\",\"J1939PG\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"StandardCAN_FD\",\"ExtendedCAN_FD\";\n\
            BA_DEF_DEF_ \"VFrameFormat\" \"StandardCAN\";\nBA_ \"VFrameFormat\" BO_ 72 14;\n";
        let db = db(body);
        let fd: Vec<&str> = db.fd_messages().map(|m| m.name.as_str()).collect();
        assert_eq!(
            fd,
            ["Long", "FdShort"],
            "longer than 8 bytes, or VFrameFormat CAN FD"
        );
        let long = db.message_by_name("Long").unwrap_or_else(|| panic!("Long"));
        let mut data = vec![0u8; 64];
        data[0] = 9;
        long.signals[1].encode(-100.5, &mut data);
        long.signals[2].encode(0xABCDEF as f64, &mut data);
        assert_eq!(&data[32..35], &[0xAB, 0xCD, 0xEF], "Motorola beyond byte 8");
        let d = db
            .decode_data(71, false, &data)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            (d.value("Head"), d.value("Far"), d.value("MotoFar")),
            (
                Some(Value::Int(9)),
                Some(Value::Float(-100.5)),
                Some(Value::Int(0xABCDEF))
            )
        );
        assert_eq!(long.encode_data(&[9.0, -100.5, 0xABCDEF as f64]), data);
        assert!(matches!(
            db.decode_data(71, false, &data[..20]),
            Err(DecodeError::ShortData { got: 20, .. })
        ));
        // Classic frames never match an FD message.
        let e = db.decode(&CanFrame::new(72, &[1; 8])).unwrap_err();
        assert!(
            matches!(&e, DecodeError::FdMessage { name, .. } if name == "FdShort"),
            "{e}"
        );
        assert!(e.to_string().contains("CAN FD"), "{e}");
        assert!(matches!(
            db.signal("Long", "Head"),
            Err(DbcError::FdMessage { .. })
        ));
        let (classic, dropped) = db.classic_only();
        assert_eq!(dropped, ["Long", "FdShort"]);
        assert_eq!(classic.messages().len(), 1);
        assert_eq!(classic.report().skipped.len(), 2);
        assert!(classic.report().skipped[0].reason.contains("CAN FD"));
        assert!(matches!(
            classic.decode(&CanFrame::new(72, &[1; 8])),
            Err(DecodeError::UnknownId { .. })
        ));
    }

    #[test]
    fn the_independent_signals_pseudo_message_is_not_a_message() {
        let db = db(
            "BO_ 1 Real: 1 A\n SG_ R : 0|8@1+ (1,0) [0|0] \"\" B\nBO_ 3221225472 VECTOR__INDEPENDENT_SIG_MSG: 0 Vector__XXX\n SG_ Orphan : 0|8@1+ (1,0) [0|0] \"\" Vector__XXX\nVAL_ 3221225472 Orphan 0 \"x\" ;\n",
        );
        assert_eq!(db.messages().len(), 1);
        assert!(db.message_by_name("VECTOR__INDEPENDENT_SIG_MSG").is_none());
        assert_eq!(db.report().ignored.len(), 1);
        assert!(
            db.report().ignored[0].contains("line 7"),
            "{:?}",
            db.report()
        );
        assert!(
            db.report().warnings.is_empty(),
            "its VAL_ is not an unused entry"
        );
    }

    #[test]
    fn ids_are_validated_as_cantools_does() {
        // 0x0CF00400 without bit 31: was silently truncated to 0x400.
        let e = Database::parse(
            &format!("{HEAD}BO_ 217056256 J1939: 8 A\n SG_ S : 0|8@1+ (1,0) [0|0] \"\" B\n"),
            "j.dbc",
        )
        .unwrap_err();
        assert!(
            matches!(
                &e,
                DbcError::BadId {
                    id: 0x0CF0_0400,
                    extended: false,
                    line: 5,
                    ..
                }
            ),
            "{e}"
        );
        assert!(
            e.to_string().contains("J1939") && e.to_string().contains("0x80000000 | id"),
            "{e}"
        );
        // Bit 31 plus 30 more bits: more than 29 (can-dbc masked it to 29 bits).
        let e = Database::parse(&format!("{HEAD}BO_ 4294967295 Wide: 8 A\n"), "w.dbc").unwrap_err();
        assert!(
            matches!(
                &e,
                DbcError::BadId {
                    id: 0x7FFF_FFFF,
                    extended: true,
                    ..
                }
            ),
            "{e}"
        );
        let ok = db("BO_ 2047 MaxStd: 1 A\nBO_ 2684354559 MaxExt: 1 A\n");
        assert!(
            ok.message_by_id(0x7FF, false).is_some()
                && ok.message_by_id(0x1FFF_FFFF, true).is_some()
        );
    }

    #[test]
    fn duplicate_ids_and_names_warn_and_lookups_find_the_last_as_cantools() {
        let db = db(
            "BO_ 5 First: 1 A\n SG_ S : 0|8@1+ (1,0) [0|0] \"\" B\nBO_ 5 Second: 1 A\n SG_ T : 0|8@1+ (1,0) [0|0] \"\" B\n",
        );
        assert_eq!(db.messages().len(), 2);
        assert_eq!(
            db.message_by_id(5, false).map(|m| m.name.as_str()),
            Some("Second")
        );
        assert_eq!(
            db.decode(&CanFrame::new(5, &[1]))
                .map(|d| d.name().to_string()),
            Ok("Second".to_string())
        );
        assert!(
            db.report().warnings[0]
                .text
                .contains("same ID 0x5 as First"),
            "{:?}",
            db.report()
        );
    }

    #[test]
    fn unsupported_messages_are_skipped_with_a_reason_and_the_rest_loads() {
        let db = db(
            "BO_ 1 Ok: 1 A\n SG_ S : 0|8@1+ (1,0) [0|0] \"\" B\nBO_ 2 Half: 8 A\n SG_ H : 0|16@1- (1,0) [0|0] \"\" B\nSIG_VALTYPE_ 2 H : 1;\nVAL_ 9 Ghost 0 \"x\" ;\n",
        );
        assert_eq!(db.messages().len(), 1);
        let s = &db.report().skipped[0];
        assert_eq!((s.name.as_str(), s.id, s.line), ("Half", 2, 7));
        assert!(s.reason.contains("float32 must be 32 bits"), "{}", s.reason);
        assert!(
            db.report()
                .warnings
                .iter()
                .any(|w| w.text.contains("VAL_ 9 Ghost")),
            "{:?}",
            db.report()
        );
    }

    #[test]
    fn long_name_attributes_rename_as_in_cantools() {
        let db = db(
            "BO_ 1 M: 1 A\n SG_ S : 0|8@1+ (1,0) [0|0] \"\" B\nBA_DEF_ BO_ \"SystemMessageLongSymbol\" STRING ;\nBA_DEF_ SG_ \"SystemSignalLongSymbol\" STRING ;\n\
            BA_ \"SystemMessageLongSymbol\" BO_ 1 \"MessageWithALongName\";\nBA_ \"SystemSignalLongSymbol\" SG_ 1 S \"SignalWithALongName\";\nVAL_ 1 S 1 \"one\" ;\n",
        );
        let d = db
            .decode(&CanFrame::new(1, &[1]))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(d.name(), "MessageWithALongName");
        assert_eq!(d.label("SignalWithALongName"), Some("one"));
    }

    /// A signal at a random place: width 1..=64, either byte order, signed or not, in an
    /// 8-byte (classic) or 64-byte (FD) payload.
    fn arb_signal() -> impl Strategy<Value = (SignalDef, usize)> {
        (
            1u32..=64,
            any::<bool>(),
            any::<bool>(),
            any::<bool>(),
            0u32..512,
            0usize..4,
        )
            .prop_map(|(size, le, signed, fd, pos, scaling)| {
                let len: usize = if fd { 64 } else { 8 };
                let bits = len as u32 * 8;
                let first = pos % (bits - size + 1); // bit offset of the MSB/LSB run
                let start_bit = if le {
                    first
                } else {
                    // Motorola: `first` counts from the payload's first bit; the DBC start
                    // bit is that bit in sawtooth numbering.
                    (first / 8) * 8 + (7 - first % 8)
                };
                let (factor, offset) =
                    [(1.0, 0.0), (0.01, -40.0), (2.0, 5.0), (0.37, 1.5)][scaling];
                let s = SignalDef {
                    name: "S".into(),
                    start_bit,
                    size,
                    little_endian: le,
                    signed,
                    value_type: ValueType::Integer,
                    factor,
                    offset,
                    min: 0.0,
                    max: 0.0,
                    unit: String::new(),
                    receivers: Vec::new(),
                    values: Vec::new(),
                    comment: String::new(),
                    is_multiplexor: false,
                    mux: Mux::Always,
                };
                (s, len)
            })
    }

    proptest! {
        #[test]
        fn encode_then_decode_is_exact_for_integers_and_within_half_a_factor_when_scaled(
            (s, len) in arb_signal(),
            u in 0.0f64..=1.0,
            noise in prop::collection::vec(any::<u8>(), 64),
        ) {
            prop_assert!(s.bytes_needed() as usize <= len, "{s} in {len} bytes");
            let (lo, hi) = s.raw_type_range();
            let raw = lo + ((hi - lo) as f64 * u) as i128;
            let raw = raw.clamp(lo, hi);
            // Bits of other signals (noise) are left alone.
            let mut data = noise[..len].to_vec();
            let before = data.clone();
            s.encode_raw(raw, &mut data);
            prop_assert_eq!(s.raw_i128(s.raw_bits(&data)), raw, "{}", s);
            let mut cleared = data.clone();
            s.encode_raw(s.raw_i128(s.raw_bits(&before)), &mut cleared);
            prop_assert_eq!(&cleared, &before, "only the signal's bits change");
            // Physical round trip.
            let physical = raw as f64 * s.factor + s.offset;
            let mut p = vec![0u8; len];
            s.encode(physical, &mut p);
            let back = s.decode(&p);
            if s.is_integer() && raw.abs() < (1 << 53) {
                prop_assert_eq!(back, physical);
                prop_assert_eq!(s.decode_value(&p).as_f64(), physical);
            } else {
                let tol = s.factor.abs() / 2.0 + 1e-9 * physical.abs();
                prop_assert!((back - physical).abs() <= tol, "{}: {} -> {}", s, physical, back);
            }
        }

        #[test]
        fn the_json_writer_agrees_with_the_typed_decoder_on_features_dbc(
            bytes in prop::collection::vec(any::<u8>(), 64),
        ) {
            static FEATURES: std::sync::OnceLock<Database> = std::sync::OnceLock::new();
            let db = FEATURES.get_or_init(|| {
                Database::parse(include_str!("../tests/fixtures/features.dbc"), "features.dbc")
                    .unwrap_or_else(|e| panic!("{e}"))
            });
            for m in db.messages() {
                let data = &bytes[..m.dlc as usize];
                let d = db.decode_data(m.id, m.extended, data);
                prop_assert!(d.is_ok());
                let Ok(d) = d else { continue };
                let mut out = Vec::new();
                prop_assert!(db.write_json_data(m.id, m.extended, data, &mut out, JsonStyle::Labels).is_ok());
                let j: serde_json::Value = serde_json::from_slice(&out).unwrap_or_default();
                for v in &d.values {
                    let got = &j[v.name()];
                    match v.value {
                        Value::Int(i) => prop_assert_eq!(got.as_i64(), Some(i), "{}.{}", m.name, v.name()),
                        Value::UInt(u) => prop_assert_eq!(got.as_u64(), Some(u), "{}.{}", m.name, v.name()),
                        Value::Float(x) if !x.is_finite() => prop_assert!(got.is_null()),
                        Value::Float(x) => {
                            let g = got.as_f64().unwrap_or(f64::NAN);
                            prop_assert!((g - x).abs() <= 1e-9 * x.abs() + 1e-9 * v.signal.factor.abs(), "{}.{}: {} vs {}", m.name, v.name(), g, x);
                        }
                    }
                    prop_assert_eq!(j[format!("{}_label", v.name())].as_str(), v.label);
                }
            }
        }
    }

    fn d_value(db: &Database, f: &CanFrame, name: &str) -> Option<f64> {
        db.decode(f).ok().and_then(|d| d.get(name))
    }
}
