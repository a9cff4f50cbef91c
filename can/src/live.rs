//! The live view: a running bus served over the Foxglove WebSocket protocol (the `foxglove`
//! crate's server), so Foxglove ("Open connection" -> "Foxglove WebSocket", `ws://HOST:PORT`)
//! plots a running rig.
//!
//! The channels are a recording's ([`tankbench_dbc::channels`]): `/can/raw` with every frame,
//! and `/can/<Message>` with the decoded physical values of every message of the bus's DBC,
//! the same topics, JSON Schemas and JSON, so one Foxglove layout
//! (`foxglove/tankbench-layout.json`) serves a live rig and a recording. A decoded channel is
//! advertised the first time its message decodes (as the recorder registers it); a message is
//! encoded only while a client is subscribed to its channel, so a server nobody watches costs
//! a map lookup per frame. Message times are the frames' (`log_time`, ns since the epoch: the
//! kernel receive time on SocketCAN, the session's UTC time base in a lockstep run).
//!
//! The server runs on the `foxglove` crate's own tokio runtime (threads of its own), so the
//! caller's loop is never blocked by a slow client: a client's queue that fills drops its
//! oldest messages. Start it outside any async context ([`LiveServer::start`]).

use std::collections::{BTreeMap, HashMap};
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;

use foxglove::{
    Context, FoxgloveError, PartialMetadata, RawChannel, Schema, WebSocketServer,
    WebSocketServerHandle,
};
use tankbench_dbc::CanFrame;
use tankbench_dbc::channels::{self, raw_json};
use tankbench_dbc::generic::Database;

/// The address `--live` serves on when given without one: Foxglove's default port, local
/// connections only.
pub const DEFAULT_LIVE_ADDR: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 8765);

/// `--live[=ADDR]` as the CLIs take it.
pub const LIVE_HELP: &str = "Serve the decoded bus live over the Foxglove WebSocket protocol (open ws://ADDR in Foxglove: channels /can/raw and /can/<Message>, layout foxglove/tankbench-layout.json). ADDR is IP:PORT or PORT; default 127.0.0.1:8765; port 0 picks a free port (the address is printed on stderr).";

/// clap value parser of `--live=ADDR`: `IP:PORT`, `[IPv6]:PORT`, or a port alone (on
/// 127.0.0.1).
pub fn parse_live_addr(s: &str) -> Result<SocketAddr, String> {
    if let Ok(port) = s.parse::<u16>() {
        return Ok(SocketAddr::new(DEFAULT_LIVE_ADDR.ip(), port));
    }
    s.parse::<SocketAddr>().map_err(|e| {
        format!(
            "{s:?} is not an address to serve on ({e}): give IP:PORT (e.g. 0.0.0.0:8765) or a port"
        )
    })
}

/// Why the live view could not be served.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The WebSocket server did not start (e.g. the port is taken).
    #[error("live view: cannot serve on {addr}: {source}")]
    Start {
        addr: SocketAddr,
        #[source]
        source: FoxgloveError,
    },
    /// A channel could not be created.
    #[error("live view: cannot create channel {topic}: {source}")]
    Channel {
        topic: String,
        #[source]
        source: FoxgloveError,
    },
}

/// What a live server has published.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LiveStats {
    /// Frames handed to [`LiveServer::publish`].
    pub frames: u64,
    /// Decoded channels advertised so far (besides `/can/raw`).
    pub decoded_channels: usize,
}

/// A Foxglove WebSocket server publishing one bus.
pub struct LiveServer {
    /// The channels' context: private to this server (not the process-wide default one).
    ctx: Arc<Context>,
    handle: Option<WebSocketServerHandle>,
    addr: SocketAddr,
    bus: Database,
    raw: Arc<RawChannel>,
    /// The decoded channel of each message seen; `None` when its creation failed (warned once).
    decoded: HashMap<(u32, bool), Option<Arc<RawChannel>>>,
    buf: Vec<u8>,
    stats: LiveStats,
    /// The last log time published: log times never go back (a node's received frame carries
    /// its kernel receive time, which may precede the wall-clock time at which the node sent
    /// its previous frame; Foxglove expects a channel's log times in order).
    last_log_ns: u64,
}

impl std::fmt::Debug for LiveServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveServer")
            .field("addr", &self.addr)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

fn raw_channel(
    ctx: &Arc<Context>,
    topic: &str,
    schema_name: &str,
    schema: String,
    metadata: BTreeMap<String, String>,
) -> Result<Arc<RawChannel>, LiveError> {
    ctx.channel_builder(topic)
        .message_encoding(channels::MESSAGE_ENCODING)
        .metadata(metadata)
        .schema(Schema::new(
            schema_name,
            channels::SCHEMA_ENCODING,
            schema.into_bytes(),
        ))
        .build_raw()
        .map_err(|source| LiveError::Channel {
            topic: topic.to_string(),
            source,
        })
}

impl LiveServer {
    /// Serves `bus` on `addr` (port 0: a free port, see [`LiveServer::addr`]); `interface`
    /// is the raw channel's metadata, `name` is the server name Foxglove shows. Must not be
    /// called from inside a tokio runtime (the server starts its own).
    pub fn start(
        addr: SocketAddr,
        bus: Database,
        interface: &str,
        name: &str,
    ) -> Result<LiveServer, LiveError> {
        let ctx = Context::new();
        let raw = raw_channel(
            &ctx,
            channels::RAW_TOPIC,
            raw_json::RAW_SCHEMA_NAME,
            raw_json::RAW_SCHEMA.to_string(),
            BTreeMap::from([("interface".to_owned(), interface.to_owned())]),
        )?;
        let handle = WebSocketServer::new()
            .name(name)
            .bind(addr.ip().to_string(), addr.port())
            .context(&ctx)
            .start_blocking()
            .map_err(|source| LiveError::Start { addr, source })?;
        let addr = SocketAddr::new(addr.ip(), handle.port());
        Ok(LiveServer {
            ctx,
            handle: Some(handle),
            addr,
            bus,
            raw,
            decoded: HashMap::new(),
            buf: Vec::with_capacity(256),
            stats: LiveStats::default(),
            last_log_ns: 0,
        })
    }

    /// The address served on (with the port picked when 0 was asked for).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://ADDR`, what Foxglove connects to.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    /// What has been published.
    pub fn stats(&self) -> LiveStats {
        self.stats
    }

    /// Publishes a frame seen at `t_ns` (ns since the epoch): on `/can/raw`, and decoded on
    /// `/can/<Message>` when it is a valid data frame of the bus's DBC. Never blocks. A time
    /// before the last one published is published as the last one.
    pub fn publish(&mut self, t_ns: u64, frame: &CanFrame) {
        let t_ns = t_ns.max(self.last_log_ns);
        self.last_log_ns = t_ns;
        self.stats.frames += 1;
        let meta = || PartialMetadata::with_log_time(t_ns);
        if self.raw.has_sinks() {
            self.buf.clear();
            raw_json::write_raw_json(&mut self.buf, frame);
            self.raw.log_with_meta(&self.buf, meta());
        }
        if frame.error {
            return;
        }
        let key = (frame.id, frame.extended);
        match self.decoded.get(&key) {
            Some(Some(ch)) => {
                if ch.has_sinks() {
                    self.buf.clear();
                    if channels::write_decoded_json(&self.bus, frame, &mut self.buf).is_ok() {
                        ch.log_with_meta(&self.buf, meta());
                    }
                }
            }
            Some(None) => {}
            None => self.first_decode(key, frame),
        }
    }

    /// A frame of a message without a channel yet: advertise the channel if it decodes.
    #[cold]
    fn first_decode(&mut self, key: (u32, bool), frame: &CanFrame) {
        self.buf.clear();
        let Ok(m) = channels::write_decoded_json(&self.bus, frame, &mut self.buf) else {
            // Unknown ID, wrong DLC, RTR: `/can/raw` only (a later valid frame may still come).
            return;
        };
        let name = m.name.clone();
        let made = raw_channel(
            &self.ctx,
            &channels::decoded_topic(&name),
            &channels::decoded_schema_name(&name),
            channels::decoded_schema(m),
            BTreeMap::new(),
        );
        match made {
            Ok(ch) => {
                self.stats.decoded_channels += 1;
                self.decoded.insert(key, Some(ch));
            }
            Err(e) => {
                tracing::warn!("{e}; its frames stay on {}", channels::RAW_TOPIC);
                self.decoded.insert(key, None);
            }
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        if let Some(h) = self.handle.take() {
            // Close the clients' connections in the background (never blocks, also inside a
            // runtime).
            h.stop().detach_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn live_addresses_are_ip_port_or_a_port_on_localhost() {
        assert_eq!(
            parse_live_addr("0.0.0.0:9000"),
            Ok("0.0.0.0:9000".parse().unwrap())
        );
        assert_eq!(
            parse_live_addr("8766"),
            Ok("127.0.0.1:8766".parse().unwrap())
        );
        assert_eq!(parse_live_addr("[::1]:0"), Ok("[::1]:0".parse().unwrap()));
        let e = parse_live_addr("scenarios/pi.toml").unwrap_err();
        assert!(e.contains("IP:PORT"), "{e}");
    }

    #[test]
    fn a_server_on_port_0_binds_a_free_port_and_a_taken_port_is_an_error() {
        let bus = Database::bundled();
        let a = LiveServer::start("127.0.0.1:0".parse().unwrap(), bus.clone(), "t", "t").unwrap();
        assert_ne!(a.addr().port(), 0);
        assert_eq!(a.url(), format!("ws://127.0.0.1:{}", a.addr().port()));
        let e = LiveServer::start(a.addr(), bus, "t", "t").unwrap_err();
        assert!(matches!(e, LiveError::Start { .. }), "{e}");
        assert!(e.to_string().contains(&a.addr().to_string()), "{e}");
    }
}
