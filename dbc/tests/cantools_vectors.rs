//! The generic decoder against cantools 45.1.0, value by value, on real public DBC files and
//! on `features.dbc` (multiplexing, extended multiplexing, IEEE floats, 64-bit raw values,
//! integer scaling, CAN FD, value tables, long names, the independent-signals pseudo-message).
//!
//! `tests/fixtures/gen_vectors.py` decoded random payloads (fixed seed) of every message with
//! cantools into `tests/fixtures/vectors/*.json`; this test needs no Python. For every frame
//! it checks the typed decode ([`Database::decode_data`], and [`Database::decode`] for classic
//! messages) and the JSON writer ([`Database::write_json_data`] / [`Database::write_json`]):
//! the same signals present, integers exactly equal (and JSON integers), floats equal to 1e-9
//! relative (or a billionth of the signal's factor near zero, where cantools' `raw * factor +
//! offset` rounding differs from the exact decimal the JSON writer prints), the same labels.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value as Json;
use tankbench_dbc::CanFrame;
use tankbench_dbc::generic::{Database, DbcError, JsonStyle, ParseOptions, Value};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len() / 2)
        .map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).unwrap())
        .collect()
}

/// A cantools value: an exact integer, a float, or a non-finite float written as a string.
#[derive(Debug, Clone, Copy)]
enum Want {
    Int(i128),
    Float(f64),
}

fn want(v: &Json) -> Want {
    match v {
        Json::Number(n) if n.is_i64() => Want::Int(i128::from(n.as_i64().unwrap())),
        Json::Number(n) if n.is_u64() => Want::Int(i128::from(n.as_u64().unwrap())),
        Json::Number(n) => Want::Float(n.as_f64().unwrap()),
        Json::String(s) => Want::Float(match s.as_str() {
            "NaN" => f64::NAN,
            "Infinity" => f64::INFINITY,
            "-Infinity" => f64::NEG_INFINITY,
            other => panic!("bad non-finite marker {other}"),
        }),
        other => panic!("unexpected reference value {other}"),
    }
}

fn float_close(got: f64, want: f64, factor: f64) -> bool {
    if want.is_nan() {
        return got.is_nan();
    }
    if want.is_infinite() {
        return got == want;
    }
    got == want || (got - want).abs() <= 1e-9 * got.abs().max(want.abs()) + 1e-9 * factor.abs()
}

struct Counts {
    frames: usize,
    values: usize,
    labels: usize,
}

fn check_value(ctx: &str, got: Value, want: Want, factor: f64) {
    match (got, want) {
        (Value::Int(g), Want::Int(w)) => assert_eq!(i128::from(g), w, "{ctx}"),
        (Value::UInt(g), Want::Int(w)) => assert_eq!(i128::from(g), w, "{ctx}"),
        (Value::Float(g), Want::Float(w)) => {
            assert!(float_close(g, w, factor), "{ctx}: {g} vs cantools {w}")
        }
        (g, w) => panic!("{ctx}: type differs: ours {g:?}, cantools {w:?}"),
    }
}

fn check_json(ctx: &str, got: Option<&Json>, want: Want, factor: f64) {
    let got = got.unwrap_or_else(|| panic!("{ctx}: missing from the JSON"));
    match want {
        Want::Int(w) => {
            let g = got
                .as_i64()
                .map(i128::from)
                .or_else(|| got.as_u64().map(i128::from))
                .unwrap_or_else(|| panic!("{ctx}: JSON {got} is not an integer"));
            assert_eq!(g, w, "{ctx}");
        }
        Want::Float(w) if !w.is_finite() => assert!(got.is_null(), "{ctx}: {got} for {w}"),
        Want::Float(w) => {
            let g = got.as_f64().unwrap_or_else(|| panic!("{ctx}: JSON {got}"));
            assert!(float_close(g, w, factor), "{ctx}: JSON {g} vs cantools {w}");
        }
    }
}

fn check_file(vectors: &Path, counts: &mut Counts) {
    let doc: Json = serde_json::from_str(&std::fs::read_to_string(vectors).unwrap()).unwrap();
    let dbc = fixtures().join(doc["dbc"].as_str().unwrap());
    let strict = doc["strict"].as_bool().unwrap();
    let db =
        Database::from_file_with(&dbc, ParseOptions { strict }).unwrap_or_else(|e| panic!("{e}"));
    let file = doc["dbc"].as_str().unwrap();
    // cantools loads messages with overlapping signals or signals outside the message with
    // strict=False but cannot decode them ("unpacking failed"). tankbench decodes the first
    // kind (and warns about the overlap) and skips the second (with the reason).
    let skipped = |name: &str| db.report().skipped.iter().any(|s| s.name == name);
    let mut cantools: Vec<&Json> = Vec::new();
    for m in doc["messages"].as_array().unwrap() {
        let name = m["name"].as_str().unwrap();
        if m["undecodable"].as_bool().unwrap() {
            let warned = db.report().warnings.iter().any(|w| {
                w.text.contains(&format!("message {name}:")) && w.text.contains("overlap")
            });
            assert!(
                skipped(name) || warned,
                "{file}: {name}: neither skipped nor an overlap warning: {:?}",
                db.report()
            );
            if skipped(name) {
                continue;
            }
        } else {
            assert!(
                !skipped(name),
                "{file}: {name} skipped: {:?}",
                db.report().skipped
            );
        }
        cantools.push(m);
    }
    let ours: Vec<&str> = db.messages().iter().map(|m| m.name.as_str()).collect();
    let theirs: Vec<&str> = cantools
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(ours, theirs, "{file}: loaded messages");
    for (m, def) in cantools.iter().zip(db.messages()) {
        let ctx = format!("{file}: {}", def.name);
        let id = m["id"].as_u64().unwrap() as u32;
        let extended = m["extended"].as_bool().unwrap();
        let length = m["length"].as_u64().unwrap();
        assert_eq!(
            (def.id, def.extended, u64::from(def.dlc)),
            (id, extended, length),
            "{ctx}"
        );
        assert_eq!(
            def.is_fd(),
            m["is_fd"].as_bool().unwrap() || length > 8,
            "{ctx}: is_fd"
        );
        assert_eq!(
            def.cycle_time_ms.map(u64::from),
            m["cycle_time"].as_u64(),
            "{ctx}: cycle time"
        );
        let senders: Vec<&str> = m["senders"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s.as_str().unwrap())
            .collect();
        assert_eq!(def.senders, senders, "{ctx}: senders");
        let mut names: Vec<&str> = def.signals.iter().map(|s| s.name.as_str()).collect();
        let mut want_names: Vec<&str> = m["signals"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s.as_str().unwrap())
            .collect();
        names.sort_unstable();
        want_names.sort_unstable();
        assert_eq!(names, want_names, "{ctx}: signals");
        let classic = !def.is_fd();
        for (k, f) in m["frames"].as_array().unwrap().iter().enumerate() {
            let data = hex(f["data"].as_str().unwrap());
            let ctx = format!("{ctx} frame {k} ({})", f["data"].as_str().unwrap());
            let signals = f["signals"].as_object().unwrap();
            let labels: BTreeMap<&str, &str> = f
                .get("labels")
                .and_then(|l| l.as_object())
                .map(|l| {
                    l.iter()
                        .map(|(k, v)| (k.as_str(), v.as_str().unwrap()))
                        .collect()
                })
                .unwrap_or_default();
            let d = db
                .decode_data(id, extended, &data)
                .unwrap_or_else(|e| panic!("{ctx}: {e}"));
            let mut present: Vec<&str> = d.values.iter().map(|v| v.name()).collect();
            let mut want_present: Vec<&str> = signals.keys().map(String::as_str).collect();
            present.sort_unstable();
            want_present.sort_unstable();
            assert_eq!(present, want_present, "{ctx}: signals present");
            let mut json = Vec::new();
            db.write_json_data(id, extended, &data, &mut json, JsonStyle::Labels)
                .unwrap_or_else(|e| panic!("{ctx}: {e}"));
            let j: Json = serde_json::from_slice(&json).unwrap_or_else(|e| {
                panic!("{ctx}: bad JSON {e}: {}", String::from_utf8_lossy(&json))
            });
            let obj = j.as_object().unwrap();
            assert_eq!(
                obj.len(),
                signals.len()
                    + d.values
                        .iter()
                        .filter(|v| v.label.is_some()
                            && !signals.contains_key(&format!("{}_label", v.name())))
                        .count(),
                "{ctx}: JSON keys {}",
                String::from_utf8_lossy(&json)
            );
            for v in &d.values {
                let name = v.name();
                let w = want(&signals[name]);
                let sctx = format!("{ctx}.{name}");
                check_value(&sctx, v.value, w, v.signal.factor);
                check_json(&sctx, obj.get(name), w, v.signal.factor);
                assert_eq!(v.label, labels.get(name).copied(), "{sctx}: label");
                let label_key = format!("{name}_label");
                if !signals.contains_key(&label_key) {
                    assert_eq!(
                        obj.get(&label_key).and_then(|l| l.as_str()),
                        labels.get(name).copied(),
                        "{sctx}: JSON label"
                    );
                }
                counts.values += 1;
                counts.labels += usize::from(v.label.is_some());
            }
            if classic {
                let frame = CanFrame::try_new(id, extended, &data).unwrap();
                let c = db.decode(&frame).unwrap_or_else(|e| panic!("{ctx}: {e}"));
                assert_eq!(c.values.len(), d.values.len(), "{ctx}");
                for (a, b) in c.values.iter().zip(&d.values) {
                    assert_eq!(
                        (a.name(), a.bits, a.label),
                        (b.name(), b.bits, b.label),
                        "{ctx}"
                    );
                }
                let mut cj = Vec::new();
                db.write_json(&frame, &mut cj, JsonStyle::Labels)
                    .unwrap_or_else(|e| panic!("{ctx}: {e}"));
                assert_eq!(cj, json, "{ctx}: classic and payload JSON writers agree");
            }
            counts.frames += 1;
        }
    }
}

#[test]
fn generic_decoder_matches_cantools_value_by_value_on_every_fixture() {
    let mut files: Vec<PathBuf> = std::fs::read_dir(fixtures().join("vectors"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    assert!(files.len() >= 9, "vector files: {files:?}");
    let mut counts = Counts {
        frames: 0,
        values: 0,
        labels: 0,
    };
    for f in &files {
        check_file(f, &mut counts);
    }
    eprintln!(
        "compared {} frames, {} values, {} labels with cantools over {} DBC files",
        counts.frames,
        counts.values,
        counts.labels,
        files.len()
    );
    assert!(counts.values > 10_000, "{}", counts.values);
}

#[test]
fn a_standard_id_above_11_bits_refuses_the_file_as_cantools_does() {
    // chrysler_cusw.dbc (opendbc): BO_ 103596083 BSM_LEFT has no extended bit.
    let e = Database::from_file(&fixtures().join("chrysler_cusw.dbc")).unwrap_err();
    assert!(
        matches!(&e, DbcError::BadId { message, id: 0x62C_C033, extended: false, .. } if message == "BSM_LEFT"),
        "{e}"
    );
    let text = e.to_string();
    assert!(
        text.contains("chrysler_cusw.dbc:182") && text.contains("more than 11 bits"),
        "{text}"
    );
}
