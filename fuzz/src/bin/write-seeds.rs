//! `write-seeds DIR`: the seed inputs of every fuzz target into `DIR/<target>/` (fuzz/run
//! starts each libFuzzer corpus from them).

use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    let Some(dir) = std::env::args_os().nth(1).map(PathBuf::from) else {
        eprintln!("usage: write-seeds DIR");
        return ExitCode::from(2);
    };
    for (name, _) in tankbench_fuzz::TARGETS {
        let d = dir.join(name);
        let r = tankbench_fuzz::seeds(name).and_then(|seeds| {
            std::fs::create_dir_all(&d)?;
            for (i, s) in seeds.iter().enumerate() {
                std::fs::write(d.join(format!("seed-{i}")), s)?;
            }
            Ok(seeds.len())
        });
        match r {
            Ok(n) => println!("{}: {n} seeds", d.display()),
            Err(e) => {
                eprintln!("write-seeds: {name}: {e}");
                return ExitCode::from(1);
            }
        }
    }
    ExitCode::SUCCESS
}
