//! Bus faults of a scenario: a `[[fault]]` table with `kind = "bus"`.
//!
//! A bus fault is not a plant fault: the plant and both nodes are untouched, the frames between
//! them are not. While it is active (`at_s` up to the optional `until_s`) it acts on the frames
//! it selects (by DBC message name, default every message, and/or by sender) with any of:
//! random loss, delay and jitter, bit corruption, duplication, reordering, a silent selection
//! (every selected frame dropped: a silent node with `sender`), and a babbling node that floods
//! the bus with frames of one ID (or random IDs) at a fixed period.
//!
//! ```toml
//! [[fault]]
//! kind = "bus"
//! at_s = 0
//! until_s = 1800                 # optional end
//! messages = ["PlantLevels", "PlantInflow"]   # optional, default: every message
//! sender = "emulator"            # optional: emulator | diag_node, default: either
//! loss_rate = 0.2                # 0..1, each selected frame lost with this probability
//! delay_ms = 2.0                 # every selected frame arrives this much later...
//! jitter_ms = 1.0                # ...plus a uniform random 0..jitter_ms
//! corrupt_rate = 0.01            # a random payload bit flipped
//! duplicate_rate = 0.01          # the frame arrives twice
//! reorder_rate = 0.01            # swapped with the sender's next selected frame
//! silent = false                 # true: every selected frame lost
//! babble_id = 0x000              # a babbling node: this ID, or "random" (any 11-bit ID)
//! babble_period_ms = 0.1         # one babble frame every 0.1 ms (8 random bytes)
//! ```
//!
//! The random draws are seeded from the scenario's seed: a rerun is byte-identical. The
//! injector that applies them is `tankbench::bus_fault` (the lockstep runner's bus).

use serde::{Deserialize, Serialize};
use tankbench_dbc::generic::Database;

/// The most bus faults one scenario may hold.
pub const MAX_BUS_FAULTS: usize = 64;
/// Longest delay or jitter of a bus fault, ms.
pub const MAX_DELAY_MS: f64 = 10_000.0;
/// Shortest babble period, ms (a classic frame of 8 bytes takes about 0.11 ms at 1 Mbit/s).
pub const MIN_BABBLE_PERIOD_MS: f64 = 0.05;
/// Most babble frames one bus fault may send (bounded work and recording).
pub const MAX_BABBLE_FRAMES: f64 = 1.0e8;

/// Which node's frames a bus fault selects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BusSender {
    /// The plant emulator (or the rig): sensor frames, heartbeat, ground truth.
    Emulator,
    /// The diag node: pump command and status.
    DiagNode,
}

/// The ID of a babbling node's frames: a fixed 11-bit ID, or `"random"` (any 11-bit ID).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(untagged)]
pub enum BabbleId {
    Fixed(u32),
    Named(String),
}

impl BabbleId {
    /// The fixed ID, or `None` for random IDs (after validation).
    pub fn fixed(&self) -> Option<u32> {
        match self {
            BabbleId::Fixed(id) => Some(*id),
            BabbleId::Named(_) => None,
        }
    }
}

/// One bus fault, as written in a scenario's `[[fault]]` table with `kind = "bus"` (the `kind`
/// key is taken off before the rest is read into this).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct BusFaultSpec {
    /// Onset, s of simulated time.
    pub at_s: f64,
    /// End, s; `None`: to the end of the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub until_s: Option<f64>,
    /// DBC message names selected; empty: every message.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub messages: Vec<String>,
    /// The sender selected; `None`: either node.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sender: Option<BusSender>,
    /// Probability that a selected frame is lost.
    #[serde(default)]
    pub loss_rate: f64,
    /// Delay of every selected frame, ms.
    #[serde(default)]
    pub delay_ms: f64,
    /// A uniform random extra delay in [0, jitter_ms), ms.
    #[serde(default)]
    pub jitter_ms: f64,
    /// Probability that one random payload bit of a selected frame is flipped.
    #[serde(default)]
    pub corrupt_rate: f64,
    /// Probability that a selected frame arrives twice.
    #[serde(default)]
    pub duplicate_rate: f64,
    /// Probability that a selected frame is held back and arrives after the sender's next
    /// selected frame.
    #[serde(default)]
    pub reorder_rate: f64,
    /// Every selected frame is lost (a silent node, with `sender`).
    #[serde(default)]
    pub silent: bool,
    /// A babbling node's ID (or `"random"`); needs `babble_period_ms`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub babble_id: Option<BabbleId>,
    /// One babble frame every this many ms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub babble_period_ms: Option<f64>,
    /// The position of this table among the scenario's `[[fault]]` tables (for messages).
    #[serde(skip)]
    pub table_index: usize,
}

impl BusFaultSpec {
    /// True when the fault is active at `t_s`.
    pub fn is_active(&self, t_s: f64) -> bool {
        t_s >= self.at_s && self.until_s.is_none_or(|u| t_s < u)
    }

    /// True when the fault acts on frames that cross the bus (anything but babbling).
    pub fn acts_on_frames(&self) -> bool {
        self.silent
            || self.loss_rate > 0.0
            || self.delay_ms > 0.0
            || self.jitter_ms > 0.0
            || self.corrupt_rate > 0.0
            || self.duplicate_rate > 0.0
            || self.reorder_rate > 0.0
    }

    /// Checks the spec against the run's duration and the bus's DBC. `Err((key, reason))`
    /// names the key within the table (`loss_rate`).
    pub fn validate(
        &self,
        duration_s: f64,
        bus: Option<&Database>,
    ) -> Result<(), (String, String)> {
        let bad = |key: &str, reason: String| Err((key.to_string(), reason));
        if !(self.at_s.is_finite() && self.at_s >= 0.0 && self.at_s <= duration_s) {
            return bad(
                "at_s",
                format!(
                    "must be in [0, duration_s = {duration_s}] s, got {}",
                    self.at_s
                ),
            );
        }
        if let Some(u) = self.until_s
            && !(u.is_finite() && u > self.at_s)
        {
            return bad(
                "until_s",
                format!("must be > at_s = {} s, got {u}", self.at_s),
            );
        }
        for (key, v) in [
            ("loss_rate", self.loss_rate),
            ("corrupt_rate", self.corrupt_rate),
            ("duplicate_rate", self.duplicate_rate),
            ("reorder_rate", self.reorder_rate),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return bad(key, format!("must be a probability in [0, 1], got {v}"));
            }
        }
        for (key, v) in [("delay_ms", self.delay_ms), ("jitter_ms", self.jitter_ms)] {
            if !(v.is_finite() && (0.0..=MAX_DELAY_MS).contains(&v)) {
                return bad(key, format!("must be in [0, {MAX_DELAY_MS}] ms, got {v}"));
            }
        }
        if let Some(bus) = bus {
            for (i, name) in self.messages.iter().enumerate() {
                if bus.message_by_name(name).is_none() {
                    return bad(
                        &format!("messages[{i}]"),
                        format!("no message {name:?} in the bus's DBC ({})", bus.origin()),
                    );
                }
            }
        }
        match (&self.babble_id, self.babble_period_ms) {
            (None, None) => {}
            (None, Some(_)) => {
                return bad(
                    "babble_period_ms",
                    "needs babble_id (an 11-bit ID, or \"random\")".into(),
                );
            }
            (Some(_), None) => {
                return bad(
                    "babble_id",
                    "needs babble_period_ms (one babble frame every this many ms)".into(),
                );
            }
            (Some(id), Some(p)) => {
                match id {
                    BabbleId::Fixed(id) if *id > 0x7FF => {
                        return bad(
                            "babble_id",
                            format!("must be an 11-bit ID (0 to 0x7FF), got {id:#X}"),
                        );
                    }
                    BabbleId::Named(s) if s != "random" => {
                        return bad(
                            "babble_id",
                            format!("must be an 11-bit ID or \"random\", got {s:?}"),
                        );
                    }
                    _ => {}
                }
                if !(p.is_finite() && (MIN_BABBLE_PERIOD_MS..=60_000.0).contains(&p)) {
                    return bad(
                        "babble_period_ms",
                        format!("must be in [{MIN_BABBLE_PERIOD_MS}, 60000] ms, got {p}"),
                    );
                }
                let window_s = self.until_s.unwrap_or(duration_s).min(duration_s) - self.at_s;
                let frames = window_s * 1e3 / p;
                if frames > MAX_BABBLE_FRAMES {
                    return bad(
                        "babble_period_ms",
                        format!(
                            "{frames:.3e} babble frames over {window_s} s: at most {MAX_BABBLE_FRAMES:.0e} (set until_s, or a longer period)"
                        ),
                    );
                }
            }
        }
        if !self.acts_on_frames() && self.babble_id.is_none() {
            return bad(
                "kind",
                "a bus fault without an effect: set loss_rate, delay_ms, jitter_ms, corrupt_rate, duplicate_rate, reorder_rate, silent or babble_id".into(),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> BusFaultSpec {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn a_bus_fault_without_an_effect_or_with_a_bad_value_names_its_key() {
        let bus = Database::bundled();
        let check = |t: &str| spec(t).validate(60.0, Some(&bus)).map_err(|(k, _)| k);
        assert_eq!(check("at_s = 1"), Err("kind".into()));
        assert_eq!(check("at_s = 1\nloss_rate = 1.5"), Err("loss_rate".into()));
        assert_eq!(check("at_s = 1\ndelay_ms = -1"), Err("delay_ms".into()));
        assert_eq!(check("at_s = 70\nsilent = true"), Err("at_s".into()));
        assert_eq!(
            check("at_s = 10\nuntil_s = 5\nsilent = true"),
            Err("until_s".into())
        );
        assert_eq!(
            check("at_s = 1\nsilent = true\nmessages = [\"PlantLevels\", \"Nope\"]"),
            Err("messages[1]".into())
        );
        assert_eq!(check("at_s = 1\nbabble_id = 0"), Err("babble_id".into()));
        assert_eq!(
            check("at_s = 1\nbabble_id = 0x800\nbabble_period_ms = 1"),
            Err("babble_id".into())
        );
        assert_eq!(
            check("at_s = 1\nbabble_id = \"any\"\nbabble_period_ms = 1"),
            Err("babble_id".into())
        );
        assert_eq!(
            check("at_s = 1\nbabble_id = 0\nbabble_period_ms = 0.01"),
            Err("babble_period_ms".into())
        );
        assert_eq!(
            check("at_s = 0\nbabble_id = \"random\"\nbabble_period_ms = 0.1"),
            Ok(())
        );
        // 30 days of babble every 0.1 ms is 2.6e10 frames: refused, not run.
        assert_eq!(
            spec("at_s = 0\nbabble_id = 0\nbabble_period_ms = 0.1")
                .validate(30.0 * 86_400.0, Some(&bus))
                .map_err(|(k, _)| k),
            Err("babble_period_ms".into())
        );
        assert_eq!(
            check("at_s = 0\nmessages = [\"PlantLevels\"]\nsender = \"emulator\"\nloss_rate = 0.2"),
            Ok(())
        );
    }
}
