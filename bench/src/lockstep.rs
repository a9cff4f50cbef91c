//! The lockstep run: the plant emulator and the diag node in one process, over the in-memory
//! bus, in simulated time, as fast as the CPU goes.
//!
//! Each step: take the earliest wake-up of the two nodes, poll the nodes due then, and deliver
//! every frame they send to the other node at that same instant (a node never receives its
//! own frames, as on SocketCAN with `CAN_RAW_RECV_OWN_MSGS` off). Frames sent in reaction are
//! delivered in the same instant, in order. Every frame is handed to the [`FrameSink`] (the
//! recorder and the scorer) in the order it crossed the bus. Deterministic: same scenario, same
//! frames, same bytes.
//!
//! With bus faults in the scenario, every frame a node sends goes through the
//! [`BusFaultInjector`] first, and only what crosses is delivered and handed to the sink (lost
//! frames not at all, corrupted ones corrupted, delayed ones later, a babbling node's frames
//! from [`Sender::Babbler`] to both nodes): the recording is what a candump of the bus would
//! show. Without bus faults there is no injector and no work for one.

use diag_node::DiagNode;
use plant_emulator::node::EmulatorNode;
use tankbench_dbc::{CanFrame, Node};
use tankbench_rig::Setup;

use crate::bus_fault::{BusFaultCounts, BusFaultError, BusFaultInjector};

/// Who sent a frame on the in-memory bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sender {
    Emulator,
    DiagNode,
    /// A babbling node of a bus fault: its frames reach both nodes.
    Babbler,
}

/// Receives every frame that crosses the bus, in order.
pub trait FrameSink {
    type Error;
    fn on_frame(&mut self, t_ns: u64, frame: &CanFrame, sender: Sender) -> Result<(), Self::Error>;
}

/// The two nodes of a lockstep run.
pub struct Lockstep {
    pub emulator: EmulatorNode,
    pub diag: DiagNode,
    /// The in-memory bus: frames in flight at the current instant, in order.
    bus: std::collections::VecDeque<(Sender, CanFrame)>,
    tx: Vec<CanFrame>,
    /// The scenario's bus faults between the nodes (`None`: none, the fast path).
    injector: Option<BusFaultInjector>,
    /// Frames through the injector, crossing the bus at the current instant.
    crossed: Vec<(Sender, CanFrame)>,
    end_ns: u64,
    now_ns: u64,
}

/// Why a lockstep run could not start.
#[derive(Debug, thiserror::Error)]
pub enum LockstepError {
    #[error("plant: {0}")]
    Plant(#[from] plant_emulator::model::ParamError),
    #[error("diag node: {0}")]
    Node(#[from] diag_node::config::ConfigError),
    #[error("bus faults: {0}")]
    BusFault(#[from] BusFaultError),
}

impl Lockstep {
    /// Build both nodes of a setup. Time on this bus is the setup's UTC time base plus the
    /// simulated time (ns since the epoch), as a live capture's is.
    pub fn new(setup: &Setup) -> Result<Self, LockstepError> {
        Ok(Lockstep {
            emulator: setup.emulator_node()?,
            diag: setup.diag_node()?,
            bus: std::collections::VecDeque::with_capacity(16),
            tx: Vec::with_capacity(16),
            injector: BusFaultInjector::new(
                &setup.scenario.bus_faults,
                &setup.rig().bus,
                setup.scenario.seed,
                setup.scenario.start_utc_ns,
            )?,
            crossed: Vec::with_capacity(16),
            end_ns: setup.end_ns(),
            now_ns: setup.scenario.start_utc_ns,
        })
    }

    /// Time reached on the bus's clock, ns since the epoch.
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// The end of the run on the bus's clock, ns.
    pub fn end_ns(&self) -> u64 {
        self.end_ns
    }

    /// What the bus fault injector did so far (`None` without bus faults).
    pub fn bus_fault_counts(&self) -> Option<BusFaultCounts> {
        self.injector.as_ref().map(BusFaultInjector::counts)
    }

    /// Run until `until_ns` on the bus's clock (capped at the scenario's end). Returns false
    /// once the end is reached.
    pub fn run_until<S: FrameSink>(
        &mut self,
        until_ns: u64,
        sink: &mut S,
    ) -> Result<bool, S::Error> {
        let until = until_ns.min(self.end_ns);
        loop {
            let mut t = self
                .emulator
                .next_wakeup_ns()
                .min(self.diag.next_wakeup_ns());
            if let Some(inj) = &self.injector {
                t = t.min(inj.next_wakeup_ns());
            }
            if t > until {
                self.now_ns = until;
                return Ok(until < self.end_ns);
            }
            self.now_ns = t;
            if let Some(inj) = self.injector.as_mut()
                && inj.next_wakeup_ns() <= t
            {
                inj.poll(t, &mut self.crossed);
                for (sender, f) in std::mem::take(&mut self.crossed) {
                    self.deliver(t, sender, &f, sink)?;
                }
            }
            if self.emulator.next_wakeup_ns() <= t {
                self.emulator.poll(t, &mut self.tx);
                for f in self.tx.drain(..) {
                    self.bus.push_back((Sender::Emulator, f));
                }
            }
            if self.diag.next_wakeup_ns() <= t {
                self.diag.poll(t, &mut self.tx);
                for f in self.tx.drain(..) {
                    self.bus.push_back((Sender::DiagNode, f));
                }
            }
            while let Some((sender, f)) = self.bus.pop_front() {
                match self.injector.as_mut() {
                    None => self.deliver(t, sender, &f, sink)?,
                    Some(inj) => {
                        let mut crossed = std::mem::take(&mut self.crossed);
                        inj.transmit(t, sender, f, &mut crossed);
                        for (s, g) in crossed.drain(..) {
                            self.deliver(t, s, &g, sink)?;
                        }
                        self.crossed = crossed;
                    }
                }
            }
        }
    }

    /// `f` crosses the bus at `t`: the sink sees it, the other node (both, for a babbler's)
    /// receives it, and what they send in reaction joins the bus's queue.
    #[inline]
    fn deliver<S: FrameSink>(
        &mut self,
        t: u64,
        sender: Sender,
        f: &CanFrame,
        sink: &mut S,
    ) -> Result<(), S::Error> {
        sink.on_frame(t, f, sender)?;
        if sender != Sender::DiagNode {
            self.diag.on_frame(t, f, &mut self.tx);
            for g in self.tx.drain(..) {
                self.bus.push_back((Sender::DiagNode, g));
            }
        }
        if sender != Sender::Emulator {
            self.emulator.on_frame(t, f, &mut self.tx);
            for g in self.tx.drain(..) {
                self.bus.push_back((Sender::Emulator, g));
            }
        }
        Ok(())
    }

    /// Run to the end of the scenario.
    pub fn run<S: FrameSink>(&mut self, sink: &mut S) -> Result<(), S::Error> {
        self.run_until(self.end_ns, sink).map(|_| ())
    }
}
