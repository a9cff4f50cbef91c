//! The code generator behind [`crate::msg`]: Rust source for typed codecs from a parsed DBC.
//!
//! [`generate`] turns a [`Database`] into one Rust source file: per message a `Copy` struct with
//! straight-line bit code (no run-time signal tables), `encode`/`decode`/`write_json`; per value
//! table an enum; the `Message` enum, `write_json`, `MESSAGES` metadata and `meta_by_id`.
//!
//! The output for `dbc/tank.dbc` is committed as `src/msg_generated.rs` (and for the test DBC
//! `src/testdata/moto.dbc` as `src/testdata/moto_generated.rs`), so it can be read, reviewed and
//! diffed. The test `generated_code_is_up_to_date` regenerates both and compares them byte for
//! byte; `TANKBENCH_REGEN=1 cargo test -p tankbench-dbc generated_code_is_up_to_date` rewrites
//! them. The generated code expects the helpers of `src/msg.rs` in scope (`check_frame`,
//! `push_*`, `UnknownLabel`, the metadata types).
//!
//! ## Value-table enums
//!
//! Every signal with a `VAL_` table and an integer field (factor 1, offset 0) gets an enum: one
//! variant per entry (UpperCamelCase of the label: `possible_leak` -> `PossibleLeak`), with
//! `ALL`, `LABELS`, `from_raw`, `raw`, `label`, `from_label`, `Display` and `FromStr` (the label),
//! `From<Enum>` for the raw type, and serde `Serialize` as the label. Naming:
//! - a signal whose table has the same entries as a named `VAL_TABLE_` uses that table's name,
//!   and every such signal shares the enum (tank.dbc: `StageFlag` for the five stage flags and
//!   the EKF flag, `FaultKind` for `FaultKind` and `TrueFaultKind`, `NodeState`);
//! - otherwise the enum is named after the signal, and signals with the same name and the same
//!   entries share it (tank.dbc: `SensorTimeout` and `Interlock`, each in two messages);
//! - when one name would stand for two different tables, the signal-named ones are qualified by
//!   their message (`PumpCmdStatus`); a name that still clashes is an error.
//!
//! The struct field stays the raw integer, so decoding stays total (a raw value outside the
//! table decodes as itself) and bit-exact; `field_enum()` returns `Option<Enum>`, `None` outside
//! the table. Signals with a value table but a scaled (`f64`) field get no enum.

use std::fmt::Write as _;

use crate::codegen_shared::NumFmt;
use crate::generic::{Database, MessageDef, Mux, SignalDef, ValueType};

/// Why a database cannot be turned into Rust code.
#[derive(Debug, thiserror::Error)]
#[error("{origin}: cannot generate code for {what}: {why}")]
pub struct CodegenError {
    /// The DBC the database came from.
    pub origin: String,
    /// The message, signal or table concerned.
    pub what: String,
    /// What is wrong.
    pub why: String,
}

const RESERVED_TYPE_NAMES: &[&str] = &[
    "Message",
    "MessageMeta",
    "SignalMeta",
    "DecodeError",
    "UnknownLabel",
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

/// Expression extracting the raw value (type `raw_type`) from the payload words; `None` when
/// the signal does not lie within 8 bytes.
fn raw_expr(s: &SignalDef) -> Option<String> {
    let shift = s.shift()?;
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
    Some(if s.signed {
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

/// One doc line for a signal field; `enum_name` is its value-table enum, if it has one.
fn signal_doc(s: &SignalDef, enum_name: Option<&str>) -> String {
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
    if let Some(e) = enum_name {
        let _ = write!(d, " (see [`{e}`])");
    }
    d.push('.');
    d.replace('\n', " ")
}

fn doc_lines(out: &mut String, indent: &str, text: &str) {
    for line in text.lines() {
        let line = line.trim_end();
        if line.is_empty() {
            let _ = writeln!(out, "{indent}///");
        } else {
            let _ = writeln!(out, "{indent}/// {line}");
        }
    }
}

fn err(origin: &str, what: impl Into<String>, why: impl Into<String>) -> CodegenError {
    CodegenError {
        origin: origin.to_string(),
        what: what.into(),
        why: why.into(),
    }
}

/// The Rust source of typed codecs for every message of `db`, and one enum per value table
/// (see the module docs). The result is deterministic: the same database gives the same bytes.
pub fn generate(db: &Database) -> Result<String, CodegenError> {
    let origin = db.origin();
    let messages = db.messages();
    let mut o = String::new();
    let _ = writeln!(
        o,
        "// Generated by tankbench_dbc::codegen from {origin}. Do not edit: regenerate with\n\
         // TANKBENCH_REGEN=1 cargo test -p tankbench-dbc generated_code_is_up_to_date\n"
    );
    let mut type_names: Vec<String> = Vec::new();
    for m in messages {
        if m.is_fd() {
            return Err(err(
                origin,
                format!("message {}", m.name),
                "CAN FD messages are not generated (the typed codecs use the classic CanFrame)",
            ));
        }
        if let Some(s) = m
            .signals
            .iter()
            .find(|s| s.mux != Mux::Always || s.is_multiplexor)
        {
            return Err(err(
                origin,
                format!("signal {}.{}", m.name, s.name),
                "multiplexed messages are not generated (use the generic decoder)",
            ));
        }
        if let Some(s) = m
            .signals
            .iter()
            .find(|s| s.value_type != ValueType::Integer)
        {
            return Err(err(
                origin,
                format!("signal {}.{}", m.name, s.name),
                "IEEE float signals are not generated (use the generic decoder)",
            ));
        }
        let t = type_name(&m.name);
        if !is_ident(&m.name) || RESERVED_TYPE_NAMES.contains(&t.as_str()) || t.is_empty() {
            return Err(err(
                origin,
                format!("message {}", m.name),
                "its name cannot be a Rust type name here",
            ));
        }
        if type_names.contains(&t) {
            return Err(err(
                origin,
                format!("message {}", m.name),
                format!("another message maps to the Rust type name {t}"),
            ));
        }
        type_names.push(t);
    }
    let enums = plan_enums(db, &type_names)?;
    for e in &enums {
        gen_value_enum(&mut o, e);
    }
    for (idx, (m, t)) in messages.iter().zip(&type_names).enumerate() {
        gen_message(&mut o, idx, m, t, origin, &enums)?;
    }
    let dbc_name = origin.rsplit('/').next().unwrap_or(origin);
    gen_enum(&mut o, dbc_name, messages, &type_names);
    gen_meta(&mut o, dbc_name, messages);
    gen_test_support(&mut o, &type_names);
    Ok(o)
}

/// One value-table enum and the signals that use it.
struct EnumPlan {
    name: String,
    /// Raw type of `from_raw`/`raw` (the widest field type of its users).
    raw_type: &'static str,
    /// (variant, raw value, label) in DBC order.
    variants: Vec<(String, i64, String)>,
    /// (message index, signal index) of every user.
    users: Vec<(usize, usize)>,
    /// `VAL_TABLE_` name when the enum is named after one.
    table: Option<String>,
    /// "Message.Signal" of every user, for the docs.
    user_names: Vec<String>,
}

/// Table entries compared regardless of order.
fn table_key(values: &[(i64, String)]) -> Vec<(i64, String)> {
    let mut v = values.to_vec();
    v.sort();
    v
}

/// UpperCamelCase variant name of a label: `possible_leak` -> `PossibleLeak`, `NOT AVAIL` ->
/// `NotAvail`, `3 bar` -> `V3Bar`.
fn variant_name(label: &str) -> String {
    let mut s = String::new();
    for word in label
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
    {
        let all_upper = !word.chars().any(|c| c.is_ascii_lowercase());
        let mut cs = word.chars();
        if let Some(f) = cs.next() {
            s.push(f.to_ascii_uppercase());
            if all_upper {
                s.extend(cs.map(|c| c.to_ascii_lowercase()));
            } else {
                s.extend(cs);
            }
        }
    }
    if s.is_empty() || s.starts_with(|c: char| c.is_ascii_digit()) {
        s.insert(0, 'V');
    }
    if s == "Self" {
        s.push('_');
    }
    s
}

/// The widest of the field types of an enum's users.
fn widest_raw_type(types: &[&'static str]) -> &'static str {
    const UNSIGNED: [&str; 4] = ["u8", "u16", "u32", "u64"];
    const SIGNED: [&str; 4] = ["i8", "i16", "i32", "i64"];
    let rank = |t: &str, set: &[&str; 4]| set.iter().position(|x| *x == t);
    if let Some(r) = types
        .iter()
        .map(|t| rank(t, &UNSIGNED))
        .collect::<Option<Vec<_>>>()
    {
        return UNSIGNED[r.into_iter().max().unwrap_or(0)];
    }
    if let Some(r) = types
        .iter()
        .map(|t| rank(t, &SIGNED))
        .collect::<Option<Vec<_>>>()
    {
        return SIGNED[r.into_iter().max().unwrap_or(0)];
    }
    "i64"
}

/// Names the value-table enums and assigns every signal with a table and an integer field to
/// one (rules in the module docs).
fn plan_enums(db: &Database, type_names: &[String]) -> Result<Vec<EnumPlan>, CodegenError> {
    let origin = db.origin();
    // (message index, signal index, candidate name, from a VAL_TABLE_, key)
    struct Cand {
        mi: usize,
        si: usize,
        name: String,
        table: Option<String>,
        key: Vec<(i64, String)>,
    }
    let tables: Vec<(String, Vec<(i64, String)>)> = db
        .value_tables()
        .iter()
        .map(|t| (t.name.clone(), table_key(&t.values)))
        .collect();
    let mut cands: Vec<Cand> = Vec::new();
    for (mi, m) in db.messages().iter().enumerate() {
        for (si, s) in m.signals.iter().enumerate() {
            if s.values.is_empty() || field_type(s) == "f64" {
                continue;
            }
            let key = table_key(&s.values);
            let table = tables
                .iter()
                .find(|(_, k)| *k == key)
                .map(|(n, _)| n.clone());
            let name = type_name(table.as_deref().unwrap_or(&s.name));
            cands.push(Cand {
                mi,
                si,
                name,
                table,
                key,
            });
        }
    }
    // A name standing for two different tables: qualify the signal-named ones by message.
    let clashing: Vec<String> = cands
        .iter()
        .filter(|c| cands.iter().any(|d| d.name == c.name && d.key != c.key))
        .map(|c| c.name.clone())
        .collect();
    for c in &mut cands {
        if c.table.is_none() && clashing.contains(&c.name) {
            c.name = format!("{}{}", type_names[c.mi], c.name);
        }
    }
    let mut plans: Vec<EnumPlan> = Vec::new();
    for c in &cands {
        let m = &db.messages()[c.mi];
        let s = &m.signals[c.si];
        let user = format!("{}.{}", m.name, s.name);
        if let Some(p) = plans.iter_mut().find(|p| p.name == c.name) {
            let first = &db.messages()[p.users[0].0].signals[p.users[0].1];
            if table_key(&first.values) != c.key {
                return Err(err(
                    origin,
                    format!("signal {user}"),
                    format!(
                        "its value table would be the enum {}, which another table already names",
                        c.name
                    ),
                ));
            }
            p.users.push((c.mi, c.si));
            p.user_names.push(user);
            continue;
        }
        if type_names.contains(&c.name) || RESERVED_TYPE_NAMES.contains(&c.name.as_str()) {
            return Err(err(
                origin,
                format!("signal {user}"),
                format!(
                    "its value-table enum would be named {}, which is a message or reserved type name",
                    c.name
                ),
            ));
        }
        let (lo, hi) = s.raw_type_range();
        let mut variants: Vec<(String, i64, String)> = Vec::new();
        for (raw, label) in &s.values {
            if i128::from(*raw) < lo || i128::from(*raw) > hi {
                return Err(err(
                    origin,
                    format!("signal {user}"),
                    format!(
                        "value table entry {raw} ({label:?}) is outside the raw range {lo}..={hi}"
                    ),
                ));
            }
            let mut v = variant_name(label);
            if variants.iter().any(|(n, _, _)| *n == v) {
                v = if *raw < 0 {
                    format!("{v}M{}", raw.unsigned_abs())
                } else {
                    format!("{v}{raw}")
                };
            }
            if variants.iter().any(|(n, _, _)| *n == v) {
                return Err(err(
                    origin,
                    format!("signal {user}"),
                    format!("two value table entries map to the variant name {v}"),
                ));
            }
            if variants.iter().any(|(_, r, _)| r == raw) {
                return Err(err(
                    origin,
                    format!("signal {user}"),
                    format!("raw value {raw} appears twice in the value table"),
                ));
            }
            variants.push((v, *raw, label.clone()));
        }
        plans.push(EnumPlan {
            name: c.name.clone(),
            raw_type: "u8",
            variants,
            users: vec![(c.mi, c.si)],
            table: c.table.clone(),
            user_names: vec![user],
        });
    }
    for p in &mut plans {
        let types: Vec<&'static str> = p
            .users
            .iter()
            .map(|&(mi, si)| field_type(&db.messages()[mi].signals[si]))
            .collect();
        p.raw_type = widest_raw_type(&types);
    }
    Ok(plans)
}

fn gen_value_enum(o: &mut String, e: &EnumPlan) {
    let n = &e.name;
    let rt = e.raw_type;
    let mut doc = match &e.table {
        Some(t) => format!("Value table `{t}` (DBC `VAL_TABLE_`)"),
        None => "Value table (DBC `VAL_`)".to_string(),
    };
    let _ = write!(doc, " of {}.", e.user_names.join(", "));
    doc.push_str(
        "\n\n`Display`, `FromStr` and serde `Serialize` use the DBC label; `raw()` is the value on \
         the bus.",
    );
    doc_lines(o, "", &doc);
    let _ = writeln!(
        o,
        "#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]\n#[repr({rt})]\npub enum {n} {{"
    );
    for (v, raw, label) in &e.variants {
        let _ = writeln!(o, "    /// `{label}` (raw {raw}).\n    {v} = {raw},");
    }
    let _ = writeln!(o, "}}\n");
    let k = e.variants.len();
    let all: Vec<String> = e
        .variants
        .iter()
        .map(|(v, _, _)| format!("{n}::{v}"))
        .collect();
    let labels: Vec<String> = e
        .variants
        .iter()
        .map(|(_, _, l)| format!("{l:?}"))
        .collect();
    let _ = writeln!(o, "impl {n} {{");
    let _ = writeln!(
        o,
        "    /// Every value, in DBC order.\n    pub const ALL: [{n}; {k}] = [{}];",
        all.join(", ")
    );
    let _ = writeln!(
        o,
        "    /// Every label, in DBC order.\n    pub const LABELS: [&'static str; {k}] = [{}];\n",
        labels.join(", ")
    );
    let _ = writeln!(
        o,
        "    /// The value with this raw code; `None` for a code outside the table.\n    #[inline]\n    pub const fn from_raw(raw: {rt}) -> Option<{n}> {{\n        match raw {{"
    );
    for (v, raw, _) in &e.variants {
        let _ = writeln!(o, "            {raw} => Some({n}::{v}),");
    }
    let _ = writeln!(o, "            _ => None,\n        }}\n    }}\n");
    let _ = writeln!(
        o,
        "    /// The raw code on the bus.\n    #[inline]\n    pub const fn raw(self) -> {rt} {{\n        self as {rt}\n    }}\n"
    );
    let _ = writeln!(
        o,
        "    /// The DBC label.\n    pub const fn label(self) -> &'static str {{\n        match self {{"
    );
    for (v, _, l) in &e.variants {
        let _ = writeln!(o, "            {n}::{v} => {l:?},");
    }
    let _ = writeln!(o, "        }}\n    }}\n");
    let _ = writeln!(
        o,
        "    /// The value with this DBC label (exact match).\n    pub fn from_label(label: &str) -> Option<{n}> {{\n        match label {{"
    );
    let mut seen: Vec<&str> = Vec::new();
    for (v, _, l) in &e.variants {
        // A label listed twice resolves to its first entry.
        if !seen.contains(&l.as_str()) {
            seen.push(l);
            let _ = writeln!(o, "            {l:?} => Some({n}::{v}),");
        }
    }
    let _ = writeln!(o, "            _ => None,\n        }}\n    }}\n}}\n");
    let _ = writeln!(
        o,
        "impl From<{n}> for {rt} {{\n    fn from(v: {n}) -> {rt} {{\n        v.raw()\n    }}\n}}\n"
    );
    let _ = writeln!(
        o,
        "impl core::fmt::Display for {n} {{\n    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {{\n        f.write_str(self.label())\n    }}\n}}\n"
    );
    let _ = writeln!(
        o,
        "impl core::str::FromStr for {n} {{\n    type Err = UnknownLabel;\n    fn from_str(s: &str) -> Result<{n}, UnknownLabel> {{\n        {n}::from_label(s).ok_or_else(|| UnknownLabel::new({n:?}, s, &{n}::LABELS))\n    }}\n}}\n"
    );
    let _ = writeln!(
        o,
        "impl serde::Serialize for {n} {{\n    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {{\n        s.serialize_str(self.label())\n    }}\n}}\n"
    );
}

fn gen_message(
    o: &mut String,
    idx: usize,
    m: &MessageDef,
    t: &str,
    origin: &str,
    enums: &[EnumPlan],
) -> Result<(), CodegenError> {
    let what = |s: &SignalDef| format!("signal {}.{}", m.name, s.name);
    let mut fields: Vec<String> = Vec::new();
    for s in &m.signals {
        if !is_ident(&s.name) {
            return Err(err(origin, what(s), "its name is not an identifier"));
        }
        let f = snake_case(&s.name);
        if fields.contains(&f) {
            return Err(err(
                origin,
                what(s),
                format!("another signal of {} maps to the field name {f}", m.name),
            ));
        }
        fields.push(f);
    }
    let mut raws: Vec<String> = Vec::new();
    for s in &m.signals {
        raws.push(
            raw_expr(s)
                .ok_or_else(|| err(origin, what(s), "its bit layout does not fit 8 bytes"))?,
        );
    }
    let enum_of =
        |si: usize| -> Option<&EnumPlan> { enums.iter().find(|e| e.users.contains(&(idx, si))) };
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
    for (si, (s, f)) in m.signals.iter().zip(&fields).enumerate() {
        let e = enum_of(si).map(|e| e.name.as_str());
        doc_lines(o, "    ", &signal_doc(s, e));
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
        // raw_expr succeeded above, so the signal has a shift.
        let shift = s.shift().unwrap_or(0);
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
    for ((s, f), r) in m.signals.iter().zip(&fields).zip(&raws) {
        let r = r.clone();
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
        let r = raws[i].clone();
        let ri = if s.signed {
            r.clone()
        } else {
            format!("{r} as i64")
        };
        // One decision for the generated and the generic writer (codegen_shared::num_fmt).
        let line = match s.num_fmt() {
            // 0..=7: one digit.
            NumFmt::Digit => format!("out.push(b'0' + {r} as u8)"),
            NumFmt::Raw => {
                if s.signed {
                    format!("push_i64(out, {r})")
                } else {
                    format!("push_u64(out, {r})")
                }
            }
            NumFmt::Fixed { add, decimals } => {
                let val = if add == 0 {
                    ri
                } else {
                    format!("{ri} + {add}")
                };
                if decimals == 0 {
                    format!("push_i64(out, {val})")
                } else {
                    format!("push_fixed(out, {val}, {decimals})")
                }
            }
            NumFmt::IntLinear {
                factor,
                offset,
                wide: false,
            } => format!("push_i64(out, {ri} * {factor} + {offset})"),
            NumFmt::IntLinear {
                factor,
                offset,
                wide: true,
            } => format!("push_i128(out, ({r} as i128) * {factor} + {offset})"),
            NumFmt::Float { factor, offset } => format!(
                "push_f64(out, {r} as f64 * {} + {})",
                f64_lit(factor),
                f64_lit(offset)
            ),
            NumFmt::Float32 { .. } | NumFmt::Float64 { .. } => {
                return Err(err(origin, what(s), "IEEE float signals are not generated"));
            }
        };
        let _ = writeln!(o, "        {line};");
    }
    if !m.signals.is_empty() {
        let _ = writeln!(o, "        out.push(b'}}');");
    }
    let _ = writeln!(o, "        Ok(())\n    }}\n");

    // Value-table accessors.
    for (si, (s, f)) in m.signals.iter().zip(&fields).enumerate() {
        let Some(e) = enum_of(si) else { continue };
        let ft = field_type(s);
        let arg = if ft == e.raw_type {
            format!("self.{f}")
        } else {
            format!("self.{f} as {}", e.raw_type)
        };
        let _ = writeln!(
            o,
            "    /// `{}` as [`{}`]; `None` for a raw value outside the DBC value table.\n    #[inline]\n    pub fn {f}_enum(&self) -> Option<{}> {{\n        {}::from_raw({arg})\n    }}\n",
            s.name, e.name, e.name, e.name
        );
    }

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

fn gen_enum(o: &mut String, dbc_name: &str, messages: &[MessageDef], types: &[String]) {
    let _ = writeln!(o, "/// Any message of {dbc_name}, decoded.");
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

fn gen_meta(o: &mut String, dbc_name: &str, messages: &[MessageDef]) {
    let _ = writeln!(
        o,
        "/// Every message of {dbc_name} with its signals, in DBC order."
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
        "/// The metadata of the message with this identifier, if {dbc_name} has one.\npub fn meta_by_id(id: u32, extended: bool) -> Option<&'static MessageMeta> {{\n    match (id, extended) {{"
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variant_names_are_upper_camel_case_of_labels() {
        for (label, want) in [
            ("possible_leak", "PossibleLeak"),
            ("ok", "Ok"),
            ("NOT AVAILABLE", "NotAvailable"),
            ("SensorFault", "SensorFault"),
            ("3 bar", "V3Bar"),
            ("", "V"),
            ("self", "Self_"),
            ("on/off", "OnOff"),
        ] {
            assert_eq!(variant_name(label), want, "{label:?}");
        }
    }

    const HEAD: &str = "VERSION \"\"\nNS_ :\nBS_:\nBU_: A\n";

    fn plan(body: &str) -> Result<Vec<(String, Vec<String>)>, CodegenError> {
        let db =
            Database::parse(&format!("{HEAD}{body}"), "t.dbc").unwrap_or_else(|e| panic!("{e}"));
        let types: Vec<String> = db.messages().iter().map(|m| type_name(&m.name)).collect();
        Ok(plan_enums(&db, &types)?
            .into_iter()
            .map(|p| (p.name, p.user_names))
            .collect())
    }

    #[test]
    fn enums_are_shared_by_val_table_name_or_by_signal_name_and_qualified_on_a_clash() {
        let body = "VAL_TABLE_ OnOff 0 \"off\" 1 \"on\" ;\n\
            BO_ 1 Alpha: 2 A\n SG_ Status : 0|2@1+ (1,0) [0|0] \"\" A\n SG_ Pump : 2|1@1+ (1,0) [0|0] \"\" A\n SG_ Mode : 3|2@1+ (1,0) [0|0] \"\" A\n\
            BO_ 2 Beta: 2 A\n SG_ Status : 0|2@1+ (1,0) [0|0] \"\" A\n SG_ Fan : 2|1@1+ (1,0) [0|0] \"\" A\n SG_ Mode : 3|2@1+ (1,0) [0|0] \"\" A\n SG_ Scaled : 8|8@1+ (0.5,0) [0|0] \"\" A\n\
            VAL_ 1 Status 0 \"ok\" 1 \"bad\" ;\nVAL_ 2 Status 0 \"idle\" 1 \"busy\" ;\n\
            VAL_ 1 Pump 1 \"on\" 0 \"off\" ;\nVAL_ 2 Fan 0 \"off\" 1 \"on\" ;\n\
            VAL_ 1 Mode 0 \"a\" 1 \"b\" ;\nVAL_ 2 Mode 0 \"a\" 1 \"b\" ;\nVAL_ 2 Scaled 0 \"zero\" ;\n";
        let p = plan(body).unwrap_or_else(|e| panic!("{e}"));
        let names: Vec<&str> = p.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["AlphaStatus", "OnOff", "Mode", "BetaStatus"]);
        assert_eq!(
            p[1].1,
            ["Alpha.Pump", "Beta.Fan"],
            "same entries in another order"
        );
        assert_eq!(p[2].1, ["Alpha.Mode", "Beta.Mode"]);
        // A scaled signal's table gets no enum.
        assert!(!p.iter().any(|(_, u)| u.iter().any(|x| x == "Beta.Scaled")));
    }

    #[test]
    fn an_enum_name_clashing_with_a_message_type_is_an_error_naming_the_signal() {
        let body = "BO_ 1 Mode: 1 A\n SG_ X : 0|1@1+ (1,0) [0|0] \"\" A\n\
            BO_ 2 Other: 1 A\n SG_ Mode : 0|1@1+ (1,0) [0|0] \"\" A\nVAL_ 2 Mode 0 \"a\" 1 \"b\" ;\n";
        let e = plan(body).map(|_| ()).unwrap_err().to_string();
        assert!(
            e.contains("t.dbc") && e.contains("Other.Mode") && e.contains("Mode"),
            "{e}"
        );
    }

    #[test]
    fn generated_code_names_its_dbc_and_how_to_regenerate() {
        let db = Database::bundled();
        let code = generate(&db).unwrap_or_else(|e| panic!("{e}"));
        assert!(code.starts_with("// Generated by tankbench_dbc::codegen from dbc/tank.dbc."));
        assert!(code.contains(
            "TANKBENCH_REGEN=1 cargo test -p tankbench-dbc generated_code_is_up_to_date"
        ));
        assert!(code.contains("pub enum StageFlag {"));
        assert!(code.contains("pub fn diag_state_enum(&self) -> Option<DiagState>"));
    }
}
