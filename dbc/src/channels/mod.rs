//! The bus as Foxglove/MCAP channels: the topics, schemas and JSON messages that the MCAP
//! recorder (bench) and the live Foxglove WebSocket server (tankbench-can) both publish, so a
//! recording opened in Foxglove and a live rig show the same channels with the same schemas.
//!
//! - `/can/raw` (schema [`raw_json::RAW_SCHEMA_NAME`], `jsonschema`; messages `json`): every
//!   frame, decodable or not ([`raw_json`]).
//! - `/can/<MessageName>` (schema `tankbench.<MessageName>`, a JSON Schema from the DBC;
//!   messages `json`): the decoded physical values of one message of the bus's DBC
//!   ([`write_decoded_json`], [`decoded_schema`]).
//!
//! Pure encoding, no I/O.

pub mod raw_json;

use crate::CanFrame;
use crate::generic::{Database, DecodeError, MessageDef};
use crate::json::JsonStyle;

/// Topic of the channel that carries every frame.
pub const RAW_TOPIC: &str = "/can/raw";

/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";

/// Schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";

/// Topic of the decoded channel of message `name`: `/can/<name>`.
pub fn decoded_topic(name: &str) -> String {
    format!("/can/{name}")
}

/// Schema name of the decoded channel of message `name`: `tankbench.<name>`.
pub fn decoded_schema_name(name: &str) -> String {
    format!("tankbench.{name}")
}

/// Appends the decoded values of `frame` as one JSON object (keys = DBC signal names, value
/// table labels as `<Signal>_label` beside the numbers, integers exact; shape in
/// [`crate::json`]) and returns its message; nothing is appended on error. The one encoder of
/// the decoded channels: the recorder and the live server both call it.
#[inline]
pub fn write_decoded_json<'a>(
    bus: &'a Database,
    frame: &CanFrame,
    out: &mut Vec<u8>,
) -> Result<&'a MessageDef, DecodeError> {
    bus.write_json(frame, out, JsonStyle::Labels)
}

/// The JSON Schema of the decoded channel of `m` (what [`write_decoded_json`] writes).
pub fn decoded_schema(m: &MessageDef) -> String {
    m.json_schema(JsonStyle::Labels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{self, PlantLevels};

    #[test]
    fn decoded_json_has_every_signal_of_the_message_and_its_schema_names_them() {
        let bus = Database::bundled();
        let f = PlantLevels {
            h1_cm: 30.12,
            h2_cm: 15.0,
            level_seq: 3,
            level_status: 0,
            level_crc: 0,
        }
        .encode();
        let mut out = Vec::new();
        let m = write_decoded_json(&bus, &f, &mut out).unwrap();
        assert_eq!(m.name, "PlantLevels");
        let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
        assert_eq!(v["H1_cm"], 30.12);
        let schema: serde_json::Value = serde_json::from_str(&decoded_schema(m)).unwrap();
        let meta = msg::MESSAGES
            .iter()
            .find(|x| x.name == "PlantLevels")
            .unwrap();
        for s in meta.signals {
            assert!(v.get(s.name).is_some(), "{}", s.name);
            assert!(schema["properties"].get(s.name).is_some(), "{}", s.name);
        }
        assert_eq!(decoded_topic(&m.name), "/can/PlantLevels");
        // Undecodable frames append nothing.
        let mut out = Vec::new();
        let bad = CanFrame::new(0x7AB, &[1]);
        assert!(write_decoded_json(&bus, &bad, &mut out).is_err());
        assert!(out.is_empty());
    }
}
