//! Watching a session while it runs: the live Foxglove view ([`tankbench_can::live`]), the
//! one-line terminal status, and, for a lockstep run served live, the pacing.
//!
//! - **Live view** (`--live[=ADDR]`): every frame is published on the recording's channels
//!   (`/can/raw`, `/can/<Message>`), at its time on the bus's clock.
//! - **Status line**: when stderr is a terminal, one line redrawn four times a second:
//!   session time, diagnosis state (and isolated fault), H1, pump command, and the detections
//!   so far (stage flags and states that rose). Off when stderr is not a terminal (CI logs,
//!   pipes).
//! - **Pacing** (lockstep with `--live`): a lockstep run is thousands of times faster than
//!   real time, far too fast to watch; served live it is paced at `--speed` times real time
//!   (the same pace `--iface` runs at), each frame published when the wall clock reaches its
//!   simulated time. The simulation is the same: same frames, same bytes in the recording.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tankbench_can::live::LiveServer;
use tankbench_dbc::CanFrame;
use tankbench_dbc::msg::DiagStatus;
use tankbench_dbc::roles::ResolvedRoles;
use tankbench_rig::RigProfile;

use crate::score::value_label;

/// Stage flags of DiagStatus in bus order, by the names the summary uses.
const STAGES: [&str; 6] = ["limit", "slope", "kalman_lrt", "cusum", "rls", "ekf"];

/// What the status line shows, updated frame by frame (no I/O: [`StatusLine`] draws it).
#[derive(Clone, Debug)]
pub struct Status {
    roles: ResolvedRoles,
    /// DiagStatus (tank.dbc) is on this bus.
    has_status: bool,
    t_s: f64,
    h1_cm: Option<f64>,
    pump_pct: Option<f64>,
    state: Option<DiagStatus>,
    prev_flags: [bool; 6],
    prev_state: u8,
    /// Stage flags and states that rose, in order (each named once).
    raised: Vec<String>,
}

impl Status {
    /// For a session on `rig`'s bus: H1 and the pump command through its roles, the diag
    /// node's state from tank.dbc's DiagStatus when the bus carries it.
    pub fn new(rig: &RigProfile) -> Status {
        Status {
            roles: rig.resolved.clone(),
            has_status: rig
                .bus
                .message_by_name(DiagStatus::NAME)
                .is_some_and(|m| m.id == DiagStatus::ID && !m.extended),
            t_s: 0.0,
            h1_cm: None,
            pump_pct: None,
            state: None,
            prev_flags: [false; 6],
            prev_state: 0,
            raised: Vec::new(),
        }
    }

    fn raise(&mut self, name: String) {
        if !self.raised.contains(&name) {
            self.raised.push(name);
        }
    }

    /// A frame at session time `t_s` (s since the session's start).
    pub fn observe(&mut self, t_s: f64, f: &CanFrame) {
        self.t_s = self.t_s.max(t_s);
        if let Some(Ok(v)) = self.roles.h1_cm.read(f) {
            self.h1_cm = Some(v);
        }
        if let Some(Ok(v)) = self.roles.pump_cmd_pct.read(f) {
            self.pump_pct = Some(v);
        }
        if self.has_status
            && f.id == DiagStatus::ID
            && !f.extended
            && let Ok(s) = DiagStatus::decode(f)
        {
            let flags = [
                s.limit_flag,
                s.slope_flag,
                s.kalman_lrt_flag,
                s.cusum_flag,
                s.rls_flag,
                s.ekf_flag,
            ];
            for (i, &fl) in flags.iter().enumerate() {
                let on = fl != 0;
                if on && !self.prev_flags[i] {
                    self.raise(STAGES[i].to_string());
                }
                self.prev_flags[i] = on;
            }
            if s.diag_state != self.prev_state && s.diag_state > 0 {
                self.raise(value_label("DiagStatus", "DiagState", s.diag_state));
            }
            self.prev_state = s.diag_state;
            self.state = Some(s);
        }
    }

    /// The line: `t 905.4 s | leak_detected (tank_leak) | H1 29.87 cm | pump 45.2 % |
    /// detections 4, last leak_detected`.
    pub fn line(&self) -> String {
        let state = match &self.state {
            Some(s) => {
                let st = value_label("DiagStatus", "DiagState", s.diag_state);
                if s.isolated_fault != 0 {
                    let k = value_label("DiagStatus", "IsolatedFault", s.isolated_fault);
                    format!("{st} ({k})")
                } else {
                    st
                }
            }
            None if self.has_status => "state -".to_string(),
            None => "no DiagStatus on this bus".to_string(),
        };
        let num = |v: Option<f64>, unit: &str| {
            v.map_or_else(|| "-".to_string(), |v| format!("{v:.2} {unit}"))
        };
        let det = match self.raised.last() {
            Some(last) => format!("detections {}, last {last}", self.raised.len()),
            None => "detections 0".to_string(),
        };
        format!(
            "t {:.1} s | {state} | H1 {} | pump {} | {det}",
            self.t_s,
            num(self.h1_cm, "cm"),
            num(self.pump_pct, "%")
        )
    }
}

/// [`Status`] drawn on stderr as one line, when stderr is a terminal.
pub struct StatusLine {
    status: Status,
    bar: indicatif::ProgressBar,
    last_draw: Option<Instant>,
}

/// Redraw interval of the status line.
const STATUS_EVERY: Duration = Duration::from_millis(250);

impl StatusLine {
    /// A status line for a session on `rig`, or `None` when stderr is not a terminal.
    pub fn on_terminal(rig: &RigProfile) -> Option<StatusLine> {
        if !std::io::stderr().is_terminal() {
            return None;
        }
        let bar = indicatif::ProgressBar::new_spinner();
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {wide_msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        Some(StatusLine {
            status: Status::new(rig),
            bar,
            last_draw: None,
        })
    }

    /// A frame at session time `t_s`; the line is redrawn at most every 250 ms.
    pub fn observe(&mut self, t_s: f64, f: &CanFrame) {
        self.status.observe(t_s, f);
        let now = Instant::now();
        if self
            .last_draw
            .is_none_or(|t| now.duration_since(t) >= STATUS_EVERY)
        {
            self.last_draw = Some(now);
            self.bar.set_message(self.status.line());
            self.bar.tick();
        }
    }
}

impl Drop for StatusLine {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// Holds a lockstep run to `speed` times real time: [`Pacer::wait_for`] sleeps until the wall
/// clock reaches a frame's simulated time.
#[derive(Clone, Copy, Debug)]
pub struct Pacer {
    speed: f64,
    start_ns: u64,
    t0: Instant,
}

impl Pacer {
    /// Simulated time `start_ns` is now; `speed` > 0.
    pub fn new(speed: f64, start_ns: u64) -> Pacer {
        Pacer {
            speed,
            start_ns,
            t0: Instant::now(),
        }
    }

    /// The wall time since the start at which simulated time `t_ns` is due.
    pub fn due(&self, t_ns: u64) -> Duration {
        Duration::from_secs_f64(t_ns.saturating_sub(self.start_ns) as f64 * 1e-9 / self.speed)
    }

    /// Sleeps until simulated time `t_ns` is due (not at all when it is already).
    pub fn wait_for(&self, t_ns: u64) {
        let due = self.due(t_ns);
        let elapsed = self.t0.elapsed();
        if due > elapsed + Duration::from_millis(1) {
            std::thread::sleep(due - elapsed);
        }
    }
}

/// How a session is watched: any of the live view, the status line and the pace.
#[derive(Default)]
pub struct Watch {
    pub live: Option<LiveServer>,
    pub status: Option<StatusLine>,
    pub pacer: Option<Pacer>,
}

impl Watch {
    /// Serves the live view on `live` (if given) for a session on `rig`'s bus seen on
    /// `interface`, with the status line when stderr is a terminal. Prints the address on
    /// stderr. Call outside a tokio runtime.
    pub fn start(
        rig: &RigProfile,
        live: Option<SocketAddr>,
        interface: &str,
        name: &str,
    ) -> anyhow::Result<Watch> {
        let live = match live {
            Some(addr) => {
                let l = LiveServer::start(
                    addr,
                    rig.bus.clone(),
                    interface,
                    &format!("tankbench {name}"),
                )?;
                eprintln!(
                    "live view on {} (Foxglove: Open connection, Foxglove WebSocket; layout foxglove/tankbench-layout.json)",
                    l.url()
                );
                Some(l)
            }
            None => None,
        };
        Ok(Watch {
            live,
            status: StatusLine::on_terminal(rig),
            pacer: None,
        })
    }

    /// A frame at `t_ns` on the bus's clock (ns since the epoch), `session_ns` since the
    /// session's start: paced, published, shown.
    pub fn on_frame(&mut self, t_ns: u64, session_ns: u64, f: &CanFrame) {
        if let Some(p) = &self.pacer {
            p.wait_for(t_ns);
        }
        if let Some(l) = &mut self.live {
            l.publish(t_ns, f);
        }
        if let Some(s) = &mut self.status {
            s.observe(session_ns as f64 * 1e-9, f);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tankbench_dbc::msg::{PlantLevels, PumpCmd};

    #[test]
    fn the_status_line_shows_time_state_h1_pump_and_the_detections() {
        let rig = RigProfile::bundled();
        let mut s = Status::new(&rig);
        assert_eq!(s.line(), "t 0.0 s | state - | H1 - | pump - | detections 0");
        let levels = PlantLevels {
            h1_cm: 29.87,
            h2_cm: 15.0,
            level_seq: 1,
            level_status: 0,
            level_crc: 0,
        };
        s.observe(900.0, &levels.encode());
        let cmd = PumpCmd {
            pump_cmd_pct: 45.2,
            ..Default::default()
        };
        s.observe(900.1, &cmd.encode());
        let mut st = DiagStatus {
            slope_flag: 1,
            diag_state: 1,
            ..Default::default()
        };
        s.observe(905.4, &st.encode());
        st.ekf_flag = 1;
        st.diag_state = 3;
        st.isolated_fault = 1;
        s.observe(935.4, &st.encode());
        s.observe(935.5, &st.encode());
        assert_eq!(
            s.line(),
            "t 935.5 s | leak_isolated_sized (tank_leak) | H1 29.87 cm | pump 45.20 % | detections 4, last leak_isolated_sized"
        );
    }

    #[test]
    fn the_pacer_holds_a_frame_until_its_time_at_the_speed() {
        let p = Pacer::new(100.0, 1_000_000_000);
        assert_eq!(p.due(1_000_000_000), Duration::ZERO);
        assert_eq!(p.due(2_000_000_000), Duration::from_millis(10));
        let t0 = Instant::now();
        p.wait_for(1_000_000_000 + 5_000_000_000); // 5 simulated s at 100x: 50 ms
        assert!(
            t0.elapsed() >= Duration::from_millis(45),
            "{:?}",
            t0.elapsed()
        );
        // Past frames do not wait.
        let t1 = Instant::now();
        p.wait_for(1_000_000_000);
        assert!(t1.elapsed() < Duration::from_millis(45));
    }
}
