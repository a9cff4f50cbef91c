//! Where the commands write, so that nothing is half-written, mixed or overwritten:
//!
//! - [`OutputDir::claim`]: an output directory is held with an exclusive lock (`flock` on
//!   `DIR/.bench.lock`, released when the process ends, however it ends): a second bench
//!   given the same `--out` is refused instead of interleaving two runs in one file;
//! - [`refuse_overwrite`]: no command writes over one of its own inputs (`bench export
//!   S.mcap --candump --out S.mcap`), whatever path spells it (links, `./`);
//! - [`partial_path`] and [`OutputDir::publish`]: files are written under a temporary name
//!   and renamed into place, and a directory's files of the previous run are removed just
//!   before the new ones are renamed in, so a directory never mixes two runs.

use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::session::InputError;

/// Name of the lock file in an output directory.
pub const LOCK_FILE: &str = ".bench.lock";

/// An output directory this process holds.
#[derive(Debug)]
pub struct OutputDir {
    dir: PathBuf,
    // Held for the lock; closing it (at drop or exit) releases it.
    _lock: File,
}

impl OutputDir {
    /// Creates `dir` if needed and takes its lock; another bench holding it is bad input
    /// (`flag` names the option, e.g. `--out`).
    pub fn claim(dir: &Path, flag: &str) -> anyhow::Result<OutputDir> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(LOCK_FILE);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                return Err(InputError::Other(format!(
                    "{flag} {}: in use by another bench ({}); choose another directory or wait for it to end",
                    dir.display(),
                    holder.trim()
                ))
                .into());
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", path.display()));
            }
        }
        // Who holds it, for the message above (best effort: the lock is what counts).
        let _ = file.set_len(0);
        let _ = writeln!(file, "pid {}", std::process::id());
        Ok(OutputDir {
            dir: dir.to_path_buf(),
            _lock: file,
        })
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// A file of the directory.
    pub fn join(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// [`publish`] into this directory.
    pub fn publish(&self, stale: &[&str], renames: &[(PathBuf, PathBuf)]) -> anyhow::Result<()> {
        publish(&self.dir, stale, renames)
    }
}

/// Puts a run's finished files in place in `dir`: removes every file named in `stale` (the
/// previous run's, e.g. its `summary.json` and `report.html`), then renames each
/// `(partial, final)` in order. A process killed in between leaves files of one run only: the
/// old ones are gone before the first new one appears.
pub fn publish(dir: &Path, stale: &[&str], renames: &[(PathBuf, PathBuf)]) -> anyhow::Result<()> {
    for name in stale {
        let p = dir.join(name);
        match std::fs::remove_file(&p) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e).with_context(|| format!("removing {}", p.display())),
        }
    }
    for (from, to) in renames {
        std::fs::rename(from, to)
            .with_context(|| format!("renaming {} to {}", from.display(), to.display()))?;
    }
    Ok(())
}

/// The temporary name a file is written under before it is renamed to `path`:
/// `session.mcap` -> `session.mcap.partial` (a crashed run leaves it, readable up to its last
/// complete chunk).
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

/// True when `a` and `b` are the same existing file (same device and inode: any path that
/// spells it, through links or `..`).
pub fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}

/// Refuses to write `output` (given by option `out_flag`) when it is one of `inputs` (each
/// with the option or argument that named it): bad input, exit code 2.
pub fn refuse_overwrite(
    output: &Path,
    out_flag: &str,
    inputs: &[(&str, Option<&Path>)],
) -> Result<(), InputError> {
    for (what, input) in inputs {
        if let Some(input) = input
            && same_file(output, input)
        {
            return Err(InputError::Other(format!(
                "{out_flag} {} is the {what} ({}): refusing to write over an input",
                output.display(),
                input.display()
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tankbench-output-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_claimed_directory_is_refused_to_a_second_claim_until_released() {
        let d = tmp("lock");
        let first = OutputDir::claim(&d, "--out").unwrap();
        let e = OutputDir::claim(&d, "--out").unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("in use by another bench"), "{msg}");
        assert!(
            msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        assert!(e.chain().any(|c| c.is::<InputError>()));
        drop(first);
        OutputDir::claim(&d, "--out").unwrap();
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_same_file_is_found_through_another_spelling() {
        let d = tmp("same");
        std::fs::create_dir_all(d.join("sub")).unwrap();
        let f = d.join("s.mcap");
        std::fs::write(&f, b"x").unwrap();
        let other = d.join("sub/../s.mcap");
        assert!(same_file(&f, &other));
        assert!(!same_file(&f, &d.join("missing")));
        let e = refuse_overwrite(&other, "--out", &[("recording", Some(&f))]).unwrap_err();
        assert!(
            e.to_string().contains("refusing to write over an input"),
            "{e}"
        );
        refuse_overwrite(&d.join("new.log"), "--out", &[("recording", Some(&f))]).unwrap();
        let _ = std::fs::remove_dir_all(&d);
    }
}
