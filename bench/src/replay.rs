//! `bench replay`: the diagnosis offline over a recording, with the same code as the live
//! diag node (a fresh [`DiagNode`]), and the check that a lockstep session replays exactly.
//!
//! The recording's frames are split by sender: the diag node's own frames (the rig's pump
//! command message, and the tank.dbc status messages on the bus: DiagStatus, DiagEstimate,
//! DiagCounters, DiagHeartbeat) are the reference and are not fed to the node; every other
//! frame (plant, ground truth, bench) is delivered in recording order. The rig, scenario and
//! calibration come from the recording ([`crate::recorded`]) unless given. The order of the lockstep run ([`crate::lockstep`]) is
//! reproduced: before the frames of time `t` are delivered the node is polled at each of its
//! wake-ups `w <= t` (at `w` itself, as the lockstep loop does), and after the last frame it
//! is polled up to the end of the run. A frame whose time is earlier than the one before it
//! (a live capture's clock stepping back) is delivered at the later time and counted.
//!
//! Time base (`start_ns` of the node's timers), on the recording's clock (ns since the epoch:
//! a lockstep session's UTC time base, a live capture's kernel time):
//! - lockstep recordings (metadata `tankbench.mode = "lockstep"`): the recorded time base
//!   (`scenario.start_ns`), as in the run; the replay then reproduces every diag frame bit for
//!   bit, or it is a bug (exit code 1);
//! - SocketCAN recordings and candump logs: the time of the log's first frame (any sender).
//!   A live node's timers started near its first frame, so its frames are matched only
//!   approximately and the match rate is reported. A candump export of a lockstep session
//!   starts at its time base (the lockstep run sends its first frames there), so this rule
//!   gives the same time base and the replay is exact again (microsecond timestamps lose
//!   nothing on the lockstep's millisecond grid).
//!
//! The run ends at `start_ns` + the scenario's duration for a lockstep recording, otherwise at
//! the last frame of the recording. A recording cut short (a crashed recorder) is replayed up
//! to its last frame: the node's frames of that last instant that the cut left out of the
//! file are not counted against it, and the report says where the recording ends.
//!
//! Bounded whatever the time stamps: memory, because at most [`MAX_LAG_FRAMES`] frames per
//! message wait for their counterpart (beyond that lag the sequences are not the same run, and
//! only the counts are followed); work, because a replay spans at most [`MAX_SPAN_S`] of the
//! node's time from its time base (the longest scenario): a frame stamped later (a clock that
//! jumped, a stamp near `u64::MAX`) is refused with its index and time, instead of polling the
//! node through centuries.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use diag_node::DiagNode;
use tankbench_dbc::generic::Database;
use tankbench_dbc::msg::{DiagEstimate, DiagStatus};
use tankbench_dbc::{CanFrame, Node, TimedFrame};
use tankbench_rig::Setup;

use crate::candump::CandumpReader;
use crate::interrupt::Interrupt;
use crate::recorded::{self, RecordedOverrides};
use crate::recording::{RecordError, read_session};
use crate::score::{Scorer, Summary};
use crate::session::{self, InputError};

/// What to replay.
#[derive(Clone, Debug)]
pub struct ReplayOptions {
    /// A session recording (.mcap) or, with `candump`, a candump -L log.
    pub input: PathBuf,
    /// `input` is a candump -L log.
    pub candump: bool,
    /// Calibration (default: the recording's scenario's, else the bundled one).
    pub calibration: Option<PathBuf>,
    /// Scenario describing the run (default: the one recorded in the MCAP metadata).
    pub scenario: Option<PathBuf>,
    /// Rig profile of the recording's bus (default: the one recorded, else the bundled).
    pub rig: Option<PathBuf>,
    /// Write the replay's summary.json here (a `.json` path, else a directory that gets
    /// `summary.json`).
    pub out: Option<PathBuf>,
    /// Write the verdicts of the scenario's `[expect]` table as JUnit XML here.
    pub junit: Option<PathBuf>,
}

/// Where the frames came from, which decides the time base and whether exactness is owed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReplaySource {
    /// An MCAP session of an in-process lockstep run: simulated time from 0, exact replay.
    Lockstep,
    /// An MCAP recording of a SocketCAN bus (`bench run --iface`, `bench record`).
    SocketCan,
    /// A candump -L log.
    Candump,
}

impl ReplaySource {
    /// `lockstep`, `socketcan` or `candump`.
    pub fn as_str(self) -> &'static str {
        match self {
            ReplaySource::Lockstep => "lockstep",
            ReplaySource::SocketCan => "socketcan",
            ReplaySource::Candump => "candump",
        }
    }
}

/// tank.dbc messages whose whole `(t_ns, frame)` sequence is compared (beside the rig's pump
/// command, which always is).
pub const COMPARED: [&str; 2] = [DiagStatus::NAME, DiagEstimate::NAME];

/// The first difference between the recorded and the replayed sequence of one message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mismatch {
    /// 0-based index of the frame in the message's sequence.
    pub index: u64,
    /// The recorded frame there (`None`: the recording has fewer frames).
    pub recorded: Option<TimedFrame>,
    /// The replayed frame there (`None`: the replay sent fewer frames).
    pub replayed: Option<TimedFrame>,
}

/// Recorded versus replayed frames of one diag-node message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MessageComparison {
    /// DBC message name.
    pub name: String,
    /// Frames in the recording.
    pub recorded: u64,
    /// Frames the replayed node sent.
    pub replayed: u64,
    /// True when the `(t_ns, frame)` sequences are compared ([`COMPARED`]); else counts only.
    pub sequence_checked: bool,
    /// Same index, same time and same bytes.
    pub exact: u64,
    /// Same index and same bytes (time ignored).
    pub same_payload: u64,
    /// First frame that is not exact.
    pub first_mismatch: Option<Mismatch>,
    /// The two sequences drifted more than [`MAX_LAG_FRAMES`] apart: from there on only the
    /// counts were followed (never exact).
    pub lag_exceeded: bool,
    /// The session's bus faults act on this message's frames: the recording holds what
    /// crossed the bus (lost, corrupted, late frames), not what the node sent, so it is
    /// compared without being required to match.
    pub bus_faulted: bool,
}

impl MessageComparison {
    /// Both sequences have the same length and (when compared) are identical.
    pub fn is_exact(&self) -> bool {
        !self.lag_exceeded
            && self.recorded == self.replayed
            && (!self.sequence_checked || self.exact == self.recorded)
    }
}

/// What a replay found.
#[derive(Clone, Debug)]
pub struct ReplayReport {
    /// The recording's bus (to describe its frames).
    pub bus: Database,
    /// Where the frames came from.
    pub source: ReplaySource,
    /// The node's time base, ns.
    pub start_ns: u64,
    /// Where the replay stopped polling, ns.
    pub end_ns: u64,
    /// Frames delivered to the node.
    pub input_frames: u64,
    /// Input frames whose time went backwards (delivered at the previous frame's time).
    pub out_of_order_frames: u64,
    /// Per diag-node message, in tank.dbc order.
    pub messages: Vec<MessageComparison>,
    /// The replay scored: input frames and the replayed diag frames.
    pub summary: Summary,
    /// A recording cut short (crashed recorder): frames up to its last complete chunk.
    pub truncated: Option<String>,
    /// Frames the node sent at the instant a cut (or interrupted) replay ends that the file
    /// does not hold (not counted against the replay).
    pub beyond_cut_frames: u64,
    /// The scenario's duration, s (a cut recording ends before it).
    pub scenario_duration_s: f64,
}

impl ReplayReport {
    /// Every diag-node message replayed exactly (counts, and sequences of [`COMPARED`]), but
    /// those the session's bus faults act on.
    pub fn is_exact(&self) -> bool {
        self.messages.iter().all(|m| m.bus_faulted || m.is_exact())
    }

    /// The comparison of message `name`.
    pub fn message(&self, name: &str) -> Option<&MessageComparison> {
        self.messages.iter().find(|m| m.name == name)
    }
}

/// Why a replay could not run to the end.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The node's next wake-up did not move past a poll: replaying on would never end.
    #[error("{path}: the diag node's wake-up is stuck at {t_ns} ns after a poll (a node bug)")]
    Stuck {
        /// The recording.
        path: PathBuf,
        /// The wake-up time.
        t_ns: u64,
    },
}

/// Most frames of one message that wait for their counterpart (the lag between the recorded
/// and the replayed sequence); 10 minutes of DiagStatus at 100 ms. Past it the two sequences
/// are not the same run: their first difference is kept, and only the counts go on.
pub const MAX_LAG_FRAMES: usize = 6000;

/// Longest span of node time a replay covers, s: the longest scenario.
pub const MAX_SPAN_S: f64 = tankbench_rig::scenario::MAX_DURATION_S;

/// One diag-node message followed through the replay.
struct TrackedMsg {
    id: u32,
    extended: bool,
    /// Frames waiting for their counterpart (the lag between the two sides).
    recorded_q: VecDeque<TimedFrame>,
    replayed_q: VecDeque<TimedFrame>,
    pairs: u64,
    cmp: MessageComparison,
    /// The time of the last replayed frame and how many were sent then.
    tail: (u64, u64),
}

impl TrackedMsg {
    fn push_recorded(&mut self, tf: TimedFrame) {
        self.cmp.recorded += 1;
        if self.cmp.sequence_checked {
            self.recorded_q.push_back(tf);
            self.drain_pairs();
            self.bound_lag();
        }
    }

    fn push_replayed(&mut self, tf: TimedFrame) {
        self.cmp.replayed += 1;
        if self.tail.0 == tf.t_ns {
            self.tail.1 += 1;
        } else {
            self.tail = (tf.t_ns, 1);
        }
        if self.cmp.sequence_checked {
            self.replayed_q.push_back(tf);
            self.drain_pairs();
            self.bound_lag();
        }
    }

    /// A lag past [`MAX_LAG_FRAMES`]: the sequences differ (their first difference is kept);
    /// from here on only the counts are followed, in constant memory.
    fn bound_lag(&mut self) {
        if self.recorded_q.len().max(self.replayed_q.len()) <= MAX_LAG_FRAMES {
            return;
        }
        if self.cmp.first_mismatch.is_none() {
            self.cmp.first_mismatch = Some(Mismatch {
                index: self.pairs,
                recorded: self.recorded_q.front().copied(),
                replayed: self.replayed_q.front().copied(),
            });
        }
        self.recorded_q = VecDeque::new();
        self.replayed_q = VecDeque::new();
        self.cmp.sequence_checked = false;
        self.cmp.lag_exceeded = true;
    }

    /// The recording was cut at `cut_ns`: the node's frames of that instant (and after) that
    /// have no recorded counterpart are beyond the cut, not a difference. Returns how many.
    fn drop_beyond_cut(&mut self, cut_ns: u64) -> u64 {
        let mut dropped = 0;
        if self.cmp.sequence_checked {
            if self.recorded_q.is_empty() {
                while self.replayed_q.back().is_some_and(|f| f.t_ns >= cut_ns) {
                    self.replayed_q.pop_back();
                    dropped += 1;
                }
            }
        } else if self.tail.0 >= cut_ns {
            // Counted only: the excess of replayed frames, up to those of the last instant.
            dropped = self
                .cmp
                .replayed
                .saturating_sub(self.cmp.recorded)
                .min(self.tail.1);
        }
        self.cmp.replayed -= dropped;
        dropped
    }

    fn drain_pairs(&mut self) {
        while !self.recorded_q.is_empty() && !self.replayed_q.is_empty() {
            let (Some(r), Some(p)) = (self.recorded_q.pop_front(), self.replayed_q.pop_front())
            else {
                break;
            };
            let same_payload = r.frame == p.frame;
            if same_payload {
                self.cmp.same_payload += 1;
            }
            if same_payload && r.t_ns == p.t_ns {
                self.cmp.exact += 1;
            } else if self.cmp.first_mismatch.is_none() {
                self.cmp.first_mismatch = Some(Mismatch {
                    index: self.pairs,
                    recorded: Some(r),
                    replayed: Some(p),
                });
            }
            self.pairs += 1;
        }
    }

    fn finish(mut self) -> MessageComparison {
        if self.cmp.first_mismatch.is_none() {
            let recorded = self.recorded_q.front().copied();
            let replayed = self.replayed_q.front().copied();
            if recorded.is_some() || replayed.is_some() {
                self.cmp.first_mismatch = Some(Mismatch {
                    index: self.pairs,
                    recorded,
                    replayed,
                });
            }
        }
        self.cmp
    }
}

/// What [`Replayer::finish`] returns.
#[derive(Clone, Debug)]
pub struct ReplayOutcome {
    /// Per diag-node message, in tank.dbc order.
    pub messages: Vec<MessageComparison>,
    /// The replay scored.
    pub summary: Summary,
    /// Frames delivered to the node.
    pub input_frames: u64,
    /// Input frames whose time went backwards.
    pub out_of_order_frames: u64,
    /// Frames the node sent at the instant a cut recording ends that the file does not hold.
    pub beyond_cut_frames: u64,
}

/// The replay engine: feed it every frame of a recording in recording order with
/// [`Replayer::push`], then call [`Replayer::finish`]. Sans-IO like the node it drives, and
/// constant memory: only the lag between recorded and replayed diag frames is queued.
pub struct Replayer {
    node: DiagNode,
    bus: Database,
    tx: Vec<CanFrame>,
    scorer: Scorer,
    tracked: Vec<TrackedMsg>,
    last_t_ns: Option<u64>,
    input_frames: u64,
    out_of_order: u64,
    start_ns: u64,
}

/// The diag node's messages on a rig's bus: its pump command and the status messages the
/// rig lets onto the bus, as (name, id, extended, sequence compared).
pub fn diag_outputs(setup: &Setup) -> Vec<(String, u32, bool, bool)> {
    let rig = setup.rig();
    let cmd = &rig.resolved.pump_cmd_pct.binding;
    let mut out = vec![(cmd.message().to_string(), cmd.id(), cmd.extended(), true)];
    for name in rig.publish.names() {
        if let Some(m) = rig.bus.message_by_name(name) {
            out.push((m.name.clone(), m.id, m.extended, COMPARED.contains(&name)));
        }
    }
    out
}

impl Replayer {
    /// A fresh diag node of `setup` with its timers starting at `start_ns` (on the
    /// recording's clock), and a scorer for the scenario's ground truth.
    pub fn new(setup: &Setup, start_ns: u64) -> Result<Self, diag_node::config::ConfigError> {
        let node = setup.diag.node(start_ns)?;
        let bus_faulted = |name: &str| {
            setup.scenario.bus_faults.iter().any(|b| {
                b.acts_on_frames()
                    && b.sender != Some(tankbench_rig::bus_fault::BusSender::Emulator)
                    && (b.messages.is_empty() || b.messages.iter().any(|m| m == name))
            })
        };
        let tracked = diag_outputs(setup)
            .into_iter()
            .map(|(name, id, extended, sequence_checked)| TrackedMsg {
                id,
                extended,
                recorded_q: VecDeque::new(),
                replayed_q: VecDeque::new(),
                pairs: 0,
                tail: (0, 0),
                cmp: MessageComparison {
                    recorded: 0,
                    replayed: 0,
                    sequence_checked,
                    exact: 0,
                    same_payload: 0,
                    first_mismatch: None,
                    lag_exceeded: false,
                    bus_faulted: bus_faulted(&name),
                    name,
                },
            })
            .collect();
        Ok(Replayer {
            node,
            bus: setup.rig().bus.clone(),
            tx: Vec::with_capacity(16),
            scorer: session::scorer_for(setup, "replay", start_ns),
            tracked,
            last_t_ns: None,
            input_frames: 0,
            out_of_order: 0,
            start_ns,
        })
    }

    /// The node's time base, ns.
    pub fn start_ns(&self) -> u64 {
        self.start_ns
    }

    /// The node being replayed (its report, counters).
    pub fn node(&self) -> &DiagNode {
        &self.node
    }

    #[inline]
    fn tracked_index(&self, f: &CanFrame) -> Option<usize> {
        if f.rtr || f.error {
            return None;
        }
        self.tracked
            .iter()
            .position(|t| t.id == f.id && t.extended == f.extended)
    }

    /// The node's frames sent at `t_ns`: scored, and compared when tracked.
    #[inline]
    fn emit(&mut self, t_ns: u64) {
        for f in self.tx.drain(..) {
            self.scorer.observe(t_ns, &f);
            if f.rtr || f.error {
                continue;
            }
            if let Some(t) = self
                .tracked
                .iter_mut()
                .find(|t| t.id == f.id && t.extended == f.extended)
            {
                t.push_replayed(TimedFrame { t_ns, frame: f });
            }
        }
    }

    /// Poll the node at each of its wake-ups up to `t_ns` (at the wake-up time itself, as the
    /// lockstep loop does).
    fn poll_through(&mut self, t_ns: u64) -> Result<(), u64> {
        loop {
            let w = self.node.next_wakeup_ns();
            if w > t_ns {
                return Ok(());
            }
            self.node.poll(w, &mut self.tx);
            self.emit(w);
            if self.node.next_wakeup_ns() <= w {
                return Err(w);
            }
        }
    }

    /// One frame of the recording, in recording order. A diag-node frame is kept as the
    /// reference; any other frame is delivered to the node after polling it up to the
    /// frame's time. `Err(t)`: the node's wake-up got stuck at `t`.
    pub fn push(&mut self, tf: &TimedFrame) -> Result<(), u64> {
        if let Some(i) = self.tracked_index(&tf.frame) {
            self.tracked[i].push_recorded(*tf);
            return Ok(());
        }
        let t = match self.last_t_ns {
            Some(last) if tf.t_ns < last => {
                self.out_of_order += 1;
                last
            }
            _ => tf.t_ns,
        };
        self.poll_through(t)?;
        self.last_t_ns = Some(t);
        self.input_frames += 1;
        self.scorer.observe(t, &tf.frame);
        self.node.on_frame(t, &tf.frame, &mut self.tx);
        self.emit(t);
        Ok(())
    }

    /// Poll the node up to `end_ns`, compare, score. `Err(t)`: the wake-up got stuck at `t`.
    pub fn finish(self, end_ns: u64) -> Result<ReplayOutcome, u64> {
        self.finish_at(end_ns, false)
    }

    /// As [`Replayer::finish`] for a recording cut at `end_ns` (its last frame): the node's
    /// frames of that instant that the cut left out of the file are not counted
    /// ([`ReplayOutcome::beyond_cut_frames`]).
    pub fn finish_cut(self, end_ns: u64) -> Result<ReplayOutcome, u64> {
        self.finish_at(end_ns, true)
    }

    fn finish_at(mut self, end_ns: u64, cut: bool) -> Result<ReplayOutcome, u64> {
        self.poll_through(end_ns)?;
        let beyond_cut_frames = if cut {
            self.tracked
                .iter_mut()
                .map(|t| t.drop_beyond_cut(end_ns))
                .sum()
        } else {
            0
        };
        let duration_s = end_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
        Ok(ReplayOutcome {
            messages: self.tracked.into_iter().map(TrackedMsg::finish).collect(),
            summary: self.scorer.finish(duration_s),
            input_frames: self.input_frames,
            out_of_order_frames: self.out_of_order,
            beyond_cut_frames,
        })
    }
}

/// The frames of the input, streamed.
enum Frames {
    Mcap(Box<crate::recording::FrameStream>),
    Candump(CandumpReader),
}

impl Frames {
    /// Bytes read and the input's length.
    fn progress(&self) -> (u64, u64) {
        match self {
            Frames::Mcap(s) => s.progress(),
            Frames::Candump(r) => r.progress(),
        }
    }

    /// The next frame; `Ok(None)` at the end. A truncated MCAP ends the stream with its
    /// message in `truncated`.
    fn next_frame(&mut self, truncated: &mut Option<String>) -> anyhow::Result<Option<TimedFrame>> {
        match self {
            Frames::Mcap(s) => match s.next() {
                None => Ok(None),
                Some(Ok(tf)) => Ok(Some(tf)),
                Some(Err(e @ RecordError::Truncated { .. })) => {
                    *truncated = Some(e.to_string());
                    Ok(None)
                }
                Some(Err(e)) => Err(e.into()),
            },
            Frames::Candump(r) => match r.next() {
                None => Ok(None),
                Some(Ok(rec)) => Ok(Some(rec.frame)),
                Some(Err(e)) => Err(InputError::Other(e.to_string()).into()),
            },
        }
    }
}

/// Run the diagnosis over the recording and compare; see the module docs.
pub fn replay(opts: &ReplayOptions) -> anyhow::Result<ReplayReport> {
    replay_with(opts, None)
}

/// As [`replay`], stopping at `interrupt` (checked every 4096 frames): the replay then ends
/// at the last frame read, and its summary says `interrupted`.
pub fn replay_with(
    opts: &ReplayOptions,
    interrupt: Option<&Interrupt>,
) -> anyhow::Result<ReplayReport> {
    std::fs::metadata(&opts.input)
        .map_err(|e| InputError::Other(format!("{}: cannot read: {e}", opts.input.display())))?;
    let overrides = RecordedOverrides {
        scenario: opts.scenario.clone(),
        rig: opts.rig.clone(),
        calibration: opts.calibration.clone(),
    };
    let (source, setup, recorded_start_ns, mut frames) = if opts.candump {
        let Some(scenario) = &opts.scenario else {
            return Err(InputError::Other(format!(
                "{}: a candump log carries no scenario; pass --scenario FILE (the scenario the run used)",
                opts.input.display()
            ))
            .into());
        };
        let o = tankbench_rig::Overrides {
            rig: opts.rig.clone(),
            calibration: opts.calibration.clone(),
        };
        (
            ReplaySource::Candump,
            Setup::load(scenario, &o).map_err(InputError::from)?,
            None,
            Frames::Candump(
                CandumpReader::open(&opts.input).map_err(|e| InputError::Other(e.to_string()))?,
            ),
        )
    } else {
        let reader = read_session(&opts.input)?;
        let lockstep = reader
            .metadata_record("tankbench")
            .and_then(|m| m.get("mode"))
            .is_some_and(|m| m == "lockstep");
        let source = if lockstep {
            ReplaySource::Lockstep
        } else {
            ReplaySource::SocketCan
        };
        let setup = recorded::setup_of(&reader, &overrides, recorded::Diagnosis::On)
            .map_err(InputError::from)?
            .ok_or_else(|| {
                InputError::Other(format!(
                    "{}: the recording has no scenario metadata; pass --scenario FILE (the scenario the run used)",
                    opts.input.display()
                ))
            })?;
        // The recorded time base; a recording without one (from before time bases were
        // recorded, or a foreign file) starts where a lockstep run sends its first frames:
        // at its first frame.
        let start = reader
            .metadata_record("scenario")
            .and_then(|m| m.get("start_ns"))
            .and_then(|v| v.parse().ok());
        (
            source,
            setup,
            start,
            Frames::Mcap(Box::new(reader.frames())),
        )
    };
    let mut truncated = None;
    let first = frames
        .next_frame(&mut truncated)
        .with_context(|| format!("reading {}", opts.input.display()))?;
    let Some(first) = first else {
        return Err(InputError::Other(format!(
            "{}: no frames to replay{}",
            opts.input.display(),
            truncated
                .as_deref()
                .map(|t| format!(" ({t})"))
                .unwrap_or_default()
        ))
        .into());
    };
    let start_ns = match (source, recorded_start_ns) {
        (ReplaySource::Lockstep, Some(t)) => t,
        _ => first.t_ns,
    };
    let span_ns = (MAX_SPAN_S * 1e9) as u64;
    let latest_ns = start_ns.saturating_add(span_ns);
    let too_late = |index: u64, tf: &TimedFrame| -> anyhow::Error {
        InputError::Other(format!(
            "{}: frame {index} is stamped {} ns, {:.0} s after the replay's time base {start_ns} ns: a replay covers at most {MAX_SPAN_S} s (the longest scenario); the recording's clock jumped",
            opts.input.display(),
            tf.t_ns,
            tf.t_ns.saturating_sub(start_ns) as f64 * 1e-9
        ))
        .into()
    };
    let mut replayer = Replayer::new(&setup, start_ns)
        .with_context(|| format!("building the diag node for {}", setup.source.path.display()))?;
    let stuck = |t_ns| ReplayError::Stuck {
        path: opts.input.clone(),
        t_ns,
    };
    if first.t_ns > latest_ns {
        return Err(too_late(0, &first));
    }
    let (_, total_bytes) = frames.progress();
    let mut bar = crate::progress::Progress::bytes(
        total_bytes,
        format!("replaying {}", opts.input.display()),
        true,
    );
    let mut last_t_ns = first.t_ns;
    let mut index = 0u64;
    let mut interrupted = false;
    replayer.push(&first).map_err(stuck)?;
    while let Some(tf) = frames
        .next_frame(&mut truncated)
        .with_context(|| format!("reading {}", opts.input.display()))?
    {
        index += 1;
        if tf.t_ns > latest_ns {
            return Err(too_late(index, &tf));
        }
        last_t_ns = last_t_ns.max(tf.t_ns);
        replayer.push(&tf).map_err(stuck)?;
        if index.is_multiple_of(4096) {
            bar.set_position(frames.progress().0);
            if interrupt.is_some_and(Interrupt::is_set) {
                interrupted = true;
                break;
            }
        }
    }
    bar.finish();
    if let Some(t) = &truncated {
        tracing::warn!("{t}; replayed the frames before it");
    }
    let end_ns = if source == ReplaySource::Lockstep && truncated.is_none() && !interrupted {
        last_t_ns.max(start_ns.saturating_add(setup.scenario.duration_ns()))
    } else {
        last_t_ns
    };
    let bus = replayer.bus.clone();
    let outcome = if truncated.is_some() || interrupted {
        replayer.finish_cut(end_ns)
    } else {
        replayer.finish(end_ns)
    }
    .map_err(stuck)?;
    let mut summary = outcome.summary;
    summary.mode = format!("replay-{}", source.as_str());
    if interrupted {
        summary.interrupted = true;
        summary.duration_s = if source == ReplaySource::Lockstep {
            setup.scenario.duration_s
        } else {
            summary.reached_s
        };
    }
    summary.verdicts = crate::verdict::check(&setup.scenario.expect, &summary);
    Ok(ReplayReport {
        bus,
        source,
        start_ns,
        end_ns,
        input_frames: outcome.input_frames,
        out_of_order_frames: outcome.out_of_order_frames,
        beyond_cut_frames: outcome.beyond_cut_frames,
        scenario_duration_s: setup.scenario.duration_s,
        messages: outcome.messages,
        summary,
        truncated,
    })
}

/// A frame decoded for a report: `t=1767225612.300000000 s DiagStatus {...}`, or its bytes.
pub fn describe(bus: &Database, tf: Option<&TimedFrame>) -> String {
    let Some(tf) = tf else {
        return "(none)".to_owned();
    };
    let body = match bus.decode(&tf.frame) {
        Ok(d) => {
            let values: Vec<String> = d
                .values
                .iter()
                .map(|v| format!("{}={}", v.name(), v.value))
                .collect();
            format!("{} {{{}}}", d.message.name, values.join(", "))
        }
        Err(_) => format!("0x{:X} {:02X?}", tf.frame.id, tf.frame.payload()),
    };
    format!(
        "t={}.{:09} s {body}",
        tf.t_ns / 1_000_000_000,
        tf.t_ns % 1_000_000_000
    )
}

/// The report's lines (what `bench replay` prints).
pub fn report_lines(r: &ReplayReport, input: &Path) -> Vec<String> {
    let mut out = vec![format!(
        "replay of {} ({}; node time base {} ns; {} input frames{}; {:.1} s)",
        input.display(),
        r.source.as_str(),
        r.start_ns,
        r.input_frames,
        if r.out_of_order_frames > 0 {
            format!(", {} out of order", r.out_of_order_frames)
        } else {
            String::new()
        },
        r.end_ns.saturating_sub(r.start_ns) as f64 * 1e-9
    )];
    if let Some(t) = &r.truncated {
        out.push(format!(
            "warning: {t}; the recording ends at {:.1} s{} and was replayed to there{}",
            r.end_ns.saturating_sub(r.start_ns) as f64 * 1e-9,
            if r.source == ReplaySource::Lockstep {
                format!(" of the scenario's {} s", r.scenario_duration_s)
            } else {
                String::new()
            },
            if r.beyond_cut_frames > 0 {
                format!(
                    " ({} frames the node sent at that last instant are beyond the cut)",
                    r.beyond_cut_frames
                )
            } else {
                String::new()
            }
        ));
    }
    if r.summary.interrupted {
        out.push(format!(
            "interrupted at {:.1} s: the comparison and the summary cover the frames before it",
            r.summary.reached_s
        ));
    }
    for m in &r.messages {
        if !m.sequence_checked {
            out.push(format!(
                "{}: {} recorded, {} replayed{}",
                m.name,
                m.recorded,
                m.replayed,
                if m.recorded == m.replayed {
                    " (same count)"
                } else {
                    " (COUNT DIFFERS)"
                }
            ));
        } else if m.is_exact() {
            out.push(format!(
                "exact match: {}/{} {} frames",
                m.exact, m.recorded, m.name
            ));
        } else {
            let pct = |n: u64| {
                if m.recorded > 0 {
                    100.0 * n as f64 / m.recorded as f64
                } else {
                    0.0
                }
            };
            out.push(format!(
                "{}: {} recorded, {} replayed; exact (time and bytes) {}/{} ({:.1} %), same bytes at the same index {} ({:.1} %)",
                m.name,
                m.recorded,
                m.replayed,
                m.exact,
                m.recorded,
                pct(m.exact),
                m.same_payload,
                pct(m.same_payload)
            ));
            if m.bus_faulted {
                out.push(format!(
                    "  the scenario's bus faults act on {}: the recording holds what crossed the bus, not what the node sent (not required to match)",
                    m.name
                ));
            }
            if let Some(mm) = &m.first_mismatch {
                out.push(format!(
                    "  first mismatch, {} frame #{}: recorded {} / replayed {}",
                    m.name,
                    mm.index,
                    describe(&r.bus, mm.recorded.as_ref()),
                    describe(&r.bus, mm.replayed.as_ref())
                ));
            }
        }
    }
    let s = &r.summary;
    if s.detections.is_empty() {
        out.push("detections: none".to_owned());
    }
    for d in &s.detections {
        out.push(format!(
            "detection: {} at {:.1} s (delay {:.1} s)",
            d.stage, d.t_s, d.delay_s
        ));
    }
    out.push(format!(
        "false alarms: {}{}",
        s.false_alarms.len(),
        s.false_alarms
            .iter()
            .take(5)
            .map(|f| format!(" {}@{:.1}s", f.stage, f.t_s))
            .collect::<String>()
    ));
    out.push(format!(
        "final: state {}, isolated {}, degree {}, leak {:.5} cm^2 (true {:.5}), leak flow {:.3} cm^3/s (true {:.3})",
        s.estimate.state,
        s.estimate.isolated_fault,
        s.estimate.degree,
        s.estimate.leak_area_cm2,
        s.estimate.true_leak_area_cm2,
        s.estimate.leak_flow_cm3s,
        s.estimate.true_leak_flow_cm3s
    ));
    out
}

/// Where `--out` puts summary.json: a `.json` path as is, else `DIR/summary.json`.
pub fn summary_path_of(out: &Path) -> PathBuf {
    if out.extension().is_some_and(|e| e == "json") {
        out.to_path_buf()
    } else {
        out.join("summary.json")
    }
}

/// [`summary_path_of`], with its directory created.
fn summary_path(out: &Path) -> anyhow::Result<PathBuf> {
    let path = summary_path_of(out);
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(path)
}

/// Run the replay; prints a report and returns the process exit code: 1 when a lockstep
/// session does not replay exactly (a bug), else 3 when an expectation of the scenario's
/// `[expect]` table failed on the replay ([`crate::verdict::EXIT_EXPECTATION_FAILED`]),
/// else 0.
pub fn run_replay(opts: &ReplayOptions) -> anyhow::Result<std::process::ExitCode> {
    run_replay_with(opts, None)
}

/// As [`run_replay`], stopping at `interrupt`: the summary (with `--out`) says
/// `"interrupted": true`, and the exit code is 128 + the signal.
pub fn run_replay_with(
    opts: &ReplayOptions,
    interrupt: Option<&Interrupt>,
) -> anyhow::Result<std::process::ExitCode> {
    use std::io::Write;
    let started = std::time::Instant::now();
    let report = replay_with(opts, interrupt)?;
    let mut lines = report_lines(&report, &opts.input);
    if let Some(out) = &opts.out {
        let path = summary_path(out)?;
        session::write_summary(&path, &report.summary)?;
        lines.push(format!("summary: {}", path.display()));
    }
    let mut stdout = std::io::stdout().lock();
    for l in &lines {
        match writeln!(stdout, "{l}") {
            Ok(()) => {}
            // `bench replay ... | head`: the reader went away; the exit code still tells.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => break,
            Err(e) => return Err(anyhow::Error::new(e).context("writing the report to stdout")),
        }
    }
    drop(stdout);
    let s = &report.summary;
    let verdicts = crate::verdict::print(&s.scenario, &s.verdicts);
    if let Some(path) = &opts.junit {
        let command = format!("bench replay {}", opts.input.display());
        crate::verdict::write_junit(path, s, &command, started.elapsed())?;
    }
    if let Some(i) = interrupt.filter(|_| report.summary.interrupted) {
        return Ok(ExitCode::from(i.exit_code()));
    }
    if report.source == ReplaySource::Lockstep && !report.is_exact() {
        eprintln!(
            "error: {}: the lockstep session did not replay exactly (a determinism bug, or a different calibration: pass the run's --calibration)",
            opts.input.display()
        );
        return Ok(ExitCode::from(1));
    }
    Ok(verdicts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::OnceLock;

    const PI_LEAK_300S: &str = r#"
name = "replay-pi-leak"
duration_s = 300
seed = 11

[controller]
kind = "pi"
setpoint_cm = 30

[[fault]]
kind = "leak"
at_s = 150
area_cm2 = 0.02
"#;

    fn unique_dir(tag: &str) -> PathBuf {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let d = std::env::temp_dir().join(format!(
            "tankbench-replay-{}-{}-{tag}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    struct Session {
        dir: PathBuf,
        scenario: PathBuf,
        mcap: PathBuf,
        summary: Summary,
    }

    /// One recorded 300 s PI session with a leak at 150 s, shared by the tests.
    fn session() -> &'static Session {
        static S: OnceLock<Session> = OnceLock::new();
        S.get_or_init(|| {
            let dir = unique_dir("session");
            let scenario = dir.join("pi-leak-300.toml");
            std::fs::write(&scenario, PI_LEAK_300S).unwrap();
            let setup = Setup::load(&scenario, &tankbench_rig::Overrides::default()).unwrap();
            let summary = session::run_lockstep_session(&setup, &dir).unwrap();
            Session {
                mcap: dir.join("session.mcap"),
                dir,
                scenario,
                summary,
            }
        })
    }

    fn opts(input: &Path) -> ReplayOptions {
        ReplayOptions {
            input: input.to_path_buf(),
            candump: false,
            calibration: None,
            scenario: None,
            rig: None,
            out: None,
            junit: None,
        }
    }

    fn assert_exact(r: &ReplayReport) {
        for m in &r.messages {
            assert!(m.is_exact(), "{m:?}");
            assert!(m.recorded > 0, "{m:?}");
        }
        // 300 s at 100 ms, from t = 0 to t = 300 s inclusive.
        let st = r.message(DiagStatus::NAME).unwrap();
        assert_eq!(st.recorded, 3001);
        assert_eq!(st.exact, 3001);
        assert_eq!(
            r.message(DiagEstimate::NAME).unwrap().exact,
            r.message(DiagEstimate::NAME).unwrap().recorded
        );
        assert_eq!(
            r.message(tankbench_dbc::msg::PumpCmd::NAME).unwrap().exact,
            r.message(tankbench_dbc::msg::PumpCmd::NAME)
                .unwrap()
                .recorded
        );
    }

    #[test]
    fn lockstep_session_replays_every_diag_status_frame_exactly() {
        let s = session();
        let r = replay(&opts(&s.mcap)).unwrap();
        assert_eq!(r.source, ReplaySource::Lockstep);
        let base = tankbench_rig::timebase::DEFAULT_START_UTC_NS;
        assert_eq!(r.start_ns, base, "the scenario's UTC time base");
        assert_eq!(r.end_ns, base + 300_000_000_000);
        assert!(r.truncated.is_none());
        assert_eq!(r.out_of_order_frames, 0);
        assert_exact(&r);
        assert!(r.is_exact());
        let lines = report_lines(&r, &s.mcap);
        assert!(
            lines
                .iter()
                .any(|l| l == "exact match: 3001/3001 DiagStatus frames"),
            "{lines:#?}"
        );
    }

    #[test]
    fn replayed_scoring_finds_the_recorded_detections_and_estimate() {
        let s = session();
        let r = replay(&opts(&s.mcap)).unwrap();
        assert!(
            !s.summary.detections.is_empty(),
            "the 0.02 cm^2 leak is detected in the run"
        );
        assert_eq!(r.summary.detections, s.summary.detections);
        assert_eq!(r.summary.false_alarms, s.summary.false_alarms);
        assert_eq!(r.summary.estimate, s.summary.estimate);
        assert_eq!(r.summary.faults, s.summary.faults);
        assert_eq!(r.summary.mode, "replay-lockstep");
    }

    #[test]
    fn candump_export_of_the_session_replays_exactly_from_its_utc_time_base() {
        let s = session();
        let log = s.dir.join("session.log");
        let n = crate::candump::export_candump(&s.mcap, Some(&log), None).unwrap();
        assert!(n > 10_000, "{n} frames");
        let mut o = opts(&log);
        o.candump = true;
        o.scenario = Some(s.scenario.clone());
        let r = replay(&o).unwrap();
        assert_eq!(r.source, ReplaySource::Candump);
        assert_eq!(
            r.start_ns,
            tankbench_rig::timebase::DEFAULT_START_UTC_NS,
            "the lockstep run's first frame is at its time base"
        );
        assert_exact(&r);
        assert_eq!(r.summary.detections, s.summary.detections);
    }

    #[test]
    fn summary_json_is_written_where_out_says() {
        let s = session();
        let dir = unique_dir("out");
        let mut o = opts(&s.mcap);
        o.out = Some(dir.join("sub"));
        assert_eq!(run_replay(&o).unwrap(), ExitCode::SUCCESS);
        let text = std::fs::read_to_string(dir.join("sub/summary.json")).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["mode"], "replay-lockstep");
        assert_eq!(v["scenario"], "replay-pi-leak");
        o.out = Some(dir.join("r.json"));
        run_replay(&o).unwrap();
        assert!(dir.join("r.json").is_file());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn replay_with_another_scenario_reports_the_first_mismatch_and_exits_1() {
        let s = session();
        let dir = unique_dir("other");
        let other = dir.join("other.toml");
        std::fs::write(
            &other,
            PI_LEAK_300S.replace("setpoint_cm = 30", "setpoint_cm = 25"),
        )
        .unwrap();
        let mut o = opts(&s.mcap);
        o.scenario = Some(other);
        let r = replay(&o).unwrap();
        assert!(!r.is_exact());
        let pump = r.message(tankbench_dbc::msg::PumpCmd::NAME).unwrap();
        let mm = pump
            .first_mismatch
            .as_ref()
            .expect("a different setpoint changes the pump commands");
        assert_ne!(mm.recorded, mm.replayed);
        let lines = report_lines(&r, &s.mcap).join("\n");
        assert!(lines.contains("first mismatch, PumpCmd frame #"), "{lines}");
        assert!(lines.contains("recorded t="), "{lines}");
        assert_eq!(run_replay(&o).unwrap(), ExitCode::from(1));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn recording_without_scenario_needs_scenario_flag_and_names_the_file() {
        use crate::recording::{RecorderOptions, RecordingMode, SessionRecorder};
        let dir = unique_dir("noscenario");
        let mcap = dir.join("bare.mcap");
        let mut rec = SessionRecorder::create(
            &mcap,
            RecorderOptions::for_rig(
                &tankbench_rig::RigProfile::bundled(),
                RecordingMode::SocketCan,
                "vcan0",
            ),
        )
        .unwrap();
        rec.record(5_000_000_000, &CanFrame::new(0x100, &[0; 8]))
            .unwrap();
        rec.finish().unwrap();
        let err = replay(&opts(&mcap)).unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains(&mcap.display().to_string()), "{msg}");
        assert!(msg.contains("pass --scenario"), "{msg}");
        assert!(
            err.chain().any(|c| c.is::<InputError>()),
            "exit code 2: {msg}"
        );

        let log = dir.join("bare.log");
        std::fs::write(&log, "(5.000000) vcan0 100#0000000000000000\n").unwrap();
        let mut o = opts(&log);
        o.candump = true;
        let msg = format!("{:#}", replay(&o).unwrap_err());
        assert!(
            msg.contains("bare.log") && msg.contains("pass --scenario"),
            "{msg}"
        );

        // A malformed candump log is an input error naming file:line.
        std::fs::write(&log, "(5.000000) vcan0 100##0\n").unwrap();
        o.scenario = Some(session().scenario.clone());
        let err = replay(&o).unwrap_err();
        let msg = format!("{err:#}");
        assert!(
            msg.contains("bare.log:1:") && msg.contains("CAN FD"),
            "{msg}"
        );
        assert!(err.chain().any(|c| c.is::<InputError>()), "{msg}");
        let msg = format!(
            "{:#}",
            replay(&opts(&dir.join("missing.mcap"))).unwrap_err()
        );
        assert!(msg.contains("missing.mcap"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn socketcan_recording_replays_from_its_first_frame_time() {
        // A live-style recording: the node's timers start at the first frame, here 2023-11-14
        // (the session's frames shifted back from its 2026 time base).
        let s = session();
        let dir = unique_dir("live");
        let live = dir.join("live.mcap");
        let t0 = 1_700_000_000_000_000_000u64;
        let base = tankbench_rig::timebase::DEFAULT_START_UTC_NS;
        {
            use crate::recording::{RecorderOptions, RecordingMode, SessionRecorder};
            let mut rec = SessionRecorder::create(
                &live,
                RecorderOptions::for_rig(
                    &tankbench_rig::RigProfile::bundled(),
                    RecordingMode::SocketCan,
                    "vcan0",
                ),
            )
            .unwrap();
            for tf in crate::recording::read_frames_streaming(&s.mcap) {
                let tf = tf.unwrap();
                rec.record(tf.t_ns - base + t0, &tf.frame).unwrap();
            }
            rec.finish().unwrap();
        }
        let mut o = opts(&live);
        o.scenario = Some(s.scenario.clone());
        let r = replay(&o).unwrap();
        assert_eq!(r.source, ReplaySource::SocketCan);
        assert_eq!(r.start_ns, t0);
        // Shifted by a constant, the same node produces the same frames at shifted times.
        assert!(r.is_exact(), "{:#?}", r.messages);
        assert_eq!(run_replay(&o).unwrap(), ExitCode::SUCCESS);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Issue 9: a truncated recording replayed every frame exactly, then exited 1 calling it
    /// "a determinism bug". Cut anywhere, it now replays what it holds, exactly, says where it
    /// ends, and exits 0.
    #[test]
    fn a_cut_recording_replays_what_it_holds_exactly_and_says_where_it_ends() {
        let s = session();
        let bytes = std::fs::read(&s.mcap).unwrap();
        let dir = unique_dir("cut");
        for frac in [0.25, 0.5, 0.8] {
            let cut = dir.join(format!("cut-{frac}.mcap"));
            std::fs::write(&cut, &bytes[..(bytes.len() as f64 * frac) as usize]).unwrap();
            let r = replay(&opts(&cut)).unwrap();
            assert!(r.truncated.is_some(), "{frac}");
            assert!(r.is_exact(), "{frac}: {:#?}", r.messages);
            let st = r.message(DiagStatus::NAME).unwrap();
            assert!(st.recorded > 100 && st.recorded < 3001, "{frac}: {st:?}");
            assert!(r.end_ns < r.start_ns + 300_000_000_000);
            let lines = report_lines(&r, &cut).join("\n");
            assert!(
                lines.contains("the recording ends at")
                    && lines.contains("of the scenario's 300 s"),
                "{lines}"
            );
            assert_eq!(
                run_replay(&opts(&cut)).unwrap(),
                ExitCode::SUCCESS,
                "{frac}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn record_frames(path: &Path, mode: RecordingMode, meta: bool, frames: &[TimedFrame]) {
        use crate::recording::{RecorderOptions, SessionRecorder};
        let s = session();
        let setup = Setup::load(&s.scenario, &tankbench_rig::Overrides::default()).unwrap();
        let mut o = RecorderOptions::for_rig(setup.rig(), mode, "vcan0");
        if meta {
            let mut m = session::session_metadata(&setup, None);
            m[0].1.remove("start_ns");
            o.metadata = m;
        }
        let mut rec = SessionRecorder::create(path, o).unwrap();
        for tf in frames {
            rec.record(tf.t_ns, &tf.frame).unwrap();
        }
        rec.finish().unwrap();
    }

    use crate::recording::RecordingMode;

    /// Issue 9: a recording whose time base is not recorded but whose stamps are epoch
    /// nanoseconds (what real recordings have) made the replay poll the node from 0 to 2026
    /// and queue every frame it sent (OOM-killed at 24 GB). It now starts at the first frame.
    #[test]
    fn a_lockstep_recording_without_its_time_base_starts_at_its_first_frame() {
        let s = session();
        let dir = unique_dir("nostart");
        let f = dir.join("nostart.mcap");
        let frames: Vec<TimedFrame> = crate::recording::read_frames_streaming(&s.mcap)
            .map(|r| r.unwrap())
            .collect();
        record_frames(&f, RecordingMode::Lockstep, true, &frames);
        let r = replay(&opts(&f)).unwrap();
        assert_eq!(r.start_ns, tankbench_rig::timebase::DEFAULT_START_UTC_NS);
        assert!(r.is_exact(), "{:#?}", r.messages);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Issue 9: a stamp near u64::MAX (in a recording or a candump log) meant polling the node
    /// for centuries with every frame it sent queued. It is refused, naming the frame.
    #[test]
    fn a_far_future_stamp_is_refused_naming_the_frame() {
        let s = session();
        let dir = unique_dir("future");
        let f = dir.join("future.mcap");
        let t0 = 1_700_000_000_000_000_000u64;
        let frames = [
            TimedFrame {
                t_ns: t0,
                frame: CanFrame::new(0x100, &[0; 8]),
            },
            TimedFrame {
                t_ns: u64::MAX - 1000,
                frame: CanFrame::new(0x100, &[0; 8]),
            },
        ];
        record_frames(&f, RecordingMode::SocketCan, false, &frames);
        let mut o = opts(&f);
        o.scenario = Some(s.scenario.clone());
        let e = replay(&o).unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("frame 1 is stamped 18446744073709550615 ns"),
            "{msg}"
        );
        assert!(e.chain().any(|c| c.is::<InputError>()), "exit 2: {msg}");
        let log = dir.join("future.log");
        std::fs::write(
            &log,
            "(1700000000.000000) vcan0 100#0000000000000000\n(18446744073.709551) vcan0 100#0000000000000000\n",
        )
        .unwrap();
        let mut o = opts(&log);
        o.candump = true;
        o.scenario = Some(s.scenario.clone());
        let msg = format!("{:#}", replay(&o).unwrap_err());
        assert!(msg.contains("frame 1 is stamped"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The lag between the recorded and the replayed sequence is bounded: a node that sends
    /// where the recording holds nothing fills no unbounded queue.
    #[test]
    fn the_comparison_queues_at_most_max_lag_frames() {
        let mut t = TrackedMsg {
            id: 0x210,
            extended: false,
            recorded_q: VecDeque::new(),
            replayed_q: VecDeque::new(),
            pairs: 0,
            tail: (0, 0),
            cmp: MessageComparison {
                name: "DiagStatus".into(),
                recorded: 0,
                replayed: 0,
                sequence_checked: true,
                exact: 0,
                same_payload: 0,
                first_mismatch: None,
                lag_exceeded: false,
                bus_faulted: false,
            },
        };
        for i in 0..(3 * MAX_LAG_FRAMES as u64) {
            t.push_replayed(TimedFrame {
                t_ns: i,
                frame: CanFrame::new(0x210, &[0; 8]),
            });
            assert!(t.replayed_q.len() <= MAX_LAG_FRAMES + 1);
        }
        let c = t.finish();
        assert!(c.lag_exceeded && !c.is_exact());
        assert_eq!(c.replayed, 3 * MAX_LAG_FRAMES as u64);
        assert!(c.first_mismatch.is_some());
    }
}
