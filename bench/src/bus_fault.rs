//! The bus fault injector: a scenario's bus faults (`[[fault]] kind = "bus"`,
//! [`tankbench_rig::bus_fault::BusFaultSpec`]) applied to the frames between the nodes.
//!
//! Sans-IO: time is passed in (ns on the bus's clock), randomness is one ChaCha8 stream seeded
//! from the scenario's seed, so a rerun crosses the bus with the same frames, byte for byte.
//! The lockstep runner hands every frame a node sends to [`BusFaultInjector::transmit`] and
//! delivers (and records) only what comes out: a lost frame never crosses, a corrupted one
//! crosses corrupted, a delayed one crosses later ([`BusFaultInjector::poll`] at
//! [`BusFaultInjector::next_wakeup_ns`]), a babbling node's frames cross from their own sender.
//!
//! Per frame, every active fault that selects it (message and sender) acts in turn: loss (or
//! `silent`) ends it; corruption flips one random payload bit; duplication sends it twice;
//! delays add up; reordering holds it until the sender's next frame the same fault selects has
//! crossed. Babble frames are not themselves subject to the faults.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tankbench_dbc::CanFrame;
use tankbench_dbc::generic::Database;
use tankbench_rig::bus_fault::{BusFaultSpec, BusSender, MAX_BUS_FAULTS};

use crate::lockstep::Sender;

/// What the injector did, for `summary.json` (`bus_faults`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BusFaultCounts {
    /// Frames a fault selected while active (each counted once).
    pub selected: u64,
    /// Selected frames lost (loss or a silent selection): they never crossed the bus.
    pub dropped: u64,
    /// Frames that crossed with one payload bit flipped.
    pub corrupted: u64,
    /// Frames that crossed twice.
    pub duplicated: u64,
    /// Frames that crossed later than sent (delay or jitter).
    pub delayed: u64,
    /// Frames held back and crossed after the sender's next frame.
    pub reordered: u64,
    /// Frames of a babbling node that crossed.
    pub babbled: u64,
}

/// A bus fault that cannot act on this bus.
#[derive(Debug, thiserror::Error)]
pub enum BusFaultError {
    #[error("fault[{index}].messages: no message {name:?} in the bus's DBC")]
    UnknownMessage { index: usize, name: String },
    #[error("{0} bus faults: at most {MAX_BUS_FAULTS} (one bit each in a frame's selection)")]
    TooMany(usize),
}

/// One fault, resolved against the bus and the time base.
#[derive(Clone, Debug)]
struct Resolved {
    start_ns: u64,
    end_ns: u64,
    /// (ID, extended) selected; empty: every frame.
    ids: Vec<(u32, bool)>,
    sender: Option<Sender>,
    loss: f64,
    corrupt: f64,
    duplicate: f64,
    reorder: f64,
    silent: bool,
    delay_ns: u64,
    jitter_ns: u64,
    babble: Option<Babble>,
}

#[derive(Clone, Copy, Debug)]
struct Babble {
    id: Option<u32>,
    period_ns: f64,
    /// Babble frames sent so far: the next one is due at start + k * period.
    k: u64,
}

impl Resolved {
    fn selects(&self, sender: Sender, f: &CanFrame) -> bool {
        self.sender.is_none_or(|s| s == sender)
            && (self.ids.is_empty() || self.ids.contains(&(f.id, f.extended)))
    }

    fn active(&self, t_ns: u64) -> bool {
        t_ns >= self.start_ns && t_ns < self.end_ns
    }

    fn next_babble_ns(&self) -> Option<u64> {
        let b = self.babble?;
        let t = self.start_ns + (b.k as f64 * b.period_ns).round() as u64;
        (t < self.end_ns).then_some(t)
    }
}

/// A frame on its way: what to do when it crosses.
#[derive(Clone, Copy, Debug)]
struct InFlight {
    sender: Sender,
    frame: CanFrame,
    duplicate: bool,
    /// The fault that holds it back for reordering.
    reorder: Option<usize>,
    /// The faults that select it (bit i: fault i), whose held frame it releases.
    selected_by: u64,
}

/// A delayed frame in the queue, due at `due_ns` (ties in the order sent).
#[derive(Clone, Copy, Debug)]
struct Delayed {
    due_ns: u64,
    seq: u64,
    f: InFlight,
}

impl PartialEq for Delayed {
    fn eq(&self, o: &Self) -> bool {
        (self.due_ns, self.seq) == (o.due_ns, o.seq)
    }
}
impl Eq for Delayed {}
impl PartialOrd for Delayed {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Delayed {
    /// Reversed: the earliest is the heap's top.
    fn cmp(&self, o: &Self) -> Ordering {
        (o.due_ns, o.seq).cmp(&(self.due_ns, self.seq))
    }
}

/// The injector of a scenario's bus faults.
#[derive(Clone, Debug)]
pub struct BusFaultInjector {
    faults: Vec<Resolved>,
    rng: ChaCha8Rng,
    delayed: BinaryHeap<Delayed>,
    seq: u64,
    /// Per fault, per sender (emulator, diag node): the frame held back for reordering.
    held: Vec<[Option<InFlight>; 2]>,
    counts: BusFaultCounts,
}

fn slot(s: Sender) -> usize {
    match s {
        Sender::Emulator => 0,
        Sender::DiagNode | Sender::Babbler => 1,
    }
}

impl BusFaultInjector {
    /// The injector of `specs` on `bus`, times relative to `start_ns` on the bus's clock; `None`
    /// when there are no bus faults (the lockstep runner's fast path).
    pub fn new(
        specs: &[BusFaultSpec],
        bus: &Database,
        seed: u64,
        start_ns: u64,
    ) -> Result<Option<BusFaultInjector>, BusFaultError> {
        if specs.is_empty() {
            return Ok(None);
        }
        if specs.len() > MAX_BUS_FAULTS {
            return Err(BusFaultError::TooMany(specs.len()));
        }
        let ns = |s: f64| start_ns.saturating_add((s * 1e9).round() as u64);
        let mut faults = Vec::with_capacity(specs.len());
        for s in specs {
            let mut ids = Vec::with_capacity(s.messages.len());
            for name in &s.messages {
                let m = bus
                    .message_by_name(name)
                    .ok_or_else(|| BusFaultError::UnknownMessage {
                        index: s.table_index,
                        name: name.clone(),
                    })?;
                ids.push((m.id, m.extended));
            }
            faults.push(Resolved {
                start_ns: ns(s.at_s),
                end_ns: s.until_s.map_or(u64::MAX, ns),
                ids,
                sender: s.sender.map(|b| match b {
                    BusSender::Emulator => Sender::Emulator,
                    BusSender::DiagNode => Sender::DiagNode,
                }),
                loss: s.loss_rate,
                corrupt: s.corrupt_rate,
                duplicate: s.duplicate_rate,
                reorder: s.reorder_rate,
                silent: s.silent,
                delay_ns: (s.delay_ms * 1e6).round() as u64,
                jitter_ns: (s.jitter_ms * 1e6).round() as u64,
                babble: s
                    .babble_id
                    .as_ref()
                    .zip(s.babble_period_ms)
                    .map(|(id, p)| Babble {
                        id: id.fixed(),
                        period_ns: p * 1e6,
                        k: 0,
                    }),
            });
        }
        Ok(Some(BusFaultInjector {
            held: vec![[None, None]; faults.len()],
            faults,
            // The sensor noise uses the seed as it is: a stream of its own for the bus.
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xB0_5F_A0_17_B0_5F_A0_17),
            delayed: BinaryHeap::new(),
            seq: 0,
            counts: BusFaultCounts::default(),
        }))
    }

    /// What the injector did so far.
    pub fn counts(&self) -> BusFaultCounts {
        self.counts
    }

    /// When a delayed frame or a babble frame is next due (`u64::MAX`: never).
    pub fn next_wakeup_ns(&self) -> u64 {
        let babble = self
            .faults
            .iter()
            .filter_map(Resolved::next_babble_ns)
            .min();
        let delayed = self.delayed.peek().map(|d| d.due_ns);
        babble.into_iter().chain(delayed).min().unwrap_or(u64::MAX)
    }

    /// Frames that cross the bus at `t_ns` of their own: delayed frames now due, then babble
    /// frames due, appended to `out` in the order they cross.
    pub fn poll(&mut self, t_ns: u64, out: &mut Vec<(Sender, CanFrame)>) {
        while self.delayed.peek().is_some_and(|d| d.due_ns <= t_ns) {
            if let Some(d) = self.delayed.pop() {
                self.cross(d.f, out);
            }
        }
        for i in 0..self.faults.len() {
            while self.faults[i].next_babble_ns().is_some_and(|b| b <= t_ns) {
                let Some(b) = self.faults[i].babble.as_mut() else {
                    break;
                };
                b.k += 1;
                let id = b.id.unwrap_or_else(|| self.rng.random_range(0..=0x7FF));
                let data: [u8; 8] = self.rng.random();
                out.push((Sender::Babbler, CanFrame::new(id, &data)));
                self.counts.babbled += 1;
            }
        }
    }

    /// A node sends `frame` at `t_ns`: what crosses the bus now is appended to `out` (nothing
    /// when it is lost or delayed, the frame and a held-back one after it, ...).
    pub fn transmit(
        &mut self,
        t_ns: u64,
        sender: Sender,
        mut frame: CanFrame,
        out: &mut Vec<(Sender, CanFrame)>,
    ) {
        let mut f = InFlight {
            sender,
            frame,
            duplicate: false,
            reorder: None,
            selected_by: 0,
        };
        let mut delay_ns = 0u64;
        let mut selected = false;
        for (i, r) in self.faults.iter().enumerate() {
            if !r.selects(sender, &frame) {
                continue;
            }
            f.selected_by |= 1 << i;
            if !r.active(t_ns) {
                continue;
            }
            selected = true;
            let rng = &mut self.rng;
            if r.silent || (r.loss > 0.0 && rng.random_bool(r.loss)) {
                self.counts.selected += 1;
                self.counts.dropped += 1;
                return;
            }
            let bits = u32::from(frame.dlc.min(8)) * 8;
            if r.corrupt > 0.0 && bits > 0 && rng.random_bool(r.corrupt) {
                let bit = rng.random_range(0..bits);
                frame.data[(bit / 8) as usize] ^= 1 << (bit % 8);
                self.counts.corrupted += 1;
            }
            if r.duplicate > 0.0 && rng.random_bool(r.duplicate) {
                f.duplicate = true;
            }
            if r.reorder > 0.0 && f.reorder.is_none() && rng.random_bool(r.reorder) {
                f.reorder = Some(i);
            }
            delay_ns += r.delay_ns;
            if r.jitter_ns > 0 {
                delay_ns += rng.random_range(0..r.jitter_ns);
            }
        }
        self.counts.selected += u64::from(selected);
        f.frame = frame;
        if delay_ns > 0 {
            self.counts.delayed += 1;
            self.seq += 1;
            self.delayed.push(Delayed {
                due_ns: t_ns.saturating_add(delay_ns),
                seq: self.seq,
                f,
            });
        } else {
            self.cross(f, out);
        }
    }

    /// `f` reaches the bus: held back for reordering, or crosses (twice when duplicated),
    /// followed by the frames its faults held back from its sender.
    fn cross(&mut self, f: InFlight, out: &mut Vec<(Sender, CanFrame)>) {
        let s = slot(f.sender);
        if let Some(i) = f.reorder
            && self.held[i][s].is_none()
        {
            self.held[i][s] = Some(InFlight { reorder: None, ..f });
            self.counts.reordered += 1;
            return;
        }
        self.emit(f, out);
        let mut mask = f.selected_by;
        while mask != 0 {
            let i = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            if let Some(h) = self.held[i][s].take() {
                self.emit(h, out);
            }
        }
    }

    fn emit(&mut self, f: InFlight, out: &mut Vec<(Sender, CanFrame)>) {
        out.push((f.sender, f.frame));
        if f.duplicate {
            out.push((f.sender, f.frame));
            self.counts.duplicated += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn injector(toml_text: &str, seed: u64) -> BusFaultInjector {
        let spec: BusFaultSpec = toml::from_str(toml_text).unwrap();
        BusFaultInjector::new(&[spec], &Database::bundled(), seed, 0)
            .unwrap()
            .unwrap()
    }

    fn levels(seq: u8) -> CanFrame {
        CanFrame::new(0x100, &[seq, 0, 0, 0, 0, 0, 0, 0])
    }

    #[test]
    fn no_bus_fault_builds_no_injector() {
        assert!(
            BusFaultInjector::new(&[], &Database::bundled(), 1, 0)
                .unwrap()
                .is_none()
        );
    }

    #[test]
    fn loss_drops_about_its_rate_of_the_selected_frames_only_and_reruns_are_identical() {
        let run = |seed| {
            let mut inj = injector(
                "at_s = 0\nmessages = [\"PlantLevels\"]\nloss_rate = 0.2",
                seed,
            );
            let mut out = Vec::new();
            for k in 0..10_000u64 {
                inj.transmit(k * 100_000_000, Sender::Emulator, levels(k as u8), &mut out);
                let inflow = CanFrame::new(0x101, &[0; 5]);
                inj.transmit(k * 100_000_000, Sender::Emulator, inflow, &mut out);
            }
            (inj.counts(), out)
        };
        let (c, out) = run(7);
        assert_eq!(c.selected, 10_000);
        assert!((1_800..2_200).contains(&c.dropped), "{c:?}");
        assert_eq!(out.len() as u64, 20_000 - c.dropped);
        assert_eq!(out.iter().filter(|(_, f)| f.id == 0x101).count(), 10_000);
        assert_eq!(run(7), (c, out.clone()), "same seed, same frames");
        assert_ne!(run(8).1, out, "another seed, other losses");
    }

    #[test]
    fn a_fault_acts_only_inside_its_window_and_on_its_sender() {
        let mut inj = injector(
            "at_s = 1\nuntil_s = 2\nsender = \"emulator\"\nsilent = true",
            0,
        );
        let mut out = Vec::new();
        for t_ms in [0u64, 999, 1000, 1500, 1999, 2000] {
            inj.transmit(t_ms * 1_000_000, Sender::Emulator, levels(0), &mut out);
            inj.transmit(
                t_ms * 1_000_000,
                Sender::DiagNode,
                CanFrame::new(0x200, &[0; 5]),
                &mut out,
            );
        }
        assert_eq!(inj.counts().dropped, 3);
        assert_eq!(
            out.iter().filter(|(s, _)| *s == Sender::Emulator).count(),
            3
        );
        assert_eq!(
            out.iter().filter(|(s, _)| *s == Sender::DiagNode).count(),
            6
        );
    }

    #[test]
    fn corruption_flips_exactly_one_payload_bit() {
        let mut inj = injector("at_s = 0\ncorrupt_rate = 1", 3);
        let mut out = Vec::new();
        for k in 0..=255u8 {
            inj.transmit(u64::from(k), Sender::Emulator, levels(k), &mut out);
        }
        assert_eq!(inj.counts().corrupted, 256);
        for (k, (_, f)) in out.iter().enumerate() {
            let orig = levels(k as u8);
            let flipped: u32 = (0..8)
                .map(|b| (f.data[b] ^ orig.data[b]).count_ones())
                .sum();
            assert_eq!(flipped, 1, "frame {k}");
            assert_eq!((f.id, f.dlc), (orig.id, orig.dlc));
        }
    }

    #[test]
    fn delay_and_jitter_hold_frames_until_due_and_poll_releases_them_in_order() {
        let mut inj = injector("at_s = 0\ndelay_ms = 5\njitter_ms = 2", 1);
        let mut out = Vec::new();
        inj.transmit(0, Sender::Emulator, levels(1), &mut out);
        inj.transmit(0, Sender::Emulator, levels(2), &mut out);
        assert!(out.is_empty());
        let due = inj.next_wakeup_ns();
        assert!((5_000_000..7_000_000).contains(&due), "{due}");
        inj.poll(due - 1, &mut out);
        assert!(out.is_empty());
        inj.poll(7_000_000, &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(inj.counts().delayed, 2);
        assert_eq!(inj.next_wakeup_ns(), u64::MAX);
    }

    #[test]
    fn reordering_swaps_a_frame_with_the_senders_next_selected_frame() {
        let mut inj = injector(
            "at_s = 0\nmessages = [\"PlantLevels\"]\nreorder_rate = 1",
            1,
        );
        let mut out = Vec::new();
        inj.transmit(0, Sender::Emulator, levels(1), &mut out);
        inj.transmit(0, Sender::Emulator, CanFrame::new(0x101, &[0; 5]), &mut out);
        assert_eq!(
            out.len(),
            1,
            "PlantInflow is not selected: it does not release the hold"
        );
        inj.transmit(1, Sender::Emulator, levels(2), &mut out);
        let seqs: Vec<u8> = out
            .iter()
            .filter(|(_, f)| f.id == 0x100)
            .map(|(_, f)| f.data[0])
            .collect();
        assert_eq!(seqs, vec![2, 1]);
        assert_eq!(inj.counts().reordered, 1);
    }

    #[test]
    fn duplication_sends_a_frame_twice() {
        let mut inj = injector("at_s = 0\nduplicate_rate = 1", 1);
        let mut out = Vec::new();
        inj.transmit(0, Sender::DiagNode, CanFrame::new(0x200, &[1; 5]), &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(out[0], out[1]);
        assert_eq!(inj.counts().duplicated, 1);
    }

    #[test]
    fn a_babbling_node_sends_on_its_period_inside_its_window() {
        let mut inj = injector(
            "at_s = 1\nuntil_s = 1.01\nbabble_id = 0\nbabble_period_ms = 0.1",
            1,
        );
        let mut out = Vec::new();
        assert_eq!(inj.next_wakeup_ns(), 1_000_000_000);
        while inj.next_wakeup_ns() != u64::MAX {
            let t = inj.next_wakeup_ns();
            inj.poll(t, &mut out);
        }
        assert_eq!(out.len(), 100, "10 ms of one frame every 0.1 ms");
        assert!(
            out.iter()
                .all(|(s, f)| *s == Sender::Babbler && f.id == 0 && f.dlc == 8)
        );
        assert_eq!(inj.counts().babbled, 100);
        let mut random = injector("at_s = 0\nbabble_id = \"random\"\nbabble_period_ms = 1", 1);
        let mut out = Vec::new();
        random.poll(999_999_999, &mut out);
        assert_eq!(out.len(), 1000);
        let distinct: std::collections::BTreeSet<u32> = out.iter().map(|(_, f)| f.id).collect();
        assert!(distinct.len() > 300 && distinct.iter().all(|&id| id <= 0x7FF));
    }
}
