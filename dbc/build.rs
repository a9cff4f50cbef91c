//! Generates `$OUT_DIR/messages.rs` (included by `src/msg.rs`) from `tank.dbc`: one typed
//! struct per message with straight-line bit code (no run-time signal tables), the `Message`
//! enum, `write_json`, `MESSAGES` metadata and `meta_by_id`.
//!
//! The DBC model (parsing, validation, bit geometry, saturation bounds) is shared with the
//! run-time generic decoder through `src/codegen_shared.rs`, so both agree by construction.

#[path = "src/codegen_shared.rs"]
#[allow(dead_code)]
mod codegen_shared;

use codegen_shared::{MessageDef, SignalDef};
use std::fmt::Write as _;

const DBC_FILE: &str = "tank.dbc";
const TEST_DBC_FILE: &str = "src/testdata/moto.dbc";

fn main() {
    println!("cargo:rerun-if-changed={DBC_FILE}");
    println!("cargo:rerun-if-changed={TEST_DBC_FILE}");
    println!("cargo:rerun-if-changed=src/codegen_shared.rs");
    println!("cargo:rerun-if-changed=build.rs");
    if let Err(e) = run() {
        eprintln!("error: tankbench-dbc code generation failed: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), String> {
    let manifest =
        std::env::var("CARGO_MANIFEST_DIR").map_err(|e| format!("CARGO_MANIFEST_DIR: {e}"))?;
    let path = std::path::Path::new(&manifest).join(DBC_FILE);
    let origin = format!("dbc/{DBC_FILE}");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let messages = codegen_shared::parse_dbc(&text, &origin).map_err(|e| e.to_string())?;
    let code = generate(&messages, &origin)?;
    let out_dir = std::env::var("OUT_DIR").map_err(|e| format!("OUT_DIR: {e}"))?;
    let out = std::path::Path::new(&out_dir).join("messages.rs");
    std::fs::write(&out, code).map_err(|e| format!("cannot write {}: {e}", out.display()))?;

    // The generator's Motorola, signed-integer and extended-ID paths, which tank.dbc does not
    // use, are exercised by the unit tests of src/msg.rs on this test DBC (cantools vectors).
    let test_path = std::path::Path::new(&manifest).join(TEST_DBC_FILE);
    let test_origin = format!("dbc/{TEST_DBC_FILE}");
    let test_text = std::fs::read_to_string(&test_path)
        .map_err(|e| format!("cannot read {}: {e}", test_path.display()))?;
    let test_messages =
        codegen_shared::parse_dbc(&test_text, &test_origin).map_err(|e| e.to_string())?;
    let test_code = generate(&test_messages, &test_origin)?;
    let test_out = std::path::Path::new(&out_dir).join("test_messages.rs");
    std::fs::write(&test_out, test_code)
        .map_err(|e| format!("cannot write {}: {e}", test_out.display()))?;
    Ok(())
}

const RESERVED_TYPE_NAMES: &[&str] = &[
    "Message",
    "MessageMeta",
    "SignalMeta",
    "DecodeError",
    "CanFrame",
    "Self",
    "Result",
    "Option",
    "Vec",
];

const RUST_KEYWORDS: &[&str] = &[
    "as", "break", "const", "continue", "crate", "else", "enum", "extern", "false", "fn", "for",
    "if", "impl", "in", "let", "loop", "match", "mod", "move", "mut", "pub", "ref", "return",
    "self", "static", "struct", "super", "trait", "true", "type", "unsafe", "use", "where",
    "while", "async", "await", "dyn", "abstract", "become", "box", "do", "final", "macro",
    "override", "priv", "typeof", "unsized", "virtual", "yield", "try", "gen",
];

/// snake_case of a DBC signal name: `H1_cm` -> `h1_cm`, `AHat` -> `a_hat`,
/// `LeakFlowCi95_cm3s` -> `leak_flow_ci95_cm3s`.
fn snake_case(name: &str) -> String {
    let chars: Vec<char> = name.chars().collect();
    let mut s = String::with_capacity(name.len() + 4);
    for (i, &c) in chars.iter().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            let prev = chars[i - 1];
            let next_lower = chars.get(i + 1).is_some_and(|n| n.is_ascii_lowercase());
            let boundary = prev.is_ascii_lowercase()
                || prev.is_ascii_digit()
                || (prev.is_ascii_uppercase() && next_lower);
            if boundary && !s.ends_with('_') {
                s.push('_');
            }
        }
        s.push(c.to_ascii_lowercase());
    }
    if RUST_KEYWORDS.contains(&s.as_str()) {
        s.push('_');
    }
    if s.starts_with(|c: char| c.is_ascii_digit()) {
        s.insert(0, '_');
    }
    s
}

/// UpperCamelCase type name of a DBC message name (`PlantLevels` stays, `plant_levels` ->
/// `PlantLevels`).
fn type_name(name: &str) -> String {
    let mut s = String::new();
    for part in name.split('_').filter(|p| !p.is_empty()) {
        let mut cs = part.chars();
        if let Some(f) = cs.next() {
            s.push(f.to_ascii_uppercase());
            s.extend(cs);
        }
    }
    if s.starts_with(|c: char| c.is_ascii_digit()) {
        s.insert(0, 'M');
    }
    s
}

fn is_ident(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// A Rust f64 literal that round-trips exactly.
fn f64_lit(v: f64) -> String {
    let s = format!("{v:?}");
    if s.contains(['.', 'e', 'E']) || s.contains("inf") || s.contains("NaN") {
        s
    } else {
        format!("{s}.0")
    }
}

/// The field type of a signal: an integer type when factor 1 and offset 0, else f64.
fn field_type(s: &SignalDef) -> &'static str {
    if !s.is_integer() {
        return "f64";
    }
    match (s.signed, s.size) {
        (false, 0..=8) => "u8",
        (false, 9..=16) => "u16",
        (false, 17..=32) => "u32",
        (false, _) => "u64",
        (true, 0..=8) => "i8",
        (true, 9..=16) => "i16",
        (true, 17..=32) => "i32",
        (true, _) => "i64",
    }
}

fn raw_type(s: &SignalDef) -> &'static str {
    if s.signed { "i64" } else { "u64" }
}

fn word_name(s: &SignalDef) -> &'static str {
    if s.little_endian { "le" } else { "be" }
}

/// Expression extracting the raw value (type `raw_type`) from the payload words.
fn raw_expr(s: &SignalDef) -> Result<String, String> {
    let shift = s
        .shift()
        .ok_or_else(|| format!("signal {}: bit layout does not fit 8 bytes", s.name))?;
    let w = word_name(s);
    let shifted = if shift == 0 {
        w.to_string()
    } else {
        format!("({w} >> {shift})")
    };
    let masked = if s.size == 64 {
        shifted
    } else {
        format!("({shifted} & 0x{:X})", s.mask())
    };
    Ok(if s.signed {
        if s.size == 64 {
            format!("({masked} as i64)")
        } else {
            let k = 64 - s.size;
            format!("((({masked} << {k}) as i64) >> {k})")
        }
    } else {
        masked
    })
}

fn power_of_ten_exponent(factor: f64) -> Option<i32> {
    let s = format!("{factor:e}");
    let rest = s.strip_prefix("1e")?;
    rest.parse::<i32>().ok()
}

/// Offset in raw steps when it is (within 1e-6) a whole number of factors.
fn offset_steps(s: &SignalDef) -> Option<i64> {
    let r = s.offset / s.factor;
    let rr = r.round();
    ((r - rr).abs() <= 1e-6 && rr.abs() < (1u64 << 52) as f64).then_some(rr as i64)
}

/// One doc line for a signal field.
fn signal_doc(s: &SignalDef) -> String {
    let mut d = String::new();
    if !s.comment.is_empty() {
        d.push_str(s.comment.trim());
        d.push(' ');
    }
    let _ = write!(d, "DBC `{}`", s.name);
    if !s.unit.is_empty() {
        let _ = write!(d, ", unit {}", s.unit);
    }
    if s.has_range() {
        let _ = write!(d, ", range [{}, {}]", s.min, s.max);
    }
    if !s.is_integer() {
        let _ = write!(d, ", factor {} offset {}", s.factor, s.offset);
    }
    if !s.values.is_empty() {
        d.push_str(", values: ");
        let v: Vec<String> = s.values.iter().map(|(k, l)| format!("{k} = {l}")).collect();
        d.push_str(&v.join(", "));
    }
    d.push('.');
    d.replace('\n', " ")
}

fn doc_lines(out: &mut String, indent: &str, text: &str) {
    for line in text.lines() {
        let _ = writeln!(out, "{indent}/// {}", line.trim_end());
    }
}

fn generate(messages: &[MessageDef], origin: &str) -> Result<String, String> {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "// Generated by dbc/build.rs from {origin}. Do not edit.\n"
    );
    let mut type_names: Vec<String> = Vec::new();
    for m in messages {
        let t = type_name(&m.name);
        if !is_ident(&m.name) || RESERVED_TYPE_NAMES.contains(&t.as_str()) || t.is_empty() {
            return Err(format!(
                "{origin}: message name {:?} cannot be a Rust type name here",
                m.name
            ));
        }
        if type_names.contains(&t) {
            return Err(format!(
                "{origin}: two messages map to the Rust type name {t}"
            ));
        }
        type_names.push(t);
    }

    for (idx, (m, t)) in messages.iter().zip(&type_names).enumerate() {
        gen_message(&mut o, idx, m, t, origin)?;
    }
    gen_enum(&mut o, messages, &type_names);
    gen_meta(&mut o, messages);
    gen_test_support(&mut o, &type_names);
    Ok(o)
}

fn gen_message(
    o: &mut String,
    idx: usize,
    m: &MessageDef,
    t: &str,
    origin: &str,
) -> Result<(), String> {
    let mut fields: Vec<String> = Vec::new();
    for s in &m.signals {
        if !is_ident(&s.name) {
            return Err(format!(
                "{origin}: signal {}.{} is not an identifier",
                m.name, s.name
            ));
        }
        let f = snake_case(&s.name);
        if fields.contains(&f) {
            return Err(format!(
                "{origin}: two signals of {} map to the field name {f}",
                m.name
            ));
        }
        fields.push(f);
    }
    // Struct.
    let mut head = String::new();
    if !m.comment.is_empty() {
        head.push_str(m.comment.trim());
        head.push_str("\n\n");
    }
    let _ = write!(
        head,
        "DBC message `{}`: ID 0x{:X}{}, DLC {}, sent by {}, cycle {}.",
        m.name,
        m.id,
        if m.extended { " (extended)" } else { "" },
        m.dlc,
        if m.senders.is_empty() {
            "nobody".to_string()
        } else {
            m.senders.join(", ")
        },
        m.cycle_time_ms
            .map_or("none (event)".to_string(), |c| format!("{c} ms"))
    );
    doc_lines(o, "", &head);
    let _ = writeln!(o, "#[derive(Clone, Copy, Debug, PartialEq, Default)]");
    let _ = writeln!(o, "pub struct {t} {{");
    for (s, f) in m.signals.iter().zip(&fields) {
        doc_lines(o, "    ", &signal_doc(s));
        let _ = writeln!(o, "    pub {f}: {},", field_type(s));
    }
    let _ = writeln!(o, "}}\n");

    let uses_le = m.signals.iter().any(|s| s.little_endian);
    let uses_be = m.signals.iter().any(|s| !s.little_endian);

    let _ = writeln!(o, "impl {t} {{");
    let _ = writeln!(
        o,
        "    /// CAN identifier (without flag bits).\n    pub const ID: u32 = 0x{:X};",
        m.id
    );
    let _ = writeln!(
        o,
        "    /// True for a 29-bit identifier.\n    pub const EXTENDED: bool = {};",
        m.extended
    );
    let _ = writeln!(
        o,
        "    /// The DBC message name.\n    pub const NAME: &'static str = {:?};",
        m.name
    );
    let _ = writeln!(
        o,
        "    /// Data length code.\n    pub const DLC: u8 = {};",
        m.dlc
    );
    let _ = writeln!(
        o,
        "    /// `GenMsgCycleTime` in ms, 0 if none (event message).\n    pub const CYCLE_TIME_MS: u32 = {};",
        m.cycle_time_ms.unwrap_or(0)
    );
    let _ = writeln!(
        o,
        "    /// The message's metadata in [`MESSAGES`].\n    pub fn meta() -> &'static MessageMeta {{\n        &MESSAGES[{idx}]\n    }}\n"
    );

    // encode
    let _ = writeln!(
        o,
        "    /// Physical -> frame: rounds to the nearest raw value, saturates to the raw range and\n    /// to the DBC `[min|max]`; NaN encodes as raw 0 (clamped into that range)."
    );
    let _ = writeln!(o, "    #[inline]\n    pub fn encode(&self) -> CanFrame {{");
    if uses_le {
        let _ = writeln!(o, "        let mut le: u64 = 0;");
    }
    if uses_be {
        let _ = writeln!(o, "        let mut be: u64 = 0;");
    }
    for (s, f) in m.signals.iter().zip(&fields) {
        let b = s.raw_bounds();
        let rt = raw_type(s);
        let shift = s
            .shift()
            .ok_or_else(|| format!("signal {}.{}: layout", m.name, s.name))?;
        let w = word_name(s);
        let (lo, hi) = (b.lo, b.hi);
        let raw = if s.is_integer() {
            format!("(self.{f} as {rt}).clamp({lo}, {hi})")
        } else {
            let nan = 0i128.clamp(lo, hi);
            let scaled = if s.offset == 0.0 {
                format!("(v / {})", f64_lit(s.factor))
            } else {
                format!("((v - {}) / {})", f64_lit(s.offset), f64_lit(s.factor))
            };
            format!(
                "{{\n            let v = self.{f};\n            if v.is_nan() {{ {nan} }} else {{ {scaled}.round().clamp({}, {}) as {rt} }}\n        }}",
                f64_lit(lo as f64),
                f64_lit(hi as f64)
            )
        };
        let _ = writeln!(o, "        let raw_{f}: {rt} = {raw};");
        let as_u = if s.signed {
            format!("(raw_{f} as u64)")
        } else {
            format!("raw_{f}")
        };
        let masked = if s.size == 64 {
            as_u
        } else {
            format!("({as_u} & 0x{:X})", s.mask())
        };
        if shift == 0 {
            let _ = writeln!(o, "        {w} |= {masked};");
        } else {
            let _ = writeln!(o, "        {w} |= {masked} << {shift};");
        }
    }
    let data = match (uses_le, uses_be) {
        (true, false) => "le.to_le_bytes()",
        (false, true) => "be.to_be_bytes()",
        (true, true) => "(le | be.swap_bytes()).to_le_bytes()",
        (false, false) => "[0u8; 8]",
    };
    let _ = writeln!(
        o,
        "        CanFrame {{ id: Self::ID, extended: Self::EXTENDED, rtr: false, error: false, dlc: Self::DLC, data: {data} }}\n    }}\n"
    );

    let words = |o: &mut String| {
        if uses_le {
            let _ = writeln!(o, "        let le = u64::from_le_bytes(frame.data);");
        }
        if uses_be {
            let _ = writeln!(o, "        let be = u64::from_be_bytes(frame.data);");
        }
    };

    // decode
    let _ = writeln!(
        o,
        "    /// Frame -> physical. Checks the ID, the extended flag, RTR/error flags and the DLC."
    );
    let _ = writeln!(
        o,
        "    #[inline]\n    pub fn decode(frame: &CanFrame) -> Result<Self, DecodeError> {{"
    );
    let _ = writeln!(
        o,
        "        check_frame(frame, Self::ID, Self::EXTENDED, Self::DLC, Self::NAME)?;"
    );
    words(o);
    let _ = writeln!(o, "        Ok(Self {{");
    for (s, f) in m.signals.iter().zip(&fields) {
        let r = raw_expr(s)?;
        let ft = field_type(s);
        let v = if s.is_integer() {
            if ft == raw_type(s) {
                r
            } else {
                format!("{r} as {ft}")
            }
        } else if s.offset == 0.0 {
            format!("{r} as f64 * {}", f64_lit(s.factor))
        } else {
            format!("{r} as f64 * {} + {}", f64_lit(s.factor), f64_lit(s.offset))
        };
        let _ = writeln!(o, "            {f}: {v},");
    }
    let _ = writeln!(o, "        }})\n    }}\n");

    // write_json
    let _ = writeln!(
        o,
        "    /// Appends the physical values of `frame` as one compact JSON object (keys = DBC signal\n    /// names). Nothing is appended on error."
    );
    let _ = writeln!(
        o,
        "    #[inline]\n    pub fn write_json(frame: &CanFrame, out: &mut Vec<u8>) -> Result<(), DecodeError> {{"
    );
    let _ = writeln!(
        o,
        "        check_frame(frame, Self::ID, Self::EXTENDED, Self::DLC, Self::NAME)?;"
    );
    words(o);
    // Upper bound of the object's length: keys, separators, and at most 24 bytes per value
    // (sign, 20 digits, point, or ryu's 24-byte maximum).
    let max_len: usize = 2 + m
        .signals
        .iter()
        .map(|s| s.name.len() + 4 + 24)
        .sum::<usize>();
    let _ = writeln!(o, "        out.reserve({max_len});");
    if m.signals.is_empty() {
        let _ = writeln!(o, "        out.extend_from_slice(b\"{{}}\");");
    }
    for (i, s) in m.signals.iter().enumerate() {
        let key = format!("{}\\\"{}\\\":", if i == 0 { "{" } else { "," }, s.name);
        let _ = writeln!(o, "        out.extend_from_slice(b\"{key}\");");
        let r = raw_expr(s)?;
        let exp = power_of_ten_exponent(s.factor);
        let steps = offset_steps(s);
        let small = s.size <= 62;
        let line = match (exp, steps) {
            (Some(0), Some(0)) if !s.signed && s.size <= 3 => {
                // 0..=7: one digit.
                format!("out.push(b'0' + {r} as u8)")
            }
            (Some(0), Some(0)) => {
                if s.signed {
                    format!("push_i64(out, {r})")
                } else {
                    format!("push_u64(out, {r})")
                }
            }
            (Some(e), Some(k)) if (-18..=0).contains(&e) && small => {
                let ri = if s.signed {
                    r.clone()
                } else {
                    format!("{r} as i64")
                };
                let val = if k == 0 { ri } else { format!("{ri} + {k}") };
                if e == 0 {
                    format!("push_i64(out, {val})")
                } else {
                    format!("push_fixed(out, {val}, {})", -e)
                }
            }
            (Some(e), Some(k)) if e > 0 && e <= 6 && s.size <= 40 => {
                let ri = if s.signed {
                    r.clone()
                } else {
                    format!("{r} as i64")
                };
                let val = if k == 0 { ri } else { format!("({ri} + {k})") };
                format!("push_i64(out, {val} * {})", 10i64.pow(e as u32))
            }
            _ => {
                format!(
                    "push_f64(out, {r} as f64 * {} + {})",
                    f64_lit(s.factor),
                    f64_lit(s.offset)
                )
            }
        };
        let _ = writeln!(o, "        {line};");
    }
    if !m.signals.is_empty() {
        let _ = writeln!(o, "        out.push(b'}}');");
    }
    let _ = writeln!(o, "        Ok(())\n    }}\n");

    // Test support: physical values as f64 in signal order (integer fields cast).
    let _ = writeln!(
        o,
        "    #[cfg(test)]\n    pub(crate) fn from_f64s(v: &[f64]) -> Self {{\n        Self {{"
    );
    for (i, (s, f)) in m.signals.iter().zip(&fields).enumerate() {
        let ft = field_type(s);
        if ft == "f64" {
            let _ = writeln!(o, "            {f}: v[{i}],");
        } else {
            let _ = writeln!(o, "            {f}: v[{i}] as {ft},");
        }
    }
    let _ = writeln!(o, "        }}\n    }}\n");
    let _ = writeln!(
        o,
        "    #[cfg(test)]\n    pub(crate) fn values_f64(&self) -> Vec<f64> {{"
    );
    let items: Vec<String> = m
        .signals
        .iter()
        .zip(&fields)
        .map(|(s, f)| {
            if field_type(s) == "f64" {
                format!("self.{f}")
            } else {
                format!("self.{f} as f64")
            }
        })
        .collect();
    let _ = writeln!(o, "        vec![{}]\n    }}\n}}\n", items.join(", "));

    let _ = writeln!(
        o,
        "impl From<{t}> for Message {{\n    fn from(m: {t}) -> Message {{\n        Message::{t}(m)\n    }}\n}}\n"
    );
    Ok(())
}

fn gen_enum(o: &mut String, messages: &[MessageDef], types: &[String]) {
    let _ = writeln!(o, "/// Any message of tank.dbc, decoded.");
    let _ = writeln!(
        o,
        "#[derive(Clone, Copy, Debug, PartialEq)]\npub enum Message {{"
    );
    for (m, t) in messages.iter().zip(types) {
        let _ = writeln!(o, "    /// `{}` (0x{:X}).\n    {t}({t}),", m.name, m.id);
    }
    let _ = writeln!(o, "}}\n");
    let _ = writeln!(o, "impl Message {{");
    let _ = writeln!(
        o,
        "    /// Decodes any known frame (match on ID); unknown IDs, wrong DLCs, RTR and error frames are errors."
    );
    let _ = writeln!(
        o,
        "    #[inline]\n    pub fn decode(frame: &CanFrame) -> Result<Message, DecodeError> {{"
    );
    let _ = writeln!(
        o,
        "        if frame.error {{\n            return Err(DecodeError::ErrorFrame {{ class: frame.id }});\n        }}"
    );
    let _ = writeln!(o, "        match (frame.id, frame.extended) {{");
    for (m, t) in messages.iter().zip(types) {
        let _ = writeln!(
            o,
            "            (0x{:X}, {}) => {t}::decode(frame).map(Message::{t}),",
            m.id, m.extended
        );
    }
    let _ = writeln!(
        o,
        "            (id, extended) => Err(DecodeError::UnknownId {{ id, extended }}),\n        }}\n    }}\n"
    );
    let _ = writeln!(
        o,
        "    /// The DBC message name.\n    pub fn name(&self) -> &'static str {{\n        match self {{"
    );
    for t in types {
        let _ = writeln!(o, "            Message::{t}(_) => {t}::NAME,");
    }
    let _ = writeln!(o, "        }}\n    }}\n");
    let _ = writeln!(
        o,
        "    /// The CAN identifier.\n    pub fn id(&self) -> u32 {{\n        match self {{"
    );
    for t in types {
        let _ = writeln!(o, "            Message::{t}(_) => {t}::ID,");
    }
    let _ = writeln!(o, "        }}\n    }}\n");
    let _ = writeln!(
        o,
        "    /// Encodes the message into its frame.\n    #[inline]\n    pub fn encode(&self) -> CanFrame {{\n        match self {{"
    );
    for t in types {
        let _ = writeln!(o, "            Message::{t}(m) => m.encode(),");
    }
    let _ = writeln!(o, "        }}\n    }}\n}}\n");

    let _ = writeln!(
        o,
        "/// Appends the decoded physical values of a known frame as one compact JSON object\n/// (`{{\"H1_cm\":30.12,...}}`, keys = DBC signal names) and returns the message name.\n/// Power-of-ten factors are printed exactly from the raw integer (shortest form), others\n/// with ryu. Nothing is appended on error."
    );
    let _ = writeln!(
        o,
        "#[inline]\npub fn write_json(frame: &CanFrame, out: &mut Vec<u8>) -> Result<&'static str, DecodeError> {{"
    );
    let _ = writeln!(
        o,
        "    if frame.error {{\n        return Err(DecodeError::ErrorFrame {{ class: frame.id }});\n    }}"
    );
    let _ = writeln!(o, "    match (frame.id, frame.extended) {{");
    for (m, t) in messages.iter().zip(types) {
        let _ = writeln!(
            o,
            "        (0x{:X}, {}) => {t}::write_json(frame, out).map(|()| {t}::NAME),",
            m.id, m.extended
        );
    }
    let _ = writeln!(
        o,
        "        (id, extended) => Err(DecodeError::UnknownId {{ id, extended }}),\n    }}\n}}\n"
    );
}

fn gen_test_support(o: &mut String, types: &[String]) {
    let _ = writeln!(
        o,
        "/// Test support: encode message `i` of MESSAGES from f64 values in signal order."
    );
    let _ = writeln!(
        o,
        "#[cfg(test)]\npub(crate) fn test_encode(i: usize, v: &[f64]) -> Option<CanFrame> {{\n    match i {{"
    );
    for (i, t) in types.iter().enumerate() {
        let _ = writeln!(o, "        {i} => Some({t}::from_f64s(v).encode()),");
    }
    let _ = writeln!(o, "        _ => None,\n    }}\n}}\n");
    let _ = writeln!(
        o,
        "/// Test support: decode any frame to f64 values in signal order."
    );
    let _ = writeln!(
        o,
        "#[cfg(test)]\npub(crate) fn test_decode(frame: &CanFrame) -> Result<Vec<f64>, DecodeError> {{"
    );
    let _ = writeln!(o, "    Ok(match Message::decode(frame)? {{");
    for t in types {
        let _ = writeln!(o, "        Message::{t}(m) => m.values_f64(),");
    }
    let _ = writeln!(o, "    }})\n}}\n");
}

fn str_list(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|s| format!("{s:?}")).collect();
    format!("&[{}]", items.join(", "))
}

fn gen_meta(o: &mut String, messages: &[MessageDef]) {
    let _ = writeln!(
        o,
        "/// Every message of tank.dbc with its signals, in DBC order."
    );
    let _ = writeln!(o, "pub static MESSAGES: &[MessageMeta] = &[");
    for m in messages {
        let _ = writeln!(o, "    MessageMeta {{");
        let _ = writeln!(o, "        name: {:?},", m.name);
        let _ = writeln!(o, "        id: 0x{:X},", m.id);
        let _ = writeln!(o, "        extended: {},", m.extended);
        let _ = writeln!(o, "        dlc: {},", m.dlc);
        let _ = writeln!(
            o,
            "        cycle_time_ms: {},",
            m.cycle_time_ms.unwrap_or(0)
        );
        let _ = writeln!(o, "        senders: {},", str_list(&m.senders));
        let _ = writeln!(o, "        comment: {:?},", m.comment);
        let _ = writeln!(o, "        signals: &[");
        for s in &m.signals {
            let values: Vec<String> = s
                .values
                .iter()
                .map(|(k, l)| format!("({k}, {l:?})"))
                .collect();
            let _ = writeln!(
                o,
                "            SignalMeta {{ name: {:?}, start_bit: {}, size: {}, little_endian: {}, signed: {}, factor: {}, offset: {}, min: {}, max: {}, unit: {:?}, receivers: {}, values: &[{}], comment: {:?} }},",
                s.name,
                s.start_bit,
                s.size,
                s.little_endian,
                s.signed,
                f64_lit(s.factor),
                f64_lit(s.offset),
                f64_lit(s.min),
                f64_lit(s.max),
                s.unit,
                str_list(&s.receivers),
                values.join(", "),
                s.comment
            );
        }
        let _ = writeln!(o, "        ],\n    }},");
    }
    let _ = writeln!(o, "];\n");
    let _ = writeln!(
        o,
        "/// The metadata of the message with this identifier, if tank.dbc has one.\npub fn meta_by_id(id: u32, extended: bool) -> Option<&'static MessageMeta> {{\n    match (id, extended) {{"
    );
    for (i, m) in messages.iter().enumerate() {
        let _ = writeln!(
            o,
            "        (0x{:X}, {}) => Some(&MESSAGES[{i}]),",
            m.id, m.extended
        );
    }
    let _ = writeln!(o, "        _ => None,\n    }}\n}}");
}
