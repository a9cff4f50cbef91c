//! Micro benchmark: nanoseconds per frame of the decoded-JSON writers, generated
//! (`msg::write_json`) against generic (`Database::write_json`, numbers only and with labels),
//! over one simulated hour of tank.dbc traffic (the lockstep run's mix: four 10 Hz messages,
//! six 1 Hz ones, 165 600 frames), and the generic writer over random payloads of a rig DBC.
//!
//! Run: `cargo run --release -p tankbench-dbc --example json_write_cost [RIG.dbc]`
//!
//! The writers take turns over the whole hour, `JSON_BENCH_REPS` rounds (default 21), so a
//! busy machine slows all of them alike; reported are the median and the best round, and the
//! median of the per-round ratio to the generated writer. `--only generated|numbers|labels`
//! runs one writer (for `perf record` / `valgrind --tool=callgrind`).

use std::hint::black_box;
use std::time::Instant;

use tankbench_dbc::generic::{Database, JsonStyle};
use tankbench_dbc::{CanFrame, msg};

fn reps() -> usize {
    std::env::var("JSON_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(21)
}

/// Deterministic payload bytes (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// One simulated hour of tank.dbc frames with in-range physical values.
fn tank_hour(db: &Database) -> Vec<CanFrame> {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let mut frames = Vec::with_capacity(166_000);
    let fast = ["PlantLevels", "PlantInflow", "PumpCmd", "DiagStatus"];
    for _second in 0..3600u32 {
        for tick in 0..10 {
            for (k, m) in db.messages().iter().enumerate() {
                let rate_hz = if fast.contains(&m.name.as_str()) {
                    10
                } else {
                    1
                };
                if m.name == "BenchFaultCmd" || (rate_hz == 1 && tick != k % 10) {
                    continue;
                }
                let values: Vec<f64> = m
                    .signals
                    .iter()
                    .map(|s| {
                        let b = s.raw_bounds();
                        let raw = b.lo as f64 + rng.unit() * (b.hi - b.lo) as f64;
                        raw.round() * s.factor + s.offset
                    })
                    .collect();
                frames.push(m.encode(&values));
            }
        }
    }
    frames
}

type Writer<'a> = Box<dyn FnMut(&CanFrame, &mut Vec<u8>) -> bool + 'a>;

/// ns/frame of one pass of `write` over `frames`, and the JSON bytes written. The output is
/// cleared every 4096 frames (the recorder writes into a chunk buffer).
fn pass(frames: &[CanFrame], write: &mut Writer<'_>, out: &mut Vec<u8>) -> (f64, usize) {
    out.clear();
    let t = Instant::now();
    let mut ok = 0usize;
    let mut bytes = 0;
    for (i, f) in frames.iter().enumerate() {
        if i % 4096 == 0 {
            bytes += out.len();
            out.clear();
        }
        ok += usize::from(write(black_box(f), out));
    }
    bytes += out.len();
    black_box(&out);
    assert_eq!(ok, frames.len(), "every frame decodes");
    (t.elapsed().as_nanos() as f64 / frames.len() as f64, bytes)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs the writers in turn, `reps()` rounds, and prints one line each.
fn compare(frames: &[CanFrame], writers: &mut [(&str, Writer<'_>)]) {
    let mut out = Vec::with_capacity(1 << 20);
    let n = writers.len();
    let mut ns: Vec<Vec<f64>> = vec![Vec::new(); n];
    let mut bytes = vec![0usize; n];
    for _ in 0..reps() {
        for (k, (_, w)) in writers.iter_mut().enumerate() {
            let (t, b) = pass(frames, w, &mut out);
            ns[k].push(t);
            bytes[k] = b;
        }
    }
    for k in 0..n {
        let mut ratio: Vec<f64> = ns[k].iter().zip(&ns[0]).map(|(a, b)| a / b).collect();
        let best = ns[k].iter().copied().fold(f64::INFINITY, f64::min);
        let med = median(&mut ns[k].clone());
        println!(
            "{:<40} {med:6.1} ns/frame median, {best:6.1} best, {:.2}x the first; {:.4} s per simulated hour; {:.1} JSON bytes/frame",
            writers[k].0,
            median(&mut ratio),
            med * 165_600.0 / 1e9,
            bytes[k] as f64 / frames.len() as f64
        );
    }
}

fn main() {
    let db = Database::bundled();
    let frames = tank_hour(&db);
    let args: Vec<String> = std::env::args().collect();
    let mut writers: Vec<(&str, Writer<'_>)> = vec![
        (
            "generated msg::write_json",
            Box::new(|f: &CanFrame, out: &mut Vec<u8>| msg::write_json(f, out).is_ok()),
        ),
        (
            "generic write_json, JsonStyle::Numbers",
            Box::new(|f: &CanFrame, out: &mut Vec<u8>| {
                db.write_json(f, out, JsonStyle::Numbers).is_ok()
            }),
        ),
        (
            "generic write_json, JsonStyle::Labels",
            Box::new(|f: &CanFrame, out: &mut Vec<u8>| {
                db.write_json(f, out, JsonStyle::Labels).is_ok()
            }),
        ),
    ];
    if let Some(i) = args.iter().position(|a| a == "--only") {
        let k = match args.get(i + 1).map(String::as_str) {
            Some("generated") => 0,
            Some("numbers") => 1,
            Some("labels") => 2,
            other => {
                eprintln!("--only generated|numbers|labels, not {other:?}");
                std::process::exit(2);
            }
        };
        let one = writers.swap_remove(k);
        compare(&frames, &mut [one]);
        return;
    }
    println!("tank.dbc, one simulated hour: {} frames", frames.len());
    compare(&frames, &mut writers);
    if let Some(path) = args.get(1) {
        let rig = Database::from_file(std::path::Path::new(path)).unwrap_or_else(|e| {
            eprintln!("{e}");
            std::process::exit(2);
        });
        let (rig, _) = rig.classic_only();
        let mut rng = Rng(7);
        let classic: Vec<&_> = rig.messages().iter().collect();
        let frames: Vec<CanFrame> = (0..165_600)
            .map(|i| {
                let m = classic[i % classic.len()];
                let data: Vec<u8> = (0..m.dlc).map(|_| rng.next() as u8).collect();
                CanFrame::try_new(m.id, m.extended, &data).unwrap_or(CanFrame::new(0, &[]))
            })
            .collect();
        println!(
            "{path}: {} messages, {} random frames",
            classic.len(),
            frames.len()
        );
        compare(
            &frames,
            &mut [
                (
                    "generic write_json, JsonStyle::Numbers",
                    Box::new(|f: &CanFrame, out: &mut Vec<u8>| {
                        rig.write_json(f, out, JsonStyle::Numbers).is_ok()
                    }),
                ),
                (
                    "generic write_json, JsonStyle::Labels",
                    Box::new(|f: &CanFrame, out: &mut Vec<u8>| {
                        rig.write_json(f, out, JsonStyle::Labels).is_ok()
                    }),
                ),
            ],
        );
    }
}
