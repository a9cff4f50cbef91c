//! Measures what MCAP recording costs per CAN frame on a one-simulated-hour workload
//! (36,000 steps of 100 ms, ~165,600 frames, i.e. ~331,000 MCAP messages: raw + decoded).
//!
//! `cargo run --release -p bench --example mcap_recording_cost [-- out_dir]`
//!
//! Prints one table row per configuration: our `SessionRecorder` (zstd levels x chunk sizes)
//! and, for comparison, `mcap::Writer` 0.26 fed the same JSON bytes. Times are the best of
//! several runs of this thread's CPU time (CLOCK_THREAD_CPUTIME_ID, so that other load on a
//! shared machine does not count), one thread, writing a real file.
//! `-- <dir> <level> <chunk_MiB> <runs>` runs only our recorder with that configuration
//! (for `perf record`).

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use tankbench::recording::raw_json::write_raw_json;
use tankbench::recording::{RecorderOptions, RecordingMode, SessionRecorder};
use tankbench_dbc::msg::{self, MESSAGES};
use tankbench_dbc::{CanFrame, TimedFrame};

/// A plausible hour of bus traffic: levels, inflow, pump command and diagnosis status every
/// 100 ms; estimate, counters, heartbeats and truth every second. Slowly varying values with
/// sensor noise, running sequence counters.
fn one_hour() -> Vec<TimedFrame> {
    let mut out = Vec::with_capacity(170_000);
    let mut noise = 0x1234_5678_u64;
    let mut rnd = move || {
        noise ^= noise << 13;
        noise ^= noise >> 7;
        noise ^= noise << 17;
        (noise % 7) as i64 - 3
    };
    let id = |name: &str| {
        MESSAGES
            .iter()
            .find(|m| m.name == name)
            .map(|m| m.id)
            .unwrap_or(0)
    };
    let (levels, inflow, pump, status) = (
        id("PlantLevels"),
        id("PlantInflow"),
        id("PumpCmd"),
        id("DiagStatus"),
    );
    let slow: Vec<u32> = [
        "DiagEstimate",
        "DiagCounters",
        "PlantHeartbeat",
        "DiagHeartbeat",
        "TruthLeak",
        "TruthState",
    ]
    .iter()
    .map(|n| id(n))
    .collect();
    for step in 0..36_000u64 {
        let t_ns = step * 100_000_000;
        let s = step as f64 / 36_000.0;
        let h1 = (3000.0 + 1500.0 * (s * 20.0).sin()) as i64 + rnd();
        let h2 = (2000.0 + 800.0 * (s * 20.0).cos()) as i64 + rnd();
        let seq = (step & 0xFF) as u8;
        let mut d = [0u8; 8];
        d[..2].copy_from_slice(&(h1 as i16).to_le_bytes());
        d[2..4].copy_from_slice(&(h2 as i16).to_le_bytes());
        d[4] = seq;
        out.push(TimedFrame {
            t_ns,
            frame: CanFrame::new(levels, &d),
        });
        let qi = (4500 + rnd()) as i16;
        let mut d = [0u8; 4];
        d[..2].copy_from_slice(&qi.to_le_bytes());
        d[2] = seq;
        out.push(TimedFrame {
            t_ns: t_ns + 50_000,
            frame: CanFrame::new(inflow, &d),
        });
        let cmd = (5000 + 10 * rnd()) as u16;
        let mut d = [0u8; 4];
        d[..2].copy_from_slice(&cmd.to_le_bytes());
        d[2] = 1;
        d[3] = seq;
        out.push(TimedFrame {
            t_ns: t_ns + 300_000,
            frame: CanFrame::new(pump, &d),
        });
        let mut d = [0u8; 8];
        let resid = ((100 + 20 * rnd()) as u32) << 1;
        d[2] = (resid & 0xFF) as u8;
        d[3] = (resid >> 8) as u8;
        d[6] = seq;
        out.push(TimedFrame {
            t_ns: t_ns + 400_000,
            frame: CanFrame::new(status, &d),
        });
        if step % 10 == 0 {
            for (k, &sid) in slow.iter().enumerate() {
                let Some(m) = msg::meta_by_id(sid, false) else {
                    continue;
                };
                let mut d = [0u8; 8];
                d[0] = (step / 10 % 16) as u8;
                d[2] = (200 + rnd()) as u8;
                out.push(TimedFrame {
                    t_ns: t_ns + 500_000 + k as u64 * 10_000,
                    frame: CanFrame::new(sid, &d[..usize::from(m.dlc)]),
                });
            }
        }
    }
    out
}

/// The workload, for other measuring programs that include this file.
#[allow(dead_code)]
pub fn one_hour_pub() -> Vec<TimedFrame> {
    one_hour()
}

struct Row {
    what: String,
    ns_per_frame: f64,
    /// All threads, ns/frame.
    process_ns: f64,
    wall_ns: f64,
    raw_b_per_frame: f64,
    file_b_per_frame: f64,
}

fn clock_s(clock: libc::clockid_t) -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// CPU time of this thread, seconds.
fn thread_cpu_s() -> f64 {
    clock_s(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time of the whole process (all threads, background compression included), seconds.
fn process_cpu_s() -> f64 {
    clock_s(libc::CLOCK_PROCESS_CPUTIME_ID)
}

fn best_of<F: FnMut() -> (f64, u64, u64)>(runs: usize, mut f: F) -> (f64, u64, u64) {
    let mut best = (f64::INFINITY, 0, 0);
    for _ in 0..runs {
        let r = f();
        if r.0 < best.0 {
            best = r;
        }
    }
    best
}

/// Returns (recording-thread CPU s, uncompressed bytes, file bytes); the process CPU time
/// and wall time of the best run go to `extra`.
fn ours(
    frames: &[TimedFrame],
    path: &Path,
    level: i32,
    chunk: usize,
    background: bool,
    extra: &mut (f64, f64),
) -> (f64, u64, u64) {
    let mut o = RecorderOptions::for_rig(
        &tankbench_rig::RigProfile::bundled(),
        RecordingMode::Lockstep,
        "lockstep",
    );
    o.zstd_level = level;
    o.chunk_size = chunk;
    o.background_compression = background;
    let (p0, w0) = (process_cpu_s(), std::time::Instant::now());
    let t0 = thread_cpu_s();
    let mut rec = SessionRecorder::create(path, o).expect("create");
    for tf in frames {
        rec.record(tf.t_ns, &tf.frame).expect("record");
    }
    let stats = rec.finish().expect("finish");
    let dt = thread_cpu_s() - t0;
    let (p, w) = (process_cpu_s() - p0, w0.elapsed().as_secs_f64());
    if extra.0 == 0.0 || dt < extra.0 {
        *extra = (p, w);
    }
    (dt, stats.uncompressed_bytes, stats.file_bytes)
}

/// The JSON encoding alone (raw + decoded into a reused buffer): the floor of any writer.
fn json_only(frames: &[TimedFrame]) -> (f64, u64, u64) {
    let mut buf = Vec::with_capacity(1024);
    let mut total = 0u64;
    let t0 = thread_cpu_s();
    for tf in frames {
        buf.clear();
        write_raw_json(&mut buf, &tf.frame);
        let _ = msg::write_json(&tf.frame, &mut buf);
        total += buf.len() as u64;
    }
    let dt = thread_cpu_s() - t0;
    std::hint::black_box(&buf);
    (dt, total, 0)
}

fn mcap_crate(frames: &[TimedFrame], path: &Path, level: u32, chunk: u64) -> (f64, u64, u64) {
    let t0 = thread_cpu_s();
    let file = std::fs::File::create(path).expect("create");
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(level)
        .chunk_size(Some(chunk))
        .library("tankbench-bench")
        .create(BufWriter::with_capacity(256 * 1024, file))
        .expect("mcap writer");
    let raw_schema = w
        .add_schema(
            tankbench::recording::raw_json::RAW_SCHEMA_NAME,
            "jsonschema",
            tankbench::recording::raw_json::RAW_SCHEMA.as_bytes(),
        )
        .expect("schema");
    let raw = w
        .add_channel(raw_schema, "/can/raw", "json", &BTreeMap::new())
        .expect("channel");
    let mut chans: BTreeMap<u32, u16> = BTreeMap::new();
    for m in MESSAGES {
        let s = w
            .add_schema(
                &format!("tankbench.{}", m.name),
                "jsonschema",
                msg::json_schema(m).as_bytes(),
            )
            .expect("schema");
        let c = w
            .add_channel(s, &format!("/can/{}", m.name), "json", &BTreeMap::new())
            .expect("channel");
        chans.insert(m.id, c);
    }
    let mut buf = Vec::with_capacity(1024);
    let mut seq = 0u32;
    for tf in frames {
        buf.clear();
        write_raw_json(&mut buf, &tf.frame);
        let header = mcap::records::MessageHeader {
            channel_id: raw,
            sequence: seq,
            log_time: tf.t_ns,
            publish_time: tf.t_ns,
        };
        w.write_to_known_channel(&header, &buf).expect("write");
        buf.clear();
        if msg::write_json(&tf.frame, &mut buf).is_ok() {
            let header = mcap::records::MessageHeader {
                channel_id: chans[&tf.frame.id],
                ..header
            };
            w.write_to_known_channel(&header, &buf).expect("write");
        }
        seq = seq.wrapping_add(1);
    }
    w.finish().expect("finish");
    drop(w);
    let dt = thread_cpu_s() - t0;
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    (dt, 0, size)
}

fn main() {
    let dir = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir);
    let path = dir.join(format!("mcap-cost-{}.mcap", std::process::id()));
    let frames = one_hour();
    let n = frames.len() as f64;
    let args: Vec<String> = std::env::args().collect();
    if args.len() >= 5 {
        let level: i32 = args[2].parse().expect("level");
        let chunk: usize = args[3].parse::<usize>().expect("chunk MiB") << 20;
        let runs: usize = args[4].parse().expect("runs");
        let background = args.get(5).is_some_and(|a| a == "bg");
        let mut extra = (0.0, 0.0);
        let (dt, raw, file) = best_of(runs, || {
            ours(&frames, &path, level, chunk, background, &mut extra)
        });
        println!(
            "zstd {level} chunk {} MiB background {background}: {:.0} ns/frame recording thread, \
             {:.0} all threads, {:.0} wall, {:.1} B/frame uncompressed, {:.1} B/frame file",
            chunk >> 20,
            dt * 1e9 / n,
            extra.0 * 1e9 / n,
            extra.1 * 1e9 / n,
            raw as f64 / n,
            file as f64 / n
        );
        let _ = std::fs::remove_file(&path);
        return;
    }
    let runs = 5;
    println!(
        "workload: {} frames (one simulated hour), {} runs each, best shown",
        frames.len(),
        runs
    );
    let mut rows = Vec::new();
    let (dt, bytes, _) = best_of(runs, || json_only(&frames));
    rows.push(Row {
        what: "JSON encoding only (raw + decoded)".into(),
        ns_per_frame: dt * 1e9 / n,
        process_ns: f64::NAN,
        wall_ns: f64::NAN,
        raw_b_per_frame: bytes as f64 / n,
        file_b_per_frame: 0.0,
    });
    for (chunk, level, background) in [
        (1usize << 20, -3, false),
        (1 << 20, 1, false),
        (2 << 20, -7, false),
        (2 << 20, -5, false),
        (2 << 20, -3, false),
        (2 << 20, -1, false),
        (2 << 20, 1, false),
        (2 << 20, 3, false),
        (4 << 20, -3, false),
        (4 << 20, 1, false),
        (1 << 20, -3, true),
        (1 << 20, 1, true),
        (2 << 20, -3, true),
        (2 << 20, 1, true),
        (2 << 20, 3, true),
    ] {
        let mut extra = (0.0, 0.0);
        let (dt, raw, file) = best_of(runs, || {
            ours(&frames, &path, level, chunk, background, &mut extra)
        });
        rows.push(Row {
            what: format!(
                "SessionRecorder zstd {level:>2}, chunk {} MiB, {}",
                chunk >> 20,
                if background { "background" } else { "inline" }
            ),
            ns_per_frame: dt * 1e9 / n,
            process_ns: extra.0 * 1e9 / n,
            wall_ns: extra.1 * 1e9 / n,
            raw_b_per_frame: raw as f64 / n,
            file_b_per_frame: file as f64 / n,
        });
    }
    for &level in &[1u32, 3] {
        let (dt, _, file) = best_of(runs, || mcap_crate(&frames, &path, level, 2 << 20));
        rows.push(Row {
            what: format!("mcap::Writer 0.26 zstd {level:>2}, chunk 2 MiB"),
            ns_per_frame: dt * 1e9 / n,
            process_ns: f64::NAN,
            wall_ns: f64::NAN,
            raw_b_per_frame: f64::NAN,
            file_b_per_frame: file as f64 / n,
        });
    }
    let _ = std::fs::remove_file(&path);
    println!(
        "| configuration | recording-thread CPU ns/frame | ms/hour | all-threads CPU ns/frame | wall ns/frame | uncompressed B/frame | file B/frame |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        println!(
            "| {} | {:.0} | {:.1} | {:.0} | {:.0} | {:.1} | {:.1} |",
            r.what,
            r.ns_per_frame,
            r.ns_per_frame * n / 1e6,
            r.process_ns,
            r.wall_ns,
            r.raw_b_per_frame,
            r.file_b_per_frame
        );
    }
}
