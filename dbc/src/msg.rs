//! Typed codecs for every message of `dbc/tank.dbc`, generated at build time by `build.rs`.
//!
//! For each message (e.g. [`PlantLevels`], ID 0x100) there is a `Copy` struct with one field
//! per signal (snake_case of the signal name; an integer type when factor 1 and offset 0,
//! else `f64` in physical units) and `ID`, `EXTENDED`, `NAME`, `DLC`, `CYCLE_TIME_MS`
//! constants, `encode()` and `decode()`. The bit code is straight-line (no run-time signal
//! tables): this is the hot path of the lockstep run.
//!
//! Encoding rounds to the nearest raw value (half away from zero), saturates to the raw range
//! and to the DBC `[min|max]`, and encodes NaN as raw 0 (clamped into that range when 0 is
//! outside it, e.g. for a signal whose minimum is above its offset).
//!
//! Also generated: [`Message`] (any message, `decode` by ID), [`write_json`] (the recorder's
//! fast path), [`MESSAGES`] metadata, [`meta_by_id`]. [`json_schema`] builds the MCAP channel
//! schema from the metadata.

use crate::frame::CanFrame;

/// Why a frame could not be decoded as a tank.dbc message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// No message of tank.dbc has this identifier (with this extended flag).
    #[error("frame 0x{id:X}{}: no such message in tank.dbc", if *extended { " (extended)" } else { "" })]
    UnknownId { id: u32, extended: bool },
    /// The frame's DLC differs from the DBC's.
    #[error("frame 0x{id:X} ({name}): DLC {got}, the DBC says {expected}")]
    WrongDlc {
        name: &'static str,
        id: u32,
        expected: u8,
        got: u8,
    },
    /// A remote-request frame has the message's ID but carries no data.
    #[error("frame 0x{id:X} ({name}): remote request (RTR) frame, carries no signals")]
    Rtr { name: &'static str, id: u32 },
    /// An error frame (CAN_ERR_FLAG); `class` holds the error class bits.
    #[error("error frame (class bits 0x{class:X}), not a data frame")]
    ErrorFrame { class: u32 },
}

/// Static description of one message of tank.dbc.
#[derive(Debug, PartialEq)]
pub struct MessageMeta {
    /// DBC message name.
    pub name: &'static str,
    /// Identifier without flag bits.
    pub id: u32,
    /// True for a 29-bit identifier.
    pub extended: bool,
    /// Data length code.
    pub dlc: u8,
    /// `GenMsgCycleTime` in ms, 0 if none.
    pub cycle_time_ms: u32,
    /// Sending nodes.
    pub senders: &'static [&'static str],
    /// Message comment, empty if none.
    pub comment: &'static str,
    /// Signals in DBC order.
    pub signals: &'static [SignalMeta],
}

/// Static description of one signal of tank.dbc.
#[derive(Debug, PartialEq)]
pub struct SignalMeta {
    /// DBC signal name (also the JSON key written by [`write_json`]).
    pub name: &'static str,
    /// DBC start bit (LSB for Intel, MSB in sawtooth numbering for Motorola).
    pub start_bit: u32,
    /// Width in bits.
    pub size: u32,
    /// Intel (`@1`) byte order.
    pub little_endian: bool,
    /// Two's-complement raw value.
    pub signed: bool,
    /// physical = raw * factor + offset.
    pub factor: f64,
    /// physical = raw * factor + offset.
    pub offset: f64,
    /// Physical minimum (equal to `max` when the DBC gives no range).
    pub min: f64,
    /// Physical maximum.
    pub max: f64,
    /// Unit.
    pub unit: &'static str,
    /// Receiving nodes.
    pub receivers: &'static [&'static str],
    /// Value table (`VAL_`).
    pub values: &'static [(i64, &'static str)],
    /// Signal comment, empty if none.
    pub comment: &'static str,
}

impl SignalMeta {
    /// True when the decoded value is always an integer (JSON "integer").
    pub fn is_integer_valued(&self) -> bool {
        self.factor.fract() == 0.0 && self.offset.fract() == 0.0
    }
}

impl MessageMeta {
    /// The signal with this DBC name.
    pub fn signal(&self, name: &str) -> Option<&'static SignalMeta> {
        self.signals.iter().find(|s| s.name == name)
    }
}

/// The frame checks shared by every generated `decode`/`write_json`.
#[inline(always)]
fn check_frame(
    frame: &CanFrame,
    id: u32,
    extended: bool,
    dlc: u8,
    name: &'static str,
) -> Result<(), DecodeError> {
    if frame.error {
        return Err(DecodeError::ErrorFrame { class: frame.id });
    }
    if frame.id != id || frame.extended != extended {
        return Err(DecodeError::UnknownId {
            id: frame.id,
            extended: frame.extended,
        });
    }
    if frame.rtr {
        return Err(DecodeError::Rtr { name, id });
    }
    if frame.dlc != dlc {
        return Err(DecodeError::WrongDlc {
            name,
            id,
            expected: dlc,
            got: frame.dlc,
        });
    }
    Ok(())
}

#[inline(always)]
fn push_i64(out: &mut Vec<u8>, v: i64) {
    let mut b = itoa::Buffer::new();
    out.extend_from_slice(b.format(v).as_bytes());
}

#[inline(always)]
fn push_u64(out: &mut Vec<u8>, v: u64) {
    let mut b = itoa::Buffer::new();
    out.extend_from_slice(b.format(v).as_bytes());
}

/// Appends `n / 10^decimals` exactly, in its shortest form: trailing fractional zeros and a
/// bare point are dropped (3012, 2 -> `30.12`; -5, 2 -> `-0.05`; 1200, 2 -> `12`).
#[inline]
fn push_fixed(out: &mut Vec<u8>, n: i64, decimals: u32) {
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
#[allow(dead_code)] // used only when a DBC factor is not a power of ten
fn push_f64(out: &mut Vec<u8>, v: f64) {
    if v.is_finite() {
        let mut b = ryu::Buffer::new();
        out.extend_from_slice(b.format_finite(v).as_bytes());
    } else {
        out.extend_from_slice(b"null");
    }
}

/// The generated code (`$OUT_DIR/messages.rs`), re-exported below. Its bit expressions are
/// fully parenthesised on purpose (one template for every shift/mask case).
#[allow(unused_parens)]
mod generated {
    #[allow(unused_imports)] // which helpers are used depends on the DBC
    use super::{
        CanFrame, DecodeError, MessageMeta, SignalMeta, check_frame, push_f64, push_fixed,
        push_i64, push_u64,
    };
    include!(concat!(env!("OUT_DIR"), "/messages.rs"));
}
pub use generated::*;

/// Codecs generated from `src/testdata/moto.dbc` (Motorola, signed integer and extended-ID
/// signals that tank.dbc lacks), to test those generator paths.
#[cfg(test)]
#[allow(unused_parens, dead_code)]
mod moto_generated {
    #[allow(unused_imports)]
    use super::{
        CanFrame, DecodeError, MessageMeta, SignalMeta, check_frame, push_f64, push_fixed,
        push_i64, push_u64,
    };
    include!(concat!(env!("OUT_DIR"), "/test_messages.rs"));
}

/// A JSON Schema (draft 2020-12) of the object [`write_json`] writes for `meta`: one property
/// per signal ("number", or "integer" when factor and offset are whole), its comment and unit
/// as "description", the DBC range as "minimum"/"maximum" (when the DBC gives one), and value
/// tables listed in the description. Used as the MCAP channel schema (encoding `jsonschema`).
pub fn json_schema(meta: &MessageMeta) -> String {
    let mut props = serde_json::Map::new();
    for s in meta.signals {
        let mut p = serde_json::Map::new();
        let ty = if s.is_integer_valued() {
            "integer"
        } else {
            "number"
        };
        p.insert("type".into(), ty.into());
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
        if desc.is_empty() {
            desc.push_str(s.name);
        }
        p.insert("description".into(), desc.into());
        if s.min < s.max {
            p.insert("minimum".into(), schema_number(s.min, ty));
            p.insert("maximum".into(), schema_number(s.max, ty));
        }
        if !s.unit.is_empty() {
            p.insert("unit".into(), s.unit.into());
        }
        props.insert(s.name.into(), serde_json::Value::Object(p));
    }
    let required: Vec<serde_json::Value> = meta.signals.iter().map(|s| s.name.into()).collect();
    let mut desc = meta.comment.trim().to_string();
    if !desc.is_empty() {
        desc.push(' ');
    }
    desc.push_str(&format!("CAN ID 0x{:X}, DLC {}.", meta.id, meta.dlc));
    let schema = serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": meta.name,
        "description": desc,
        "type": "object",
        "properties": serde_json::Value::Object(props),
        "required": required,
        "additionalProperties": false,
    });
    schema.to_string()
}

fn schema_number(v: f64, ty: &str) -> serde_json::Value {
    if ty == "integer" && v.abs() < 9.0e15 {
        serde_json::Value::from(v as i64)
    } else {
        serde_json::Number::from_f64(v).map_or(serde_json::Value::Null, serde_json::Value::Number)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Physical test range of a signal: its DBC range, or the raw range scaled.
    fn phys_range(s: &SignalMeta) -> (f64, f64) {
        if s.min < s.max {
            (s.min, s.max)
        } else {
            let (lo, hi) = if s.signed {
                (
                    -(2f64.powi(s.size as i32 - 1)),
                    2f64.powi(s.size as i32 - 1) - 1.0,
                )
            } else {
                (0.0, 2f64.powi(s.size as i32) - 1.0)
            };
            (lo * s.factor + s.offset, hi * s.factor + s.offset)
        }
    }

    fn pick(s: &SignalMeta, u: f64) -> f64 {
        let (lo, hi) = phys_range(s);
        let x = lo + u * (hi - lo);
        if s.factor == 1.0 && s.offset == 0.0 {
            x.round().clamp(lo, hi)
        } else {
            x.clamp(lo, hi)
        }
    }

    #[test]
    fn generated_constants_match_the_dbc() {
        assert_eq!(PlantLevels::ID, 0x100);
        assert_eq!(PlantLevels::NAME, "PlantLevels");
        assert_eq!(PlantLevels::DLC, 8);
        assert_eq!(PlantLevels::CYCLE_TIME_MS, 100);
        assert_eq!(PlantInflow::DLC, 4);
        assert_eq!(DiagEstimate::CYCLE_TIME_MS, 1000);
        assert_eq!(BenchFaultCmd::CYCLE_TIME_MS, 0);
        assert_eq!(PlantHeartbeat::DLC, 1);
        assert_eq!(MESSAGES.len(), 11);
        for m in MESSAGES {
            assert_eq!(meta_by_id(m.id, m.extended).map(|x| x.name), Some(m.name));
        }
        assert!(meta_by_id(0x100, true).is_none());
        assert!(meta_by_id(0x7FF, false).is_none());
        assert_eq!(PlantLevels::meta().signals[0].name, "H1_cm");
        let v = TruthLeak::meta()
            .signal("TrueFaultKind")
            .map(|s| s.values.len());
        assert_eq!(v, Some(6));
        assert_eq!(
            DiagStatus::meta()
                .signal("ResidualNorm")
                .map(|s| s.comment.contains("eq. 13")),
            Some(true)
        );
    }

    #[test]
    fn field_names_are_snake_case_of_signal_names() {
        // Compiles only if the generated names are the documented ones.
        let e = DiagEstimate {
            leak_area_cm2: 0.1,
            leak_flow_cm3s: 2.0,
            leak_flow_ci95_cm3s: 0.5,
            a_hat: 0.9,
        };
        let t = TruthState {
            true_h1_cm: 1.0,
            true_h2_cm: 2.0,
            true_qi_cm3s: 3.0,
            true_pump_cmd_pct: 4.0,
        };
        let p = PumpCmd {
            pump_cmd_pct: 50.0,
            ctrl_mode: 3,
            interlock: 0,
            sensor_timeout: 0,
            cmd_seq: 9,
        };
        let s = DiagStatus {
            residual_norm: -1.25,
            kalman_lrt_flag: 1,
            ..Default::default()
        };
        assert_eq!(DiagEstimate::decode(&e.encode()), Ok(e));
        assert_eq!(TruthState::decode(&t.encode()), Ok(t));
        assert_eq!(PumpCmd::decode(&p.encode()), Ok(p));
        assert_eq!(DiagStatus::decode(&s.encode()), Ok(s));
        let i = PlantInflow {
            qi_cm3s: 12.34,
            flow_seq: 200,
            flow_status: 1,
        };
        assert_eq!(Message::decode(&i.encode()), Ok(Message::PlantInflow(i)));
        assert_eq!(Message::from(i).name(), "PlantInflow");
        assert_eq!(Message::from(i).id(), 0x101);
        assert_eq!(Message::from(i).encode(), i.encode());
    }

    #[test]
    fn plant_levels_encode_is_little_endian_scaled_by_0_01() {
        let f = PlantLevels {
            h1_cm: 30.12,
            h2_cm: -0.05,
            level_seq: 17,
            level_status: 2,
        }
        .encode();
        // 3012 = 0x0BC4, -5 = 0xFFFB
        assert_eq!(f.data, [0xC4, 0x0B, 0xFB, 0xFF, 17, 2, 0, 0]);
        assert_eq!(
            (f.id, f.dlc, f.extended, f.rtr, f.error),
            (0x100, 8, false, false, false)
        );
        let mut out = Vec::new();
        assert_eq!(write_json(&f, &mut out), Ok("PlantLevels"));
        assert_eq!(
            std::str::from_utf8(&out),
            Ok(r#"{"H1_cm":30.12,"H2_cm":-0.05,"LevelSeq":17,"LevelStatus":2}"#)
        );
    }

    #[test]
    fn encode_saturates_to_min_max_and_raw_range_and_nan_is_raw_0() {
        let f = PlantLevels {
            h1_cm: 1e9,
            h2_cm: -1e9,
            level_seq: 255,
            level_status: 7,
        }
        .encode();
        let d = PlantLevels::decode(&f).unwrap_or_default();
        assert!(
            (d.h1_cm - 327.67).abs() < 1e-9 && (d.h2_cm + 327.68).abs() < 1e-9,
            "{d:?}"
        );
        assert_eq!(d.level_status, 3);
        let p = PumpCmd::decode(
            &PumpCmd {
                pump_cmd_pct: 150.0,
                ctrl_mode: 6,
                ..Default::default()
            }
            .encode(),
        );
        let p = p.unwrap_or_default();
        assert!(
            (p.pump_cmd_pct - 100.0).abs() < 1e-9,
            "PumpCmd_pct max is 100, got {}",
            p.pump_cmd_pct
        );
        assert_eq!(p.ctrl_mode, 4);
        let p = PumpCmd::decode(
            &PumpCmd {
                pump_cmd_pct: -3.0,
                ..Default::default()
            }
            .encode(),
        )
        .unwrap_or_default();
        assert_eq!(p.pump_cmd_pct, 0.0);
        // AHat has offset 0.4: below-range values saturate to 0.4; NaN is raw 0 = 0.4.
        let e = DiagEstimate {
            a_hat: 0.0,
            ..Default::default()
        }
        .encode();
        assert!((DiagEstimate::decode(&e).unwrap_or_default().a_hat - 0.4).abs() < 1e-12);
        let n = PlantLevels {
            h1_cm: f64::NAN,
            h2_cm: f64::INFINITY,
            ..Default::default()
        }
        .encode();
        assert_eq!(&n.data[..4], &[0, 0, 0xFF, 0x7F]);
        let n = DiagEstimate {
            a_hat: f64::NAN,
            ..Default::default()
        }
        .encode();
        assert_eq!(&n.data[6..8], &[0, 0]);
    }

    #[test]
    fn encode_rounds_half_away_from_zero() {
        let f = PlantInflow {
            qi_cm3s: 0.004999,
            ..Default::default()
        }
        .encode();
        assert_eq!(&f.data[..2], &[0, 0]);
        let f = PlantInflow {
            qi_cm3s: 0.0051,
            ..Default::default()
        }
        .encode();
        assert_eq!(&f.data[..2], &[1, 0]);
        let f = PlantInflow {
            qi_cm3s: -0.0051,
            ..Default::default()
        }
        .encode();
        assert_eq!(&f.data[..2], &[0xFF, 0xFF]);
    }

    #[test]
    fn decode_rejects_wrong_dlc_unknown_id_rtr_and_error_frames() {
        let mut f = PlantInflow::default().encode();
        f.dlc = 3;
        let e = PlantInflow::decode(&f).unwrap_err();
        assert_eq!(
            e,
            DecodeError::WrongDlc {
                name: "PlantInflow",
                id: 0x101,
                expected: 4,
                got: 3
            }
        );
        assert_eq!(
            e.to_string(),
            "frame 0x101 (PlantInflow): DLC 3, the DBC says 4"
        );
        assert_eq!(Message::decode(&f), Err(e));
        let mut out = Vec::new();
        assert_eq!(write_json(&f, &mut out), Err(e));
        assert!(out.is_empty());

        let u = CanFrame::new(0x123, &[1, 2]);
        assert_eq!(
            Message::decode(&u),
            Err(DecodeError::UnknownId {
                id: 0x123,
                extended: false
            })
        );
        assert!(
            Message::decode(&u)
                .unwrap_err()
                .to_string()
                .contains("0x123")
        );
        assert_eq!(
            PlantLevels::decode(&u),
            Err(DecodeError::UnknownId {
                id: 0x123,
                extended: false
            })
        );
        let mut x = PlantLevels::default().encode();
        x.extended = true;
        assert_eq!(
            Message::decode(&x),
            Err(DecodeError::UnknownId {
                id: 0x100,
                extended: true
            })
        );
        let mut r = PlantLevels::default().encode();
        r.rtr = true;
        assert_eq!(
            Message::decode(&r),
            Err(DecodeError::Rtr {
                name: "PlantLevels",
                id: 0x100
            })
        );
        let mut ef = PlantLevels::default().encode();
        ef.error = true;
        assert_eq!(
            Message::decode(&ef),
            Err(DecodeError::ErrorFrame { class: 0x100 })
        );
        assert_eq!(
            write_json(&ef, &mut out),
            Err(DecodeError::ErrorFrame { class: 0x100 })
        );
    }

    #[test]
    fn push_fixed_prints_exact_shortest_decimals() {
        let cases: &[(i64, u32, &str)] = &[
            (3012, 2, "30.12"),
            (-5, 2, "-0.05"),
            (1200, 2, "12"),
            (0, 2, "0"),
            (-1200, 2, "-12"),
            (1, 5, "0.00001"),
            (65535, 5, "0.65535"),
            (105535, 5, "1.05535"),
            (-2147483648, 6, "-2147.483648"),
            (10, 1, "1"),
            (15, 1, "1.5"),
            (i64::MIN, 3, "-9223372036854775.808"),
        ];
        for &(n, d, want) in cases {
            let mut out = Vec::new();
            push_fixed(&mut out, n, d);
            assert_eq!(std::str::from_utf8(&out), Ok(want), "push_fixed({n}, {d})");
        }
    }

    #[test]
    fn json_schema_is_valid_json_with_one_property_per_signal() {
        for m in MESSAGES {
            let s = json_schema(m);
            let v: serde_json::Value = serde_json::from_str(&s).unwrap_or_default();
            assert_eq!(v["title"], m.name, "{s}");
            assert_eq!(v["type"], "object");
            assert_eq!(v["$schema"], "https://json-schema.org/draft/2020-12/schema");
            let props = v["properties"].as_object().map(|p| p.len());
            assert_eq!(props, Some(m.signals.len()), "{s}");
            for sig in m.signals {
                let p = &v["properties"][sig.name];
                let want = if sig.is_integer_valued() {
                    "integer"
                } else {
                    "number"
                };
                assert_eq!(p["type"], want, "{}.{}", m.name, sig.name);
                assert!(p["description"].as_str().is_some_and(|d| !d.is_empty()));
                if sig.min < sig.max {
                    assert!(
                        p["minimum"]
                            .as_f64()
                            .is_some_and(|x| (x - sig.min).abs() < 1e-12)
                    );
                    assert!(
                        p["maximum"]
                            .as_f64()
                            .is_some_and(|x| (x - sig.max).abs() < 1e-12)
                    );
                }
            }
        }
        let s = json_schema(PlantLevels::meta());
        assert!(
            s.contains("0 = ok, 1 = overflow, 2 = sensor_fault, 3 = not_available"),
            "{s}"
        );
        assert!(s.contains("Unit: cm."), "{s}");
    }

    #[test]
    fn generated_motorola_codecs_match_cantools_reference_vectors() {
        use moto_generated::{Message as M, Mixed, MotoExt};
        assert_eq!((MotoExt::ID, MotoExt::EXTENDED), (0x400, true));
        let m = MotoExt {
            speed: 123.45,
            temp: -12.3,
            flag: 1,
            nib: 5,
            cross: -1234,
            low: 9,
        };
        assert_eq!(m.encode().data, [48, 57, 17, 93, 0, 59, 46, 9]);
        let m = MotoExt {
            speed: 655.35,
            temp: 164.7,
            flag: 0,
            nib: 7,
            cross: 8191,
            low: 15,
        };
        assert_eq!(m.encode().data, [255, 255, 127, 247, 0, 31, 255, 15]);
        let m = MotoExt {
            speed: 0.01,
            temp: -244.8,
            flag: 1,
            nib: 0,
            cross: -8192,
            low: 0,
        };
        assert_eq!(m.encode().data, [0, 1, 128, 8, 0, 32, 0, 0]);
        let x = Mixed {
            m1: 1000,
            i1: -100.5,
            m2: -1.234,
        };
        assert_eq!(x.encode().data, [15, 160, 53, 3, 251, 46, 0, 0]);
        let x = Mixed {
            m1: 517,
            i1: 0.0,
            m2: -32.768,
        };
        assert_eq!(x.encode().data, [8, 20, 254, 3, 128, 0, 0, 0]);
        // Saturation of a signed integer field to its [min|max].
        let s = MotoExt {
            cross: i16::MAX,
            ..Default::default()
        }
        .encode();
        assert_eq!(MotoExt::decode(&s).map(|m| m.cross), Ok(8191));

        let f = CanFrame::try_new(
            0x400,
            true,
            &[0xde, 0xad, 0xbe, 0xef, 0x01, 0x23, 0x45, 0x67],
        );
        let f = f.unwrap_or(CanFrame::new(0, &[]));
        let d = M::decode(&f);
        let Ok(M::MotoExt(d)) = d else {
            panic!("{d:?}")
        };
        assert!(
            (d.speed - 570.05).abs() < 1e-9 && (d.temp + 144.2).abs() < 1e-9,
            "{d:?}"
        );
        assert_eq!((d.flag, d.nib, d.cross, d.low), (1, 7, -7355, 7));
        let mut out = Vec::new();
        assert_eq!(moto_generated::write_json(&f, &mut out), Ok("MotoExt"));
        assert_eq!(
            std::str::from_utf8(&out),
            Ok(r#"{"Speed":570.05,"Temp":-144.2,"Flag":1,"Nib":7,"Cross":-7355,"Low":7}"#)
        );
        let f = CanFrame::new(300, &[0xde, 0xad, 0xbe, 0xef, 0x01, 0x23]);
        let d = M::decode(&f);
        let Ok(M::Mixed(d)) = d else { panic!("{d:?}") };
        assert_eq!(d.m1, 939);
        assert!(
            (d.i1 + 32.0).abs() < 1e-9 && (d.m2 - 0.291).abs() < 1e-9,
            "{d:?}"
        );
    }

    proptest! {
        #[test]
        fn generated_motorola_codecs_agree_with_the_generic_decoder(
            bytes in prop::array::uniform8(any::<u8>()),
            u in prop::collection::vec(0.0f64..=1.0, 6),
        ) {
            let db = crate::generic::Database::parse(include_str!("testdata/moto.dbc"), "moto.dbc");
            prop_assert!(db.is_ok());
            let Ok(db) = db else { return Ok(()) };
            for (i, m) in moto_generated::MESSAGES.iter().enumerate() {
                let f = CanFrame::try_new(m.id, m.extended, &bytes[..m.dlc as usize]);
                let f = f.unwrap_or(CanFrame::new(0, &[]));
                let generated = moto_generated::test_decode(&f).unwrap_or_default();
                let generic: Vec<f64> =
                    db.decode(&f).map(|d| d.values.iter().map(|v| v.1).collect()).unwrap_or_default();
                prop_assert_eq!(&generated, &generic, "{}", m.name);
                let x: Vec<f64> = m.signals.iter().enumerate().map(|(k, s)| pick(s, u[k])).collect();
                let def = db.message_by_name(m.name);
                prop_assert!(def.is_some());
                let want = def.map(|d| d.encode(&x));
                prop_assert_eq!(moto_generated::test_encode(i, &x), want, "{} {:?}", m.name, x);
                let mut out = Vec::new();
                prop_assert_eq!(moto_generated::write_json(&f, &mut out), Ok(m.name));
                let v: serde_json::Value = serde_json::from_slice(&out).unwrap_or_default();
                for (k, s) in m.signals.iter().enumerate() {
                    let j = v[s.name].as_f64();
                    prop_assert!(j.is_some_and(|j| (j - generated[k]).abs() <= 1e-9), "{}.{}", m.name, s.name);
                }
            }
        }

        #[test]
        fn decode_of_encode_is_within_half_a_factor_over_every_signal_range(
            u in prop::collection::vec(0.0f64..=1.0, 16),
            edge in 0usize..3,
        ) {
            for (i, m) in MESSAGES.iter().enumerate() {
                let x: Vec<f64> = m.signals.iter().enumerate().map(|(k, s)| match edge {
                    1 if k % 2 == 0 => phys_range(s).0,
                    2 if k % 2 == 1 => phys_range(s).1,
                    _ => pick(s, u[k]),
                }).collect();
                let frame = test_encode(i, &x);
                prop_assert!(frame.is_some());
                let frame = frame.unwrap_or(CanFrame::new(0, &[]));
                let y = test_decode(&frame);
                prop_assert!(y.is_ok(), "{}: {:?}", m.name, y);
                let y = y.unwrap_or_default();
                for (k, s) in m.signals.iter().enumerate() {
                    let tol = s.factor.abs() / 2.0 * (1.0 + 1e-9) + 1e-12;
                    prop_assert!((y[k] - x[k]).abs() <= tol, "{}.{}: {} -> {}", m.name, s.name, x[k], y[k]);
                }
            }
        }

        #[test]
        fn write_json_parses_and_equals_decode_for_any_payload(bytes in prop::array::uniform8(any::<u8>())) {
            for m in MESSAGES {
                let frame = CanFrame::try_new(m.id, m.extended, &bytes[..m.dlc as usize]);
                prop_assert!(frame.is_ok());
                let frame = frame.unwrap_or(CanFrame::new(0, &[]));
                let mut out = b"junk-before,".to_vec();
                let name = write_json(&frame, &mut out);
                prop_assert_eq!(name, Ok(m.name));
                let text = std::str::from_utf8(&out[12..]).unwrap_or("");
                let v: Result<serde_json::Value, _> = serde_json::from_str(text);
                prop_assert!(v.is_ok(), "{}: invalid JSON {}", m.name, text);
                let v = v.unwrap_or_default();
                let obj = v.as_object();
                prop_assert!(obj.is_some_and(|o| o.len() == m.signals.len()), "{}", text);
                let y = test_decode(&frame).unwrap_or_default();
                for (k, s) in m.signals.iter().enumerate() {
                    let j = v[s.name].as_f64();
                    prop_assert!(j.is_some_and(|j| (j - y[k]).abs() <= 1e-9), "{}.{}: json {:?} decode {}", m.name, s.name, j, y[k]);
                    if s.is_integer_valued() {
                        prop_assert!(v[s.name].is_i64() || v[s.name].is_u64(), "{}.{} not an integer in {}", m.name, s.name, text);
                    }
                }
            }
        }
    }
}
