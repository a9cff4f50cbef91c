//! The thin tokio shell that puts a sans-IO [`Node`] on a SocketCAN bus.
//!
//! Time: the node lives in *bench time*, nanoseconds since the shell started, multiplied by
//! the speed factor (`--speed 5` runs the plant five times faster than real time; every node
//! on the bus must use the same factor). Received frames carry their kernel receive timestamp,
//! mapped into bench time; the node's timers are slept on with tokio.
//!
//! The loop ends when the `shutdown` future resolves (the binaries pass
//! [`shutdown_signal`]: Ctrl-C or SIGTERM), at `stop_after` (bench time), or when the bus goes
//! away (an error naming the interface). The shutdown is passed in as a future, as mini-redis
//! does, so a caller decides what stops the loop and the loop itself installs no handler.

use std::collections::BTreeMap;
use std::future::Future;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use tankbench_dbc::{CanFrame, Node};

use crate::transport::{CanBus, TransportError};

/// How the shell runs its node.
#[derive(Clone, Copy, Debug)]
pub struct DriveOptions {
    /// Bench time runs this many times faster than wall time.
    pub speed: f64,
    /// Stop after this much bench time, ns (None: until shutdown).
    pub stop_after_ns: Option<u64>,
}

/// Why the shell stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The shutdown future resolved (a signal).
    Shutdown,
    /// `stop_after_ns` was reached.
    Duration,
}

/// A frame identity for per-ID counters: `"0x100"` or `"0x18DAF110x"` (extended) in JSON.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FrameKey {
    pub id: u32,
    pub extended: bool,
}

impl std::fmt::Display for FrameKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "0x{:X}{}", self.id, if self.extended { "x" } else { "" })
    }
}

impl std::str::FromStr for FrameKey {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (body, extended) = match s.strip_suffix('x') {
            Some(b) => (b, true),
            None => (s, false),
        };
        let hex = body
            .strip_prefix("0x")
            .ok_or_else(|| format!("frame key {s:?}: expected 0x<hex>[x]"))?;
        let id = u32::from_str_radix(hex, 16).map_err(|e| format!("frame key {s:?}: {e}"))?;
        Ok(FrameKey { id, extended })
    }
}

impl Serialize for FrameKey {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for FrameKey {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Counters of the shell: what crossed the socket.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DriveStats {
    pub rx_frames: u64,
    pub tx_frames: u64,
    /// Frames sent per identifier.
    pub tx_by_id: BTreeMap<FrameKey, u64>,
    /// Frames received per identifier.
    pub rx_by_id: BTreeMap<FrameKey, u64>,
    /// CAN FD frames received and skipped (the transport is classic CAN).
    pub can_fd_skipped: u64,
}

fn epoch_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM. If the SIGTERM handler cannot be installed, only
/// Ctrl-C stops it (logged).
pub async fn shutdown_signal() {
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        Err(e) => {
            tracing::warn!(error = %e, "cannot install the SIGTERM handler; Ctrl-C still stops");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Run `node` on `bus` until `shutdown` resolves, the duration is reached, or a bus error.
pub async fn drive<N: Node>(
    node: &mut N,
    bus: &CanBus,
    opts: DriveOptions,
    stats: &mut DriveStats,
    shutdown: impl Future<Output = ()>,
) -> Result<StopReason, TransportError> {
    drive_observed(node, bus, opts, stats, shutdown, &mut |_, _| {}).await
}

/// As [`drive`], handing every frame the node sends (after it went out, at the wall clock's
/// time) and receives (at its kernel receive time) to `observe`, with its time in ns since
/// the epoch: e.g. to serve the node's view of the bus live.
pub async fn drive_observed<N: Node>(
    node: &mut N,
    bus: &CanBus,
    opts: DriveOptions,
    stats: &mut DriveStats,
    shutdown: impl Future<Output = ()>,
    observe: &mut dyn FnMut(u64, &CanFrame),
) -> Result<StopReason, TransportError> {
    let speed = if opts.speed.is_finite() && opts.speed > 0.0 {
        opts.speed
    } else {
        1.0
    };
    let t0_epoch = epoch_ns();
    let t0 = tokio::time::Instant::now();
    let to_bench = |epoch: u64| (epoch.saturating_sub(t0_epoch) as f64 * speed) as u64;
    let now_bench = move || (t0.elapsed().as_nanos() as f64 * speed) as u64;
    let mut tx: Vec<CanFrame> = Vec::with_capacity(16);
    tokio::pin!(shutdown);
    // Time handed to the node never goes backwards (a kernel timestamp may be a little older
    // than the last timer tick).
    let mut last = 0u64;
    let result = loop {
        let now = now_bench().max(last);
        last = now;
        if let Some(stop) = opts.stop_after_ns
            && now >= stop
        {
            break Ok(StopReason::Duration);
        }
        if node.next_wakeup_ns() <= now {
            node.poll(now, &mut tx);
        }
        for f in tx.drain(..) {
            bus.send(&f).await?;
            observe(epoch_ns(), &f);
            stats.tx_frames += 1;
            *stats
                .tx_by_id
                .entry(FrameKey {
                    id: f.id,
                    extended: f.extended,
                })
                .or_insert(0) += 1;
        }
        let mut wake = node.next_wakeup_ns();
        if let Some(stop) = opts.stop_after_ns {
            wake = wake.min(stop);
        }
        let sleep_ns = (wake.saturating_sub(now_bench()) as f64 / speed) as u64;
        let deadline = tokio::time::Instant::now() + Duration::from_nanos(sleep_ns);
        tokio::select! {
            biased;
            _ = &mut shutdown => break Ok(StopReason::Shutdown),
            r = bus.recv() => {
                let tf = match r {
                    Ok(tf) => tf,
                    Err(e) => break Err(e),
                };
                stats.rx_frames += 1;
                *stats
                    .rx_by_id
                    .entry(FrameKey { id: tf.frame.id, extended: tf.frame.extended })
                    .or_insert(0) += 1;
                observe(tf.t_ns, &tf.frame);
                // Kernel timestamp into bench time; never before what the node has seen.
                let t = to_bench(tf.t_ns).clamp(last, now_bench().max(last));
                last = t;
                node.on_frame(t, &tf.frame, &mut tx);
            }
            _ = tokio::time::sleep_until(deadline) => {}
        }
    };
    stats.can_fd_skipped = bus.can_fd_skipped();
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_keys_print_and_parse_standard_and_extended_ids() {
        let k = FrameKey {
            id: 0x18DA_F110,
            extended: true,
        };
        assert_eq!(k.to_string(), "0x18DAF110x");
        assert_eq!("0x18DAF110x".parse::<FrameKey>(), Ok(k));
        assert_eq!(
            "0x100".parse::<FrameKey>(),
            Ok(FrameKey {
                id: 0x100,
                extended: false
            })
        );
        assert!("256".parse::<FrameKey>().is_err());
        let mut m = BTreeMap::new();
        m.insert(k, 3u64);
        let json = serde_json::to_string(&m).unwrap_or_default();
        assert_eq!(json, r#"{"0x18DAF110x":3}"#);
        let back: BTreeMap<FrameKey, u64> = serde_json::from_str(&json).unwrap_or_default();
        assert_eq!(back, m);
    }
}
