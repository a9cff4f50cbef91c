//! Measures the plant model's speed: one simulated hour at a 100 ms sample period (10 ms RK4
//! sub-steps, 360,000 RK4 steps) under a PI level controller whose command changes every
//! sample, so every sample also has a delayed-input breakpoint. A leak ramps in at 20 min.
//!
//! Run: `cargo run --release -p plant-emulator --example plant_speed`

use std::time::Instant;

use plant_emulator::faults::{FaultKind, FaultSchedule, FaultSpec};
use plant_emulator::model::{Plant, PlantParams};

/// Chunks of the hour timed separately (100 simulated seconds each).
const CHUNKS: usize = 36;

/// Runs one simulated hour; returns final H1, the largest command history seen and the wall
/// time of each 100 s chunk.
fn one_hour() -> (f64, usize, u64, [f64; CHUNKS]) {
    let mut plant = Plant::new(PlantParams::default()).expect("default params are valid");
    let mut leak = FaultSpec::new(FaultKind::Leak, 1200.0, 0.05);
    leak.ramp_s = 300.0;
    plant.set_faults(FaultSchedule::new(vec![leak]).expect("valid leak"));
    let (kp, ki, period_s, r_cm) = (8.0, 0.05, 0.1, 30.0);
    let mut integral = 0.0;
    let mut max_history = 0;
    let mut chunk_s = [0.0; CHUNKS];
    for (j, chunk) in chunk_s.iter_mut().enumerate() {
        let start = Instant::now();
        for i in 1..=1000u32 {
            let k = u32::try_from(j).expect("36 chunks") * 1000 + i;
            let t = f64::from(k) * period_s;
            plant.advance_to(t);
            let s = plant.state();
            let e = r_cm - s.h1_cm;
            integral += e * period_s;
            plant.set_pump_cmd(t, kp * e + ki * integral);
            max_history = max_history.max(plant.command_history_len());
        }
        *chunk = start.elapsed().as_secs_f64();
    }
    (
        plant.state().h1_cm,
        max_history,
        plant.rk4_step_count(),
        chunk_s,
    )
}

/// On-CPU time of this thread (ns) from Linux's /proc/thread-self/schedstat, if available:
/// unlike wall time it excludes the time the thread waited for a core on a loaded machine.
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

fn main() {
    // The machine is shared: a whole-hour run is often preempted, so also report the sum over
    // chunks of each chunk's fastest time across runs (close to the unloaded time).
    let runs = 20;
    let mut best_hour_s = f64::INFINITY;
    let mut best_chunk_s = [f64::INFINITY; CHUNKS];
    let mut h1_cm = 0.0;
    let mut max_history = 0;
    let mut steps = 0;
    for _ in 0..runs {
        let start = Instant::now();
        let chunks;
        (h1_cm, max_history, steps, chunks) = one_hour();
        best_hour_s = best_hour_s.min(start.elapsed().as_secs_f64());
        for (best, c) in best_chunk_s.iter_mut().zip(chunks) {
            *best = best.min(c);
        }
    }
    let sum_best_chunks_s: f64 = best_chunk_s.iter().sum();
    println!(
        "closed loop, one simulated hour (36,000 samples, {steps} RK4 steps), {runs} runs: best \
         whole hour {:.2} ms, sum of fastest 100 s chunks {:.2} ms; final H1 = {h1_cm:.3} cm; \
         max command history = {max_history}",
        best_hour_s * 1e3,
        sum_best_chunks_s * 1e3
    );
    // The integrator alone: one advance_to over 360 s at constant command, no faults.
    let mut best_raw_s = f64::INFINITY;
    for _ in 0..100 {
        let mut plant = Plant::new(PlantParams::default()).expect("default params are valid");
        plant.set_pump_cmd(0.0, 42.87);
        let start = Instant::now();
        plant.advance_to(360.0);
        best_raw_s = best_raw_s.min(start.elapsed().as_secs_f64());
        std::hint::black_box(plant.state());
    }
    if let Some(cpu0) = thread_cpu_ns() {
        let start = Instant::now();
        let runs = 10;
        for _ in 0..runs {
            std::hint::black_box(one_hour());
        }
        let wall_s = start.elapsed().as_secs_f64() / f64::from(runs);
        if let Some(cpu1) = thread_cpu_ns() {
            println!(
                "closed loop, mean of {runs} hours: {:.2} ms on-CPU per simulated hour ({:.2} ms wall)",
                (cpu1 - cpu0) as f64 / f64::from(runs) * 1e-6,
                wall_s * 1e3
            );
        }
    }
    println!(
        "integrator alone: 36,000 RK4 steps in {:.3} ms (best of 100) = {:.2} ms per simulated hour",
        best_raw_s * 1e3,
        best_raw_s * 1e4
    );
}
