//! # tankbench-fuzz: the input readers under arbitrary bytes
//!
//! One function per reader a user feeds files to; each takes any bytes and must return
//! without panicking, within [`MEMORY_LIMIT`] of allocations, in bounded time:
//!
//! | target | what it reads | and then |
//! |---|---|---|
//! | [`scenario`] | a scenario file (on the bundled rig) | builds both nodes and runs 2 simulated s lockstep |
//! | [`rig_profile`] | a rig profile (with the bundled tank.dbc) | builds the emulator's bus |
//! | [`calibration`] | a calibration file | builds the diag node with all five stages and polls it |
//! | [`candump`] | a candump -L log | every line through the streaming reader |
//! | [`mcap`] | a recording | the session reader (summary, metadata), every frame, a candump export |
//! | [`dbc`] | a DBC file | decodes a frame of every message |
//!
//! They run under libFuzzer (`fuzz/run`: 10^6 inputs each, with libFuzzer's RSS, malloc and
//! time limits and the [`cap`] allocator below) and, a few thousand mutated seeds each,
//! in `cargo test` (tests/bounded.rs, same allocator limit).

use std::path::{Path, PathBuf};

use tankbench::lockstep::{FrameSink, Lockstep, Sender};
use tankbench_dbc::CanFrame;
use tankbench_rig::{RigProfile, Scenario, Setup, SourceFile};

/// Every target stays below this much live heap, bytes: the largest buffer a reader may hold
/// for a small input is a decompressed MCAP chunk (at most 256 MiB, `MAX_CHUNK_LEN`), plus
/// what the nodes and the parsers need (a few MiB).
pub const MEMORY_LIMIT: usize = 320 << 20;

/// A fuzz target: one input, any bytes.
pub type Target = fn(&[u8]);

/// The targets by name (the libFuzzer binaries' names).
pub const TARGETS: [(&str, Target); 6] = [
    ("scenario", scenario),
    ("rig_profile", rig_profile),
    ("calibration", calibration),
    ("candump", candump),
    ("mcap", mcap),
    ("dbc", dbc),
];

/// Text of a TOML input: invalid UTF-8 is a refusal like any other.
fn text(data: &[u8]) -> Option<&str> {
    std::str::from_utf8(data).ok()
}

struct CountFrames(u64);

impl FrameSink for CountFrames {
    type Error = std::convert::Infallible;
    fn on_frame(&mut self, _: u64, _: &CanFrame, _: Sender) -> Result<(), Self::Error> {
        self.0 += 1;
        Ok(())
    }
}

/// A scenario file on the bundled rig (its own `rig` key is not followed: the fuzzer must not
/// read files of this machine). Accepted ones build both nodes and run 2 simulated seconds.
pub fn scenario(data: &[u8]) {
    let Some(text) = text(data) else { return };
    let source = SourceFile {
        path: PathBuf::from("fuzz.toml"),
        text: text.to_string(),
    };
    let Ok((s, rig)) = Scenario::on_loaded_rig(&source, RigProfile::bundled()) else {
        return;
    };
    let Ok(setup) = Setup::control_only(s, source, rig) else {
        return;
    };
    if let Ok(mut run) = Lockstep::new(&setup) {
        let start = setup.scenario.start_utc_ns;
        let mut sink = CountFrames(0);
        let _ = run.run_until(start.saturating_add(2_000_000_000), &mut sink);
    }
}

/// A rig profile with the bundled tank.dbc as its DBC.
pub fn rig_profile(data: &[u8]) {
    let Some(text) = text(data) else { return };
    if let Ok(rig) =
        RigProfile::from_recorded("fuzz.toml", text, "tank.dbc", tankbench_dbc::TANK_DBC)
    {
        let _ = rig.emulator_bus();
    }
}

/// A calibration file; an accepted one builds the diag node (every stage's windows and
/// delays are allocated here) and polls it once.
pub fn calibration(data: &[u8]) {
    use diag_node::config::DiagNodeConfig;
    use diag_node::control::{ControllerConfig, ControllerKind};
    let Some(text) = text(data) else { return };
    let Ok(cal) = diag_node::diagnosis::Calibration::from_toml(text, "fuzz.toml") else {
        return;
    };
    let mut cfg = DiagNodeConfig::new(ControllerConfig::new(ControllerKind::Pi, cal.setpoint_cm));
    // The node refuses a calibration of another period: give it the calibration's.
    let period_ms = (cal.period_s * 1000.0).round();
    if (1.0..=60_000.0).contains(&period_ms) {
        cfg.period_ms = period_ms as u32;
        cfg.sensor_timeout_ms = cfg.sensor_timeout_ms.max(cfg.period_ms);
    }
    let bus = tankbench_dbc::generic::Database::bundled();
    if let Ok(mut node) = diag_node::DiagNode::new(cfg, bus, cal, 0) {
        use tankbench_dbc::Node as _;
        let mut tx = Vec::new();
        let t = node.next_wakeup_ns();
        node.poll(t, &mut tx);
    }
}

/// A candump -L log, line by line through the streaming reader.
pub fn candump(data: &[u8]) {
    let len = data.len() as u64;
    let reader = tankbench::candump::CandumpReader::from_reader(
        Path::new("fuzz.log"),
        std::io::Cursor::new(data.to_vec()),
        len,
    );
    for item in reader {
        if item.is_err() {
            break;
        }
    }
}

/// Where the MCAP target writes its input: the reader reads files (as `bench` does), so the
/// input goes to a file of its own on tmpfs when there is one.
fn scratch_file() -> PathBuf {
    let dir = Path::new("/dev/shm");
    let dir = if dir.is_dir() {
        dir.to_path_buf()
    } else {
        std::env::temp_dir()
    };
    let thread = format!("{:?}", std::thread::current().id())
        .chars()
        .filter(char::is_ascii_digit)
        .collect::<String>();
    dir.join(format!(
        "tankbench-fuzz-{}-{thread}.mcap",
        std::process::id()
    ))
}

/// A recording: the session reader (summary section or data section, metadata, attachments),
/// every frame of the streaming reader, and a candump export of it.
pub fn mcap(data: &[u8]) {
    let path = scratch_file();
    if std::fs::write(&path, data).is_err() {
        return;
    }
    if let Ok(r) = tankbench::recording::read_session(&path) {
        let _ = r.statistics();
        for f in r.frames() {
            if f.is_err() {
                break;
            }
        }
    }
    let _ = tankbench::candump::write_candump(
        &path,
        &mut std::io::sink(),
        "can0",
        Path::new("-"),
        None,
    );
    let _ = std::fs::remove_file(&path);
}

/// A DBC file: every message decodes a frame of its ID and DLC (data from the input).
pub fn dbc(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let Ok(db) = tankbench_dbc::generic::Database::parse(&text, "fuzz.dbc") else {
        return;
    };
    let mut payload = [0u8; 8];
    for (b, d) in payload.iter_mut().zip(data.iter().rev()) {
        *b = *d;
    }
    for m in db.messages().iter().take(256) {
        if let Ok(f) = CanFrame::try_new(m.id, m.extended, &payload[..usize::from(m.dlc.min(8))]) {
            let _ = db.decode(&f);
        }
    }
}

/// The workspace root.
fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

/// The seed inputs of a target: the repository's own files of that kind (every scenario, the
/// bundled profile, the calibrations, tank.dbc and the test DBC) and, for the readers of
/// recordings and logs, a short lockstep session and its candump export.
pub fn seeds(target: &str) -> std::io::Result<Vec<Vec<u8>>> {
    let ws = workspace();
    let read = |rel: &str| std::fs::read(ws.join(rel));
    let mut out = Vec::new();
    match target {
        "scenario" => {
            let mut names: Vec<PathBuf> = std::fs::read_dir(ws.join("scenarios"))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.extension().is_some_and(|e| e == "toml")
                        && !p.to_string_lossy().ends_with(".cal.toml")
                })
                .collect();
            names.sort();
            for p in names {
                out.push(std::fs::read(p)?);
            }
        }
        "rig_profile" => out.push(read("rigs/tank.toml")?),
        "calibration" => {
            out.push(read("diag-node/calibration/default.toml")?);
            out.push(read("scenarios/single-tank.cal.toml")?);
        }
        "dbc" => {
            out.push(read("dbc/tank.dbc")?);
            out.push(read("dbc/src/testdata/moto.dbc")?);
        }
        "mcap" | "candump" => {
            let mcap = short_session()?;
            if target == "mcap" {
                out.push(mcap);
            } else {
                let path = scratch_file();
                std::fs::write(&path, &mcap)?;
                let mut log = Vec::new();
                let r = tankbench::candump::write_candump(
                    &path,
                    &mut log,
                    "vcan0",
                    Path::new("-"),
                    None,
                );
                let _ = std::fs::remove_file(&path);
                r.map_err(std::io::Error::other)?;
                out.push(log);
            }
        }
        other => {
            return Err(std::io::Error::other(format!("no fuzz target {other}")));
        }
    }
    Ok(out)
}

/// A 3-second lockstep session with a leak from 1 s, recorded: about 140 frames in a few
/// chunks, with the scenario, rig, calibration and DBC in its metadata and attachments.
fn short_session() -> std::io::Result<Vec<u8>> {
    let source = SourceFile {
        path: PathBuf::from("seed.toml"),
        text: "name = \"seed\"\nduration_s = 3\nseed = 1\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n[[fault]]\nkind = \"leak\"\nat_s = 1\narea_cm2 = 0.02\n".into(),
    };
    let (s, rig) =
        Scenario::on_loaded_rig(&source, RigProfile::bundled()).map_err(std::io::Error::other)?;
    let setup = Setup::with_calibration(
        s,
        source,
        rig,
        (
            diag_node::diagnosis::Calibration::bundled(),
            tankbench_rig::setup::CalibrationSource::Bundled,
        ),
    )
    .map_err(std::io::Error::other)?;
    let path = scratch_file().with_extension("seed.mcap");
    let opts = tankbench::session::SessionOptions {
        record: Some(tankbench::session::RecordTo {
            path: path.clone(),
            threads: tankbench::session::RecordThreads::Inline,
        }),
        ..Default::default()
    };
    tankbench::session::run_session(&setup, &opts).map_err(std::io::Error::other)?;
    let bytes = std::fs::read(&path)?;
    let _ = std::fs::remove_file(&path);
    Ok(bytes)
}
