//! End-to-end (E2E) protection of a message: an alive counter and a CRC, in the style of the
//! AUTOSAR E2E profiles (1, 2 and 11: counter, data ID, CRC-8).
//!
//! A protected message carries a counter signal (the rig's `level_seq`, `flow_seq` or `cmd_seq`
//! role, any width: it wraps at its width) and an 8-bit CRC signal that fills one payload byte
//! (the `level_crc`, `flow_crc` or `cmd_crc` role). The sender writes the counter, then every
//! other signal, then the CRC: CRC-8/AUTOSAR (polynomial 0x2F, initial value 0xFF, final XOR
//! 0xFF: AUTOSAR's `Crc_CalculateCRC8H2F`, the CRC of E2E profile 2) over the message's 16-bit
//! data ID (low byte, then high byte, as profile 1's `DATAID_BOTH`; the data ID is not sent)
//! followed by the frame's payload bytes other than the CRC byte, in order. The data ID makes a
//! frame of one message that lands in another's ID (a misrouting gateway, a babbling node on a
//! protected ID) fail the check.
//!
//! Why 0x2F and not profile 1's SAE J1850 polynomial 0x1D: over an 8-byte frame (7 payload
//! bytes, the CRC, and the 2 data-ID bytes in the sum) 0x1D misses 198 of the 41,664 possible
//! 3-bit errors, 0x2F none (Hamming distance 4 up to 119 data bits); both catch every 1- and
//! 2-bit error. The test `every_error_of_up_to_three_bits_is_detected_in_every_protected_message`
//! checks all of them.
//!
//! The receiver ([`E2eReceiver`]) checks every frame of the message and sorts it:
//! - wrong CRC: **corrupted**, discarded;
//! - counter equal to the last accepted one, or behind it (within half the counter's range):
//!   **repeated** (a duplicate, or a late frame whose data a newer frame already replaced),
//!   discarded;
//! - counter ahead by `d` (1 <= d <= half the range): accepted, `d - 1` frames **lost**.
//!
//! A frame's values are used only when it is accepted. A counter that jumps by more than half
//! its range (the sender restarted, or fell silent for that many frames) is taken as behind and
//! discarded; the next frame that continues from it (counter + 1) resynchronises the receiver.
//!
//! With a CRC-8 the check still misses some corruptions: every error of up to three bits in a
//! frame of up to 8 bytes is detected, but a random payload (a babbling node on a protected ID)
//! passes the CRC with probability 1/256, and then needs a counter that looks new.

use crc::{CRC_8_AUTOSAR, Crc};
use serde::Serialize;

use crate::CanFrame;
use crate::generic::SignalBinding;

/// AUTOSAR's CRC-8 (0x2F, "8H2F"), from the `crc` crate's catalogue.
const CRC8: Crc<u8> = Crc::<u8>::new(&CRC_8_AUTOSAR);

/// The E2E protection of one message: where its counter and CRC are, and its data ID.
#[derive(Clone, Debug, PartialEq)]
pub struct E2eProtection {
    id: u32,
    extended: bool,
    dlc: usize,
    crc_byte: usize,
    counter: SignalBinding,
    /// The counter counts modulo this (2^width).
    modulus: u64,
    data_id: u16,
}

impl E2eProtection {
    /// The protection of `crc`'s message, with `counter` in the same message. `Err` says why the
    /// signals cannot carry it (the CRC must be an unsigned 8-bit integer signal filling one
    /// byte, factor 1, offset 0; the counter an unsigned integer of at most 32 bits, factor 1,
    /// offset 0, not overlapping the CRC).
    pub fn new(
        counter: &SignalBinding,
        crc: &SignalBinding,
        data_id: u16,
    ) -> Result<E2eProtection, String> {
        if counter.id() != crc.id() || counter.extended() != crc.extended() {
            return Err(format!(
                "the CRC {} is in {}, its counter {} in {}: both must be in one message",
                crc.signal().name,
                crc.message(),
                counter.signal().name,
                counter.message()
            ));
        }
        let cs = crc.signal();
        let plain = |s: &crate::generic::SignalDef| {
            s.value_type == crate::generic::ValueType::Integer
                && !s.signed
                && s.factor == 1.0
                && s.offset == 0.0
                && s.mux == crate::generic::Mux::Always
        };
        let (first, last) = cs.byte_span();
        if !(plain(cs) && cs.size == 8 && first == last) {
            return Err(format!(
                "the CRC signal {}.{} must be an unsigned 8-bit integer (factor 1, offset 0, not multiplexed) filling one byte",
                crc.message(),
                cs.name
            ));
        }
        let ks = counter.signal();
        if !(plain(ks) && (1..=32).contains(&ks.size)) {
            return Err(format!(
                "the counter {}.{} must be an unsigned integer of 1-32 bits (factor 1, offset 0, not multiplexed)",
                counter.message(),
                ks.name
            ));
        }
        let (kf, kl) = ks.byte_span();
        if (kf..=kl).contains(&first) {
            return Err(format!(
                "the counter {} shares byte {first} with the CRC {}",
                ks.name, cs.name
            ));
        }
        let dlc = usize::from(crc.dlc());
        if first as usize >= dlc || dlc > 8 {
            return Err(format!(
                "the CRC {} lies outside {}'s {dlc} bytes",
                cs.name,
                crc.message()
            ));
        }
        Ok(E2eProtection {
            id: crc.id(),
            extended: crc.extended(),
            dlc,
            crc_byte: first as usize,
            counter: counter.clone(),
            modulus: 1u64 << ks.size,
            data_id,
        })
    }

    /// True when `frame` is a data frame of the protected message (ID and flags; the DLC is
    /// checked by [`E2eProtection::check`]).
    #[inline]
    pub fn matches(&self, frame: &CanFrame) -> bool {
        frame.id == self.id && frame.extended == self.extended && !frame.rtr && !frame.error
    }

    /// The message's name.
    pub fn message(&self) -> &str {
        self.counter.message()
    }

    /// The data ID.
    pub fn data_id(&self) -> u16 {
        self.data_id
    }

    /// The payload byte that holds the CRC.
    pub fn crc_byte(&self) -> usize {
        self.crc_byte
    }

    /// The CRC of a payload (the CRC byte itself is left out).
    pub fn crc(&self, data: &[u8; 8]) -> u8 {
        let [lo, hi] = self.data_id.to_le_bytes();
        let mut d = CRC8.digest();
        d.update(&[lo, hi]);
        d.update(&data[..self.crc_byte]);
        d.update(&data[self.crc_byte + 1..self.dlc]);
        d.finalize()
    }

    /// Writes the CRC into a payload whose other signals (the counter among them) are written.
    #[inline]
    pub fn protect(&self, data: &mut [u8; 8]) {
        data[self.crc_byte] = self.crc(data);
    }

    /// The frame's counter if its DLC and CRC are right.
    pub fn check(&self, frame: &CanFrame) -> Option<u64> {
        if usize::from(frame.dlc) != self.dlc || frame.data[self.crc_byte] != self.crc(&frame.data)
        {
            return None;
        }
        Some(self.counter.raw(frame) as u64 & (self.modulus - 1))
    }
}

/// What a receiver made of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum E2eVerdict {
    /// Accepted: use its values. `lost` frames were missed since the last accepted one.
    Ok { lost: u64 },
    /// Same or older counter: discarded.
    Repeated,
    /// Wrong CRC (or DLC): discarded.
    Corrupted,
}

impl E2eVerdict {
    /// True when the frame's values may be used.
    pub fn accepted(self) -> bool {
        matches!(self, E2eVerdict::Ok { .. })
    }
}

/// A receiver's E2E counts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct E2eCounts {
    /// Frames accepted.
    pub ok: u64,
    /// Frames missed (counter gaps).
    pub lost: u64,
    /// Frames discarded with the same or an older counter.
    pub repeated: u64,
    /// Frames discarded with a wrong CRC.
    pub crc_errors: u64,
}

impl std::ops::AddAssign for E2eCounts {
    fn add_assign(&mut self, o: E2eCounts) {
        self.ok += o.ok;
        self.lost += o.lost;
        self.repeated += o.repeated;
        self.crc_errors += o.crc_errors;
    }
}

/// The receiving side of one protected message: checks each frame against the last accepted
/// counter and counts what it finds.
#[derive(Clone, Debug)]
pub struct E2eReceiver {
    protection: E2eProtection,
    last: Option<u64>,
    /// The counter of the last frame discarded for a jump of more than half the range: a frame
    /// that continues from it resynchronises.
    jumped: Option<u64>,
    counts: E2eCounts,
}

impl E2eReceiver {
    /// A receiver that has seen nothing yet (it accepts the first good frame whatever its
    /// counter).
    pub fn new(protection: E2eProtection) -> E2eReceiver {
        E2eReceiver {
            protection,
            last: None,
            jumped: None,
            counts: E2eCounts::default(),
        }
    }

    /// The protection checked.
    pub fn protection(&self) -> &E2eProtection {
        &self.protection
    }

    /// True when `frame` is of the protected message.
    #[inline]
    pub fn matches(&self, frame: &CanFrame) -> bool {
        self.protection.matches(frame)
    }

    /// The counts so far.
    pub fn counts(&self) -> E2eCounts {
        self.counts
    }

    /// Checks a frame of the protected message and counts the verdict.
    pub fn check(&mut self, frame: &CanFrame) -> E2eVerdict {
        let Some(c) = self.protection.check(frame) else {
            self.counts.crc_errors += 1;
            return E2eVerdict::Corrupted;
        };
        let m = self.protection.modulus;
        let verdict = match self.last {
            None => E2eVerdict::Ok { lost: 0 },
            Some(last) => {
                let d = c.wrapping_sub(last) & (m - 1);
                if d == 0 {
                    E2eVerdict::Repeated
                } else if d <= m / 2 {
                    E2eVerdict::Ok { lost: d - 1 }
                } else if self
                    .jumped
                    .is_some_and(|j| c.wrapping_sub(j) & (m - 1) == 1)
                {
                    // Two frames in sequence far from the last accepted one: the sender
                    // restarted or was silent for long; follow it (the gap is unknown).
                    E2eVerdict::Ok { lost: 0 }
                } else {
                    self.jumped = Some(c);
                    E2eVerdict::Repeated
                }
            }
        };
        match verdict {
            E2eVerdict::Ok { lost } => {
                self.last = Some(c);
                self.jumped = None;
                self.counts.ok += 1;
                self.counts.lost += lost;
            }
            E2eVerdict::Repeated => self.counts.repeated += 1,
            E2eVerdict::Corrupted => {}
        }
        verdict
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generic::Database;
    use crate::msg::{PlantInflow, PlantLevels, PumpCmd};
    use proptest::prelude::*;

    fn levels() -> E2eProtection {
        let db = Database::bundled();
        E2eProtection::new(
            &db.signal("PlantLevels", "LevelSeq").unwrap(),
            &db.signal("PlantLevels", "LevelCrc").unwrap(),
            0x0100,
        )
        .unwrap()
    }

    fn frame(p: &E2eProtection, seq: u8, h1_cm: f64) -> CanFrame {
        let mut f = PlantLevels {
            h1_cm,
            h2_cm: 15.0,
            level_seq: seq,
            ..PlantLevels::default()
        }
        .encode();
        p.protect(&mut f.data);
        f
    }

    #[test]
    fn the_crc_is_autosar_crc8_over_the_data_id_and_the_other_bytes() {
        // The examples of AUTOSAR's CRC library specification for Crc_CalculateCRC8H2F, and
        // the catalogue's check value (of "123456789").
        assert_eq!(CRC8.checksum(&[0, 0, 0, 0]), 0x12);
        assert_eq!(CRC8.checksum(&[0xF2, 0x01, 0x83]), 0xC2);
        assert_eq!(CRC8.checksum(&[0x0F, 0xAA, 0x00, 0x55]), 0xC6);
        assert_eq!(CRC8.checksum(&[0x92, 0x6B, 0x55]), 0x33);
        assert_eq!(CRC8.checksum(&[0xFF; 4]), 0x6C);
        assert_eq!(CRC8.checksum(b"123456789"), 0xDF);
        let p = levels();
        assert_eq!(p.crc_byte(), 7);
        let f = frame(&p, 7, 30.0);
        let mut bytes = vec![0x00, 0x01];
        bytes.extend_from_slice(&f.data[..7]);
        assert_eq!(f.data[7], CRC8.checksum(&bytes));
        assert_eq!(PlantLevels::decode(&f).unwrap().level_crc, f.data[7]);
    }

    #[test]
    fn the_bundled_messages_can_be_protected() {
        let db = Database::bundled();
        for (m, k, c, dlc) in [
            (PlantInflow::NAME, "FlowSeq", "FlowCrc", 5u8),
            (PumpCmd::NAME, "CmdSeq", "CmdCrc", 5),
        ] {
            let p =
                E2eProtection::new(&db.signal(m, k).unwrap(), &db.signal(m, c).unwrap(), 0x0200)
                    .unwrap();
            assert_eq!(p.crc_byte(), usize::from(dlc) - 1, "{m}");
        }
        let e = E2eProtection::new(
            &db.signal("PlantLevels", "LevelSeq").unwrap(),
            &db.signal("PlantLevels", "H1_cm").unwrap(),
            1,
        )
        .unwrap_err();
        assert!(e.contains("unsigned 8-bit"), "{e}");
        let e = E2eProtection::new(
            &db.signal("PlantInflow", "FlowSeq").unwrap(),
            &db.signal("PlantLevels", "LevelCrc").unwrap(),
            1,
        )
        .unwrap_err();
        assert!(e.contains("one message"), "{e}");
    }

    #[test]
    fn the_receiver_sorts_lost_repeated_late_and_corrupted_frames() {
        let p = levels();
        let mut rx = E2eReceiver::new(p.clone());
        assert_eq!(rx.check(&frame(&p, 10, 30.0)), E2eVerdict::Ok { lost: 0 });
        assert_eq!(rx.check(&frame(&p, 11, 30.0)), E2eVerdict::Ok { lost: 0 });
        assert_eq!(rx.check(&frame(&p, 11, 30.0)), E2eVerdict::Repeated);
        assert_eq!(rx.check(&frame(&p, 14, 30.0)), E2eVerdict::Ok { lost: 2 });
        // A late frame (reordered): behind the last accepted one.
        assert_eq!(rx.check(&frame(&p, 13, 30.0)), E2eVerdict::Repeated);
        let mut bad = frame(&p, 15, 30.0);
        bad.data[0] ^= 0x10;
        assert_eq!(rx.check(&bad), E2eVerdict::Corrupted);
        assert_eq!(rx.check(&frame(&p, 15, 30.0)), E2eVerdict::Ok { lost: 0 });
        // Wrap of the 8-bit counter.
        assert_eq!(rx.check(&frame(&p, 255, 30.0)), E2eVerdict::Repeated);
        assert_eq!(rx.check(&frame(&p, 0, 30.0)), E2eVerdict::Ok { lost: 0 });
        let mut rx2 = E2eReceiver::new(p.clone());
        rx2.check(&frame(&p, 250, 30.0));
        assert_eq!(rx2.check(&frame(&p, 2, 30.0)), E2eVerdict::Ok { lost: 7 });
        assert_eq!(
            rx.counts(),
            E2eCounts {
                ok: 5,
                lost: 2,
                repeated: 3,
                crc_errors: 1
            }
        );
        // A wrong DLC is a corrupted frame too.
        let mut short = frame(&p, 1, 30.0);
        short.dlc = 7;
        assert_eq!(rx.check(&short), E2eVerdict::Corrupted);
    }

    #[test]
    fn a_data_id_tells_messages_apart() {
        let p = levels();
        let db = Database::bundled();
        let other = E2eProtection::new(
            &db.signal("PlantLevels", "LevelSeq").unwrap(),
            &db.signal("PlantLevels", "LevelCrc").unwrap(),
            0x0101,
        )
        .unwrap();
        let f = frame(&p, 3, 30.0);
        assert!(p.check(&f).is_some());
        assert!(other.check(&f).is_none());
    }

    #[test]
    fn a_jump_of_more_than_half_the_range_resynchronises_on_the_next_frame_in_sequence() {
        let p = levels();
        let mut rx = E2eReceiver::new(p.clone());
        rx.check(&frame(&p, 0, 30.0));
        assert_eq!(rx.check(&frame(&p, 200, 30.0)), E2eVerdict::Repeated);
        assert_eq!(rx.check(&frame(&p, 201, 30.0)), E2eVerdict::Ok { lost: 0 });
        assert_eq!(rx.check(&frame(&p, 202, 30.0)), E2eVerdict::Ok { lost: 0 });
        // A single stray old frame does not.
        assert_eq!(rx.check(&frame(&p, 100, 30.0)), E2eVerdict::Repeated);
        assert_eq!(rx.check(&frame(&p, 203, 30.0)), E2eVerdict::Ok { lost: 0 });
    }

    #[test]
    fn every_error_of_up_to_three_bits_is_detected_in_every_protected_message() {
        let db = Database::bundled();
        for (m, k, c) in [
            ("PlantLevels", "LevelSeq", "LevelCrc"),
            ("PlantInflow", "FlowSeq", "FlowCrc"),
            ("PumpCmd", "CmdSeq", "CmdCrc"),
        ] {
            let p =
                E2eProtection::new(&db.signal(m, k).unwrap(), &db.signal(m, c).unwrap(), 0x1234)
                    .unwrap();
            let def = db.message_by_name(m).unwrap();
            let bytes = [0x5A, 0xC3, 0x01, 0x80, 0x7E, 0x00, 0xFF, 0x11];
            let mut f =
                CanFrame::try_new(def.id, def.extended, &bytes[..usize::from(def.dlc)]).unwrap();
            p.protect(&mut f.data);
            let n = usize::from(f.dlc) * 8;
            let flip = |f: &CanFrame, bits: &[usize]| {
                let mut g = *f;
                for &b in bits {
                    g.data[b / 8] ^= 1 << (b % 8);
                }
                g
            };
            for a in 0..n {
                assert!(p.check(&flip(&f, &[a])).is_none(), "{m}: bit {a}");
                for b in a + 1..n {
                    assert!(p.check(&flip(&f, &[a, b])).is_none(), "{m}: {a},{b}");
                    for c in b + 1..n {
                        assert!(p.check(&flip(&f, &[a, b, c])).is_none(), "{m}: {a},{b},{c}");
                    }
                }
            }
        }
    }

    proptest! {
        #[test]
        fn any_single_corrupted_bit_is_detected_and_an_intact_frame_round_trips(
            h1 in -300.0..300.0f64, h2 in -300.0..300.0f64, seq: u8, status in 0u8..4,
            bit in 0usize..64, data_id: u16,
        ) {
            let db = Database::bundled();
            let p = E2eProtection::new(
                &db.signal("PlantLevels", "LevelSeq").unwrap(),
                &db.signal("PlantLevels", "LevelCrc").unwrap(),
                data_id,
            ).unwrap();
            let mut f = PlantLevels { h1_cm: h1, h2_cm: h2, level_seq: seq, level_status: status, level_crc: 0 }.encode();
            p.protect(&mut f.data);
            prop_assert_eq!(p.check(&f), Some(u64::from(seq)));
            let mut g = f;
            g.data[bit / 8] ^= 1 << (bit % 8);
            prop_assert_eq!(p.check(&g), None);
            let mut rx = E2eReceiver::new(p.clone());
            prop_assert_eq!(rx.check(&g), E2eVerdict::Corrupted);
            prop_assert_eq!(rx.check(&f), E2eVerdict::Ok { lost: 0 });
        }

        #[test]
        fn the_receiver_counts_every_gap_of_a_random_loss_pattern(
            keep in proptest::collection::vec(any::<bool>(), 1..600), start: u8,
        ) {
            let p = levels();
            let mut rx = E2eReceiver::new(p.clone());
            let first = keep.iter().position(|&k| k);
            let last = keep.iter().rposition(|&k| k);
            for (i, &k) in keep.iter().enumerate() {
                if k {
                    let v = rx.check(&frame(&p, start.wrapping_add(i as u8), 20.0));
                    prop_assert!(v.accepted() || v == E2eVerdict::Repeated);
                }
            }
            let c = rx.counts();
            if let (Some(first), Some(last)) = (first, last) {
                let span = (last - first + 1) as u64;
                let kept = keep.iter().filter(|&&k| k).count() as u64;
                // Gaps of at most 128 frames are counted exactly.
                let max_gap = keep[first..=last].split(|&k| k).map(|g| g.len()).max().unwrap_or(0);
                if max_gap < 128 {
                    prop_assert_eq!(c.ok, kept);
                    prop_assert_eq!(c.lost, span - kept);
                    prop_assert_eq!(c.repeated, 0);
                }
            }
        }
    }
}
