//! The `/can/raw` JSON message: written by hand (itoa + a table base64) into a reused buffer,
//! parsed back with serde_json.
//!
//! Shape (keys in this order, no whitespace):
//! `{"id":256,"extended":false,"rtr":false,"error":false,"dlc":2,"data":"AQI=","interface":"vcan0"}`

use crate::CanFrame;
use base64::Engine as _;

/// Schema name of the `/can/raw` channel.
pub const RAW_SCHEMA_NAME: &str = "tankbench.CanFrame";

/// JSON Schema (draft 2020-12) of the `/can/raw` message.
pub const RAW_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"tankbench.CanFrame","description":"One classic CAN frame as it crossed the bus.","type":"object","properties":{"id":{"type":"integer","minimum":0,"maximum":536870911,"description":"Identifier without flag bits (11-bit, or 29-bit when extended); for an error frame, the error class bits."},"extended":{"type":"boolean","description":"29-bit identifier."},"rtr":{"type":"boolean","description":"Remote transmission request."},"error":{"type":"boolean","description":"Error frame (CAN_ERR_FLAG)."},"dlc":{"type":"integer","minimum":0,"maximum":8,"description":"Data length code."},"data":{"type":"string","contentEncoding":"base64","description":"The dlc payload bytes, base64 (standard alphabet, padded)."},"interface":{"type":"string","description":"CAN interface the frame was seen on."}},"required":["id","extended","rtr","error","dlc","data","interface"]}"#;

const B64: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

/// Append the standard, padded base64 of `bytes` (at most 8 bytes: one CAN payload).
#[inline]
pub fn push_base64(out: &mut Vec<u8>, bytes: &[u8]) {
    let mut tmp = [0u8; 12];
    let mut n = 0;
    let mut chunks = bytes.chunks_exact(3);
    for c in &mut chunks {
        let v = (u32::from(c[0]) << 16) | (u32::from(c[1]) << 8) | u32::from(c[2]);
        tmp[n] = B64[(v >> 18) as usize & 63];
        tmp[n + 1] = B64[(v >> 12) as usize & 63];
        tmp[n + 2] = B64[(v >> 6) as usize & 63];
        tmp[n + 3] = B64[v as usize & 63];
        n += 4;
    }
    match *chunks.remainder() {
        [a] => {
            let v = u32::from(a) << 16;
            tmp[n] = B64[(v >> 18) as usize & 63];
            tmp[n + 1] = B64[(v >> 12) as usize & 63];
            tmp[n + 2] = b'=';
            tmp[n + 3] = b'=';
            n += 4;
        }
        [a, b] => {
            let v = (u32::from(a) << 16) | (u32::from(b) << 8);
            tmp[n] = B64[(v >> 18) as usize & 63];
            tmp[n + 1] = B64[(v >> 12) as usize & 63];
            tmp[n + 2] = B64[(v >> 6) as usize & 63];
            tmp[n + 3] = b'=';
            n += 4;
        }
        _ => {}
    }
    out.extend_from_slice(&tmp[..n]);
}

/// The constant tail of every raw message of one recording: `,"interface":"<name>"}` with
/// the interface name JSON-escaped.
pub fn interface_suffix(interface: &str) -> Vec<u8> {
    let mut s = b",\"interface\":".to_vec();
    // Serialising a &str cannot fail.
    s.extend_from_slice(
        serde_json::to_string(interface)
            .unwrap_or_default()
            .as_bytes(),
    );
    s.push(b'}');
    s
}

#[inline(always)]
fn push_bool(out: &mut Vec<u8>, b: bool) {
    out.extend_from_slice(if b { b"true" } else { b"false" });
}

/// Append the raw JSON of `frame`; `suffix` comes from [`interface_suffix`].
#[inline]
pub fn write_raw_json(out: &mut Vec<u8>, frame: &CanFrame, suffix: &[u8]) {
    let mut itoa_buf = itoa::Buffer::new();
    out.extend_from_slice(b"{\"id\":");
    out.extend_from_slice(itoa_buf.format(frame.id).as_bytes());
    out.extend_from_slice(b",\"extended\":");
    push_bool(out, frame.extended);
    out.extend_from_slice(b",\"rtr\":");
    push_bool(out, frame.rtr);
    out.extend_from_slice(b",\"error\":");
    push_bool(out, frame.error);
    out.extend_from_slice(b",\"dlc\":");
    out.extend_from_slice(itoa_buf.format(frame.dlc).as_bytes());
    out.extend_from_slice(b",\"data\":\"");
    push_base64(out, frame.payload());
    out.push(b'"');
    out.extend_from_slice(suffix);
}

#[derive(serde::Deserialize)]
struct RawFrameJson<'a> {
    id: u32,
    extended: bool,
    rtr: bool,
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
        fn push_base64_equals_base64_crate_standard(bytes in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let mut out = Vec::new();
            push_base64(&mut out, &bytes);
            prop_assert_eq!(
                String::from_utf8(out).unwrap(),
                base64::engine::general_purpose::STANDARD.encode(&bytes)
            );
        }

        #[test]
        fn raw_json_round_trips_every_frame(frame in arb_frame(), iface in "[a-z0-9\"\\\\]{0,12}") {
            let mut out = Vec::new();
            write_raw_json(&mut out, &frame, &interface_suffix(&iface));
            let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
            prop_assert_eq!(v["interface"].as_str().unwrap(), iface.as_str());
            prop_assert_eq!(v["id"].as_u64().unwrap(), u64::from(frame.id));
            prop_assert_eq!(parse_raw_json(&out).unwrap(), frame);
        }
    }

    #[test]
    fn raw_json_has_the_documented_shape() {
        let f = CanFrame::new(0x100, &[1, 2]);
        let mut out = Vec::new();
        write_raw_json(&mut out, &f, &interface_suffix("vcan0"));
        assert_eq!(
            std::str::from_utf8(&out).unwrap(),
            r#"{"id":256,"extended":false,"rtr":false,"error":false,"dlc":2,"data":"AQI=","interface":"vcan0"}"#
        );
    }

    #[test]
    fn raw_schema_is_valid_json_naming_every_field() {
        let v: serde_json::Value = serde_json::from_str(RAW_SCHEMA).unwrap();
        for k in ["id", "extended", "rtr", "error", "dlc", "data", "interface"] {
            assert!(v["properties"][k].is_object(), "{k} missing");
        }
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
}
