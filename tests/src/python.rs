//! The Python peers of the tests (python-can, cantools, mcap), installed on demand.
//!
//! `cargo test --workspace` must pass on a machine with only the Rust toolchain and a stock
//! python3 with pip, so the tests do not rely on packages installed by hand or by `.ci/run`:
//! the first test that needs Python installs the pinned `tests/requirements.txt` with
//! `pip install --target` into `<target>/tankbench-py/<hash>` (the hash covers the requirements
//! file and the interpreter's version, so an edit or another Python gets a fresh directory) and
//! runs python with that directory first on `PYTHONPATH`.
//!
//! Why `--target` and not a virtual environment: Debian's system python has no `venv` module
//! without the python3-venv package, while `pip install --target` works with any python that
//! has pip, and it is not refused by PEP 668 (it does not touch the system environment).
//!
//! Concurrency: test threads share one installation per process (a `OnceLock`); separate test
//! processes (nextest, or two `cargo test` runs) each install into a scratch directory and the
//! first to finish renames it into place, the others keep theirs aside and use the winner's.
//!
//! Inside the vcan guest (`TANKBENCH_VCAN=1`, no network) nothing is installed: the host part of
//! `tests/vcan/run-tests` installs first, and the guest finds the directory through the shared
//! target directory. `TANKBENCH_PYTHON` names the interpreter (default `python3`).

use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use crate::{vcan_enabled, workspace_dir};

/// The interpreter and the directory holding the pinned packages.
#[derive(Clone, Debug)]
pub struct PythonEnv {
    interpreter: PathBuf,
    site: PathBuf,
}

impl PythonEnv {
    /// A `Command` running python with the pinned packages importable, from the workspace root.
    pub fn command(&self) -> Command {
        let mut c = Command::new(&self.interpreter);
        let mut path = std::ffi::OsString::from(&self.site);
        if let Some(old) = std::env::var_os("PYTHONPATH") {
            path.push(":");
            path.push(old);
        }
        c.env("PYTHONPATH", path)
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .current_dir(workspace_dir())
            .stdin(Stdio::null());
        c
    }

    /// The directory the packages live in.
    pub fn site(&self) -> &Path {
        &self.site
    }
}

fn interpreter() -> PathBuf {
    std::env::var_os("TANKBENCH_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("python3"))
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .map(|t| {
            if t.is_absolute() {
                t
            } else {
                workspace_dir().join(t)
            }
        })
        .unwrap_or_else(|| workspace_dir().join("target"))
}

fn requirements_path() -> PathBuf {
    workspace_dir().join("tests/requirements.txt")
}

/// The directory name for these requirements and this interpreter.
fn env_key(requirements: &str, python_version: &str) -> String {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    requirements.hash(&mut h);
    python_version.hash(&mut h);
    format!("{:016x}", h.finish())
}

fn install(python: &Path) -> Result<PythonEnv, String> {
    let req_path = requirements_path();
    let requirements = std::fs::read_to_string(&req_path)
        .map_err(|e| format!("cannot read {}: {e}", req_path.display()))?;
    let version = Command::new(python)
        .args(["-c", "import sys; print(sys.version)"])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| {
            format!(
                "cannot run {} ({e}): these tests need python3 with pip (set TANKBENCH_PYTHON to use another interpreter)",
                python.display()
            )
        })?;
    if !version.status.success() {
        return Err(format!(
            "{} does not run: {}",
            python.display(),
            version.status
        ));
    }
    let version = String::from_utf8_lossy(&version.stdout).trim().to_string();
    let root = target_dir().join("tankbench-py");
    let site = root.join(env_key(&requirements, &version));
    let env = PythonEnv {
        interpreter: python.to_path_buf(),
        site: site.clone(),
    };
    if site.join(".complete").is_file() {
        return Ok(env);
    }
    if vcan_enabled() {
        return Err(format!(
            "{} is missing inside the vcan guest: the host part of tests/vcan/run-tests installs it first",
            site.display()
        ));
    }
    std::fs::create_dir_all(&root).map_err(|e| format!("cannot create {}: {e}", root.display()))?;
    let scratch = root.join(format!(".install-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    eprintln!(
        "installing the pinned Python test peers ({}) into {} ...",
        req_path.display(),
        site.display()
    );
    let out = Command::new(python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .args(["--no-input", "--no-warn-script-location", "--target"])
        .arg(&scratch)
        .arg("-r")
        .arg(&req_path)
        .env("PIP_BREAK_SYSTEM_PACKAGES", "1")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run {} -m pip: {e}", python.display()))?;
    if !out.status.success() {
        let _ = std::fs::remove_dir_all(&scratch);
        return Err(format!(
            "`{} -m pip install --target {} -r {}` failed ({}): {}\n(these tests need python3 with pip and access to PyPI)",
            python.display(),
            scratch.display(),
            req_path.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    std::fs::write(scratch.join(".complete"), &requirements)
        .map_err(|e| format!("cannot write {}: {e}", scratch.display()))?;
    if std::fs::rename(&scratch, &site).is_err() {
        // Another process finished first: use its directory, drop ours.
        let _ = std::fs::remove_dir_all(&scratch);
        if !site.join(".complete").is_file() {
            return Err(format!("cannot move the packages into {}", site.display()));
        }
    }
    Ok(env)
}

static ENV: OnceLock<Result<PythonEnv, String>> = OnceLock::new();

/// The Python environment with the pinned peers, installed on first use. Panics with the
/// reason (and what to do) when python3 or pip is missing: a test that needs its peer fails,
/// it never passes without having run.
pub fn python() -> PythonEnv {
    match ENV.get_or_init(|| install(&interpreter())) {
        Ok(env) => env.clone(),
        Err(e) => panic!("{e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_environment_key_changes_with_the_requirements_and_the_interpreter() {
        let a = env_key("cantools==45.1.0\n", "3.11.7");
        assert_eq!(a, env_key("cantools==45.1.0\n", "3.11.7"));
        assert_ne!(a, env_key("cantools==45.0.0\n", "3.11.7"));
        assert_ne!(a, env_key("cantools==45.1.0\n", "3.12.1"));
    }
}
