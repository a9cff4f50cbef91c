//! The `/can/raw` JSON message: written by hand (itoa, the base64 crate into a stack buffer)
//! into a reused buffer, parsed back with serde_json.
//!
//! Shape (keys in this order, no whitespace): `{"id":256,"dlc":2,"data":"AQI="}`, with
//! `"extended":true`, `"rtr":true` and `"error":true` after the id when set (absent means
//! false). The interface a recording or a live view saw the frames on is the channel's and the
//! recording's metadata (`interface`), not repeated in every message: most of the bytes the
//! recorder compresses are these messages. A reader also accepts the earlier shape with every
//! flag and an `interface` key.

use crate::CanFrame;
use base64::Engine as _;

/// Schema name of the `/can/raw` channel.
pub const RAW_SCHEMA_NAME: &str = "tankbench.CanFrame";

/// JSON Schema (draft 2020-12) of the `/can/raw` message.
pub const RAW_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tankbench.CanFrame","description":"One classic CAN frame as it crossed the bus.","type":"object","properties":{"id":{"type":"integer","minimum":0,"maximum":536870911,"description":"Identifier without flag bits (11-bit, or 29-bit when extended); for an error frame, the error class bits."},"extended":{"type":"boolean","default":false,"description":"29-bit identifier (absent: false)."},"rtr":{"type":"boolean","default":false,"description":"Remote transmission request (absent: false)."},"error":{"type":"boolean","default":false,"description":"Error frame, CAN_ERR_FLAG (absent: false)."},"dlc":{"type":"integer","minimum":0,"maximum":8,"description":"Data length code."},"data":{"type":"string","contentEncoding":"base64","description":"The dlc payload bytes, base64 (standard alphabet, padded)."}},"required":["id","dlc","data"]}"#;

/// Append the standard, padded base64 of `bytes` (at most 8 bytes: one CAN payload) through
/// the base64 crate, into a stack buffer (no allocation per frame).
#[inline]
pub fn push_base64(out: &mut Vec<u8>, bytes: &[u8]) {
    let mut tmp = [0u8; 12];
    // 8 bytes encode to 12 characters: the buffer always suffices.
    let n = base64::engine::general_purpose::STANDARD
        .encode_slice(&bytes[..bytes.len().min(8)], &mut tmp)
        .unwrap_or(0);
    out.extend_from_slice(&tmp[..n]);
}

/// Append the raw JSON of `frame`.
#[inline]
pub fn write_raw_json(out: &mut Vec<u8>, frame: &CanFrame) {
    let mut itoa_buf = itoa::Buffer::new();
    out.extend_from_slice(b"{\"id\":");
    out.extend_from_slice(itoa_buf.format(frame.id).as_bytes());
    if frame.extended {
        out.extend_from_slice(b",\"extended\":true");
    }
    if frame.rtr {
        out.extend_from_slice(b",\"rtr\":true");
    }
    if frame.error {
        out.extend_from_slice(b",\"error\":true");
    }
    out.extend_from_slice(b",\"dlc\":");
    out.extend_from_slice(itoa_buf.format(frame.dlc).as_bytes());
    out.extend_from_slice(b",\"data\":\"");
    push_base64(out, frame.payload());
    out.extend_from_slice(b"\"}");
}

#[derive(serde::Deserialize)]
struct RawFrameJson<'a> {
    id: u32,
    #[serde(default)]
    extended: bool,
    #[serde(default)]
    rtr: bool,
    #[serde(default)]
    error: bool,
    dlc: u8,
    #[serde(borrow)]
    data: &'a str,
}

/// Why a `/can/raw` message could not be read back as a frame.
#[derive(Debug, thiserror::Error)]
pub enum RawJsonError {
    /// Not the JSON object described by [`RAW_SCHEMA`].
    #[error("not a tankbench.CanFrame JSON object: {0}")]
    Json(#[from] serde_json::Error),
    /// `data` is not base64.
    #[error("field `data` is not standard base64: {0}")]
    Base64(#[from] base64::DecodeSliceError),
    /// The identifier does not fit its format: over 0x7FF for a standard frame, over
    /// 0x1FFFFFFF for an extended or error frame. Refused, never masked into another ID.
    #[error(
        "field `id` = {id} (0x{id:X}) does not fit a{} identifier (at most 0x{max:X})",
        if *extended { "n extended" } else { " standard" }
    )]
    Id {
        /// The id field.
        id: u32,
        /// The extended field.
        extended: bool,
        /// The largest identifier of that format.
        max: u32,
    },
    /// `dlc` over 8, or `data` not `dlc` bytes long.
    #[error("field `dlc` = {dlc} but field `data` holds {len} bytes (classic CAN, 8 at most)")]
    Dlc {
        /// The dlc field.
        dlc: u8,
        /// Decoded data length.
        len: usize,
    },
}

/// Parse one `/can/raw` message back into a frame.
pub fn parse_raw_json(bytes: &[u8]) -> Result<CanFrame, RawJsonError> {
    let raw: RawFrameJson<'_> = serde_json::from_slice(bytes)?;
    let max = if raw.extended || raw.error {
        0x1FFF_FFFF
    } else {
        0x7FF
    };
    if raw.id > max {
        return Err(RawJsonError::Id {
            id: raw.id,
            extended: raw.extended,
            max,
        });
    }
    let mut data = [0u8; 8];
    if raw.data.len() > 12 {
        return Err(RawJsonError::Dlc {
            dlc: raw.dlc,
            len: raw.data.len() * 3 / 4,
        });
    }
    let len = base64::engine::general_purpose::STANDARD.decode_slice(raw.data, &mut data)?;
    if raw.dlc > 8 || usize::from(raw.dlc) != len {
        return Err(RawJsonError::Dlc { dlc: raw.dlc, len });
    }
    Ok(CanFrame {
        id: raw.id,
        extended: raw.extended,
        rtr: raw.rtr,
        error: raw.error,
        dlc: raw.dlc,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn arb_frame() -> impl Strategy<Value = CanFrame> {
        (
            any::<u32>(),
            any::<bool>(),
            any::<bool>(),
            any::<bool>(),
            0u8..=8,
            any::<[u8; 8]>(),
        )
            .prop_map(|(id, extended, rtr, error, dlc, mut data)| {
                for b in &mut data[usize::from(dlc)..] {
                    *b = 0;
                }
                let id = if extended {
                    id & 0x1FFF_FFFF
                } else {
                    id & 0x7FF
                };
                CanFrame {
                    id,
                    extended,
                    rtr,
                    error,
                    dlc,
                    data,
                }
            })
    }

    proptest! {
        #[test]
        fn raw_json_round_trips_every_frame(frame in arb_frame()) {
            let mut out = Vec::new();
            write_raw_json(&mut out, &frame);
            let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
            prop_assert_eq!(v["id"].as_u64().unwrap(), u64::from(frame.id));
            // A flag is written only when it is set.
            prop_assert_eq!(v.get("extended").is_some(), frame.extended);
            prop_assert_eq!(v.get("rtr").is_some(), frame.rtr);
            prop_assert_eq!(v.get("error").is_some(), frame.error);
            prop_assert_eq!(parse_raw_json(&out).unwrap(), frame);
        }
    }

    #[test]
    fn raw_json_has_the_documented_shape() {
        let f = CanFrame::new(0x100, &[1, 2]);
        let mut out = Vec::new();
        write_raw_json(&mut out, &f);
        assert_eq!(
            std::str::from_utf8(&out).unwrap(),
            r#"{"id":256,"dlc":2,"data":"AQI="}"#
        );
        let mut out = Vec::new();
        let mut x = CanFrame::new(0x1CF0_0400, &[]);
        x.extended = true;
        x.rtr = true;
        write_raw_json(&mut out, &x);
        assert_eq!(
            std::str::from_utf8(&out).unwrap(),
            r#"{"id":485491712,"extended":true,"rtr":true,"dlc":0,"data":""}"#
        );
    }

    /// Recordings made before the compact shape (every flag, an `interface` key) still read.
    #[test]
    fn the_earlier_shape_with_every_flag_and_the_interface_still_parses() {
        let old = br#"{"id":256,"extended":false,"rtr":false,"error":false,"dlc":2,"data":"AQI=","interface":"vcan0"}"#;
        assert_eq!(parse_raw_json(old).unwrap(), CanFrame::new(0x100, &[1, 2]));
    }

    #[test]
    fn raw_schema_is_valid_json_naming_every_field() {
        let v: serde_json::Value = serde_json::from_str(RAW_SCHEMA).unwrap();
        for k in ["id", "extended", "rtr", "error", "dlc", "data"] {
            assert!(v["properties"][k].is_object(), "{k} missing");
        }
        assert_eq!(v["required"], serde_json::json!(["id", "dlc", "data"]));
    }

    #[test]
    fn parse_refuses_dlc_that_disagrees_with_data() {
        let bad = br#"{"id":1,"extended":false,"rtr":false,"error":false,"dlc":3,"data":"AQI=","interface":"x"}"#;
        assert!(matches!(
            parse_raw_json(bad),
            Err(RawJsonError::Dlc { dlc: 3, len: 2 })
        ));
        let long = br#"{"id":1,"extended":false,"rtr":false,"error":false,"dlc":9,"data":"AAAAAAAAAAAA","interface":"x"}"#;
        assert!(parse_raw_json(long).is_err());
    }

    /// Issue 9: a foreign MCAP's `/can/raw` ID out of its range was exported as another ID
    /// (masked to 11 bits); it is refused instead.
    #[test]
    fn an_identifier_out_of_its_range_is_refused_never_masked() {
        let std_over = br#"{"id":2048,"extended":false,"rtr":false,"error":false,"dlc":0,"data":"","interface":"x"}"#;
        let e = parse_raw_json(std_over).unwrap_err();
        assert!(
            matches!(
                e,
                RawJsonError::Id {
                    id: 2048,
                    extended: false,
                    max: 0x7FF
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("0x800"), "{e}");
        let ext_over = br#"{"id":536870912,"extended":true,"rtr":false,"error":false,"dlc":0,"data":"","interface":"x"}"#;
        assert!(matches!(
            parse_raw_json(ext_over),
            Err(RawJsonError::Id { .. })
        ));
        let ext_ok = br#"{"id":536870911,"extended":true,"rtr":false,"error":false,"dlc":0,"data":"","interface":"x"}"#;
        assert_eq!(parse_raw_json(ext_ok).unwrap().id, 0x1FFF_FFFF);
    }
}
