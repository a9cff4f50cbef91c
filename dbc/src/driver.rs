//! The thin tokio shell that puts a sans-IO [`Node`] on a SocketCAN bus.
//!
//! Time: the node lives in *bench time*, nanoseconds since the shell started, multiplied by
//! the speed factor (`--speed 5` runs the plant five times faster than real time; every node
//! on the bus must use the same factor). Received frames carry their kernel receive timestamp,
//! mapped into bench time; the node's timers are slept on with tokio.
//!
//! The loop ends on Ctrl-C or SIGTERM (clean stop), at `stop_after` (bench time), or when the
//! bus goes away (an error naming the interface).

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use crate::frame::{CanFrame, Node};
use crate::transport::{CanBus, TransportError};

/// How the shell runs its node.
#[derive(Clone, Copy, Debug)]
pub struct DriveOptions {
    /// Bench time runs this many times faster than wall time.
    pub speed: f64,
    /// Stop after this much bench time, ns (None: until a signal).
    pub stop_after_ns: Option<u64>,
}

/// Why the shell stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopReason {
    Signal,
    Duration,
}

/// Counters of the shell.
#[derive(Clone, Debug, Default)]
pub struct DriveStats {
    pub rx_frames: u64,
    pub tx_frames: u64,
    /// Frames sent per (id, extended).
    pub tx_by_id: std::collections::BTreeMap<(u32, bool), u64>,
    /// Frames received per (id, extended).
    pub rx_by_id: std::collections::BTreeMap<(u32, bool), u64>,
}

impl DriveStats {
    /// Per-ID counts as a JSON object keyed by the decimal ID (`x` prefix for extended IDs),
    /// the `--stats-out` format `bench run --iface` reads back.
    pub fn counts_json(map: &std::collections::BTreeMap<(u32, bool), u64>) -> serde_json::Value {
        map.iter()
            .map(|((id, ext), n)| {
                (
                    format!("{}{id}", if *ext { "x" } else { "" }),
                    serde_json::Value::from(*n),
                )
            })
            .collect::<serde_json::Map<_, _>>()
            .into()
    }
}

fn epoch_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Run `node` on `bus` until a signal, the duration, or a bus error.
pub async fn drive<N: Node>(
    node: &mut N,
    bus: &CanBus,
    opts: DriveOptions,
    stats: &mut DriveStats,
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
    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .map_err(|source| TransportError::Io {
            iface: bus.iface().to_string(),
            op: "signal handler",
            source,
        })?;
    // Time handed to the node never goes backwards (a kernel timestamp may be a little older
    // than the last timer tick).
    let mut last = 0u64;
    loop {
        let now = now_bench().max(last);
        last = now;
        if let Some(stop) = opts.stop_after_ns
            && now >= stop
        {
            return Ok(StopReason::Duration);
        }
        if node.next_wakeup_ns() <= now {
            node.poll(now, &mut tx);
        }
        for f in tx.drain(..) {
            bus.send(&f).await?;
            stats.tx_frames += 1;
            *stats.tx_by_id.entry((f.id, f.extended)).or_insert(0) += 1;
        }
        let mut wake = node.next_wakeup_ns();
        if let Some(stop) = opts.stop_after_ns {
            wake = wake.min(stop);
        }
        let sleep_ns = (wake.saturating_sub(now_bench()) as f64 / speed) as u64;
        let deadline = tokio::time::Instant::now() + Duration::from_nanos(sleep_ns);
        tokio::select! {
            biased;
            _ = tokio::signal::ctrl_c() => return Ok(StopReason::Signal),
            _ = sigterm.recv() => return Ok(StopReason::Signal),
            r = bus.recv() => {
                let tf = r?;
                stats.rx_frames += 1;
                *stats.rx_by_id.entry((tf.frame.id, tf.frame.extended)).or_insert(0) += 1;
                // Kernel timestamp into bench time; never before what the node has seen.
                let t = to_bench(tf.t_ns).clamp(last, now_bench().max(last));
                last = t;
                node.on_frame(t, &tf.frame, &mut tx);
            }
            _ = tokio::time::sleep_until(deadline) => {}
        }
    }
}

/// Write a JSON document atomically (temp file + rename), for the nodes' `--stats-out`.
pub fn write_json_atomic(path: &std::path::Path, value: &serde_json::Value) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(
        &tmp,
        serde_json::to_string_pretty(value).unwrap_or_default() + "\n",
    )?;
    std::fs::rename(&tmp, path)
}
