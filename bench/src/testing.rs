//! Test support shared by the bench's unit tests and the end-to-end tests in `tests/` (feature
//! `test-support`): deterministic synthetic bus traffic.

use tankbench_dbc::msg::MESSAGES;
use tankbench_dbc::{CanFrame, TimedFrame};

/// splitmix64: deterministic test data without a rand dependency.
struct Mix(u64);
impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// A bus-like mix: every DBC message with random payloads, plus unknown IDs, wrong DLCs,
/// RTR, error and extended frames; t_ns strictly increasing.
pub fn synthetic_bus(n: usize, seed: u64) -> Vec<TimedFrame> {
    let mut rng = Mix(seed);
    let mut t_ns = 1_000_000u64;
    (0..n)
        .map(|i| {
            t_ns += 1 + rng.next() % 20_000_000;
            let data = rng.next().to_le_bytes();
            let pick = rng.next() % 100;
            let frame = if pick < 85 {
                let m = &MESSAGES[i % MESSAGES.len()];
                let mut f = CanFrame::new(m.id, &data[..usize::from(m.dlc)]);
                f.extended = m.extended;
                f
            } else if pick < 89 {
                CanFrame::new(0x123, &data[..(rng.next() % 9) as usize]) // unknown id
            } else if pick < 93 {
                let m = &MESSAGES[(rng.next() as usize) % MESSAGES.len()];
                let dlc = (usize::from(m.dlc) + 1 + (rng.next() % 7) as usize) % 9;
                CanFrame::new(m.id, &data[..dlc]) // wrong dlc (never the DBC one)
            } else if pick < 95 {
                let m = &MESSAGES[0];
                CanFrame {
                    rtr: true,
                    ..CanFrame::new(m.id, &[])
                }
            } else if pick < 97 {
                CanFrame {
                    error: true,
                    ..CanFrame::new(0x4, &data)
                }
            } else {
                CanFrame::try_new(0x18DA_F110, true, &data[..8]).unwrap()
            };
            TimedFrame { t_ns, frame }
        })
        .collect()
}
