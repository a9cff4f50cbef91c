//! Run-time decoder for any DBC file: recordings and rigs that bring their own DBC.
//!
//! The model ([`MessageDef`], [`SignalDef`]) and its validation are shared with the build-time
//! generator of [`crate::msg`], so for tank.dbc both decode and encode bit-identically
//! (tested). Rules: both byte orders (Motorola start bit = MSB in sawtooth numbering, as in
//! DBC); extended IDs via bit 31 of the DBC ID; multiplexed messages are refused with
//! [`DbcError::Multiplexed`] naming the message; a signal outside its message's DLC is refused
//! with [`DbcError::SignalOutOfFrame`]. Encoding rounds to nearest, saturates to the raw range
//! and to `[min|max]` (when `min < max`), and encodes NaN as raw 0.

use std::collections::HashMap;
use std::path::Path;

pub use crate::codegen_shared::{DbcError, MessageDef, NamedValueTable, RawBounds, SignalDef};
use crate::codegen_shared::{close_names, parse_dbc};
use crate::frame::CanFrame;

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
}

/// A parsed, validated DBC with lookups by (id, extended) and by name.
#[derive(Clone, Debug)]
pub struct Database {
    origin: String,
    messages: Vec<MessageDef>,
    value_tables: Vec<NamedValueTable>,
    by_id: HashMap<(u32, bool), usize>,
    by_name: HashMap<String, usize>,
}

/// The physical values of one decoded frame, in DBC signal order.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodedMessage<'a> {
    /// The message definition the frame matched.
    pub message: &'a MessageDef,
    /// (signal name, physical value) in DBC order.
    pub values: Vec<(&'a str, f64)>,
}

impl DecodedMessage<'_> {
    /// The message name.
    pub fn name(&self) -> &str {
        &self.message.name
    }

    /// The physical value of the named signal.
    pub fn get(&self, signal: &str) -> Option<f64> {
        self.values
            .iter()
            .find(|(n, _)| *n == signal)
            .map(|&(_, v)| v)
    }
}

impl Database {
    /// Parses and validates DBC text; `origin` (a file name) is named in every error.
    pub fn parse(text: &str, origin: &str) -> Result<Database, DbcError> {
        let parsed = parse_dbc(text, origin)?;
        Database::assemble(parsed.messages, parsed.value_tables, origin)
    }

    /// A database of `messages` (e.g. a rig's DBC plus messages of another); IDs and names
    /// must be unique.
    pub fn from_messages(messages: Vec<MessageDef>, origin: &str) -> Result<Database, DbcError> {
        Database::assemble(messages, Vec::new(), origin)
    }

    fn assemble(
        messages: Vec<MessageDef>,
        value_tables: Vec<NamedValueTable>,
        origin: &str,
    ) -> Result<Database, DbcError> {
        for (i, m) in messages.iter().enumerate() {
            if let Some(o) = messages[..i]
                .iter()
                .find(|o| (o.id, o.extended) == (m.id, m.extended) || o.name == m.name)
            {
                return Err(DbcError::Invalid {
                    origin: origin.to_string(),
                    what: format!("message {} (0x{:X})", m.name, m.id),
                    why: format!("same ID or name as message {} (0x{:X})", o.name, o.id),
                });
            }
        }
        let by_id = messages
            .iter()
            .enumerate()
            .map(|(i, m)| ((m.id, m.extended), i))
            .collect();
        let by_name = messages
            .iter()
            .enumerate()
            .map(|(i, m)| (m.name.clone(), i))
            .collect();
        Ok(Database {
            origin: origin.to_string(),
            messages,
            value_tables,
            by_id,
            by_name,
        })
    }

    /// Reads and parses a DBC file; errors name the path. DBC files are often CP-1252: bytes
    /// that are not UTF-8 are decoded as CP-1252.
    pub fn from_file(path: &Path) -> Result<Database, DbcError> {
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
                        detail: "the file is neither UTF-8 nor CP-1252 text".to_string(),
                    });
                }
            },
        };
        Database::parse(&text, &path.display().to_string())
    }

    /// The bundled tank.dbc ([`crate::TANK_DBC`]).
    pub fn bundled() -> Database {
        // The committed generated code was produced from this very text by the same parser, and
        // the test `generated_code_is_up_to_date` parses it on every test run, so a DBC that
        // does not parse cannot be committed.
        Database::parse(crate::TANK_DBC, "dbc/tank.dbc")
            .expect("tank.dbc parses (checked by generated_code_is_up_to_date)")
    }

    /// Where the DBC came from (file name), as named in errors.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// All messages in DBC order.
    pub fn messages(&self) -> &[MessageDef] {
        &self.messages
    }

    /// The named value tables (`VAL_TABLE_`) in DBC order.
    pub fn value_tables(&self) -> &[NamedValueTable] {
        &self.value_tables
    }

    /// The message with this DBC name.
    pub fn message_by_name(&self, name: &str) -> Option<&MessageDef> {
        self.by_name.get(name).map(|&i| &self.messages[i])
    }

    /// The message with this identifier.
    pub fn message_by_id(&self, id: u32, extended: bool) -> Option<&MessageDef> {
        self.by_id.get(&(id, extended)).map(|&i| &self.messages[i])
    }

    /// Decodes a frame into its message's physical values. Checks ID, DLC, RTR and error flags.
    pub fn decode(&self, frame: &CanFrame) -> Result<DecodedMessage<'_>, DecodeError> {
        if frame.error {
            return Err(DecodeError::ErrorFrame { class: frame.id });
        }
        let m = self
            .message_by_id(frame.id, frame.extended)
            .ok_or_else(|| DecodeError::UnknownId {
                origin: self.origin.clone(),
                id: frame.id,
                extended: frame.extended,
            })?;
        m.check(frame)?;
        let values = m
            .signals
            .iter()
            .map(|s| (s.name.as_str(), s.decode(&frame.data)))
            .collect();
        Ok(DecodedMessage { message: m, values })
    }

    /// A resolved binding to one signal, for repeated decoding without lookups. The error
    /// names the message or signal and lists close names.
    pub fn signal(&self, message: &str, signal: &str) -> Result<SignalBinding, DbcError> {
        let m = self
            .message_by_name(message)
            .ok_or_else(|| DbcError::UnknownMessage {
                origin: self.origin.clone(),
                message: message.to_string(),
                close: close_names(message, self.messages.iter().map(|m| m.name.as_str())),
            })?;
        let s =
            m.signals
                .iter()
                .find(|s| s.name == signal)
                .ok_or_else(|| DbcError::UnknownSignal {
                    origin: self.origin.clone(),
                    message: m.name.clone(),
                    signal: signal.to_string(),
                    close: close_names(signal, m.signals.iter().map(|s| s.name.as_str())),
                })?;
        Ok(SignalBinding::new(m, s))
    }
}

impl MessageDef {
    /// Checks RTR, error flag, ID and DLC of `frame` against this message.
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

    /// Encodes physical values (one per signal, DBC order; missing ones encode as 0.0) into a
    /// frame of this message.
    pub fn encode(&self, physical: &[f64]) -> CanFrame {
        let mut data = [0u8; 8];
        for (i, s) in self.signals.iter().enumerate() {
            s.encode(
                physical.get(i).copied().unwrap_or(0.0),
                &mut data[..(self.dlc as usize).min(8)],
            );
        }
        CanFrame {
            id: self.id,
            extended: self.extended,
            rtr: false,
            error: false,
            dlc: self.dlc.min(8),
            data,
        }
    }

    /// The signal with this DBC name.
    pub fn signal(&self, name: &str) -> Option<&SignalDef> {
        self.signals.iter().find(|s| s.name == name)
    }
}

/// One signal resolved against its message: decodes a frame's value with no lookups.
#[derive(Clone, Debug, PartialEq)]
pub struct SignalBinding {
    message: String,
    id: u32,
    extended: bool,
    dlc: u8,
    signal: SignalDef,
    shift: u32,
    mask: u64,
}

impl SignalBinding {
    fn new(m: &MessageDef, s: &SignalDef) -> SignalBinding {
        SignalBinding {
            message: m.name.clone(),
            id: m.id,
            extended: m.extended,
            dlc: m.dlc,
            signal: s.clone(),
            // Validated by parse_dbc: the signal fits 8 bytes.
            shift: s.shift().unwrap_or(0),
            mask: s.mask(),
        }
    }

    /// True when `frame` is a data frame of this signal's message (ID and extended flag).
    pub fn matches(&self, frame: &CanFrame) -> bool {
        frame.id == self.id && frame.extended == self.extended && !frame.rtr && !frame.error
    }

    /// The signal's raw value in `frame` (no checks), sign-extended.
    #[inline]
    pub fn raw(&self, frame: &CanFrame) -> i64 {
        let word = if self.signal.little_endian {
            u64::from_le_bytes(frame.data)
        } else {
            u64::from_be_bytes(frame.data)
        };
        let raw = (word >> self.shift) & self.mask;
        if self.signal.signed && self.signal.size < 64 {
            let k = 64 - self.signal.size;
            ((raw << k) as i64) >> k
        } else {
            raw as i64
        }
    }

    /// The signal's physical value in `frame`, after checking ID, flags and DLC.
    #[inline]
    pub fn decode(&self, frame: &CanFrame) -> Result<f64, DecodeError> {
        if !self.matches(frame) {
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
        let raw = self.raw(frame);
        let raw_f = if self.signal.signed {
            raw as f64
        } else {
            raw as u64 as f64
        };
        Ok(raw_f * self.signal.factor + self.signal.offset)
    }

    /// Writes `physical` into `data` (round to nearest, saturate, NaN as raw 0).
    pub fn encode_into(&self, physical: f64, data: &mut [u8; 8]) {
        self.signal.encode(physical, data);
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
            for ((n, got), want) in d.values.iter().zip(values.iter()) {
                assert!(approx(*got, *want), "{name}.{n}: {got} vs {want}");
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
        assert_eq!((inflow.dlc, inflow.cycle_time_ms), (4, Some(100)));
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
            "frame 0x101 (PlantInflow): DLC 3, the DBC says 4"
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
                expected: 4,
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
            (0x101, false, 4, "PlantInflow")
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
        assert!(e.to_string().starts_with("rig.dbc: DBC parse error"), "{e}");
        let e = Database::from_file(Path::new("/nonexistent/tbnope.dbc"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/tbnope.dbc"), "{e}");

        let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n";
        let mux = format!(
            "{head}BO_ 10 Muxed: 8 A\n SG_ Sel M : 0|8@1+ (1,0) [0|0] \"\" A\n SG_ V m1 : 8|8@1+ (1,0) [0|0] \"\" A\n"
        );
        let e = Database::parse(&mux, "mux.dbc").unwrap_err();
        assert!(
            matches!(&e, DbcError::Multiplexed { message, .. } if message == "Muxed"),
            "{e}"
        );
        assert!(
            e.to_string().contains("mux.dbc") && e.to_string().contains("Muxed"),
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
                let generic: Vec<f64> = d.map(|d| d.values.iter().map(|v| v.1).collect()).unwrap_or_default();
                prop_assert_eq!(&generated, &generic, "{}", m.name);
                for s in &m.signals {
                    let b = db.signal(&m.name, &s.name);
                    prop_assert!(b.is_ok());
                    let b = b.unwrap_or_else(|_| SignalBinding::new(m, s));
                    prop_assert_eq!(b.decode(&f).ok(), d_value(&db, &f, &s.name));
                }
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

    fn d_value(db: &Database, f: &CanFrame, name: &str) -> Option<f64> {
        db.decode(f).ok().and_then(|d| d.get(name))
    }
}
