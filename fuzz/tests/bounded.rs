//! The fuzz targets in `cargo test`: each runs on mutations of its seeds (bit flips, byte
//! changes, insertions, deletions, duplicated and spliced ranges, and numbers of the input
//! replaced by the values that broke inputs in issue 9: nan, inf, -1, 0, 1e300, 2^32 - 1,
//! 2^64 - 1), under an allocator that fails past `MEMORY_LIMIT` (the test process aborts).
//! `TANKBENCH_FUZZ_CASES` sets the count per target (default 300); the 10^6-input runs are
//! libFuzzer's (fuzz/run).

use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};

#[global_allocator]
static ALLOC: cap::Cap<std::alloc::System> =
    cap::Cap::new(std::alloc::System, tankbench_fuzz::MEMORY_LIMIT);

const VALUES: [&str; 9] = [
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "1e300",
    "1e-9",
    "4294967295",
    "18446744073709551615",
];

/// One mutation: (kind, where, what).
type Edit = (u8, u64, u64);

fn mutate(seed: &[u8], other: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for &(kind, a, b) in edits {
        let n = v.len().max(1);
        let at = (a % n as u64) as usize;
        match kind % 8 {
            0 if !v.is_empty() => v[at] ^= 1 << (b % 8),
            1 if !v.is_empty() => v[at] = b as u8,
            2 => v.insert(at.min(v.len()), b as u8),
            3 if !v.is_empty() => {
                let end = (at + 1 + (b % 64) as usize).min(v.len());
                v.drain(at..end);
            }
            4 if !v.is_empty() => {
                let end = (at + 1 + (b % 256) as usize).min(v.len());
                let piece = v[at..end].to_vec();
                let to = (b as usize / 256) % v.len();
                v.splice(to..to, piece);
            }
            5 => v.truncate(at),
            6 if !other.is_empty() => {
                let from = (b as usize) % other.len();
                let end = (from + 1 + (a % 512) as usize).min(other.len());
                v.splice(
                    at.min(v.len())..at.min(v.len()),
                    other[from..end].iter().copied(),
                );
            }
            _ => {
                // The number after the at-th '=' (or anywhere) becomes an issue-9 value.
                let value = VALUES[(b % VALUES.len() as u64) as usize].as_bytes();
                if let Some(start) = (at..v.len()).find(|&i| v[i].is_ascii_digit()) {
                    let end = (start..v.len())
                        .find(|&i| !(v[i].is_ascii_digit() || b".eE+-".contains(&v[i])))
                        .unwrap_or(v.len());
                    v.splice(start..end, value.iter().copied());
                }
            }
        }
    }
    v
}

fn cases() -> u32 {
    std::env::var("TANKBENCH_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(300)
}

fn fuzz(name: &str) {
    let target = tankbench_fuzz::TARGETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, f)| *f)
        .expect("a target");
    let seeds = tankbench_fuzz::seeds(name).expect("the seeds");
    assert!(!seeds.is_empty(), "{name}: no seeds");
    // The seeds themselves first: every reader accepts its own repository's files.
    for s in &seeds {
        target(s);
    }
    let mut runner = TestRunner::new(Config {
        cases: cases(),
        failure_persistence: None,
        ..Config::default()
    });
    let n = seeds.len();
    let strategy = (
        0..n,
        0..n,
        proptest::collection::vec((any::<u8>(), any::<u64>(), any::<u64>()), 1..6),
    );
    runner
        .run(&strategy, |(i, j, edits)| {
            let input = mutate(&seeds[i], &seeds[j], &edits);
            target(&input);
            prop_assert!(ALLOC.allocated() < tankbench_fuzz::MEMORY_LIMIT);
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{name}: {e}"));
}

#[test]
fn scenario_reader_survives_mutated_scenarios() {
    fuzz("scenario");
}

#[test]
fn rig_profile_reader_survives_mutated_profiles() {
    fuzz("rig_profile");
}

#[test]
fn calibration_reader_survives_mutated_calibrations() {
    fuzz("calibration");
}

#[test]
fn candump_reader_survives_mutated_logs() {
    fuzz("candump");
}

#[test]
fn mcap_reader_survives_mutated_recordings() {
    fuzz("mcap");
}

#[test]
fn dbc_reader_survives_mutated_dbc_files() {
    fuzz("dbc");
}

/// The inputs issue 9 found, as fixed regressions of the targets.
#[test]
fn issue_9_inputs_pass_through_the_targets() {
    let cal = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../diag-node/calibration/default.toml"
    ))
    .unwrap();
    for (from, to) in [
        ("lrt_window = 200", "lrt_window = 4294967295"),
        ("flow_delay = 11", "flow_delay = 1000000000000"),
        ("slope_window_s = 20.0", "slope_window_s = 1e300"),
        ("arm_band_cm = 2.5", "arm_band_cm = nan"),
    ] {
        tankbench_fuzz::calibration(cal.replace(from, to).as_bytes());
    }
    tankbench_fuzz::candump(b"(18446744073.709551) vcan0 100#00\n");
    let mut tiny = b"\x89MCAP0\r\n\x06".to_vec();
    tiny.extend_from_slice(&(1u64 << 30).to_le_bytes());
    tiny.extend_from_slice(&[0; 100]);
    tankbench_fuzz::mcap(&tiny);
    tankbench_fuzz::scenario(
        b"name = \"x\"\nduration_s = 60\n[plant]\nrk4_step_s = 1e-9\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n",
    );
    tankbench_fuzz::scenario(
        b"name = \"x\"\nduration_s = 60\n[emulator]\nslow_period_ms = 0\n[controller]\nkind = \"pi\"\nsetpoint_cm = 30\n",
    );
    assert!(ALLOC.allocated() < tankbench_fuzz::MEMORY_LIMIT);
}
