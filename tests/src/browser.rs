//! Headless Chromium driven over the Chrome DevTools Protocol, for the report tests: open a
//! page from a file, record every network request, console message, exception and log
//! entry, evaluate JavaScript in it.
//!
//! The protocol runs over `--remote-debugging-pipe` (the browser reads commands from fd 3
//! and writes replies and events to fd 4, one JSON message per NUL-terminated record), so
//! no port is opened and nothing is downloaded. Chromium comes from Debian's `chromium`
//! package (`TANKBENCH_CHROMIUM` overrides the binary). Hand-written: the Rust CDP crates
//! (headless_chrome, chromiumoxide) speak WebSocket only and fetch a browser build by
//! default; this needs a pipe, a few commands and their events.

use std::io::{BufRead, BufReader, Write};
use std::os::fd::AsRawFd;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde_json::{Value, json};

/// The Chromium binary: `TANKBENCH_CHROMIUM`, else `chromium` on the PATH.
pub fn chromium_binary() -> PathBuf {
    std::env::var_os("TANKBENCH_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("chromium"))
}

/// What the page did while it loaded.
#[derive(Debug, Default)]
pub struct PageLog {
    /// URL of every request the page made (the page itself included).
    pub requests: Vec<String>,
    /// Console messages of level error or warning, exceptions, log entries of level error.
    pub errors: Vec<String>,
}

/// A running headless Chromium with one page attached.
pub struct Browser {
    child: Child,
    to_browser: std::io::PipeWriter,
    from_browser: Receiver<Value>,
    next_id: u64,
    session: String,
    log: PageLog,
    profile: crate::TempDir,
}

impl Browser {
    /// Start Chromium with the flags that work as root on these machines, and attach to a
    /// blank page with the Network, Runtime, Log and Page domains enabled.
    pub fn start() -> anyhow::Result<Browser> {
        let profile = crate::TempDir::new("chromium-profile");
        let (cmd_r, cmd_w) = std::io::pipe().context("pipe")?;
        let (resp_r, resp_w) = std::io::pipe().context("pipe")?;
        let (cmd_fd, resp_fd) = (cmd_r.as_raw_fd(), resp_w.as_raw_fd());
        let mut cmd = Command::new(chromium_binary());
        cmd.args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--remote-debugging-pipe",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg("about:blank")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(
            std::fs::File::create(profile.join("chromium.log"))
                .context("creating the Chromium log")?,
        );
        // SAFETY: between fork and exec only async-signal-safe calls (fcntl, dup2, close) are
        // made. The pipe ends are first copied above fd 10 (so that moving one onto 3 cannot
        // clobber the other), then onto 3 and 4; dup2 clears close-on-exec on the copies, so
        // the browser inherits exactly fds 3 and 4.
        unsafe {
            cmd.pre_exec(move || {
                let a = libc::fcntl(cmd_fd, libc::F_DUPFD, 10);
                let b = libc::fcntl(resp_fd, libc::F_DUPFD, 10);
                if a < 0 || b < 0 || libc::dup2(a, 3) < 0 || libc::dup2(b, 4) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                libc::close(a);
                libc::close(b);
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| {
            format!(
                "starting {} (apt-get install chromium; or set TANKBENCH_CHROMIUM)",
                chromium_binary().display()
            )
        })?;
        drop(cmd_r);
        drop(resp_w);
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            let mut r = BufReader::new(resp_r);
            let mut buf = Vec::new();
            loop {
                buf.clear();
                match r.read_until(0, &mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => {
                        if buf.last() == Some(&0) {
                            buf.pop();
                        }
                        if let Ok(v) = serde_json::from_slice::<Value>(&buf)
                            && tx.send(v).is_err()
                        {
                            break;
                        }
                    }
                }
            }
        });
        let mut b = Browser {
            child,
            to_browser: cmd_w,
            from_browser: rx,
            next_id: 0,
            session: String::new(),
            log: PageLog::default(),
            profile,
        };
        let target = b.call(None, "Target.createTarget", json!({"url": "about:blank"}))?;
        let target_id = target["targetId"]
            .as_str()
            .context("Target.createTarget: no targetId")?
            .to_owned();
        let att = b.call(
            None,
            "Target.attachToTarget",
            json!({"targetId": target_id, "flatten": true}),
        )?;
        b.session = att["sessionId"]
            .as_str()
            .context("Target.attachToTarget: no sessionId")?
            .to_owned();
        for domain in [
            "Network.enable",
            "Runtime.enable",
            "Log.enable",
            "Page.enable",
        ] {
            b.page_call(domain, json!({}))?;
        }
        Ok(b)
    }

    fn record_event(&mut self, v: &Value) {
        let p = &v["params"];
        match v["method"].as_str() {
            Some("Network.requestWillBeSent") => {
                if let Some(u) = p["request"]["url"].as_str() {
                    self.log.requests.push(u.to_owned());
                }
            }
            Some("Runtime.consoleAPICalled") => {
                let t = p["type"].as_str().unwrap_or("");
                if t == "error" || t == "warning" || t == "assert" {
                    self.log.errors.push(format!("console.{t}: {}", p["args"]));
                }
            }
            Some("Runtime.exceptionThrown") => {
                self.log
                    .errors
                    .push(format!("exception: {}", p["exceptionDetails"]));
            }
            Some("Log.entryAdded") => {
                let e = &p["entry"];
                if e["level"].as_str() == Some("error") {
                    self.log.errors.push(format!(
                        "log: {} ({})",
                        e["text"].as_str().unwrap_or(""),
                        e["url"].as_str().unwrap_or("")
                    ));
                }
            }
            Some("Network.loadingFailed") => {
                self.log.errors.push(format!("loading failed: {p}"));
            }
            _ => {}
        }
    }

    /// Next message from the browser within the deadline; events are recorded on the way.
    fn recv(&mut self, deadline: Instant) -> anyhow::Result<Value> {
        let left = deadline.saturating_duration_since(Instant::now());
        match self.from_browser.recv_timeout(left) {
            Ok(v) => {
                if v.get("method").is_some() {
                    self.record_event(&v);
                }
                Ok(v)
            }
            Err(RecvTimeoutError::Timeout) => bail!("no answer from Chromium in time"),
            Err(RecvTimeoutError::Disconnected) => bail!(
                "Chromium closed the DevTools pipe (exit: {:?}); its log:\n{}",
                self.child.try_wait(),
                self.chromium_log()
            ),
        }
    }

    /// The end of Chromium's stderr.
    fn chromium_log(&self) -> String {
        let text = std::fs::read_to_string(self.profile.join("chromium.log")).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(20)..].join("\n")
    }

    fn call(
        &mut self,
        session: Option<&str>,
        method: &str,
        params: Value,
    ) -> anyhow::Result<Value> {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if let Some(s) = session {
            msg["sessionId"] = json!(s);
        }
        let mut bytes = serde_json::to_vec(&msg)?;
        bytes.push(0);
        if let Err(e) = self.to_browser.write_all(&bytes) {
            bail!(
                "sending {method} to Chromium: {e}; its log:\n{}",
                self.chromium_log()
            );
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let v = self
                .recv(deadline)
                .with_context(|| format!("waiting for {method}"))?;
            if v["id"].as_u64() == Some(id) {
                if let Some(e) = v.get("error") {
                    bail!("{method}: {e}");
                }
                return Ok(v["result"].clone());
            }
        }
    }

    fn page_call(&mut self, method: &str, params: Value) -> anyhow::Result<Value> {
        let s = self.session.clone();
        self.call(Some(&s), method, params)
    }

    /// Navigate to a local file and wait for its load event.
    pub fn open(&mut self, file: &Path) -> anyhow::Result<String> {
        let path = file
            .canonicalize()
            .with_context(|| format!("{}", file.display()))?;
        let url = format!("file://{}", path.display());
        let r = self.page_call("Page.navigate", json!({"url": url}))?;
        if let Some(e) = r.get("errorText").and_then(Value::as_str) {
            bail!("navigating to {url}: {e}");
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let v = self.recv(deadline).context("waiting for the load event")?;
            if v["method"].as_str() == Some("Page.loadEventFired") {
                break;
            }
        }
        Ok(url)
    }

    /// Evaluate a JavaScript expression in the page; its value (returned by value).
    pub fn eval(&mut self, expression: &str) -> anyhow::Result<Value> {
        let r = self.page_call(
            "Runtime.evaluate",
            json!({"expression": expression, "returnByValue": true}),
        )?;
        if let Some(e) = r.get("exceptionDetails") {
            bail!("the expression threw: {e}");
        }
        Ok(r["result"]["value"].clone())
    }

    /// Requests and errors recorded so far (events already received).
    pub fn log(&mut self) -> &PageLog {
        // Drain what has arrived.
        while let Ok(v) = self.from_browser.try_recv() {
            if v.get("method").is_some() {
                self.record_event(&v);
            }
        }
        &self.log
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.call(None, "Browser.close", json!({}));
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
