//! The DBC model shared by the code generator ([`crate::codegen`], which writes the committed
//! `src/msg_generated.rs`) and the run-time generic decoder ([`crate::generic`]).
//!
//! One place turns the `can-dbc` AST into validated [`MessageDef`]s and knows the bit
//! geometry of a signal, so the generated codecs and the generic decoder cannot disagree on
//! where a signal lives in the frame or how it saturates.
//!
//! Rules (documented once, applied by both):
//! - Extended IDs: bit 31 of the DBC ID (`can-dbc` reports them as `MessageId::Extended`).
//! - Multiplexed messages (any `M` / `mN` signal) are refused with [`DbcError::Multiplexed`]
//!   naming the message; IEEE float signals (`SIG_VALTYPE_`) with [`DbcError::FloatSignal`].
//! - A signal must fit the message's DLC ([`DbcError::SignalOutOfFrame`]).
//! - `[min|max]` with `min == max` (the usual `[0|0]`) means "no physical range": only the raw
//!   range saturates. A physical range that does not overlap the raw range is ignored too.
//! - Encoding: NaN encodes as raw 0 (clamped into the allowed raw range if 0 is outside it);
//!   other values round to the nearest raw value (half away from zero) and saturate.

use std::fmt;

/// Why a DBC text could not be turned into a usable database.
#[derive(Debug, thiserror::Error)]
pub enum DbcError {
    /// The DBC text does not parse.
    #[error("{origin}: DBC parse error: {detail}")]
    Parse { origin: String, detail: String },
    /// The DBC file could not be read.
    #[error("cannot read DBC file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// Multiplexed messages are not supported.
    #[error(
        "{origin}: message {message} (0x{id:X}) is multiplexed (signal {signal}); multiplexed messages are not supported"
    )]
    Multiplexed {
        origin: String,
        message: String,
        id: u32,
        signal: String,
    },
    /// IEEE float signals are not supported.
    #[error(
        "{origin}: signal {message}.{signal} is an IEEE float (SIG_VALTYPE_); only integer signals are supported"
    )]
    FloatSignal {
        origin: String,
        message: String,
        signal: String,
    },
    /// A signal does not lie within its message's DLC.
    #[error(
        "{origin}: signal {message}.{signal} (start bit {start_bit}, {size} bits, {order}) does not fit the message's {dlc} data bytes"
    )]
    SignalOutOfFrame {
        origin: String,
        message: String,
        signal: String,
        start_bit: u32,
        size: u32,
        order: &'static str,
        dlc: u8,
    },
    /// A signal or message definition is unusable for another reason.
    #[error("{origin}: {what}: {why}")]
    Invalid {
        origin: String,
        what: String,
        why: String,
    },
    /// `Database::signal` was asked for a message the database does not have.
    #[error("no message named {message:?} in {origin}; close names: {close}")]
    UnknownMessage {
        origin: String,
        message: String,
        close: String,
    },
    /// `Database::signal` was asked for a signal the message does not have.
    #[error("message {message} in {origin} has no signal {signal:?}; close names: {close}")]
    UnknownSignal {
        origin: String,
        message: String,
        signal: String,
        close: String,
    },
}

/// One signal of a message, with its bit layout and scaling.
#[derive(Clone, Debug, PartialEq)]
pub struct SignalDef {
    /// Signal name as in the DBC.
    pub name: String,
    /// DBC start bit: the LSB for little-endian (Intel) signals, the MSB in sawtooth numbering
    /// for big-endian (Motorola) signals.
    pub start_bit: u32,
    /// Width in bits, 1..=64.
    pub size: u32,
    /// Intel byte order (`@1`); false for Motorola (`@0`).
    pub little_endian: bool,
    /// Two's-complement signed raw value (`-`).
    pub signed: bool,
    /// physical = raw * factor + offset.
    pub factor: f64,
    /// physical = raw * factor + offset.
    pub offset: f64,
    /// Physical minimum (`[min|max]`); equal to `max` when the DBC gives no range.
    pub min: f64,
    /// Physical maximum.
    pub max: f64,
    /// Unit string.
    pub unit: String,
    /// Receiving nodes.
    pub receivers: Vec<String>,
    /// Value table (`VAL_`): raw value and label.
    pub values: Vec<(i64, String)>,
    /// Signal comment (`CM_ SG_`), empty if none.
    pub comment: String,
}

/// One message of a DBC.
#[derive(Clone, Debug, PartialEq)]
pub struct MessageDef {
    /// Message name as in the DBC.
    pub name: String,
    /// Identifier without the extended flag.
    pub id: u32,
    /// 29-bit identifier (bit 31 set in the DBC).
    pub extended: bool,
    /// Data length in bytes.
    pub dlc: u8,
    /// `GenMsgCycleTime` (explicit or its default); `None` when absent or 0.
    pub cycle_time_ms: Option<u32>,
    /// Sending nodes (the `BO_` transmitter plus `BO_TX_BU_`).
    pub senders: Vec<String>,
    /// Message comment (`CM_ BO_`), empty if none.
    pub comment: String,
    /// Signals in DBC order.
    pub signals: Vec<SignalDef>,
}

/// A named value table (`VAL_TABLE_ name value "label" ...;`). Signals do not reference these by
/// name in DBC; the code generator names the enum of every signal whose `VAL_` table has the
/// same entries after the named table, so one Rust enum serves them all.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedValueTable {
    /// Table name as in the DBC.
    pub name: String,
    /// Raw value and label, in DBC order.
    pub values: Vec<(i64, String)>,
}

/// A parsed DBC: its messages and its named value tables.
#[derive(Clone, Debug, PartialEq)]
pub struct ParsedDbc {
    /// Messages in DBC order.
    pub messages: Vec<MessageDef>,
    /// `VAL_TABLE_` definitions in DBC order.
    pub value_tables: Vec<NamedValueTable>,
}

/// The raw-value limits of a signal after saturation to its raw range and `[min|max]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RawBounds {
    /// Smallest raw value an encoder may produce.
    pub lo: i128,
    /// Largest raw value an encoder may produce.
    pub hi: i128,
}

impl SignalDef {
    /// Bit mask of `size` ones.
    pub fn mask(&self) -> u64 {
        if self.size >= 64 {
            u64::MAX
        } else {
            (1u64 << self.size) - 1
        }
    }

    /// Shift of the signal's LSB: in the little-endian 64-bit word of the payload for Intel
    /// signals, in the big-endian word for Motorola signals. `None` if it does not fit 8 bytes.
    pub fn shift(&self) -> Option<u32> {
        if self.size == 0 || self.size > 64 || self.start_bit >= 64 {
            return None;
        }
        if self.little_endian {
            (self.start_bit + self.size <= 64).then_some(self.start_bit)
        } else {
            // Sawtooth numbering: DBC bit b is bit b%8 of byte b/8. In the big-endian word
            // byte 0 is the most significant byte, so DBC bit b sits at (7 - b/8)*8 + b%8.
            let msb = (7 - self.start_bit / 8) * 8 + self.start_bit % 8;
            (msb + 1 >= self.size).then(|| msb + 1 - self.size)
        }
    }

    /// Number of payload bytes needed to hold the signal, if it fits 8 bytes at all.
    pub fn bytes_needed(&self) -> Option<u32> {
        let shift = self.shift()?;
        if self.little_endian {
            Some((shift + self.size).div_ceil(8))
        } else {
            // The LSB is the lowest bit of the big-endian word used: byte 7 - shift/8.
            Some(8 - shift / 8)
        }
    }

    /// The raw range of the signal's width and signedness.
    pub fn raw_type_range(&self) -> (i128, i128) {
        let size = self.size.clamp(1, 64);
        if self.signed {
            (-(1i128 << (size - 1)), (1i128 << (size - 1)) - 1)
        } else {
            (0, (1i128 << size) - 1)
        }
    }

    /// True when the DBC gives a usable physical range (`min < max`).
    pub fn has_range(&self) -> bool {
        self.min < self.max
    }

    /// Raw limits: the raw type range intersected with `[min|max]` converted to raw (a
    /// physical limit within 1e-6 raw steps of a raw value counts as that value).
    pub fn raw_bounds(&self) -> RawBounds {
        let (tlo, thi) = self.raw_type_range();
        if !self.has_range() {
            return RawBounds { lo: tlo, hi: thi };
        }
        let r1 = (self.min - self.offset) / self.factor;
        let r2 = (self.max - self.offset) / self.factor;
        let (flo, fhi) = if r1 <= r2 { (r1, r2) } else { (r2, r1) };
        let snap = |x: f64, up: bool| -> f64 {
            let r = x.round();
            if (x - r).abs() <= 1e-6 {
                r
            } else if up {
                x.ceil()
            } else {
                x.floor()
            }
        };
        let plo = snap(flo, true);
        let phi = snap(fhi, false);
        // Saturating f64 -> i128 casts; an out-of-range physical range is ignored.
        let lo = (plo as i128).max(tlo);
        let hi = (phi as i128).min(thi);
        if lo > hi {
            RawBounds { lo: tlo, hi: thi }
        } else {
            RawBounds { lo, hi }
        }
    }

    /// True when the signal decodes to an integer type (factor 1, offset 0).
    pub fn is_integer(&self) -> bool {
        self.factor == 1.0 && self.offset == 0.0
    }

    /// The raw value from `data` (bytes past `data.len()` read as zero), sign-extended for
    /// signed signals. An unsigned 64-bit raw value above `i64::MAX` wraps (reinterpret with
    /// `as u64`).
    pub fn raw(&self, data: &[u8]) -> i64 {
        let Some(shift) = self.shift() else { return 0 };
        let mut buf = [0u8; 8];
        let n = data.len().min(8);
        buf[..n].copy_from_slice(&data[..n]);
        let word = if self.little_endian {
            u64::from_le_bytes(buf)
        } else {
            u64::from_be_bytes(buf)
        };
        let raw = (word >> shift) & self.mask();
        if self.signed && self.size < 64 {
            let s = 64 - self.size;
            ((raw << s) as i64) >> s
        } else {
            raw as i64
        }
    }

    /// The physical value from `data`: raw * factor + offset.
    pub fn decode(&self, data: &[u8]) -> f64 {
        let raw = self.raw(data);
        let raw_f = if self.signed {
            raw as f64
        } else {
            raw as u64 as f64
        };
        raw_f * self.factor + self.offset
    }

    /// The raw value `physical` encodes to: rounded to nearest, saturated to the raw range
    /// and to `[min|max]`; NaN encodes as raw 0 (clamped into the allowed range).
    pub fn physical_to_raw(&self, physical: f64) -> i128 {
        let b = self.raw_bounds();
        if physical.is_nan() {
            return 0i128.clamp(b.lo, b.hi);
        }
        let r = ((physical - self.offset) / self.factor).round();
        (r as i128).clamp(b.lo, b.hi)
    }

    /// Writes `physical` into `data` (round, saturate; NaN as raw 0). Bits of other signals
    /// are left alone; bytes past `data.len()` are not written.
    pub fn encode(&self, physical: f64, data: &mut [u8]) {
        self.encode_raw(self.physical_to_raw(physical), data);
    }

    /// Writes a raw value (truncated to the signal's width) into `data`.
    pub fn encode_raw(&self, raw: i128, data: &mut [u8]) {
        let Some(shift) = self.shift() else { return };
        let n = data.len().min(8);
        let mut buf = [0u8; 8];
        buf[..n].copy_from_slice(&data[..n]);
        let bits = ((raw as u64) & self.mask()) << shift;
        let clear = !(self.mask() << shift);
        let out = if self.little_endian {
            ((u64::from_le_bytes(buf) & clear) | bits).to_le_bytes()
        } else {
            ((u64::from_be_bytes(buf) & clear) | bits).to_be_bytes()
        };
        data[..n].copy_from_slice(&out[..n]);
    }
}

fn num(v: &can_dbc::NumericValue) -> f64 {
    match *v {
        can_dbc::NumericValue::Uint(u) => u as f64,
        can_dbc::NumericValue::Int(i) => i as f64,
        can_dbc::NumericValue::Double(d) => d,
    }
}

fn attr_u32(v: &can_dbc::AttributeValue) -> Option<u32> {
    match v {
        can_dbc::AttributeValue::Uint(u) => u32::try_from(*u).ok(),
        can_dbc::AttributeValue::Int(i) => u32::try_from(*i).ok(),
        can_dbc::AttributeValue::Double(d) if *d >= 0.0 && *d <= u32::MAX as f64 => Some(*d as u32),
        _ => None,
    }
}

/// Parses DBC text into validated messages. `origin` (a file name) is named in every error.
pub fn parse_dbc(text: &str, origin: &str) -> Result<ParsedDbc, DbcError> {
    let dbc = can_dbc::Dbc::try_from(text).map_err(|e| DbcError::Parse {
        origin: origin.to_string(),
        detail: e.to_string(),
    })?;
    let invalid = |what: String, why: String| DbcError::Invalid {
        origin: origin.to_string(),
        what,
        why,
    };
    let mut out: Vec<MessageDef> = Vec::with_capacity(dbc.messages.len());
    for m in &dbc.messages {
        let (id, extended) = match m.id {
            can_dbc::MessageId::Standard(id) => (u32::from(id), false),
            can_dbc::MessageId::Extended(id) => (id, true),
        };
        if !extended && id > 0x7FF {
            return Err(invalid(
                format!("message {}", m.name),
                format!("ID {id} (0x{id:X}) does not fit 11 bits and bit 31 (extended) is not set"),
            ));
        }
        if m.size > 8 {
            return Err(invalid(
                format!("message {} (0x{id:X})", m.name),
                format!(
                    "DLC {} exceeds classic CAN's 8 bytes (CAN FD is not supported)",
                    m.size
                ),
            ));
        }
        if out.iter().any(|o| o.id == id && o.extended == extended) {
            return Err(invalid(
                format!("message {} (0x{id:X})", m.name),
                "duplicate message ID".to_string(),
            ));
        }
        if out.iter().any(|o| o.name == m.name) {
            return Err(invalid(
                format!("message {}", m.name),
                "duplicate message name".to_string(),
            ));
        }
        let dlc = m.size as u8;
        let cycle_time_ms = dbc
            .resolved_message_attribute(m.id, "GenMsgCycleTime")
            .and_then(attr_u32)
            .filter(|&c| c > 0);
        let mut senders: Vec<String> = m.transmitter.iter().cloned().collect();
        for t in dbc
            .message_transmitters
            .iter()
            .filter(|t| t.message_id == m.id)
        {
            for s in &t.transmitter {
                if !senders.contains(s) {
                    senders.push(s.clone());
                }
            }
        }
        let comment = dbc.message_comment(m.id).unwrap_or("").to_string();
        let mut signals: Vec<SignalDef> = Vec::with_capacity(m.signals.len());
        for s in &m.signals {
            if s.multiplexer_indicator != can_dbc::MultiplexIndicator::Plain {
                return Err(DbcError::Multiplexed {
                    origin: origin.to_string(),
                    message: m.name.clone(),
                    id,
                    signal: s.name.clone(),
                });
            }
            if let Some(t) = dbc.extended_value_type_for_signal(m.id, &s.name)
                && *t != can_dbc::SignalExtendedValueType::SignedOrUnsignedInteger
            {
                return Err(DbcError::FloatSignal {
                    origin: origin.to_string(),
                    message: m.name.clone(),
                    signal: s.name.clone(),
                });
            }
            let what = || format!("signal {}.{}", m.name, s.name);
            if s.size == 0 || s.size > 64 {
                return Err(invalid(
                    what(),
                    format!("size {} bits is outside 1..=64", s.size),
                ));
            }
            if !(s.factor.is_finite() && s.factor != 0.0 && s.offset.is_finite()) {
                return Err(invalid(
                    what(),
                    format!("factor {} / offset {} unusable", s.factor, s.offset),
                ));
            }
            if signals.iter().any(|o| o.name == s.name) {
                return Err(invalid(what(), "duplicate signal name".to_string()));
            }
            let values = dbc
                .value_descriptions_for_signal(m.id, &s.name)
                .map(|v| v.iter().map(|d| (d.id, d.description.clone())).collect())
                .unwrap_or_default();
            let def = SignalDef {
                name: s.name.clone(),
                start_bit: s.start_bit.min(u64::from(u32::MAX)) as u32,
                size: s.size as u32,
                little_endian: s.byte_order == can_dbc::ByteOrder::LittleEndian,
                signed: s.value_type == can_dbc::ValueType::Signed,
                factor: s.factor,
                offset: s.offset,
                min: num(&s.min),
                max: num(&s.max),
                unit: s.unit.clone(),
                receivers: s.receivers.clone(),
                values,
                comment: dbc.signal_comment(m.id, &s.name).unwrap_or("").to_string(),
            };
            let fits = def.bytes_needed().is_some_and(|n| n <= u32::from(dlc));
            if !fits {
                return Err(DbcError::SignalOutOfFrame {
                    origin: origin.to_string(),
                    message: m.name.clone(),
                    signal: s.name.clone(),
                    start_bit: def.start_bit,
                    size: def.size,
                    order: if def.little_endian {
                        "Intel"
                    } else {
                        "Motorola"
                    },
                    dlc,
                });
            }
            signals.push(def);
        }
        out.push(MessageDef {
            name: m.name.clone(),
            id,
            extended,
            dlc,
            cycle_time_ms,
            senders,
            comment,
            signals,
        });
    }
    let value_tables = dbc
        .value_tables
        .iter()
        .map(|t| NamedValueTable {
            name: t.name.clone(),
            values: t
                .descriptions
                .iter()
                .map(|d| (d.id, d.description.clone()))
                .collect(),
        })
        .collect();
    Ok(ParsedDbc {
        messages: out,
        value_tables,
    })
}

/// Formats `names` as a comma-separated list, closest to `wanted` first (edit distance), at
/// most five.
pub fn close_names<'a>(wanted: &str, names: impl Iterator<Item = &'a str>) -> String {
    let mut v: Vec<(usize, &str)> = names
        .map(|n| (edit_distance(&wanted.to_lowercase(), &n.to_lowercase()), n))
        .collect();
    v.sort();
    let list: Vec<&str> = v.iter().take(5).map(|(_, n)| *n).collect();
    if list.is_empty() {
        "(none)".to_string()
    } else {
        list.join(", ")
    }
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != *cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

impl fmt::Display for SignalDef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} : {}|{}@{}{} ({},{}) [{}|{}] {:?}",
            self.name,
            self.start_bit,
            self.size,
            if self.little_endian { 1 } else { 0 },
            if self.signed { '-' } else { '+' },
            self.factor,
            self.offset,
            self.min,
            self.max,
            self.unit
        )
    }
}
