//! Helpers shared by the end-to-end tests: the workspace binaries (built once per test
//! process, never stale), a temporary directory per test, commands with a timeout, MCAP files
//! read with the `mcap` crate, frames decoded with `tankbench_dbc`, and the vcan gate;
//! [`browser`]: headless Chromium over the DevTools protocol, for the report tests.

pub mod browser;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use base64::Engine as _;
use tankbench_dbc::CanFrame;

pub mod python;
pub use python::{PythonEnv, python};

/// The workspace root (the parent of this crate's manifest directory).
pub fn workspace_dir() -> PathBuf {
    let manifest = std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    manifest.parent().map(Path::to_path_buf).unwrap_or(manifest)
}

/// A file of the workspace, e.g. `ws_path("scenarios/pi.toml")`.
pub fn ws_path(rel: &str) -> PathBuf {
    workspace_dir().join(rel)
}

/// True inside the vcan environment (`tests/vcan/run` sets `TANKBENCH_VCAN=1`).
pub fn vcan_enabled() -> bool {
    std::env::var("TANKBENCH_VCAN").is_ok_and(|v| v == "1")
}

/// Directory of the workspace binaries: `TANKBENCH_BIN_DIR`, else `<target>/debug` with
/// target = `CARGO_TARGET_DIR` or `<workspace>/target`.
pub fn bin_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("TANKBENCH_BIN_DIR") {
        return PathBuf::from(d);
    }
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .map(|t| {
            if t.is_absolute() {
                t
            } else {
                workspace_dir().join(t)
            }
        })
        .unwrap_or_else(|| workspace_dir().join("target"));
    target.join("debug")
}

static BUILD: OnceLock<Result<(), String>> = OnceLock::new();

/// Builds `bench`, `plant-emulator` and `diag-node` (debug; the nodes are tankbench-can's) once per test process, so a test
/// never runs stale binaries. Skipped when `TANKBENCH_BIN_DIR` is set or inside the vcan guest
/// (`TANKBENCH_VCAN=1`: the host built them), where the binaries must already exist.
fn ensure_built() -> Result<(), String> {
    BUILD
        .get_or_init(|| {
            if std::env::var_os("TANKBENCH_BIN_DIR").is_some() || vcan_enabled() {
                return Ok(());
            }
            let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
            let out = Command::new(cargo)
                .current_dir(workspace_dir())
                .args(["build", "-p", "bench", "-p", "tankbench-can"])
                .stdin(Stdio::null())
                .output()
                .map_err(|e| format!("cannot run cargo build: {e}"))?;
            if out.status.success() {
                Ok(())
            } else {
                Err(format!(
                    "cargo build -p bench -p tankbench-can failed ({}):\n{}",
                    out.status,
                    String::from_utf8_lossy(&out.stderr)
                ))
            }
        })
        .clone()
}

/// Path of a workspace binary (`bench`, `plant-emulator`, `diag-node`), built if needed.
/// Panics with the reason when it cannot be built or found (a test helper).
pub fn bin(name: &str) -> PathBuf {
    if let Err(e) = ensure_built() {
        panic!("{e}");
    }
    let p = bin_dir().join(name);
    assert!(
        p.is_file(),
        "{} does not exist (TANKBENCH_VCAN={}: build on the host with `cargo build -p bench -p tankbench-can`)",
        p.display(),
        std::env::var("TANKBENCH_VCAN").unwrap_or_default()
    );
    p
}

/// A `Command` for a workspace binary, run from the workspace root, stdin closed, with
/// `TANKBENCH_BIN_DIR` pointing at the binaries (so `bench run --iface` finds the nodes).
pub fn command(name: &str) -> Command {
    let mut c = Command::new(bin(name));
    c.current_dir(workspace_dir())
        .env("TANKBENCH_BIN_DIR", bin_dir())
        .stdin(Stdio::null());
    c
}

/// A temporary directory for one test, under `std::env::temp_dir()`. Removed when dropped,
/// unless the thread is panicking (a failed test keeps its files for inspection).
pub struct TempDir {
    path: PathBuf,
}

impl TempDir {
    /// A fresh, empty directory whose name contains `label`.
    pub fn new(label: &str) -> TempDir {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let path = std::env::temp_dir().join(format!(
            "tankbench-test-{label}-{}-{n}-{nanos}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path)
            .unwrap_or_else(|e| panic!("cannot create {}: {e}", path.display()));
        TempDir { path }
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A path inside the directory.
    pub fn join(&self, rel: &str) -> PathBuf {
        self.path.join(rel)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept {} for inspection", self.path.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// The outcome of a command run with [`run_timeout`].
#[derive(Debug)]
pub struct Output {
    /// Exit status.
    pub status: ExitStatus,
    /// Captured stdout (lossy UTF-8).
    pub stdout: String,
    /// Captured stderr (lossy UTF-8).
    pub stderr: String,
    /// Wall time.
    pub wall: Duration,
}

impl Output {
    /// The exit code (None when killed by a signal).
    pub fn code(&self) -> Option<i32> {
        self.status.code()
    }

    /// Panics with the command's output unless it exited with 0.
    pub fn assert_success(&self, what: &str) -> &Self {
        assert!(
            self.status.success(),
            "{what} failed ({}):\nstdout:\n{}\nstderr:\n{}",
            self.status,
            self.stdout,
            self.stderr
        );
        self
    }
}

/// A child process whose stdout and stderr are read by background threads.
pub struct Running {
    /// The child (e.g. to signal or kill it).
    pub child: Child,
    out: std::thread::JoinHandle<Vec<u8>>,
    err: std::thread::JoinHandle<Vec<u8>>,
    what: String,
}

/// Spawns `cmd` with stdout and stderr piped, read by background threads.
pub fn spawn_captured(cmd: &mut Command) -> anyhow::Result<Running> {
    let what = format!("{cmd:?}");
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot start {what}"))?;
    let mut so = child.stdout.take().context("no stdout pipe")?;
    let mut se = child.stderr.take().context("no stderr pipe")?;
    let out = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = so.read_to_end(&mut v);
        v
    });
    let err = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = se.read_to_end(&mut v);
        v
    });
    Ok(Running {
        child,
        out,
        err,
        what,
    })
}

impl Running {
    /// Waits up to `timeout`; kills the child (SIGKILL) when the time is up and returns an
    /// error with what it printed.
    pub fn wait(mut self, timeout: Duration) -> anyhow::Result<Output> {
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().context("waiting for the child")? {
                break Some(s);
            }
            if t0.elapsed() > timeout {
                let _ = self.child.kill();
                let _ = self.child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let stdout = String::from_utf8_lossy(&self.out.join().unwrap_or_default()).into_owned();
        let stderr = String::from_utf8_lossy(&self.err.join().unwrap_or_default()).into_owned();
        match status {
            Some(status) => Ok(Output {
                status,
                stdout,
                stderr,
                wall: t0.elapsed(),
            }),
            None => bail!(
                "{} did not finish within {timeout:?} (killed)\nstdout:\n{stdout}\nstderr:\n{stderr}",
                self.what
            ),
        }
    }
}

/// Runs `cmd` to completion with captured output; kills it after `timeout`. Panics when it
/// cannot be started or times out (a test helper).
pub fn run_timeout(cmd: &mut Command, timeout: Duration) -> Output {
    spawn_captured(cmd)
        .and_then(|r| r.wait(timeout))
        .unwrap_or_else(|e| panic!("{e:#}"))
}

/// `bench run SCENARIO --out OUT [extra...]` with a timeout; returns the output (not checked).
pub fn bench_run(scenario: &Path, out: &Path, extra: &[&str], timeout: Duration) -> Output {
    let mut c = command("bench");
    c.arg("run").arg(scenario).arg("--out").arg(out).args(extra);
    run_timeout(&mut c, timeout)
}

/// Reads and parses `DIR/summary.json`.
pub fn read_summary(dir: &Path) -> serde_json::Value {
    let p = dir.join("summary.json");
    let text =
        std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not JSON: {e}", p.display()))
}

/// Sum of `frames.*.<key>` (sent, received or recorded) of a summary.
pub fn frames_total(summary: &serde_json::Value, key: &str) -> u64 {
    summary["frames"]
        .as_object()
        .map(|m| m.values().filter_map(|c| c[key].as_u64()).sum())
        .unwrap_or(0)
}

/// One message of an MCAP file, as read by the `mcap` crate.
#[derive(Clone, Debug, PartialEq)]
pub struct McapMessage {
    /// Channel topic, e.g. `/can/raw`.
    pub topic: String,
    /// Log time, ns.
    pub log_time: u64,
    /// Publish time, ns.
    pub publish_time: u64,
    /// Channel sequence number.
    pub sequence: u32,
    /// Payload (JSON for tankbench channels).
    pub data: Vec<u8>,
}

/// Everything of a finished MCAP file that the tests check, read with the `mcap` crate.
#[derive(Debug)]
pub struct McapFile {
    /// Messages in file order.
    pub messages: Vec<McapMessage>,
    /// Attachments: (name, media type, content).
    pub attachments: Vec<(String, String, Vec<u8>)>,
    /// Metadata records: (name, map).
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Statistics: message count per topic.
    pub stats_per_topic: BTreeMap<String, u64>,
    /// Statistics: total message count.
    pub stats_message_count: u64,
}

/// Reads a finished MCAP file with the `mcap` crate (not tankbench's reader).
pub fn read_mcap(path: &Path) -> anyhow::Result<McapFile> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut messages = Vec::new();
    for m in mcap::MessageStream::new(&bytes)
        .with_context(|| format!("opening {} with the mcap crate", path.display()))?
    {
        let m = m.with_context(|| format!("reading a message of {}", path.display()))?;
        messages.push(McapMessage {
            topic: m.channel.topic.clone(),
            log_time: m.log_time,
            publish_time: m.publish_time,
            sequence: m.sequence,
            data: m.data.into_owned(),
        });
    }
    let summary = mcap::Summary::read(&bytes)
        .with_context(|| format!("reading the summary of {}", path.display()))?
        .with_context(|| format!("{} has no summary section", path.display()))?;
    let mut attachments = Vec::new();
    for idx in &summary.attachment_indexes {
        let a = mcap::read::attachment(&bytes, idx)
            .with_context(|| format!("attachment {} of {}", idx.name, path.display()))?;
        attachments.push((a.name, a.media_type, a.data.into_owned()));
    }
    let mut metadata = Vec::new();
    for idx in &summary.metadata_indexes {
        let m = mcap::read::metadata(&bytes, idx)
            .with_context(|| format!("metadata {} of {}", idx.name, path.display()))?;
        metadata.push((m.name, m.metadata.into_iter().collect()));
    }
    let stats = summary
        .stats
        .as_ref()
        .with_context(|| format!("{} has no Statistics record", path.display()))?;
    let mut stats_per_topic = BTreeMap::new();
    for (ch, n) in &stats.channel_message_counts {
        let topic = summary
            .channels
            .get(ch)
            .map(|c| c.topic.clone())
            .with_context(|| format!("{}: statistics name unknown channel {ch}", path.display()))?;
        *stats_per_topic.entry(topic).or_insert(0) += n;
    }
    Ok(McapFile {
        messages,
        attachments,
        metadata,
        stats_per_topic,
        stats_message_count: stats.message_count,
    })
}

/// A `/can/raw` JSON payload back to a frame (`{id, dlc, data: base64}` with `extended`, `rtr`
/// and `error` when set), read independently of tankbench's own parser.
pub fn raw_json_to_frame(data: &[u8]) -> anyhow::Result<CanFrame> {
    let v: serde_json::Value = serde_json::from_slice(data).context("/can/raw is not JSON")?;
    let id = v["id"].as_u64().context("/can/raw: no numeric id")? as u32;
    let flag = |k: &str| -> anyhow::Result<bool> {
        match &v[k] {
            serde_json::Value::Null => Ok(false),
            serde_json::Value::Bool(b) => Ok(*b),
            serde_json::Value::Number(n) => Ok(n.as_u64() == Some(1)),
            other => bail!("/can/raw: field {k} is {other}"),
        }
    };
    let dlc = v["dlc"].as_u64().context("/can/raw: no dlc")? as u8;
    let payload = base64::engine::general_purpose::STANDARD
        .decode(v["data"].as_str().context("/can/raw: no data string")?)
        .context("/can/raw: data is not base64")?;
    if payload.len() > 8 {
        bail!("/can/raw: {} data bytes", payload.len());
    }
    let mut buf = [0u8; 8];
    buf[..payload.len()].copy_from_slice(&payload);
    let frame = CanFrame {
        id,
        extended: flag("extended")?,
        rtr: flag("rtr")?,
        error: flag("error")?,
        dlc,
        data: buf,
    };
    Ok(frame)
}

/// The `/can/raw` frames of an MCAP message list, with their log times.
pub fn raw_frames(messages: &[McapMessage]) -> Vec<(u64, CanFrame)> {
    messages
        .iter()
        .filter(|m| m.topic == "/can/raw")
        .map(|m| {
            let f = raw_json_to_frame(&m.data)
                .unwrap_or_else(|e| panic!("bad /can/raw message at {} ns: {e:#}", m.log_time));
            (m.log_time, f)
        })
        .collect()
}

/// Physical values of a frame decoded by tankbench_dbc (generic decoder over the bundled
/// tank.dbc): signal name -> value. None when the frame does not decode.
pub fn decode_signals(frame: &CanFrame) -> Option<BTreeMap<String, f64>> {
    static DB: OnceLock<tankbench_dbc::generic::Database> = OnceLock::new();
    let db = DB.get_or_init(tankbench_dbc::generic::Database::bundled);
    let d = db.decode(frame).ok()?;
    Some(
        d.values
            .iter()
            .map(|v| (v.name().to_string(), v.value.as_f64()))
            .collect(),
    )
}

/// True when `a` and `b` agree to within half the last decimal a JSON writer with the signal's
/// resolution keeps (values compared with a relative+absolute tolerance of 1e-9).
pub fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()))
}

/// Sends signal number `sig` to a process this test started (with the `kill` utility: no
/// libc dependency, no unsafe).
pub fn signal(child: &Child, sig: i32) {
    let _ = Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(child.id().to_string())
        .status();
}

/// Writes a scenario file into `dir` and returns its path.
pub fn write_scenario(dir: &TempDir, file: &str, text: &str) -> PathBuf {
    let p = dir.join(file);
    std::fs::write(&p, text).unwrap_or_else(|e| panic!("cannot write {}: {e}", p.display()));
    p
}

/// A process serving the live view (`--live=127.0.0.1:0`): the `ws://` address it printed on
/// stderr, its output read by background threads.
pub struct LiveChild {
    /// The child (e.g. to signal it).
    pub child: Child,
    /// The first `ws://HOST:PORT` it printed.
    pub url: String,
    out: std::thread::JoinHandle<Vec<u8>>,
    err: std::thread::JoinHandle<String>,
}

/// Starts `cmd` (which serves the live view) and waits up to `timeout` for the `ws://` address
/// it prints on stderr; kills it and fails with what it printed when none comes.
pub fn spawn_live(cmd: &mut Command, timeout: Duration) -> anyhow::Result<LiveChild> {
    use std::io::BufRead;
    let what = format!("{cmd:?}");
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot start {what}"))?;
    let mut so = child.stdout.take().context("no stdout pipe")?;
    let se = child.stderr.take().context("no stderr pipe")?;
    let out = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = so.read_to_end(&mut v);
        v
    });
    let (tx, rx) = std::sync::mpsc::channel();
    let err = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(se).lines().map_while(Result::ok) {
            if let Some(i) = line.find("ws://") {
                let url: String = line[i..]
                    .chars()
                    .take_while(|c| !c.is_whitespace())
                    .collect();
                let _ = tx.send(url);
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    match rx.recv_timeout(timeout) {
        Ok(url) => Ok(LiveChild {
            child,
            url,
            out,
            err,
        }),
        Err(_) => {
            let _ = child.kill();
            let _ = child.wait();
            bail!(
                "{what} printed no ws:// address within {timeout:?}:\n{}",
                err.join().unwrap_or_default()
            )
        }
    }
}

impl LiveChild {
    /// Waits up to `timeout` for the child to exit (then kills it and fails).
    pub fn wait(mut self, timeout: Duration) -> anyhow::Result<Output> {
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().context("waiting for the child")? {
                break s;
            }
            if t0.elapsed() > timeout {
                let _ = self.child.kill();
                let _ = self.child.wait();
                bail!(
                    "did not finish within {timeout:?} (killed):\n{}",
                    self.err.join().unwrap_or_default()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        Ok(Output {
            status,
            stdout: String::from_utf8_lossy(&self.out.join().unwrap_or_default()).into_owned(),
            stderr: self.err.join().unwrap_or_default(),
            wall: t0.elapsed(),
        })
    }
}

/// Watches the live view at `url` with tests/py/foxglove_client.py (a Foxglove WebSocket
/// client on the pinned `websockets`) until every advertised channel delivered 3 messages and
/// every topic of `expect` is advertised; returns its JSON report, panicking (with it) when the
/// client found an error or timed out.
pub fn watch_live(url: &str, expect: &[&str], timeout: Duration) -> serde_json::Value {
    let mut c = python().command();
    c.arg("tests/py/foxglove_client.py")
        .arg(url)
        .args(["--timeout", &timeout.as_secs().to_string()])
        .args(["--min", "3", "--settle", "2"]);
    for t in expect {
        c.args(["--expect-topic", t]);
    }
    let o = run_timeout(&mut c, timeout + Duration::from_secs(30));
    let report: serde_json::Value = serde_json::from_str(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "the Foxglove client's report: {e}\nstdout:\n{}\nstderr:\n{}",
            o.stdout, o.stderr
        )
    });
    assert!(
        o.status.success() && report["errors"] == serde_json::json!([]),
        "the Foxglove client at {url}: {report}\nstderr:\n{}",
        o.stderr
    );
    report
}
