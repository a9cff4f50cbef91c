//! Decoded frames as compact JSON: the number printers shared by the generated codecs
//! ([`crate::msg::write_json`]) and the generic decoder ([`crate::generic::Database::write_json`]),
//! and the generic decoder's per-message plans.
//!
//! # Shape
//!
//! One object per frame, keys = DBC signal names in DBC order, only the signals present in the
//! frame (a multiplexed signal only under its multiplexor's value):
//!
//! ```json
//! {"DiagState":2,"DiagState_label":"leak_detected","ResidualNorm":-1.25}
//! ```
//!
//! - integer-valued signals (integer raw value, whole factor and offset) print as JSON
//!   integers, exactly, to 64 bits and beyond;
//! - a power-of-ten factor prints exactly from the raw integer in its shortest decimal form
//!   (`3012` at 0.01 is `30.12`, `1200` is `12`);
//! - other factors and IEEE floats print ryu's shortest round-trip form of
//!   `raw * factor + offset` (f64); a NaN or infinite float prints `null`;
//! - with [`JsonStyle::Labels`], a signal whose raw value has a value-table label gets a string
//!   field `<Signal>_label` right after its number (absent when the raw value has no label), so
//!   Foxglove plots the number and shows the label. A signal literally named `<Signal>_label`
//!   in the same message takes precedence: that label field is not written.
//!
//! Plans are built once per database; writing a frame allocates nothing beyond growing `out`.

use crate::codegen_shared::{MessageDef, Mux, NumFmt, SignalDef, ValueType, in_ranges, mux_order};

/// Whether value-table labels are written beside the numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JsonStyle {
    /// Numbers only (the shape [`crate::msg::write_json`] writes).
    Numbers,
    /// Numbers, and `<Signal>_label` for raw values with a value-table label.
    Labels,
}

#[inline(always)]
pub(crate) fn push_i64(out: &mut Vec<u8>, v: i64) {
    let mut b = itoa::Buffer::new();
    out.extend_from_slice(b.format(v).as_bytes());
}

#[inline(always)]
pub(crate) fn push_u64(out: &mut Vec<u8>, v: u64) {
    let mut b = itoa::Buffer::new();
    out.extend_from_slice(b.format(v).as_bytes());
}

#[inline(always)]
pub(crate) fn push_i128(out: &mut Vec<u8>, v: i128) {
    let mut b = itoa::Buffer::new();
    out.extend_from_slice(b.format(v).as_bytes());
}

/// Appends `n / 10^decimals` exactly, in its shortest form: trailing fractional zeros and a
/// bare point are dropped (3012, 2 -> `30.12`; -5, 2 -> `-0.05`; 1200, 2 -> `12`).
#[inline]
pub(crate) fn push_fixed(out: &mut Vec<u8>, n: i64, decimals: u32) {
    let mut n = n;
    let mut d = decimals;
    while d > 0 && n % 10 == 0 {
        n /= 10;
        d -= 1;
    }
    if d == 0 {
        push_i64(out, n);
        return;
    }
    if n < 0 {
        out.push(b'-');
    }
    let mut b = itoa::Buffer::new();
    let digits = b.format(n.unsigned_abs()).as_bytes();
    let d = d as usize;
    if digits.len() <= d {
        out.extend_from_slice(b"0.");
        for _ in digits.len()..d {
            out.push(b'0');
        }
        out.extend_from_slice(digits);
    } else {
        let (int, frac) = digits.split_at(digits.len() - d);
        out.extend_from_slice(int);
        out.push(b'.');
        out.extend_from_slice(frac);
    }
}

/// Appends an f64 (ryu's shortest round-trip form); non-finite values become `null` so the
/// output stays valid JSON.
#[inline]
pub(crate) fn push_f64(out: &mut Vec<u8>, v: f64) {
    if v.is_finite() {
        let mut b = ryu::Buffer::new();
        out.extend_from_slice(b.format_finite(v).as_bytes());
    } else {
        out.extend_from_slice(b"null");
    }
}

/// Appends the number [`crate::generic::Database::write_json`] prints for raw `bits` of `s`
/// (e.g. a CSV cell): exact decimals for power-of-ten factors, integers as integers.
pub fn write_number(s: &SignalDef, bits: u64, out: &mut Vec<u8>) {
    let raw_i64 = s.sign_extend(bits);
    match s.num_fmt() {
        NumFmt::Digit => out.push(b'0' + bits as u8),
        NumFmt::Raw => {
            if s.signed {
                push_i64(out, raw_i64);
            } else {
                push_u64(out, bits);
            }
        }
        // num_fmt guarantees size <= 62 and |add| < 2^61: no overflow.
        NumFmt::Fixed { add, decimals } => push_fixed(out, raw_i64 + add, decimals),
        NumFmt::IntLinear {
            factor,
            offset,
            wide: false,
        } => push_i64(out, raw_i64 * factor + offset),
        NumFmt::IntLinear {
            factor,
            offset,
            wide: true,
        } => push_i128(
            out,
            s.raw_i128(bits) * i128::from(factor) + i128::from(offset),
        ),
        NumFmt::Float { factor, offset } => {
            let raw = if s.signed {
                raw_i64 as f64
            } else {
                bits as f64
            };
            push_f64(out, raw * factor + offset);
        }
        NumFmt::Float32 { factor, offset } => push_f64(
            out,
            scale_float(f64::from(f32::from_bits(bits as u32)), factor, offset),
        ),
        NumFmt::Float64 { factor, offset } => {
            push_f64(out, scale_float(f64::from_bits(bits), factor, offset))
        }
    }
}

/// Keys are stored zero-padded in the plan's arena and copied with one `PAD`-byte move: a
/// constant-length `copy_from_slice` compiles to a couple of vector moves, a variable-length
/// one to a `memcpy` call, and keys are most of what the writer copies.
const PAD: usize = 32;

/// Signals this narrow get every member pre-rendered (at most 16 rows per table, so the
/// tables stay in cache).
const TABLE_MAX_BITS: u32 = 4;

/// Adjacent narrow signals that together span at most this many contiguous bits of one word
/// share one table (at most 64 rows): one lookup writes all their members (the usual run of
/// flags and small enums).
const RUN_MAX_BITS: u32 = 6;

/// Memory a database may spend on pre-rendered rows; signals beyond it are formatted per frame.
pub(crate) const TABLE_BUDGET_BYTES: usize = 4 << 20;

/// No pre-rendered rows.
const NO_ROWS: u32 = u32::MAX;

/// `.f` for every fraction `f` of `D` decimals (`f < 10^D`, `D <= 3`), trailing zeros
/// trimmed and empty for 0 (`D = 2`: 50 -> `.5`, 5 -> `.05`), as 4 bytes and a length.
const fn fractions<const N: usize>(decimals: usize) -> [([u8; 4], u8); N] {
    let mut t = [([0u8; 4], 0u8); N];
    let mut f = 1;
    while f < N {
        let mut digits = [b'0'; 3];
        let mut x = f;
        let mut i = decimals;
        while i > 0 {
            i -= 1;
            digits[i] = b'0' + (x % 10) as u8;
            x /= 10;
        }
        let mut len = decimals;
        while digits[len - 1] == b'0' {
            len -= 1;
        }
        let mut bytes = [b'.', 0, 0, 0];
        let mut k = 0;
        while k < len {
            bytes[k + 1] = digits[k];
            k += 1;
        }
        t[f] = (bytes, (len + 1) as u8);
        f += 1;
    }
    t
}

static FRACTIONS_1: [([u8; 4], u8); 10] = fractions::<10>(1);
static FRACTIONS_2: [([u8; 4], u8); 100] = fractions::<100>(2);
static FRACTIONS_3: [([u8; 4], u8); 1000] = fractions::<1000>(3);

/// "00" to "99".
const DIGIT_PAIRS: &[u8; 200] = b"0001020304050607080910111213141516171819\
2021222324252627282930313233343536373839\
4041424344454647484950515253545556575859\
6061626364656667686970717273747576777879\
8081828384858687888990919293949596979899";

/// Number of decimal digits of `v`.
#[inline(always)]
fn decimal_len(v: u64) -> usize {
    // Most signal values are small; ilog10 costs more than these comparisons.
    if v < 10 {
        1
    } else if v < 100 {
        2
    } else if v < 1000 {
        3
    } else if v < 10_000 {
        4
    } else {
        v.ilog10() as usize + 1
    }
}

/// Writes the decimal digits of `v` right to left so that they end at `end` (exclusive),
/// two at a time. Hand-written rather than itoa because itoa hands back a `&str` that then
/// costs a variable-length copy per number; this writes in place (the writer's hot path).
#[inline(always)]
fn digits_before(buf: &mut [u8], end: usize, v: u64) {
    let mut v = v;
    let mut e = end;
    while v >= 100 {
        let r = (v % 100) as usize * 2;
        v /= 100;
        e -= 2;
        buf[e..e + 2].copy_from_slice(&DIGIT_PAIRS[r..r + 2]);
    }
    if v >= 10 {
        let r = v as usize * 2;
        e -= 2;
        buf[e..e + 2].copy_from_slice(&DIGIT_PAIRS[r..r + 2]);
    } else {
        buf[e - 1] = b'0' + v as u8;
    }
}

/// Bytes stored for a fixed-size copy: `buf` is at least `PAD` long, `len` of it are meant.
#[derive(Clone)]
struct Padded {
    buf: Box<[u8]>,
    len: usize,
}

impl Padded {
    fn new(bytes: &[u8]) -> Padded {
        let mut buf = bytes.to_vec();
        buf.resize(bytes.len().max(PAD), 0);
        Padded {
            buf: buf.into_boxed_slice(),
            len: bytes.len(),
        }
    }
}

/// Writes into a slice sized by the plan's upper bound (plus slack for the fixed-size
/// copies); every index is bounds-checked, so a wrong bound panics instead of corrupting.
struct Cursor<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl Cursor<'_> {
    /// `len` bytes at `off` of an arena padded so that `off + PAD` is in bounds.
    #[inline(always)]
    fn put_padded(&mut self, arena: &[u8], off: usize, len: usize) {
        self.buf[self.pos..self.pos + PAD].copy_from_slice(&arena[off..off + PAD]);
        if len > PAD {
            self.buf[self.pos + PAD..self.pos + len].copy_from_slice(&arena[off + PAD..off + len]);
        }
        self.pos += len;
    }

    #[inline(always)]
    fn put(&mut self, b: &Padded) {
        self.put_padded(&b.buf, 0, b.len);
    }

    #[inline(always)]
    fn byte(&mut self, c: u8) {
        self.buf[self.pos] = c;
        self.pos += 1;
    }

    #[inline(always)]
    fn slice(&mut self, s: &[u8]) {
        self.buf[self.pos..self.pos + s.len()].copy_from_slice(s);
        self.pos += s.len();
    }

    /// Decimal digits of `v` (itoa's bytes).
    #[inline(always)]
    fn u64(&mut self, v: u64) {
        let n = decimal_len(v);
        digits_before(self.buf, self.pos + n, v);
        self.pos += n;
    }

    #[inline(always)]
    fn i64(&mut self, v: i64) {
        if v < 0 {
            self.byte(b'-');
        }
        self.u64(v.unsigned_abs());
    }

    #[inline]
    fn i128(&mut self, v: i128) {
        let mut b = itoa::Buffer::new();
        self.slice(b.format(v).as_bytes());
    }

    /// `n / 10^decimals` exactly, shortest form: the bytes `push_fixed` writes (tested).
    #[inline(always)]
    fn fixed(&mut self, n: i64, decimals: u32) {
        if n < 0 {
            self.byte(b'-');
        }
        let a = n.unsigned_abs();
        // One, two or three decimals (factors 0.1, 0.01, 0.001: most scaled signals): the
        // integer part, then the trimmed fraction from a table, with constant divisors.
        let (q, frac) = match decimals {
            1 => (a / 10, &FRACTIONS_1[(a % 10) as usize]),
            2 => (a / 100, &FRACTIONS_2[(a % 100) as usize]),
            3 => (a / 1000, &FRACTIONS_3[(a % 1000) as usize]),
            _ => return self.fixed_long(a, decimals),
        };
        self.u64(q);
        self.buf[self.pos..self.pos + 4].copy_from_slice(&frac.0);
        self.pos += usize::from(frac.1);
    }

    /// `fixed` for any number of decimals, on the magnitude (the sign is written).
    #[inline(never)]
    fn fixed_long(&mut self, a: u64, decimals: u32) {
        let mut a = a;
        let mut d = decimals as usize;
        while d > 0 && a.is_multiple_of(10) {
            a /= 10;
            d -= 1;
        }
        if d == 0 {
            self.u64(a);
            return;
        }
        let nd = decimal_len(a);
        let int_len = if nd > d { nd - d } else { 1 };
        let end = self.pos + int_len + 1 + d;
        // Right to left: d fraction digits (leading zeros included), the point, the integer.
        let mut e = end;
        let mut x = a;
        let mut left = d;
        while left >= 2 {
            let r = (x % 100) as usize * 2;
            x /= 100;
            e -= 2;
            self.buf[e..e + 2].copy_from_slice(&DIGIT_PAIRS[r..r + 2]);
            left -= 2;
        }
        if left == 1 {
            e -= 1;
            self.buf[e] = b'0' + (x % 10) as u8;
            x /= 10;
        }
        e -= 1;
        self.buf[e] = b'.';
        digits_before(self.buf, e, x);
        self.pos = end;
    }

    /// ryu's shortest round-trip form, `null` for a non-finite value: `push_f64`'s bytes.
    #[inline]
    fn f64(&mut self, v: f64) {
        if v.is_finite() {
            let mut b = ryu::Buffer::new();
            self.slice(b.format_finite(v).as_bytes());
        } else {
            self.slice(b"null");
        }
    }
}

/// Labels of one signal by raw value, each stored as its whole JSON member
/// `,"<Signal>_label":"<label>"`.
#[derive(Clone)]
enum LabelTable {
    None,
    /// `labels[raw - min]`.
    Dense {
        min: i128,
        labels: Box<[Option<Padded>]>,
    },
    /// Sorted by raw value.
    Sparse(Box<[(i128, Padded)]>),
}

impl LabelTable {
    /// `label_key` is `,"<Signal>_label":`; empty when no label field is written.
    fn new(s: &SignalDef, label_key: &str) -> LabelTable {
        if s.values.is_empty() || label_key.is_empty() {
            return LabelTable::None;
        }
        let member = |l: &str| -> Padded {
            let quoted = serde_json::to_string(l).unwrap_or_else(|_| "\"\"".to_string());
            Padded::new(format!("{label_key}{quoted}").as_bytes())
        };
        // The first entry of a raw value listed twice wins, as in SignalDef::label_of_bits.
        let mut entries: Vec<(i128, &str)> = Vec::new();
        for (v, l) in &s.values {
            if !entries.iter().any(|(k, _)| *k == i128::from(*v)) {
                entries.push((i128::from(*v), l));
            }
        }
        entries.sort_by_key(|e| e.0);
        let min = entries[0].0;
        let span = entries[entries.len() - 1].0 - min + 1;
        if span <= 1024 && span <= 4 * entries.len() as i128 + 16 {
            let mut labels: Vec<Option<Padded>> = (0..span).map(|_| None).collect();
            for (k, l) in &entries {
                labels[(k - min) as usize] = Some(member(l));
            }
            LabelTable::Dense {
                min,
                labels: labels.into_boxed_slice(),
            }
        } else {
            LabelTable::Sparse(entries.iter().map(|(k, l)| (*k, member(l))).collect())
        }
    }

    /// Longest member, for the plan's bound.
    fn max_len(&self) -> usize {
        match self {
            LabelTable::None => 0,
            LabelTable::Dense { labels, .. } => {
                labels.iter().flatten().map(|p| p.len).max().unwrap_or(0)
            }
            LabelTable::Sparse(v) => v.iter().map(|(_, p)| p.len).max().unwrap_or(0),
        }
    }

    #[inline]
    fn get(&self, key: i128) -> Option<&Padded> {
        match self {
            LabelTable::None => None,
            LabelTable::Dense { min, labels } => {
                let i = key.checked_sub(*min)?;
                if i < 0 || i >= labels.len() as i128 {
                    return None;
                }
                labels[i as usize].as_ref()
            }
            LabelTable::Sparse(v) => v.binary_search_by_key(&key, |e| e.0).ok().map(|i| &v[i].1),
        }
    }
}

/// When an op is written.
#[derive(Clone)]
enum Cond {
    Always,
    Never,
    /// The multiplexor in `slot` of the plan's selectors is present with a value in `ranges`.
    When {
        slot: usize,
        ranges: Box<[(u64, u64)]>,
    },
}

/// How an op prints its number (the parameters live in `Op::a` / `Op::b`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
enum Kind {
    Digit,
    RawU,
    RawI,
    /// a = add, decimals.
    Fixed,
    /// a = factor, b = offset (i64).
    IntLinear,
    /// a = factor, b = offset, in i128.
    IntLinearWide,
    /// a, b = factor, offset (f64 bits); the raw integer as f64.
    Float,
    Float32,
    Float64,
}

/// One signal, as the writer's loop needs it: 48 bytes, so a message's ops share few cache
/// lines. Labels, conditions and other rarely used data are in `Cold`.
#[derive(Clone, Copy)]
struct Op {
    mask: u64,
    a: u64,
    b: u64,
    /// Offset of `,"Name":` in the plan's arena (the writer turns the first member's comma
    /// into the opening brace).
    key_off: u32,
    /// Index into the plan's pre-rendered rows, or `NO_ROWS`.
    rows: u32,
    /// Index into the plan's cold data.
    cold: u32,
    key_len: u16,
    kind: Kind,
    /// 0: the little-endian word of bytes 0..8, 1: the big-endian one.
    word: u8,
    /// Shift of the LSB in that word or, when `wide`, in the 128-bit window at `Cold::base`.
    shift: u8,
    /// 64 - size for signed signals narrower than 64 bits, else 0.
    sext: u8,
    decimals: u8,
    wide: bool,
    signed: bool,
    has_labels: bool,
}

/// What the loop rarely needs.
#[derive(Clone)]
struct Cold {
    labels: LabelTable,
    cond: Cond,
    /// First byte of the 16-byte window of a wide op.
    base: usize,
    little_endian: bool,
    /// The label key of a float signal is its raw value truncated (cantools).
    float_label: bool,
    /// Index of the signal in its message.
    signal: usize,
}

/// Every member a narrow signal can produce, `,"Name":value` (in the labels table with its
/// `,"Name_label":"..."`), rendered once by the formatter itself: writing one is a lookup and
/// a fixed-size copy instead of formatting digits and looking up a label.
#[derive(Clone)]
struct Rows {
    /// Row `i` (raw value `i`) at `i * stride`.
    bytes: Box<[u8]>,
    lens: Box<[u8]>,
    /// 32 or 64: every row fits.
    stride: usize,
}

impl Rows {
    #[inline(always)]
    fn put(&self, bits: u64, c: &mut Cursor<'_>) {
        let i = bits as usize;
        match self.stride {
            32 => {
                let off = i * 32;
                c.buf[c.pos..c.pos + 32].copy_from_slice(&self.bytes[off..off + 32]);
            }
            64 => {
                let off = i * 64;
                c.buf[c.pos..c.pos + 64].copy_from_slice(&self.bytes[off..off + 64]);
            }
            _ => {
                let off = i * 128;
                c.buf[c.pos..c.pos + 128].copy_from_slice(&self.bytes[off..off + 128]);
            }
        }
        c.pos += usize::from(self.lens[i]);
    }

    /// Rows from rendered members; `None` when one is longer than 128 bytes.
    fn new(rendered: &[Vec<u8>]) -> Option<Rows> {
        let longest = rendered.iter().map(Vec::len).max().unwrap_or(0);
        let stride = match longest {
            0..=32 => 32,
            33..=64 => 64,
            65..=128 => 128,
            _ => return None,
        };
        let mut bytes = vec![0u8; rendered.len() * stride];
        let mut lens = vec![0u8; rendered.len()];
        for (i, r) in rendered.iter().enumerate() {
            bytes[i * stride..i * stride + r.len()].copy_from_slice(r);
            lens[i] = r.len() as u8;
        }
        Some(Rows {
            bytes: bytes.into_boxed_slice(),
            lens: lens.into_boxed_slice(),
            stride,
        })
    }
}

/// How to write one message's JSON object.
#[derive(Clone)]
pub(crate) struct MessagePlan {
    /// The ops of each style ([0]: numbers, [1]: labels): pre-rendered rows differ by style.
    ops: [Box<[Op]>; 2],
    /// Keys, each followed by enough zeros for a `PAD`-byte copy.
    arena: Box<[u8]>,
    cold: Box<[Cold]>,
    /// Pre-rendered rows of each style, indexed by `Op::rows`.
    rows: [Box<[Rows]>; 2],
    /// Ops of the multiplexors, parent first; their selector values fill the slots.
    muxes: Box<[usize]>,
    /// Upper bounds of the object's length in bytes, without and with labels.
    /// Bytes the writer makes room for in each style: the object's upper bound plus slack
    /// for the fixed-size copies past its end.
    room: [usize; 2],
    /// Every op lies within bytes 0..8.
    narrow: bool,
}

/// Selector slots kept on the stack; messages with more multiplexors use the heap.
const STACK_SLOTS: usize = 16;

impl MessagePlan {
    /// The plan of `m`; pre-rendered rows come out of `budget` (bytes).
    pub(crate) fn new(m: &MessageDef, budget: &mut usize) -> MessagePlan {
        let order = mux_order(&m.signals).unwrap_or_default();
        let slot_of = |i: usize| order.iter().position(|&x| x == i);
        let names: Vec<&str> = m.signals.iter().map(|s| s.name.as_str()).collect();
        let mut ops = Vec::with_capacity(m.signals.len());
        let mut cold = Vec::with_capacity(m.signals.len());
        let mut arena: Vec<u8> = Vec::new();
        // Upper bound of each op's members, without and with labels.
        let mut bounds: Vec<[usize; 2]> = Vec::with_capacity(m.signals.len());
        for (i, s) in m.signals.iter().enumerate() {
            let quoted = |n: &str| serde_json::to_string(n).unwrap_or_else(|_| "\"\"".to_string());
            let key = format!(",{}:", quoted(&s.name));
            let label_name = format!("{}_label", s.name);
            let label_key = if s.values.is_empty() || names.contains(&label_name.as_str()) {
                String::new()
            } else {
                format!(",{}:", quoted(&label_name))
            };
            let fmt = s.num_fmt();
            let number = number_len(s, fmt);
            let labels = LabelTable::new(s, &label_key);
            bounds.push([key.len() + number, key.len() + number + labels.max_len()]);
            let (wide, shift, base) = match s.shift() {
                Some(sh) => (false, sh, 0),
                None => {
                    let (base, sh) = window(s);
                    (true, sh, base)
                }
            };
            let cond = match &s.mux {
                Mux::Always => Cond::Always,
                Mux::Never => Cond::Never,
                Mux::When {
                    multiplexor,
                    ranges,
                } => match slot_of(*multiplexor) {
                    Some(slot) => Cond::When {
                        slot,
                        ranges: ranges.clone().into_boxed_slice(),
                    },
                    None => Cond::Never,
                },
            };
            let (kind, a, b, decimals) = match fmt {
                NumFmt::Digit => (Kind::Digit, 0, 0, 0),
                NumFmt::Raw if s.signed => (Kind::RawI, 0, 0, 0),
                NumFmt::Raw => (Kind::RawU, 0, 0, 0),
                NumFmt::Fixed { add, decimals } => (Kind::Fixed, add as u64, 0, decimals as u8),
                NumFmt::IntLinear {
                    factor,
                    offset,
                    wide,
                } => (
                    if wide {
                        Kind::IntLinearWide
                    } else {
                        Kind::IntLinear
                    },
                    factor as u64,
                    offset as u64,
                    0,
                ),
                NumFmt::Float { factor, offset } => {
                    (Kind::Float, factor.to_bits(), offset.to_bits(), 0)
                }
                NumFmt::Float32 { factor, offset } => {
                    (Kind::Float32, factor.to_bits(), offset.to_bits(), 0)
                }
                NumFmt::Float64 { factor, offset } => {
                    (Kind::Float64, factor.to_bits(), offset.to_bits(), 0)
                }
            };
            let key_off = arena.len() as u32;
            arena.extend_from_slice(key.as_bytes());
            let has_labels = !matches!(labels, LabelTable::None);
            ops.push(Op {
                mask: s.mask(),
                a,
                b,
                key_off,
                rows: NO_ROWS,
                cold: cold.len() as u32,
                key_len: key.len() as u16,
                kind,
                word: u8::from(!s.little_endian),
                shift: shift as u8,
                sext: if s.signed && s.size < 64 {
                    (64 - s.size) as u8
                } else {
                    0
                },
                decimals,
                wide,
                signed: s.signed,
                has_labels,
            });
            cold.push(Cold {
                labels,
                cond,
                base,
                little_endian: s.little_endian,
                float_label: s.value_type != ValueType::Integer,
                signal: i,
            });
        }
        // The last key's PAD-byte copy stays in bounds.
        arena.resize(arena.len() + PAD, 0);
        let mut plan = MessagePlan {
            ops: [Box::new([]), Box::new([])],
            arena: arena.into_boxed_slice(),
            cold: cold.into_boxed_slice(),
            rows: [Box::new([]), Box::new([])],
            muxes: order.into_boxed_slice(),
            room: [0, 0],
            narrow: ops.iter().all(|o| !o.wide),
        };
        if plan.muxes.is_empty() {
            // Without multiplexors the writer does not look at conditions.
            let cold = &plan.cold;
            ops.retain(|o| !matches!(cold[o.cold as usize].cond, Cond::Never));
        }
        for (style, labels) in [false, true].into_iter().enumerate() {
            let (o, r) = plan.tabulate(&ops, labels, budget);
            // "{}" or the closing brace, each op's longest output, and slack for the widest
            // fixed-size copy.
            let bound: usize = 2 + o
                .iter()
                .map(|op| match op.rows {
                    NO_ROWS => bounds[op.cold as usize][style],
                    k => usize::from(r[k as usize].lens.iter().copied().max().unwrap_or(0)),
                })
                .sum::<usize>();
            let slack = r.iter().map(|x| x.stride).max().unwrap_or(0).max(PAD);
            plan.room[style] = bound + slack;
            plan.ops[style] = o;
            plan.rows[style] = r;
        }
        plan
    }

    /// The ops of one style with pre-rendered rows where they fit: runs of adjacent narrow
    /// signals (in messages without multiplexors), single narrow signals, others as they are.
    fn tabulate(&self, ops: &[Op], labels: bool, budget: &mut usize) -> (Box<[Op]>, Box<[Rows]>) {
        let mut out: Vec<Op> = Vec::with_capacity(ops.len());
        let mut rows: Vec<Rows> = Vec::new();
        let merge = self.muxes.is_empty();
        let mut i = 0;
        while i < ops.len() {
            // The longest run from i: narrow, same word, bits contiguous.
            let mut end = i + 1;
            if merge && tabulable(&ops[i]) {
                while end < ops.len() && tabulable(&ops[end]) && contiguous(&ops[i..=end]) {
                    end += 1;
                }
            }
            // A run whose rows do not fit 128 bytes is shortened until they do.
            let mut done = false;
            while end > i && tabulable(&ops[i]) {
                let run = &ops[i..end];
                // At most RUN_MAX_BITS (a run) or TABLE_MAX_BITS (one op): no overflow.
                let bits: u32 = run.iter().map(|o| o.mask.count_ones()).sum();
                let cost = (128usize << bits) + (1 << bits);
                if *budget >= cost
                    && let Some(r) = self.render(run, labels)
                {
                    *budget -= cost;
                    let base = run.iter().map(|o| o.shift).min().unwrap_or(0);
                    out.push(Op {
                        shift: base,
                        mask: (1u64 << bits) - 1,
                        rows: rows.len() as u32,
                        ..run[0]
                    });
                    rows.push(r);
                    done = true;
                    break;
                }
                end -= 1;
            }
            if !done {
                end = i + 1;
                out.push(ops[i]);
            }
            i = end;
        }
        (out.into_boxed_slice(), rows.into_boxed_slice())
    }

    /// Every row of a run: for each value of its combined bits, the members of its ops in
    /// order, as the formatter writes them.
    fn render(&self, run: &[Op], labels: bool) -> Option<Rows> {
        let base = run.iter().map(|o| o.shift).min().unwrap_or(0);
        let bits: u32 = run.iter().map(|o| o.mask.count_ones()).sum();
        let mut scratch = vec![0u8; 4096];
        let mut rendered: Vec<Vec<u8>> = Vec::with_capacity(1 << bits);
        for idx in 0u64..1 << bits {
            let len = {
                let mut c = Cursor {
                    buf: &mut scratch,
                    pos: 0,
                };
                for op in run {
                    let sub = (idx >> (op.shift - base)) & op.mask;
                    if labels {
                        self.format::<true>(op, sub, &mut c);
                    } else {
                        self.format::<false>(op, sub, &mut c);
                    }
                }
                c.pos
            };
            rendered.push(scratch[..len].to_vec());
        }
        Rows::new(&rendered)
    }

    /// Appends the JSON object of `data` (the message's payload; the caller checked its
    /// length). `m` is the message the plan was built from.
    #[inline]
    pub(crate) fn write(&self, m: &MessageDef, data: &[u8], style: JsonStyle, out: &mut Vec<u8>) {
        let mut w8 = [0u8; 8];
        let n = data.len().min(8);
        w8[..n].copy_from_slice(&data[..n]);
        self.write_words(m, data, &w8, style, out);
    }

    /// [`MessagePlan::write`] for a classic frame's 8 data bytes (zero past its DLC).
    #[inline]
    pub(crate) fn write_classic(
        &self,
        m: &MessageDef,
        data: &[u8; 8],
        style: JsonStyle,
        out: &mut Vec<u8>,
    ) {
        self.write_words(m, data, data, style, out);
    }

    #[inline(always)]
    fn write_words(
        &self,
        m: &MessageDef,
        data: &[u8],
        w8: &[u8; 8],
        style: JsonStyle,
        out: &mut Vec<u8>,
    ) {
        let words = [u64::from_le_bytes(*w8), u64::from_be_bytes(*w8)];
        let start = out.len();
        out.resize(
            start + self.room[usize::from(style == JsonStyle::Labels)],
            0,
        );
        let mut c = Cursor {
            buf: &mut out[start..],
            pos: 0,
        };
        match style {
            JsonStyle::Numbers => self.write_members::<false>(m, data, &words, &mut c),
            JsonStyle::Labels => self.write_members::<true>(m, data, &words, &mut c),
        }
        // Every member starts with a comma: the first one becomes the opening brace.
        if c.pos == 0 {
            c.slice(b"{}");
        } else {
            c.buf[0] = b'{';
            c.byte(b'}');
        }
        let end = start + c.pos;
        out.truncate(end);
    }

    #[inline(always)]
    fn write_members<const LABELS: bool>(
        &self,
        m: &MessageDef,
        data: &[u8],
        words: &[u64; 2],
        c: &mut Cursor<'_>,
    ) {
        if self.muxes.is_empty() {
            // No multiplexor: every op is written (never-decoded ones were left out).
            let ops = &self.ops[usize::from(LABELS)];
            if self.narrow {
                for op in ops.iter() {
                    self.write_op::<LABELS>(op, op.bits_narrow(words), c);
                }
            } else {
                for op in ops.iter() {
                    let bits = self.bits(op, data, words);
                    self.write_op::<LABELS>(op, bits, c);
                }
            }
        } else if self.muxes.len() <= STACK_SLOTS {
            let mut sel = [None; STACK_SLOTS];
            self.selectors(m, data, words, &mut sel[..self.muxes.len()]);
            self.write_mux::<LABELS>(data, words, &sel, c);
        } else {
            let mut sel = vec![None; self.muxes.len()];
            self.selectors(m, data, words, &mut sel);
            self.write_mux::<LABELS>(data, words, &sel, c);
        }
    }

    #[inline(always)]
    fn bits(&self, op: &Op, data: &[u8], words: &[u64; 2]) -> u64 {
        if op.wide {
            let cold = &self.cold[op.cold as usize];
            bits_wide(op, cold, data)
        } else {
            op.bits_narrow(words)
        }
    }

    /// The selector value of every multiplexor present in the frame (parent first).
    fn selectors(&self, m: &MessageDef, data: &[u8], words: &[u64; 2], sel: &mut [Option<i128>]) {
        for (slot, &si) in self.muxes.iter().enumerate() {
            // Multiplexed messages keep one op per signal, in signal order, in both styles.
            let op = &self.ops[0][si];
            let cold = &self.cold[op.cold as usize];
            if !cold.active(sel) {
                sel[slot] = None;
                continue;
            }
            let bits = self.bits(op, data, words);
            sel[slot] = m.signals[cold.signal].mux_selector(bits);
        }
    }

    fn write_mux<const LABELS: bool>(
        &self,
        data: &[u8],
        words: &[u64; 2],
        sel: &[Option<i128>],
        c: &mut Cursor<'_>,
    ) {
        for op in self.ops[usize::from(LABELS)].iter() {
            if !self.cold[op.cold as usize].active(sel) {
                continue;
            }
            let bits = self.bits(op, data, words);
            self.write_op::<LABELS>(op, bits, c);
        }
    }

    #[inline(always)]
    fn write_op<const LABELS: bool>(&self, op: &Op, bits: u64, c: &mut Cursor<'_>) {
        if op.rows != NO_ROWS {
            self.rows[usize::from(LABELS)][op.rows as usize].put(bits, c);
            return;
        }
        self.format::<LABELS>(op, bits, c);
    }

    /// Formats the member(s) of `bits`.
    #[inline(always)]
    fn format<const LABELS: bool>(&self, op: &Op, bits: u64, c: &mut Cursor<'_>) {
        c.put_padded(&self.arena, op.key_off as usize, usize::from(op.key_len));
        let (fa, fb) = (f64::from_bits(op.a), f64::from_bits(op.b));
        match op.kind {
            Kind::Digit => c.byte(b'0' + bits as u8),
            Kind::RawU => c.u64(bits),
            Kind::RawI => c.i64(op.raw_i64(bits)),
            // num_fmt guarantees size <= 62 and |add| < 2^61: no overflow.
            Kind::Fixed => c.fixed(op.raw_i64(bits) + op.a as i64, u32::from(op.decimals)),
            Kind::IntLinear => c.i64(op.raw_i64(bits) * op.a as i64 + op.b as i64),
            Kind::IntLinearWide => {
                c.i128(op.raw_i128(bits) * i128::from(op.a as i64) + i128::from(op.b as i64))
            }
            Kind::Float => {
                let raw = if op.signed {
                    op.raw_i64(bits) as f64
                } else {
                    bits as f64
                };
                c.f64(raw * fa + fb);
            }
            Kind::Float32 => c.f64(scale_float(f64::from(f32::from_bits(bits as u32)), fa, fb)),
            Kind::Float64 => c.f64(scale_float(f64::from_bits(bits), fa, fb)),
        }
        if LABELS && op.has_labels {
            let cold = &self.cold[op.cold as usize];
            let key = if cold.float_label {
                let x = if op.kind == Kind::Float32 {
                    f64::from(f32::from_bits(bits as u32))
                } else {
                    f64::from_bits(bits)
                };
                if !x.is_finite() {
                    return;
                }
                x.trunc() as i128
            } else {
                op.raw_i128(bits)
            };
            if let Some(l) = cold.labels.get(key) {
                c.put(l);
            }
        }
    }
}

/// The longest number the writer prints for `s` in `fmt`.
fn number_len(s: &SignalDef, fmt: NumFmt) -> usize {
    let (lo, hi) = s.raw_type_range();
    // Digits of the larger magnitude, plus a sign.
    let int_len = |lo: i128, hi: i128| -> usize {
        let m = lo.unsigned_abs().max(hi.unsigned_abs());
        m.checked_ilog10().map_or(1, |l| l as usize + 1) + 1
    };
    match fmt {
        NumFmt::Digit => 1,
        NumFmt::Raw => int_len(lo, hi),
        // Digits, sign, point, and "0." with leading zeros for small values.
        NumFmt::Fixed { add, decimals } => {
            int_len(lo + i128::from(add), hi + i128::from(add)) + 2 + decimals as usize
        }
        NumFmt::IntLinear { factor, offset, .. } => {
            let (a, b) = (lo * i128::from(factor), hi * i128::from(factor));
            int_len(a.min(b) + i128::from(offset), a.max(b) + i128::from(offset))
        }
        // ryu: at most 24 bytes; "null".
        NumFmt::Float { .. } | NumFmt::Float32 { .. } | NumFmt::Float64 { .. } => 24,
    }
}

/// The 16-byte window of a signal beyond byte 8 (same geometry as `SignalDef::raw_bits`).
fn window(s: &SignalDef) -> (usize, u32) {
    let base = s.start_bit / 8;
    let shift = if s.little_endian {
        s.start_bit - 8 * base
    } else {
        121 + s.start_bit % 8 - s.size
    };
    (base as usize, shift)
}

impl Cold {
    #[inline(always)]
    fn active(&self, sel: &[Option<i128>]) -> bool {
        match &self.cond {
            Cond::Always => true,
            Cond::Never => false,
            Cond::When { slot, ranges } => sel
                .get(*slot)
                .copied()
                .flatten()
                .is_some_and(|v| in_ranges(v, ranges)),
        }
    }
}

/// True when an op can be pre-rendered: within bytes 0..8 and narrow.
fn tabulable(op: &Op) -> bool {
    !op.wide && op.rows == NO_ROWS && op.mask.count_ones() <= TABLE_MAX_BITS
}

/// True when the ops are in one word and their bits, together at most `RUN_MAX_BITS`, form one
/// contiguous range without overlap.
fn contiguous(run: &[Op]) -> bool {
    if run.iter().any(|o| o.word != run[0].word) {
        return false;
    }
    let mut spans: Vec<(u32, u32)> = run
        .iter()
        .map(|o| (u32::from(o.shift), o.mask.count_ones()))
        .collect();
    spans.sort_unstable();
    let total: u32 = spans.iter().map(|s| s.1).sum();
    total <= RUN_MAX_BITS && spans.windows(2).all(|w| w[0].0 + w[0].1 == w[1].0)
}

/// The bits of a signal beyond byte 8, from its 16-byte window.
#[inline]
fn bits_wide(op: &Op, cold: &Cold, data: &[u8]) -> u64 {
    let mut buf = [0u8; 16];
    if cold.base < data.len() {
        let n = (data.len() - cold.base).min(16);
        buf[..n].copy_from_slice(&data[cold.base..cold.base + n]);
    }
    let w = if cold.little_endian {
        u128::from_le_bytes(buf)
    } else {
        u128::from_be_bytes(buf)
    };
    ((w >> op.shift) as u64) & op.mask
}

impl Op {
    #[inline(always)]
    fn bits_narrow(&self, words: &[u64; 2]) -> u64 {
        (words[usize::from(self.word)] >> self.shift) & self.mask
    }

    /// The raw value as a signed integer (sign-extended, or the unsigned bits).
    #[inline(always)]
    fn raw_i64(&self, bits: u64) -> i64 {
        // sext is 0 for unsigned signals: the shifts then do nothing.
        ((bits << self.sext) as i64) >> self.sext
    }

    #[inline(always)]
    fn raw_i128(&self, bits: u64) -> i128 {
        if self.signed {
            i128::from(self.raw_i64(bits))
        } else {
            i128::from(bits)
        }
    }
}

#[inline(always)]
fn scale_float(x: f64, factor: f64, offset: f64) -> f64 {
    if factor == 1.0 && offset == 0.0 {
        x
    } else {
        x * factor + offset
    }
}

/// A JSON Schema (draft 2020-12) of the object [`MessagePlan`] writes for `m` in `style`:
/// one property per signal ("integer" for integer-valued signals, "number" else, or
/// ["number", "null"] for IEEE floats), comment and unit as "description", the DBC range as
/// "minimum"/"maximum" when it gives one; with labels, a string property `<Signal>_label`
/// listing the labels as "enum". Unmultiplexed signals are "required".
pub(crate) fn json_schema(m: &MessageDef, style: JsonStyle) -> String {
    let names: Vec<&str> = m.signals.iter().map(|s| s.name.as_str()).collect();
    let mut props = serde_json::Map::new();
    let mut required: Vec<serde_json::Value> = Vec::new();
    for s in &m.signals {
        let mut p = serde_json::Map::new();
        let integer = s.is_integer_valued();
        let ty: serde_json::Value = match s.value_type {
            ValueType::Integer if integer => "integer".into(),
            ValueType::Integer => "number".into(),
            _ => serde_json::json!(["number", "null"]),
        };
        p.insert("type".into(), ty);
        let mut desc = String::new();
        if !s.comment.is_empty() {
            desc.push_str(s.comment.trim());
        }
        if !s.unit.is_empty() {
            if !desc.is_empty() {
                desc.push(' ');
            }
            desc.push_str(&format!("Unit: {}.", s.unit));
        }
        if !s.values.is_empty() {
            if !desc.is_empty() {
                desc.push(' ');
            }
            let labels: Vec<String> = s.values.iter().map(|(v, l)| format!("{v} = {l}")).collect();
            desc.push_str(&format!("Values: {}.", labels.join(", ")));
        }
        if let Mux::When {
            multiplexor,
            ranges,
        } = &s.mux
        {
            if !desc.is_empty() {
                desc.push(' ');
            }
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
            desc.push_str(&format!(
                "Present when {} is {}.",
                m.signals[*multiplexor].name,
                r.join(", ")
            ));
        }
        if desc.is_empty() {
            desc.push_str(&s.name);
        }
        p.insert("description".into(), desc.into());
        if s.has_range() {
            p.insert("minimum".into(), schema_number(s.min, integer));
            p.insert("maximum".into(), schema_number(s.max, integer));
        }
        if !s.unit.is_empty() {
            p.insert("unit".into(), s.unit.clone().into());
        }
        props.insert(s.name.clone(), serde_json::Value::Object(p));
        let label_name = format!("{}_label", s.name);
        if style == JsonStyle::Labels
            && !s.values.is_empty()
            && !names.contains(&label_name.as_str())
        {
            let mut labels: Vec<serde_json::Value> = Vec::new();
            for (_, l) in &s.values {
                let v = serde_json::Value::from(l.clone());
                if !labels.contains(&v) {
                    labels.push(v);
                }
            }
            props.insert(
                label_name,
                serde_json::json!({
                    "type": "string",
                    "enum": labels,
                    "description": format!("Value-table label of {} (absent when the raw value has none).", s.name),
                }),
            );
        }
        if s.mux == Mux::Always {
            required.push(s.name.clone().into());
        }
    }
    let mut desc = m.comment.trim().to_string();
    if !desc.is_empty() {
        desc.push(' ');
    }
    desc.push_str(&format!(
        "CAN{} ID 0x{:X}{}, {} bytes.",
        if m.is_fd() { " FD" } else { "" },
        m.id,
        if m.extended { " (extended)" } else { "" },
        m.dlc
    ));
    serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": m.name,
        "description": desc,
        "type": "object",
        "properties": serde_json::Value::Object(props),
        "required": required,
        "additionalProperties": false,
    })
    .to_string()
}

fn schema_number(v: f64, integer: bool) -> serde_json::Value {
    if integer && v.abs() < 9.0e15 {
        serde_json::Value::from(v as i64)
    } else {
        serde_json::Number::from_f64(v).map_or(serde_json::Value::Null, serde_json::Value::Number)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn with_cursor(f: impl FnOnce(&mut Cursor<'_>)) -> Vec<u8> {
        let mut buf = vec![0u8; 256];
        let pos = {
            let mut c = Cursor {
                buf: &mut buf,
                pos: 0,
            };
            f(&mut c);
            c.pos
        };
        buf.truncate(pos);
        buf
    }

    #[test]
    fn fraction_tables_hold_trimmed_fractions() {
        assert_eq!(FRACTIONS_2[0].1, 0);
        assert_eq!(&FRACTIONS_2[5].0[..usize::from(FRACTIONS_2[5].1)], b".05");
        assert_eq!(&FRACTIONS_2[50].0[..usize::from(FRACTIONS_2[50].1)], b".5");
        assert_eq!(
            &FRACTIONS_3[120].0[..usize::from(FRACTIONS_3[120].1)],
            b".12"
        );
        assert_eq!(&FRACTIONS_1[7].0[..usize::from(FRACTIONS_1[7].1)], b".7");
    }

    #[test]
    fn write_number_prints_what_write_json_prints() {
        let db = crate::generic::Database::parse(
            include_str!("../tests/fixtures/features.dbc"),
            "features.dbc",
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let data: Vec<u8> = (0..64u8)
            .map(|i| i.wrapping_mul(37).wrapping_add(11))
            .collect();
        for m in db.messages() {
            let mut json = Vec::new();
            let d = &data[..usize::from(m.dlc)];
            db.write_json_data(m.id, m.extended, d, &mut json, JsonStyle::Numbers)
                .unwrap_or_else(|e| panic!("{e}"));
            let decoded = db
                .decode_data(m.id, m.extended, d)
                .unwrap_or_else(|e| panic!("{e}"));
            let mut want = vec![b'{'];
            for (k, v) in decoded.values.iter().enumerate() {
                if k > 0 {
                    want.push(b',');
                }
                want.extend_from_slice(
                    serde_json::to_string(v.name())
                        .unwrap_or_default()
                        .as_bytes(),
                );
                want.push(b':');
                write_number(v.signal, v.bits, &mut want);
            }
            want.push(b'}');
            assert_eq!(
                String::from_utf8_lossy(&json),
                String::from_utf8_lossy(&want),
                "{}",
                m.name
            );
        }
    }

    proptest! {
        #[test]
        fn the_cursor_prints_the_bytes_of_the_generated_codes_printers(
            n in any::<i64>(),
            small in -100_000i64..100_000,
            decimals in 0u32..=18,
            u in any::<u64>(),
        ) {
            for v in [n, small] {
                let mut want = Vec::new();
                push_fixed(&mut want, v, decimals);
                prop_assert_eq!(with_cursor(|c| c.fixed(v, decimals)), want, "fixed({}, {})", v, decimals);
                let mut want = Vec::new();
                push_i64(&mut want, v);
                prop_assert_eq!(with_cursor(|c| c.i64(v)), want);
            }
            let mut want = Vec::new();
            push_u64(&mut want, u);
            prop_assert_eq!(with_cursor(|c| c.u64(u)), want);
            let x = f64::from_bits(u);
            let mut want = Vec::new();
            push_f64(&mut want, x);
            prop_assert_eq!(with_cursor(|c| c.f64(x)), want);
        }
    }
}
