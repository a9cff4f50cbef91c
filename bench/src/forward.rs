//! The forwarder of `bench run --iface A --diag-iface B`: the bench as the only path between
//! two SocketCAN interfaces, the plant emulator's (A) and the diag node's (B), with the
//! scenario's bus faults applied on the way (the same [`BusFaultInjector`] as the lockstep bus).
//!
//! Sans-IO: [`Forwarder::on_frame`] takes a frame received on one side with its time (bench
//! ns) and yields what crosses to which side now; [`Forwarder::poll`] at
//! [`Forwarder::next_wakeup_ns`] yields the delayed frames now due and a babbling node's
//! frames. The tokio shell around it (sockets, timers) is `crate::live`.
//!
//! A frame received on the emulator's interface was sent by the emulator
//! ([`Sender::Emulator`]) and crosses to the diag node's interface; one received on the diag
//! node's interface crosses to the emulator's ([`Sender::DiagNode`]); a babbling node's frames
//! go to both. Error frames are not forwarded: they report the state of the controller that
//! received them, not a frame another node sent (a CAN gateway does not forward them either).

use tankbench_dbc::CanFrame;
use tankbench_rig::Setup;

use crate::bus_fault::{BusFaultCounts, BusFaultError, BusFaultInjector};
use crate::lockstep::Sender;

/// One of the two interfaces the forwarder joins.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// The plant emulator's interface (`--iface`).
    Emulator,
    /// The diag node's interface (`--diag-iface`).
    DiagNode,
}

/// Frames seen by the forwarder that it does not forward.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NotForwarded {
    /// Error frames received (per side: emulator's, diag node's interface).
    pub error_frames: [u64; 2],
}

/// The sans-IO forwarder between the emulator's and the diag node's interface.
#[derive(Debug)]
pub struct Forwarder {
    /// The scenario's bus faults (`None`: none, every frame crosses as received).
    injector: Option<BusFaultInjector>,
    crossed: Vec<(Sender, CanFrame)>,
    not_forwarded: NotForwarded,
}

impl Forwarder {
    /// The forwarder of a setup's bus faults, on bench time (ns since the session started,
    /// the time base of the nodes and of the scenario's `at_s`).
    pub fn new(setup: &Setup) -> Result<Forwarder, BusFaultError> {
        Ok(Forwarder {
            injector: BusFaultInjector::new(
                &setup.scenario.bus_faults,
                &setup.rig().bus,
                setup.scenario.seed,
                0,
            )?,
            crossed: Vec::with_capacity(16),
            not_forwarded: NotForwarded::default(),
        })
    }

    /// What the bus fault injector did so far (`None` without bus faults).
    pub fn bus_fault_counts(&self) -> Option<BusFaultCounts> {
        self.injector.as_ref().map(BusFaultInjector::counts)
    }

    /// Frames received and not forwarded.
    pub fn not_forwarded(&self) -> NotForwarded {
        self.not_forwarded
    }

    /// When [`Forwarder::poll`] has frames to cross (`u64::MAX`: never).
    pub fn next_wakeup_ns(&self) -> u64 {
        self.injector
            .as_ref()
            .map_or(u64::MAX, BusFaultInjector::next_wakeup_ns)
    }

    /// `frame` was received on `from` at `t_ns` (bench time): what crosses now is appended to
    /// `out` as (the side it goes to, the frame), in the order it crosses.
    pub fn on_frame(
        &mut self,
        t_ns: u64,
        from: Side,
        frame: CanFrame,
        out: &mut Vec<(Side, CanFrame)>,
    ) {
        if frame.error {
            self.not_forwarded.error_frames[from as usize] += 1;
            return;
        }
        let sender = match from {
            Side::Emulator => Sender::Emulator,
            Side::DiagNode => Sender::DiagNode,
        };
        match self.injector.as_mut() {
            None => out.push((to(sender)[0], frame)),
            Some(inj) => {
                inj.transmit(t_ns, sender, frame, &mut self.crossed);
                route(&mut self.crossed, out);
            }
        }
    }

    /// Frames that cross at `t_ns` of their own (delayed frames now due, babble), appended to
    /// `out` as in [`Forwarder::on_frame`].
    pub fn poll(&mut self, t_ns: u64, out: &mut Vec<(Side, CanFrame)>) {
        if let Some(inj) = self.injector.as_mut() {
            inj.poll(t_ns, &mut self.crossed);
            route(&mut self.crossed, out);
        }
    }
}

/// The sides a sender's frames go to: the other node's (both, for a babbling node's).
fn to(sender: Sender) -> &'static [Side] {
    match sender {
        Sender::Emulator => &[Side::DiagNode],
        Sender::DiagNode => &[Side::Emulator],
        Sender::Babbler => &[Side::DiagNode, Side::Emulator],
    }
}

fn route(crossed: &mut Vec<(Sender, CanFrame)>, out: &mut Vec<(Side, CanFrame)>) {
    for (sender, f) in crossed.drain(..) {
        out.extend(to(sender).iter().map(|&side| (side, f)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use diag_node::diagnosis::Calibration;

    /// A setup of the bundled rig with `faults` (TOML `[[fault]]` tables).
    fn setup(faults: &str) -> Setup {
        let src = tankbench_rig::SourceFile {
            path: "fwd.toml".into(),
            text: format!(
                "name = \"fwd\"\nduration_s = 60\nseed = 9\n\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n{faults}"
            ),
        };
        let (s, rig) = tankbench_rig::Scenario::from_source(&src, None).unwrap();
        Setup::from_parts(s, rig, Calibration::bundled()).unwrap()
    }

    fn levels(seq: u8) -> CanFrame {
        CanFrame::new(0x100, &[seq, 0, 0, 0, 0, 0, 0, 0])
    }

    fn cmd() -> CanFrame {
        CanFrame::new(0x200, &[1, 2, 3, 4, 5])
    }

    #[test]
    fn without_bus_faults_every_frame_crosses_to_the_other_side_unchanged() {
        let mut fwd = Forwarder::new(&setup("")).unwrap();
        assert!(fwd.bus_fault_counts().is_none());
        assert_eq!(fwd.next_wakeup_ns(), u64::MAX);
        let mut out = Vec::new();
        fwd.on_frame(1, Side::Emulator, levels(1), &mut out);
        fwd.on_frame(2, Side::DiagNode, cmd(), &mut out);
        fwd.on_frame(3, Side::Emulator, levels(2), &mut out);
        assert_eq!(
            out,
            vec![
                (Side::DiagNode, levels(1)),
                (Side::Emulator, cmd()),
                (Side::DiagNode, levels(2)),
            ]
        );
    }

    #[test]
    fn sensor_frame_loss_drops_only_the_emulators_frames_on_their_way_to_the_diag_node() {
        let mut fwd = Forwarder::new(&setup(
            "[[fault]]\nkind = \"bus\"\nat_s = 0\nmessages = [\"PlantLevels\"]\nsender = \"emulator\"\nloss_rate = 0.2\n",
        ))
        .unwrap();
        let mut out = Vec::new();
        for k in 0..5000u64 {
            fwd.on_frame(k * 100_000_000, Side::Emulator, levels(k as u8), &mut out);
            fwd.on_frame(k * 100_000_000 + 1, Side::DiagNode, cmd(), &mut out);
        }
        let c = fwd.bus_fault_counts().unwrap();
        assert_eq!(c.selected, 5000);
        assert!((800..1200).contains(&c.dropped), "{c:?}");
        let to_diag = out.iter().filter(|(s, _)| *s == Side::DiagNode).count() as u64;
        let to_emu = out.iter().filter(|(s, _)| *s == Side::Emulator).count();
        assert_eq!(to_diag, 5000 - c.dropped);
        assert_eq!(to_emu, 5000, "the diag node's frames are not selected");
        assert!(
            out.iter()
                .all(|(s, f)| (*s == Side::DiagNode) == (f.id == 0x100))
        );
    }

    #[test]
    fn a_silent_sensor_node_is_silent_on_the_diag_side_from_its_onset() {
        let mut fwd = Forwarder::new(&setup(
            "[[fault]]\nkind = \"bus\"\nat_s = 30\nsender = \"emulator\"\nsilent = true\n",
        ))
        .unwrap();
        let mut out = Vec::new();
        for t_s in 0..60u64 {
            fwd.on_frame(t_s * 1_000_000_000, Side::Emulator, levels(0), &mut out);
        }
        assert_eq!(out.len(), 30);
        assert_eq!(fwd.bus_fault_counts().unwrap().dropped, 30);
    }

    #[test]
    fn delayed_frames_cross_when_polled_at_their_wakeup() {
        let mut fwd = Forwarder::new(&setup(
            "[[fault]]\nkind = \"bus\"\nat_s = 0\nsender = \"diag_node\"\ndelay_ms = 5\n",
        ))
        .unwrap();
        let mut out = Vec::new();
        fwd.on_frame(1_000_000, Side::DiagNode, cmd(), &mut out);
        assert!(out.is_empty());
        assert_eq!(fwd.next_wakeup_ns(), 6_000_000);
        fwd.poll(5_999_999, &mut out);
        assert!(out.is_empty());
        fwd.poll(6_000_000, &mut out);
        assert_eq!(out, vec![(Side::Emulator, cmd())]);
        assert_eq!(fwd.next_wakeup_ns(), u64::MAX);
    }

    #[test]
    fn a_babbling_nodes_frames_go_to_both_sides() {
        let mut fwd = Forwarder::new(&setup(
            "[[fault]]\nkind = \"bus\"\nat_s = 1\nuntil_s = 1.01\nbabble_id = 0\nbabble_period_ms = 1\n",
        ))
        .unwrap();
        let mut out = Vec::new();
        assert_eq!(fwd.next_wakeup_ns(), 1_000_000_000);
        fwd.poll(2_000_000_000, &mut out);
        assert_eq!(out.len(), 20, "10 frames, each to both sides");
        let to_diag = out.iter().filter(|(s, _)| *s == Side::DiagNode).count();
        assert_eq!(to_diag, 10);
        assert!(out.iter().all(|(_, f)| f.id == 0 && f.dlc == 8));
        assert_eq!(fwd.bus_fault_counts().unwrap().babbled, 10);
    }

    #[test]
    fn error_frames_are_counted_and_not_forwarded() {
        let mut fwd = Forwarder::new(&setup("")).unwrap();
        let mut err = CanFrame::new(0x4, &[0; 8]);
        err.error = true;
        let mut out = Vec::new();
        fwd.on_frame(0, Side::DiagNode, err, &mut out);
        fwd.on_frame(0, Side::DiagNode, err, &mut out);
        fwd.on_frame(0, Side::Emulator, err, &mut out);
        assert!(out.is_empty());
        assert_eq!(fwd.not_forwarded().error_frames, [1, 2]);
    }
}
