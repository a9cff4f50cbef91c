//! libFuzzer target: [`tankbench_fuzz::candump`] (README.md, "Fuzzing"; the job: fuzz/run).
#![no_main]

use libfuzzer_sys::fuzz_target;

/// Allocations past the bound fail (the process aborts: libFuzzer reports the input).
#[global_allocator]
static ALLOC: cap::Cap<std::alloc::System> =
    cap::Cap::new(std::alloc::System, tankbench_fuzz::MEMORY_LIMIT);

fuzz_target!(|data: &[u8]| tankbench_fuzz::candump(data));
