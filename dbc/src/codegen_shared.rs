//! The DBC model shared by the code generator ([`crate::codegen`], which writes the committed
//! `src/msg_generated.rs`) and the run-time generic decoder ([`crate::generic`]).
//!
//! One place turns DBC text into validated [`MessageDef`]s and knows the bit geometry of a
//! signal, how a raw value scales, and how it is printed as JSON, so the generated codecs and
//! the generic decoder cannot disagree on where a signal lives in the frame, how it saturates
//! or how it prints.
//!
//! What loads and how values scale (cantools semantics) is documented in [`crate::generic`].

use std::collections::{HashMap, HashSet};
use std::fmt;

/// Why a DBC text could not be turned into a usable database.
#[derive(Debug, thiserror::Error)]
pub enum DbcError {
    /// The DBC text does not parse; `line` is 1-based when known.
    #[error("{origin}{}: DBC parse error{}: {detail}", line_suffix(*line), record.as_ref().map(|r| format!(" in {r}")).unwrap_or_default())]
    Parse {
        origin: String,
        line: Option<u32>,
        record: Option<String>,
        detail: String,
    },
    /// The DBC file could not be read.
    #[error("cannot read DBC file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// An identifier does not fit its frame format.
    #[error(
        "{origin}:{line}: message {message}: {} frame id 0x{id:X} is more than {} bits{}",
        if *extended { "extended" } else { "standard" },
        if *extended { 29 } else { 11 },
        if *extended { "" } else { " (a 29-bit ID needs bit 31 set in the DBC: 0x80000000 | id)" }
    )]
    BadId {
        origin: String,
        line: u32,
        message: String,
        id: u64,
        extended: bool,
    },
    /// A signal does not lie within its message's length (strict mode).
    #[error(
        "{origin}:{line}: signal {message}.{signal} (start bit {start_bit}, {size} bits, {}) does not fit the message's {dlc} data bytes",
        if *little_endian { "Intel" } else { "Motorola" }
    )]
    SignalOutOfFrame {
        origin: String,
        line: u32,
        message: String,
        signal: String,
        start_bit: u32,
        size: u32,
        little_endian: bool,
        dlc: u8,
    },
    /// Two signals that can be present in the same frame share a bit (strict mode).
    #[error(
        "{origin}:{line}: message {message}: signals {a} and {b} overlap (bit {bit}); load with strict checks off to accept it"
    )]
    Overlap {
        origin: String,
        line: u32,
        message: String,
        a: String,
        b: String,
        bit: u32,
    },
    /// A signal or message definition is unusable for another reason.
    #[error("{origin}{}: {what}: {why}", line_suffix(*line))]
    Invalid {
        origin: String,
        line: Option<u32>,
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
    /// A classic-CAN user asked for a signal of a CAN FD message.
    #[error(
        "message {message} in {origin} is a CAN FD message ({dlc} bytes); classic CAN frames cannot carry it"
    )]
    FdMessage {
        origin: String,
        message: String,
        dlc: u8,
    },
}

/// A 1-based line number as stored (DBC files do not reach 4 billion lines).
fn line_u32(line: usize) -> u32 {
    u32::try_from(line).unwrap_or(u32::MAX)
}

fn line_suffix(line: Option<u32>) -> String {
    line.map(|l| format!(":{l}")).unwrap_or_default()
}

/// How a signal's raw bits are interpreted (`SIG_VALTYPE_`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ValueType {
    /// Two's-complement or unsigned integer (the default).
    Integer,
    /// IEEE 754 binary32 (`SIG_VALTYPE_ ... : 1`), 32 bits wide.
    Float32,
    /// IEEE 754 binary64 (`SIG_VALTYPE_ ... : 2`), 64 bits wide.
    Float64,
}

/// When a signal is present in a frame of its message.
///
/// Resolution as in cantools: when exactly one signal of the message is marked `M` (or
/// `mNM`), every signal marked `mN` belongs to it, with the value `N` plus any `SG_MUL_VAL_`
/// ranges; otherwise (extended multiplexing) a marked signal belongs to the multiplexor its
/// `SG_MUL_VAL_` names, with those ranges. A multiplexor's value is its label's raw value when
/// the raw value has a label, else its physical value truncated to an integer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Mux {
    /// Not multiplexed: in every frame.
    Always,
    /// In a frame where the signal `multiplexor` (an index into the message's signals) is
    /// present and its value lies in one of the inclusive `ranges`.
    When {
        multiplexor: usize,
        ranges: Vec<(u64, u64)>,
    },
    /// Never decoded: it names no multiplexor values, its multiplexor is missing or not a
    /// multiplexor, or multiplexors form a cycle (cantools never decodes these either).
    Never,
}

/// One signal of a message, with its bit layout and scaling.
#[derive(Clone, Debug, PartialEq)]
pub struct SignalDef {
    /// Signal name as in the DBC (or its `SystemSignalLongSymbol`).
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
    /// Integer or IEEE float raw value.
    pub value_type: ValueType,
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
    /// True for a multiplexor (`M` or `mNM`).
    pub is_multiplexor: bool,
    /// When the signal is present.
    pub mux: Mux,
}

/// One message of a DBC.
#[derive(Clone, Debug, PartialEq)]
pub struct MessageDef {
    /// Message name as in the DBC (or its `SystemMessageLongSymbol`).
    pub name: String,
    /// Identifier without the extended flag.
    pub id: u32,
    /// 29-bit identifier (bit 31 set in the DBC).
    pub extended: bool,
    /// Data length in bytes (the DBC's message size): at most 8 for classic CAN, 64 for FD.
    pub dlc: u8,
    /// `VFrameFormat` says CAN FD (`StandardCAN_FD` / `ExtendedCAN_FD`).
    pub fd_frame_format: bool,
    /// `GenMsgCycleTime` (explicit or its default); `None` when absent or 0.
    pub cycle_time_ms: Option<u32>,
    /// Sending nodes (the `BO_` transmitter plus `BO_TX_BU_`).
    pub senders: Vec<String>,
    /// Message comment (`CM_ BO_`), empty if none.
    pub comment: String,
    /// Signals in DBC order.
    pub signals: Vec<SignalDef>,
    /// 1-based line of the `BO_` record in the DBC text.
    pub line: u32,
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

/// A message that was not loaded, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SkippedMessage {
    /// Message name.
    pub name: String,
    /// Identifier without the extended flag.
    pub id: u32,
    /// 29-bit identifier.
    pub extended: bool,
    /// 1-based line of its `BO_` record.
    pub line: u32,
    /// Why it was skipped.
    pub reason: String,
}

/// Something worth knowing about a DBC that did not stop it loading.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LoadWarning {
    /// 1-based line of the record concerned, when known.
    pub line: Option<u32>,
    /// What is odd.
    pub text: String,
}

impl fmt::Display for LoadWarning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(l) => write!(f, "line {l}: {}", self.text),
            None => f.write_str(&self.text),
        }
    }
}

/// What loading a DBC skipped, ignored and noticed.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Messages not loaded, with reasons.
    pub skipped: Vec<SkippedMessage>,
    /// Records that are not messages and were ignored (e.g. `VECTOR__INDEPENDENT_SIG_MSG`).
    pub ignored: Vec<String>,
    /// Oddities that did not stop loading.
    pub warnings: Vec<LoadWarning>,
}

/// How strictly a DBC is checked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParseOptions {
    /// cantools' `strict`: overlapping signals and signals outside their message refuse the
    /// file. Off: an overlap is a warning and such a message is skipped.
    pub strict: bool,
}

impl Default for ParseOptions {
    fn default() -> Self {
        ParseOptions { strict: true }
    }
}

/// A parsed DBC: its messages, its named value tables and what loading noticed.
#[derive(Clone, Debug, PartialEq)]
pub struct ParsedDbc {
    /// Messages in DBC order.
    pub messages: Vec<MessageDef>,
    /// `VAL_TABLE_` definitions in DBC order.
    pub value_tables: Vec<NamedValueTable>,
    /// Skipped messages, ignored records, warnings.
    pub report: LoadReport,
}

/// The raw-value limits of a signal after saturation to its raw range and `[min|max]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RawBounds {
    /// Smallest raw value an encoder may produce.
    pub lo: i128,
    /// Largest raw value an encoder may produce.
    pub hi: i128,
}

/// A decoded physical value: exact integers where cantools gives integers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Value {
    /// An integer that fits `i64`.
    Int(i64),
    /// A non-negative integer above `i64::MAX`.
    UInt(u64),
    /// Any other value (scaled signals, floats; and integers beyond 64 bits, which cantools
    /// keeps exact as Python integers).
    Float(f64),
}

impl Value {
    /// The value as f64 (rounded for integers beyond 2^53).
    pub fn as_f64(self) -> f64 {
        match self {
            Value::Int(i) => i as f64,
            Value::UInt(u) => u as f64,
            Value::Float(f) => f,
        }
    }

    /// True for [`Value::Int`] and [`Value::UInt`].
    pub fn is_integer(self) -> bool {
        !matches!(self, Value::Float(_))
    }

    fn from_i128(v: i128) -> Value {
        if let Ok(i) = i64::try_from(v) {
            Value::Int(i)
        } else if let Ok(u) = u64::try_from(v) {
            Value::UInt(u)
        } else {
            Value::Float(v as f64)
        }
    }
}

impl fmt::Display for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Value::Int(i) => write!(f, "{i}"),
            Value::UInt(u) => write!(f, "{u}"),
            Value::Float(x) => write!(f, "{x}"),
        }
    }
}

/// How the JSON writers (generated and generic) print a signal's value. One decision for
/// both, so they print the same bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum NumFmt {
    /// Identity, unsigned, at most 3 bits: one digit.
    Digit,
    /// Identity: the raw integer (signed or unsigned).
    Raw,
    /// `(raw + add) / 10^decimals`, printed exactly in its shortest form (factor 10^-decimals,
    /// offset a whole number of factors, raw + add fits i64).
    Fixed { add: i64, decimals: u32 },
    /// `raw * factor + offset` with whole factor and offset, exactly; `wide` computes in i128.
    IntLinear {
        factor: i64,
        offset: i64,
        wide: bool,
    },
    /// `raw as f64 * factor + offset`, ryu's shortest round-trip form.
    Float { factor: f64, offset: f64 },
    /// An IEEE float32 signal, scaled, as f64 (ryu); non-finite as `null`.
    Float32 { factor: f64, offset: f64 },
    /// An IEEE float64 signal, scaled (ryu); non-finite as `null`.
    Float64 { factor: f64, offset: f64 },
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

    /// Shift of the signal's LSB: in the little-endian 64-bit word of bytes 0..8 for Intel
    /// signals, in the big-endian word for Motorola signals. `None` if the signal does not lie
    /// within bytes 0..8.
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

    /// First and last payload byte (0-based, inclusive) the signal occupies.
    pub fn byte_span(&self) -> (u32, u32) {
        let first = self.start_bit / 8;
        let size = self.size.max(1);
        // Saturating: a DBC may declare any start bit and size (refused later as out of the
        // payload, never an overflow).
        let last = if self.little_endian {
            self.start_bit.saturating_add(size - 1) / 8
        } else {
            // Position counted from the payload's first (most significant) bit.
            let msb = first
                .saturating_mul(8)
                .saturating_add(7 - self.start_bit % 8);
            msb.saturating_add(size - 1) / 8
        };
        (first, last)
    }

    /// Number of payload bytes needed to hold the signal.
    pub fn bytes_needed(&self) -> u32 {
        self.byte_span().1 + 1
    }

    /// The signal's bit positions as `(byte, bit)` pairs, bit 0 the LSB of the byte.
    fn bits(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        (0..self.size).map(move |i| {
            if self.little_endian {
                let b = self.start_bit + i;
                (b / 8, b % 8)
            } else {
                // i counts from the MSB down.
                let msb = (self.start_bit / 8) * 8 + (7 - self.start_bit % 8);
                let p = msb + i;
                (p / 8, 7 - p % 8)
            }
        })
    }

    /// For a signal beyond byte 8: the first byte of a 16-byte window holding it and the
    /// shift of its LSB in that window read as u128 (LE for Intel, BE for Motorola).
    fn window(&self) -> (usize, u32) {
        let base = self.start_bit / 8;
        let shift = if self.little_endian {
            self.start_bit - 8 * base
        } else {
            // The MSB is bit (7 - start%8) from the window's top; the LSB size-1 below it.
            121 + self.start_bit % 8 - self.size
        };
        (base as usize, shift)
    }

    /// The raw bits of the signal in `data` (masked, not sign-extended); bytes past
    /// `data.len()` read as zero.
    pub fn raw_bits(&self, data: &[u8]) -> u64 {
        if self.size == 0 || self.size > 64 {
            return 0;
        }
        if let Some(shift) = self.shift() {
            let mut buf = [0u8; 8];
            let n = data.len().min(8);
            buf[..n].copy_from_slice(&data[..n]);
            let word = if self.little_endian {
                u64::from_le_bytes(buf)
            } else {
                u64::from_be_bytes(buf)
            };
            return (word >> shift) & self.mask();
        }
        let (base, shift) = self.window();
        let mut buf = [0u8; 16];
        if base < data.len() {
            let n = (data.len() - base).min(16);
            buf[..n].copy_from_slice(&data[base..base + n]);
        }
        let word = if self.little_endian {
            u128::from_le_bytes(buf)
        } else {
            u128::from_be_bytes(buf)
        };
        ((word >> shift) as u64) & self.mask()
    }

    /// Sign-extends raw bits of an integer signal (identity for unsigned ones).
    pub fn sign_extend(&self, bits: u64) -> i64 {
        if self.signed && self.size < 64 {
            let s = 64 - self.size;
            ((bits << s) as i64) >> s
        } else {
            bits as i64
        }
    }

    /// The raw integer value, exact: sign-extended for signed signals.
    pub fn raw_i128(&self, bits: u64) -> i128 {
        if self.signed {
            i128::from(self.sign_extend(bits))
        } else {
            i128::from(bits)
        }
    }

    /// The raw value from `data`, sign-extended for signed signals. An unsigned 64-bit raw
    /// value above `i64::MAX` wraps (reinterpret with `as u64`). Float signals give their bits.
    pub fn raw(&self, data: &[u8]) -> i64 {
        self.sign_extend(self.raw_bits(data))
    }

    /// The raw value as a float: the integer, or the IEEE value of a float signal.
    fn raw_f64(&self, bits: u64) -> f64 {
        match self.value_type {
            ValueType::Integer => {
                if self.signed {
                    self.sign_extend(bits) as f64
                } else {
                    bits as f64
                }
            }
            ValueType::Float32 => f64::from(f32::from_bits(bits as u32)),
            ValueType::Float64 => f64::from_bits(bits),
        }
    }

    /// True when the signal decodes to an integer type (integer signal, factor 1, offset 0).
    pub fn is_integer(&self) -> bool {
        self.value_type == ValueType::Integer && self.factor == 1.0 && self.offset == 0.0
    }

    /// True when the physical value is always an integer (cantools' identity and
    /// `LinearIntegerConversion`: an integer signal with whole factor and offset).
    pub fn is_integer_valued(&self) -> bool {
        self.value_type == ValueType::Integer
            && self.factor.fract() == 0.0
            && self.offset.fract() == 0.0
    }

    /// Whole factor and offset as integers, when they are and fit i64.
    fn integer_scaling(&self) -> Option<(i64, i64)> {
        if !self.is_integer_valued() {
            return None;
        }
        let fits = |x: f64| x.abs() < 9.2e18;
        (fits(self.factor) && fits(self.offset)).then_some((self.factor as i64, self.offset as i64))
    }

    /// The physical value of raw bits, with cantools' types (see [`Value`]).
    pub fn value_of_bits(&self, bits: u64) -> Value {
        if let Some((f, o)) = self.integer_scaling() {
            let raw = self.raw_i128(bits);
            if let Some(v) = raw
                .checked_mul(i128::from(f))
                .and_then(|x| x.checked_add(i128::from(o)))
            {
                return Value::from_i128(v);
            }
            return Value::Float(raw as f64 * self.factor + self.offset);
        }
        let raw = self.raw_f64(bits);
        if self.value_type != ValueType::Integer && self.factor == 1.0 && self.offset == 0.0 {
            return Value::Float(raw);
        }
        Value::Float(raw * self.factor + self.offset)
    }

    /// The physical value from `data` (see [`Value`]).
    pub fn decode_value(&self, data: &[u8]) -> Value {
        self.value_of_bits(self.raw_bits(data))
    }

    /// The physical value from `data` as f64: raw * factor + offset.
    pub fn decode(&self, data: &[u8]) -> f64 {
        let bits = self.raw_bits(data);
        match self.value_type {
            ValueType::Integer => self.raw_f64(bits) * self.factor + self.offset,
            _ => self.value_of_bits(bits).as_f64(),
        }
    }

    /// The label of raw bits in the value table, if any (cantools: the label of the raw value
    /// truncated to an integer, for float signals too).
    pub fn label_of_bits(&self, bits: u64) -> Option<&str> {
        if self.values.is_empty() {
            return None;
        }
        let key: i128 = match self.value_type {
            ValueType::Integer => self.raw_i128(bits),
            _ => {
                let x = self.raw_f64(bits);
                if !x.is_finite() {
                    return None;
                }
                x.trunc() as i128
            }
        };
        self.values
            .iter()
            .find(|(v, _)| i128::from(*v) == key)
            .map(|(_, l)| l.as_str())
    }

    /// The value a multiplexor selects by, as cantools computes it: the raw value of its label
    /// (the last table entry with that label) when the raw value has one, else the physical
    /// value truncated to an integer. `None` for a non-finite float.
    pub fn mux_selector(&self, bits: u64) -> Option<i128> {
        if let Some(label) = self.label_of_bits(bits) {
            return self
                .values
                .iter()
                .rev()
                .find(|(_, l)| l == label)
                .map(|(v, _)| i128::from(*v));
        }
        match self.value_of_bits(bits) {
            Value::Int(i) => Some(i128::from(i)),
            Value::UInt(u) => Some(i128::from(u)),
            Value::Float(x) => x.is_finite().then(|| x.trunc() as i128),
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
        if !self.has_range() || self.factor == 0.0 {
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

    /// The raw value `physical` encodes to: rounded to nearest, saturated to the raw range
    /// and to `[min|max]`; NaN encodes as raw 0 (clamped into the allowed range). For an
    /// integer signal only.
    pub fn physical_to_raw(&self, physical: f64) -> i128 {
        let b = self.raw_bounds();
        if physical.is_nan() || self.factor == 0.0 {
            return 0i128.clamp(b.lo, b.hi);
        }
        let r = ((physical - self.offset) / self.factor).round();
        (r as i128).clamp(b.lo, b.hi)
    }

    /// Writes `physical` into `data` (see the module docs for rounding and saturation). Bits
    /// of other signals are left alone; bytes past `data.len()` are not written.
    pub fn encode(&self, physical: f64, data: &mut [u8]) {
        match self.value_type {
            ValueType::Integer => self.encode_raw(self.physical_to_raw(physical), data),
            ValueType::Float32 | ValueType::Float64 => {
                let p = if self.has_range() && !physical.is_nan() {
                    physical.clamp(self.min, self.max)
                } else {
                    physical
                };
                let x = if self.factor == 0.0 {
                    0.0
                } else {
                    (p - self.offset) / self.factor
                };
                let bits = if self.value_type == ValueType::Float32 {
                    u64::from((x as f32).to_bits())
                } else {
                    x.to_bits()
                };
                self.encode_bits(bits, data);
            }
        }
    }

    /// Writes a raw integer value (truncated to the signal's width) into `data`.
    pub fn encode_raw(&self, raw: i128, data: &mut [u8]) {
        self.encode_bits((raw as u64) & self.mask(), data);
    }

    /// Writes raw bits (truncated to the signal's width) into `data`.
    pub fn encode_bits(&self, bits: u64, data: &mut [u8]) {
        if self.size == 0 || self.size > 64 {
            return;
        }
        let bits = bits & self.mask();
        if let Some(shift) = self.shift() {
            let n = data.len().min(8);
            let mut buf = [0u8; 8];
            buf[..n].copy_from_slice(&data[..n]);
            let clear = !(self.mask() << shift);
            let out = if self.little_endian {
                ((u64::from_le_bytes(buf) & clear) | (bits << shift)).to_le_bytes()
            } else {
                ((u64::from_be_bytes(buf) & clear) | (bits << shift)).to_be_bytes()
            };
            data[..n].copy_from_slice(&out[..n]);
            return;
        }
        let (base, shift) = self.window();
        if base >= data.len() {
            return;
        }
        let n = (data.len() - base).min(16);
        let mut buf = [0u8; 16];
        buf[..n].copy_from_slice(&data[base..base + n]);
        let clear = !(u128::from(self.mask()) << shift);
        let put = u128::from(bits) << shift;
        let out = if self.little_endian {
            ((u128::from_le_bytes(buf) & clear) | put).to_le_bytes()
        } else {
            ((u128::from_be_bytes(buf) & clear) | put).to_be_bytes()
        };
        data[base..base + n].copy_from_slice(&out[..n]);
    }

    /// How the JSON writers print this signal's value.
    pub(crate) fn num_fmt(&self) -> NumFmt {
        match self.value_type {
            ValueType::Float32 => {
                return NumFmt::Float32 {
                    factor: self.factor,
                    offset: self.offset,
                };
            }
            ValueType::Float64 => {
                return NumFmt::Float64 {
                    factor: self.factor,
                    offset: self.offset,
                };
            }
            ValueType::Integer => {}
        }
        if self.is_integer() {
            return if !self.signed && self.size <= 3 {
                NumFmt::Digit
            } else {
                NumFmt::Raw
            };
        }
        if let Some(e) = power_of_ten_exponent(self.factor)
            && (-18..=0).contains(&e)
            && self.size <= 62
            && let Some(add) = decimal_steps(self.offset, e.unsigned_abs())
            && add.unsigned_abs() < 1 << 61
        {
            return NumFmt::Fixed {
                add,
                decimals: e.unsigned_abs(),
            };
        }
        if let Some((factor, offset)) = self.integer_scaling() {
            // |raw| < 2^64, so i64 arithmetic is safe when |factor| * 2^size + |offset| < 2^63.
            let bound = (self.factor.abs() * 2f64.powi(self.size as i32)) + self.offset.abs();
            return NumFmt::IntLinear {
                factor,
                offset,
                wide: bound >= 9.2e18,
            };
        }
        NumFmt::Float {
            factor: self.factor,
            offset: self.offset,
        }
    }
}

/// `e` when `factor` is exactly `10^e` (shortest representation `1e<e>`).
fn power_of_ten_exponent(factor: f64) -> Option<i32> {
    let s = format!("{factor:e}");
    let rest = s.strip_prefix("1e")?;
    rest.parse::<i32>().ok()
}

/// `offset * 10^decimals` when the offset's shortest decimal form has at most `decimals`
/// fractional digits and the result fits i64.
fn decimal_steps(offset: f64, decimals: u32) -> Option<i64> {
    if !offset.is_finite() {
        return None;
    }
    // Display of f64 is the shortest round-trip decimal, without exponent.
    let s = format!("{}", offset.abs());
    let (int, frac) = s.split_once('.').unwrap_or((&s, ""));
    if frac.len() > decimals as usize {
        return None;
    }
    let mut digits = String::with_capacity(int.len() + decimals as usize);
    digits.push_str(int);
    digits.push_str(frac);
    for _ in frac.len()..decimals as usize {
        digits.push('0');
    }
    let v: i64 = digits.parse().ok()?;
    Some(if offset < 0.0 { -v } else { v })
}

impl MessageDef {
    /// True for a CAN FD message: longer than 8 bytes, or `VFrameFormat` says CAN FD.
    pub fn is_fd(&self) -> bool {
        self.dlc > 8 || self.fd_frame_format
    }

    /// True when some signal is multiplexed.
    pub fn is_multiplexed(&self) -> bool {
        self.signals.iter().any(|s| s.mux != Mux::Always)
    }

    /// The signal with this name.
    pub fn signal(&self, name: &str) -> Option<&SignalDef> {
        self.signals.iter().find(|s| s.name == name)
    }

    /// Which signals are present in `data`: `active[i]` for signal `i` (all true when the
    /// message is not multiplexed).
    pub fn active_signals(&self, data: &[u8]) -> Vec<bool> {
        let order = mux_order(&self.signals).unwrap_or_default();
        let mut selector: Vec<Option<i128>> = vec![None; self.signals.len()];
        let mut active: Vec<bool> = self.signals.iter().map(|s| s.mux == Mux::Always).collect();
        // Multiplexors parent-first, so a child's condition sees its multiplexor's value.
        for &i in &order {
            let s = &self.signals[i];
            active[i] = is_active(s, &selector);
            if active[i] {
                selector[i] = s.mux_selector(s.raw_bits(data));
            }
        }
        for (i, s) in self.signals.iter().enumerate() {
            if !s.is_multiplexor {
                active[i] = is_active(s, &selector);
            }
        }
        active
    }
}

/// True when `s`'s condition holds given the selector values of multiplexors (`None` when a
/// multiplexor is absent).
fn is_active(s: &SignalDef, selector: &[Option<i128>]) -> bool {
    match &s.mux {
        Mux::Always => true,
        Mux::Never => false,
        Mux::When {
            multiplexor,
            ranges,
        } => selector
            .get(*multiplexor)
            .copied()
            .flatten()
            .is_some_and(|v| in_ranges(v, ranges)),
    }
}

/// True when `v` lies in one of the inclusive ranges.
pub(crate) fn in_ranges(v: i128, ranges: &[(u64, u64)]) -> bool {
    ranges
        .iter()
        .any(|&(lo, hi)| v >= i128::from(lo) && v <= i128::from(hi))
}

/// The multiplexors of a message, each after the multiplexor it depends on; `None` on a cycle.
pub(crate) fn mux_order(signals: &[SignalDef]) -> Option<Vec<usize>> {
    let mut order: Vec<usize> = Vec::new();
    let muxes: Vec<usize> = (0..signals.len())
        .filter(|&i| signals[i].is_multiplexor)
        .collect();
    let mut placed = vec![false; signals.len()];
    while order.len() < muxes.len() {
        let before = order.len();
        for &i in &muxes {
            if placed[i] {
                continue;
            }
            let ready = match &signals[i].mux {
                Mux::When { multiplexor, .. } => placed.get(*multiplexor).copied().unwrap_or(true),
                _ => true,
            };
            if ready {
                placed[i] = true;
                order.push(i);
            }
        }
        if order.len() == before {
            return None;
        }
    }
    Some(order)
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

/// cantools' `VFrameFormat` choices when the attribute is defined as an INT.
const VFRAMEFORMAT_CHOICES: [&str; 16] = [
    "StandardCAN",
    "ExtendedCAN",
    "reserved",
    "J1939PG",
    "reserved",
    "reserved",
    "reserved",
    "reserved",
    "reserved",
    "reserved",
    "reserved",
    "reserved",
    "reserved",
    "reserved",
    "StandardCAN_FD",
    "ExtendedCAN_FD",
];

type Mid = can_dbc::MessageId;

/// can-dbc's per-signal lookups scan every record; these maps make loading linear in the file
/// size. Where a record repeats, the last one wins, as in cantools.
struct Index<'a> {
    values: HashMap<(Mid, &'a str), &'a [can_dbc::ValDescription]>,
    signal_comments: HashMap<(Mid, &'a str), &'a str>,
    message_comments: HashMap<Mid, &'a str>,
    value_types: HashMap<(Mid, &'a str), &'a can_dbc::SignalExtendedValueType>,
    message_attrs: HashMap<(Mid, &'a str), &'a can_dbc::AttributeValue>,
    signal_attrs: HashMap<(Mid, &'a str, &'a str), &'a can_dbc::AttributeValue>,
    transmitters: HashMap<Mid, Vec<&'a str>>,
}

impl<'a> Index<'a> {
    fn new(dbc: &'a can_dbc::Dbc) -> Index<'a> {
        let mut ix = Index {
            values: HashMap::new(),
            signal_comments: HashMap::new(),
            message_comments: HashMap::new(),
            value_types: HashMap::new(),
            message_attrs: HashMap::new(),
            signal_attrs: HashMap::new(),
            transmitters: HashMap::new(),
        };
        for v in &dbc.value_descriptions {
            if let can_dbc::ValueDescription::Signal {
                message_id,
                name,
                value_descriptions,
            } = v
            {
                ix.values
                    .insert((*message_id, name.as_str()), value_descriptions.as_slice());
            }
        }
        for c in &dbc.comments {
            match c {
                can_dbc::Comment::Signal {
                    message_id,
                    name,
                    comment,
                } => {
                    ix.signal_comments
                        .insert((*message_id, name.as_str()), comment.as_str());
                }
                can_dbc::Comment::Message { id, comment } => {
                    ix.message_comments.insert(*id, comment.as_str());
                }
                _ => {}
            }
        }
        for t in &dbc.signal_extended_value_type_list {
            ix.value_types.insert(
                (t.message_id, t.signal_name.as_str()),
                &t.signal_extended_value_type,
            );
        }
        for a in &dbc.attribute_values_message {
            ix.message_attrs
                .insert((a.message_id, a.name.as_str()), &a.value);
        }
        for a in &dbc.attribute_values_signal {
            ix.signal_attrs.insert(
                (a.message_id, a.signal_name.as_str(), a.name.as_str()),
                &a.value,
            );
        }
        for t in &dbc.message_transmitters {
            let v = ix.transmitters.entry(t.message_id).or_default();
            for n in &t.transmitter {
                v.push(n.as_str());
            }
        }
        ix
    }

    fn message_attr(&self, id: Mid, name: &str) -> Option<&'a can_dbc::AttributeValue> {
        self.message_attrs.get(&(id, name)).copied()
    }
}

/// The message's `VFrameFormat` name (attribute value or default), as cantools resolves it.
fn frame_format(dbc: &can_dbc::Dbc, ix: &Index<'_>, id: can_dbc::MessageId) -> Option<String> {
    let ty = dbc.attribute_definitions.iter().find_map(|d| match d {
        can_dbc::AttributeDefinition::Message(n, ty) if n == "VFrameFormat" => Some(ty),
        _ => None,
    })?;
    let choices: Vec<String> = match ty {
        can_dbc::AttributeValueType::Enum(v) => v.clone(),
        can_dbc::AttributeValueType::Int(..) | can_dbc::AttributeValueType::Hex(..) => {
            VFRAMEFORMAT_CHOICES.iter().map(|s| s.to_string()).collect()
        }
        _ => Vec::new(),
    };
    let pick = |v: &can_dbc::AttributeValue| -> Option<String> {
        match v {
            can_dbc::AttributeValue::String(s) => Some(s.clone()),
            other => attr_u32(other).and_then(|i| choices.get(i as usize).cloned()),
        }
    };
    ix.message_attr(id, "VFrameFormat")
        .and_then(pick)
        .or_else(|| dbc.attribute_default("VFrameFormat").and_then(pick))
}

fn attr_string(v: Option<&can_dbc::AttributeValue>) -> Option<String> {
    match v {
        Some(can_dbc::AttributeValue::String(s)) => Some(s.clone()),
        _ => None,
    }
}

/// A `BO_` record as written in the text: the raw ID (can-dbc truncates IDs that do not fit
/// their format) and the lines of the message and of its signals.
struct RawMessage {
    id_text: String,
    line: u32,
    signal_lines: Vec<u32>,
}

/// Scans the text for `BO_` records with pest (can-dbc's own grammar), in file order.
fn scan_messages(text: &str) -> Vec<RawMessage> {
    use can_dbc_pest::{DbcParser, Parser, Rule};
    let mut out = Vec::new();
    let Ok(pairs) = DbcParser::parse(Rule::file, text) else {
        return out;
    };
    for file in pairs {
        for p in file.into_inner() {
            if p.as_rule() != Rule::message {
                continue;
            }
            let line = line_u32(p.line_col().0);
            let mut id_text = String::new();
            let mut signal_lines = Vec::new();
            for q in p.into_inner() {
                match q.as_rule() {
                    Rule::msg_var => {
                        if let Some(id) = q.into_inner().find(|r| r.as_rule() == Rule::message_id) {
                            id_text = id.as_str().to_string();
                        }
                    }
                    Rule::signal => {
                        // The signal rule starts at its preceding newline(s).
                        let start = q.as_span().start();
                        let lead = text[start..]
                            .bytes()
                            .take_while(|b| b.is_ascii_whitespace())
                            .filter(|&b| b == b'\n')
                            .count();
                        signal_lines.push(line_u32(q.line_col().0 + lead));
                    }
                    _ => {}
                }
            }
            out.push(RawMessage {
                id_text,
                line,
                signal_lines,
            });
        }
    }
    out
}

/// Where a record that pest accepts but can-dbc refuses sits: its line and keyword.
fn locate_record_error(text: &str) -> Option<(u32, String)> {
    use can_dbc_pest::{DbcParser, Parser, Rule};
    let pairs = DbcParser::parse(Rule::file, text).ok()?;
    for file in pairs {
        for p in file.into_inner() {
            let fails = match p.as_rule() {
                Rule::message => can_dbc::Message::try_from(p.clone()).is_err(),
                Rule::comment => can_dbc::Comment::try_from(p.clone()).is_err(),
                Rule::attr_def => can_dbc::AttributeDefinition::try_from(p.clone()).is_err(),
                Rule::ba_def_def => can_dbc::AttributeDefault::try_from(p.clone()).is_err(),
                Rule::value_table => can_dbc::ValueTable::try_from(p.clone()).is_err(),
                Rule::value_table_def => can_dbc::ValueDescription::try_from(p.clone()).is_err(),
                Rule::signal_value_type => {
                    can_dbc::SignalExtendedValueTypeList::try_from(p.clone()).is_err()
                }
                Rule::message_transmitter => {
                    can_dbc::MessageTransmitter::try_from(p.clone()).is_err()
                }
                Rule::sg_mul_val => can_dbc::ExtendedMultiplex::try_from(p.clone()).is_err(),
                _ => false,
            };
            if fails {
                let line = line_u32(p.line_col().0);
                let head: String = p.as_str().trim().chars().take(60).collect();
                let head = head.lines().next().unwrap_or("").to_string();
                return Some((line, head));
            }
        }
    }
    None
}

fn parse_error(origin: &str, text: &str, e: can_dbc::DbcError) -> DbcError {
    match e {
        can_dbc::DbcError::Pest(p) => {
            let line = line_u32(match p.line_col {
                pest::error::LineColLocation::Pos((l, _)) => l,
                pest::error::LineColLocation::Span((l, _), _) => l,
            });
            let detail = p.to_string();
            DbcError::Parse {
                origin: origin.to_string(),
                line: Some(line),
                record: None,
                detail: format!("invalid syntax\n{detail}"),
            }
        }
        other => {
            let (line, record) = match locate_record_error(text) {
                Some((l, r)) => (Some(l), Some(format!("`{r}`"))),
                None => (None, None),
            };
            DbcError::Parse {
                origin: origin.to_string(),
                line,
                record,
                detail: other.to_string(),
            }
        }
    }
}

/// The name of Vector's holder of signals not assigned to any message.
pub const INDEPENDENT_SIGNALS_MESSAGE: &str = "VECTOR__INDEPENDENT_SIG_MSG";

/// Parses DBC text into validated messages. `origin` (a file name) is named in every error.
pub fn parse_dbc(text: &str, origin: &str, options: ParseOptions) -> Result<ParsedDbc, DbcError> {
    let dbc = can_dbc::Dbc::try_from(text).map_err(|e| parse_error(origin, text, e))?;
    let ix = Index::new(&dbc);
    let raws = scan_messages(text);
    let mut report = LoadReport::default();
    let invalid = |line: Option<u32>, what: String, why: String| DbcError::Invalid {
        origin: origin.to_string(),
        line,
        what,
        why,
    };
    if raws.len() != dbc.messages.len() {
        return Err(invalid(
            None,
            "messages".to_string(),
            format!(
                "the record scan found {} BO_ records, the parser {}",
                raws.len(),
                dbc.messages.len()
            ),
        ));
    }
    let mut out: Vec<MessageDef> = Vec::with_capacity(dbc.messages.len());
    let mut used_val: HashSet<(can_dbc::MessageId, &str)> = HashSet::new();
    let mut used_type: HashSet<(can_dbc::MessageId, &str)> = HashSet::new();
    for (m, raw) in dbc.messages.iter().zip(&raws) {
        let line = raw.line;
        // VAL_ and SIG_VALTYPE_ entries of any BO_ record are used, loaded or not.
        for s in &m.signals {
            used_val.insert((m.id, &s.name));
            used_type.insert((m.id, &s.name));
        }
        if m.name == INDEPENDENT_SIGNALS_MESSAGE {
            report.ignored.push(format!(
                "{} (line {line}): Vector's holder of signals not assigned to any message ({} signal{})",
                m.name,
                m.signals.len(),
                if m.signals.len() == 1 { "" } else { "s" }
            ));
            continue;
        }
        let raw_id: u64 = raw.id_text.parse().map_err(|_| {
            invalid(
                Some(line),
                format!("message {}", m.name),
                format!("ID {:?} is not a number", raw.id_text),
            )
        })?;
        let extended = raw_id & 0x8000_0000 != 0;
        let id = raw_id & 0x7FFF_FFFF;
        if (extended && id > 0x1FFF_FFFF) || (!extended && id > 0x7FF) || raw_id > 0xFFFF_FFFF {
            return Err(DbcError::BadId {
                origin: origin.to_string(),
                line,
                message: m.name.clone(),
                id: if raw_id > 0xFFFF_FFFF { raw_id } else { id },
                extended,
            });
        }
        let id = id as u32;
        let name = attr_string(ix.message_attr(m.id, "SystemMessageLongSymbol"))
            .unwrap_or_else(|| m.name.clone());
        let fd_frame_format = frame_format(&dbc, &ix, m.id).is_some_and(|f| f.ends_with("CAN_FD"));
        let skip = |reason: String| SkippedMessage {
            name: name.clone(),
            id,
            extended,
            line,
            reason,
        };
        if m.size > 64 {
            report
                .skipped
                .push(skip(format!("length {} bytes exceeds CAN FD's 64", m.size)));
            continue;
        }
        let dlc = m.size as u8;
        let cycle_time_ms = ix
            .message_attr(m.id, "GenMsgCycleTime")
            .or_else(|| dbc.attribute_default("GenMsgCycleTime"))
            .and_then(attr_u32)
            .filter(|&c| c > 0);
        let mut senders: Vec<String> = m.transmitter.iter().cloned().collect();
        for &s in ix.transmitters.get(&m.id).map(Vec::as_slice).unwrap_or(&[]) {
            if !senders.iter().any(|x| x == s) && s != "Vector__XXX" {
                senders.push(s.to_string());
            }
        }
        let comment = ix
            .message_comments
            .get(&m.id)
            .copied()
            .unwrap_or("")
            .to_string();
        let signals =
            match build_signals(&dbc, &ix, m, &name, dlc, raw, origin, options, &mut report)? {
                Ok(s) => s,
                Err(reason) => {
                    report.skipped.push(skip(reason));
                    continue;
                }
            };
        out.push(MessageDef {
            name,
            id,
            extended,
            dlc,
            fd_frame_format,
            cycle_time_ms,
            senders,
            comment,
            signals,
            line,
        });
    }
    // Duplicates: cantools warns and its lookups find the last one.
    let mut seen_id: HashMap<(u32, bool), usize> = HashMap::new();
    let mut seen_name: HashMap<&str, usize> = HashMap::new();
    for (i, m) in out.iter().enumerate() {
        if let Some(&j) = seen_id.get(&(m.id, m.extended)) {
            report.warnings.push(LoadWarning {
                line: Some(m.line),
                text: format!(
                    "message {} has the same ID 0x{:X} as {} (line {}); lookups by ID find {}",
                    m.name, m.id, out[j].name, out[j].line, m.name
                ),
            });
        }
        if let Some(&j) = seen_name.get(m.name.as_str()) {
            report.warnings.push(LoadWarning {
                line: Some(m.line),
                text: format!(
                    "message name {} is used twice (line {} and line {}); lookups by name find the second",
                    m.name, out[j].line, m.line
                ),
            });
        }
        seen_id.insert((m.id, m.extended), i);
        seen_name.insert(&m.name, i);
    }
    for v in &dbc.value_descriptions {
        if let can_dbc::ValueDescription::Signal {
            message_id, name, ..
        } = v
            && !used_val.contains(&(*message_id, name.as_str()))
        {
            report.warnings.push(LoadWarning {
                line: None,
                text: format!(
                    "VAL_ {} {name}: no such signal (cantools refuses the file)",
                    message_id.raw()
                ),
            });
        }
    }
    for t in &dbc.signal_extended_value_type_list {
        if !used_type.contains(&(t.message_id, t.signal_name.as_str())) {
            report.warnings.push(LoadWarning {
                line: None,
                text: format!(
                    "SIG_VALTYPE_ {} {}: no such signal (cantools refuses the file)",
                    t.message_id.raw(),
                    t.signal_name
                ),
            });
        }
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
        report,
    })
}

/// The signals of one message: `Ok(Ok(signals))`, `Ok(Err(reason))` to skip the message, or
/// `Err` to refuse the file.
#[allow(clippy::too_many_arguments)]
fn build_signals(
    dbc: &can_dbc::Dbc,
    ix: &Index<'_>,
    m: &can_dbc::Message,
    name: &str,
    dlc: u8,
    raw: &RawMessage,
    origin: &str,
    options: ParseOptions,
    report: &mut LoadReport,
) -> Result<Result<Vec<SignalDef>, String>, DbcError> {
    let sig_line = |i: usize| raw.signal_lines.get(i).copied().unwrap_or(raw.line);
    use can_dbc::MultiplexIndicator as MI;
    // cantools: the simple multiplexor is the one signal marked `M` or `mNM`, if exactly one.
    let marked: Vec<&str> = m
        .signals
        .iter()
        .filter(|s| {
            matches!(
                s.multiplexer_indicator,
                MI::Multiplexor | MI::MultiplexorAndMultiplexedSignal(_)
            )
        })
        .map(|s| s.name.as_str())
        .collect();
    let simple_mux = (marked.len() == 1).then(|| marked[0]);
    // SG_MUL_VAL_: (signal, multiplexor, ranges); for a signal named twice the last wins.
    let ext: Vec<&can_dbc::ExtendedMultiplex> = dbc
        .extended_multiplex
        .iter()
        .filter(|e| e.message_id == m.id)
        .collect();
    let mut signals: Vec<SignalDef> = Vec::with_capacity(m.signals.len());
    // Per signal: (multiplexor name, ranges), or None when unmultiplexed.
    let mut mux_names: Vec<Option<(String, Ranges)>> = Vec::new();
    for (i, s) in m.signals.iter().enumerate() {
        let line = sig_line(i);
        let long = attr_string(
            ix.signal_attrs
                .get(&(m.id, s.name.as_str(), "SystemSignalLongSymbol"))
                .copied(),
        )
        .unwrap_or_else(|| s.name.clone());
        let what = format!("signal {name}.{long}");
        if s.size == 0 {
            return Err(DbcError::Invalid {
                origin: origin.to_string(),
                line: Some(line),
                what,
                why: "length 0 bits".to_string(),
            });
        }
        if s.size > 64 {
            return Ok(Err(format!(
                "signal {long} is {} bits wide; raw values are 64 bits at most",
                s.size
            )));
        }
        if !(s.factor.is_finite() && s.offset.is_finite()) {
            return Ok(Err(format!(
                "signal {long}: factor {} / offset {} is not finite",
                s.factor, s.offset
            )));
        }
        if signals.iter().any(|o| o.name == long) {
            return Err(DbcError::Invalid {
                origin: origin.to_string(),
                line: Some(line),
                what,
                why: "duplicate signal name in the message".to_string(),
            });
        }
        let value_type = match ix.value_types.get(&(m.id, s.name.as_str())).copied() {
            Some(can_dbc::SignalExtendedValueType::IEEEfloat32Bit) => ValueType::Float32,
            Some(can_dbc::SignalExtendedValueType::IEEEdouble64bit) => ValueType::Float64,
            _ => ValueType::Integer,
        };
        let want = match value_type {
            ValueType::Float32 => 32,
            ValueType::Float64 => 64,
            ValueType::Integer => s.size,
        };
        if s.size != want {
            return Ok(Err(format!(
                "signal {long} is an IEEE float of {} bits; float32 must be 32 bits, float64 64",
                s.size
            )));
        }
        let values = ix
            .values
            .get(&(m.id, s.name.as_str()))
            .map(|v| v.iter().map(|d| (d.id, d.description.clone())).collect())
            .unwrap_or_default();
        let is_multiplexor = matches!(
            s.multiplexer_indicator,
            MI::Multiplexor | MI::MultiplexorAndMultiplexedSignal(_)
        );
        // (multiplexor name, ranges) or None for an unmultiplexed signal.
        let marker = s.multiplexer_indicator != MI::Plain;
        let ext_of = |mux: &str| -> Vec<(u64, u64)> {
            ext.iter()
                .rev()
                .find(|e| e.signal_name == s.name && e.multiplexor_signal_name == mux)
                .map(|e| {
                    e.mappings
                        .iter()
                        .map(|r| (r.min_value, r.max_value))
                        .collect()
                })
                .unwrap_or_default()
        };
        let cond: Option<(String, Vec<(u64, u64)>)> = if !marker {
            None
        } else if let Some(sm) = simple_mux {
            if s.name == sm {
                None
            } else {
                let mut ranges = ext_of(sm);
                if let MI::MultiplexedSignal(n) = s.multiplexer_indicator {
                    ranges.insert(0, (n, n));
                }
                Some((sm.to_string(), ranges))
            }
        } else {
            let named = ext.iter().rev().find(|e| e.signal_name == s.name);
            named.map(|e| {
                (
                    e.multiplexor_signal_name.clone(),
                    ext_of(&e.multiplexor_signal_name),
                )
            })
        };
        mux_names.push(cond);
        signals.push(SignalDef {
            name: long,
            start_bit: s.start_bit.min(u64::from(u32::MAX)) as u32,
            size: s.size as u32,
            little_endian: s.byte_order == can_dbc::ByteOrder::LittleEndian,
            signed: s.value_type == can_dbc::ValueType::Signed,
            value_type,
            factor: s.factor,
            offset: s.offset,
            min: num(&s.min),
            max: num(&s.max),
            unit: s.unit.clone(),
            receivers: s
                .receivers
                .iter()
                .filter(|r| *r != "Vector__XXX")
                .cloned()
                .collect(),
            values,
            comment: ix
                .signal_comments
                .get(&(m.id, s.name.as_str()))
                .copied()
                .unwrap_or("")
                .to_string(),
            is_multiplexor,
            mux: Mux::Always,
        });
    }
    // Resolve multiplexor names to indices (the DBC short names).
    for (i, cond) in mux_names.into_iter().enumerate() {
        let Some((mux, ranges)) = cond else { continue };
        let target = m.signals.iter().position(|x| x.name == mux);
        let line = sig_line(i);
        signals[i].mux = match target {
            Some(t) if signals[t].is_multiplexor && !ranges.is_empty() => Mux::When {
                multiplexor: t,
                ranges,
            },
            _ => {
                report.warnings.push(LoadWarning {
                    line: Some(line),
                    text: format!(
                        "signal {name}.{} is never decoded: {}",
                        signals[i].name,
                        match target {
                            None => format!("its multiplexor {mux} does not exist"),
                            Some(t) if !signals[t].is_multiplexor =>
                                format!("{mux} is not a multiplexor"),
                            _ => "it names no multiplexor value".to_string(),
                        }
                    ),
                });
                Mux::Never
            }
        };
    }
    if mux_order(&signals).is_none() {
        report.warnings.push(LoadWarning {
            line: Some(raw.line),
            text: format!(
                "message {name}: its multiplexors depend on each other in a cycle; their signals are never decoded"
            ),
        });
        for s in &mut signals {
            if s.is_multiplexor && s.mux != Mux::Always {
                s.mux = Mux::Never;
            }
        }
    }
    // Geometry: every signal within the message's length.
    for (i, s) in signals.iter().enumerate() {
        if s.bytes_needed() > u32::from(dlc) {
            if options.strict {
                return Err(DbcError::SignalOutOfFrame {
                    origin: origin.to_string(),
                    line: sig_line(i),
                    message: name.to_string(),
                    signal: s.name.clone(),
                    start_bit: s.start_bit,
                    size: s.size,
                    little_endian: s.little_endian,
                    dlc,
                });
            }
            return Ok(Err(format!(
                "signal {} (start bit {}, {} bits) does not fit the message's {dlc} bytes",
                s.name, s.start_bit, s.size
            )));
        }
    }
    if let Some((a, b, bit)) = first_overlap(&signals) {
        if options.strict {
            return Err(DbcError::Overlap {
                origin: origin.to_string(),
                line: raw.line,
                message: name.to_string(),
                a: signals[a].name.clone(),
                b: signals[b].name.clone(),
                bit,
            });
        }
        report.warnings.push(LoadWarning {
            line: Some(raw.line),
            text: format!(
                "message {name}: signals {} and {} overlap (bit {bit})",
                signals[a].name, signals[b].name
            ),
        });
    }
    Ok(Ok(signals))
}

/// Inclusive multiplexor value ranges.
type Ranges = Vec<(u64, u64)>;

/// One step of a signal's multiplexor chain: (multiplexor index, its value ranges).
type MuxLink<'a> = (usize, &'a [(u64, u64)]);

/// The multiplexor conditions from `i` up to an unmultiplexed signal.
fn mux_chain(signals: &[SignalDef], i: usize) -> Vec<MuxLink<'_>> {
    let mut chain = Vec::new();
    let mut cur = i;
    while let Mux::When {
        multiplexor,
        ranges,
    } = &signals[cur].mux
    {
        if chain.iter().any(|(m, _)| m == multiplexor) {
            break;
        }
        chain.push((*multiplexor, ranges.as_slice()));
        cur = *multiplexor;
    }
    chain
}

fn ranges_disjoint(a: &[(u64, u64)], b: &[(u64, u64)]) -> bool {
    a.iter()
        .all(|&(alo, ahi)| b.iter().all(|&(blo, bhi)| ahi < blo || bhi < alo))
}

/// The first pair of signals that can be in one frame and share a bit, with a shared bit's
/// DBC number (cantools' strict check; signals selected by disjoint values of a common
/// multiplexor, and never-decoded signals, are exempt).
fn first_overlap(signals: &[SignalDef]) -> Option<(usize, usize, u32)> {
    let masks: Vec<[u64; 8]> = signals
        .iter()
        .map(|s| {
            let mut m = [0u64; 8];
            for (byte, bit) in s.bits() {
                let n = byte * 8 + bit;
                if n < 512 {
                    m[(n / 64) as usize] |= 1 << (n % 64);
                }
            }
            m
        })
        .collect();
    let chains: Vec<Vec<MuxLink<'_>>> = (0..signals.len()).map(|i| mux_chain(signals, i)).collect();
    for a in 0..signals.len() {
        for b in a + 1..signals.len() {
            if signals[a].mux == Mux::Never || signals[b].mux == Mux::Never {
                continue;
            }
            let shared = (0..8).find_map(|w| {
                let x = masks[a][w] & masks[b][w];
                (x != 0).then(|| w as u32 * 64 + x.trailing_zeros())
            });
            let Some(n) = shared else { continue };
            let exclusive = chains[a].iter().any(|(ma, ra)| {
                chains[b]
                    .iter()
                    .any(|(mb, rb)| ma == mb && ranges_disjoint(ra, rb))
            });
            if !exclusive {
                return Some((a, b, n));
            }
        }
    }
    None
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
