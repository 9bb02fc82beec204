//! The live view: a Foxglove WebSocket server (subprotocol
//! `foxglove.websocket.v1`) publishing the recorder's channels.
//!
//! Owns one thread with a non-blocking listener and its clients, built on
//! `tungstenite` (the protocol's frames and handshake; no async runtime).
//! The recorder hands it each message with [`LiveServer::publish`], which
//! never waits: a full queue drops the message and counts it. A client
//! that reads slower than the run publishes is skipped (the message is not
//! queued for it once its write buffer holds `client_buffer_bytes`,
//! counted), and one stuck that way for [`STUCK_LIMIT`] is disconnected;
//! so neither the loops nor the recorder ever wait for a viewer.
//!
//! What it speaks, after the WebSocket handshake in which the client must
//! offer `foxglove.websocket.v1`: a `serverInfo` and one `advertise` of
//! every channel (JSON messages, JSON schemas); it answers `subscribe` and
//! `unsubscribe`, and sends each message of a subscribed channel as a
//! binary "message data" frame (opcode 1, the subscription id as u32 and
//! the time as u64 nanoseconds, little-endian, then the JSON). Anything
//! else a client sends is ignored. It listens on 127.0.0.1 unless
//! configured otherwise.

use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use tracing::{debug, info, warn};
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::record::foxglove::{Channel, ChannelInfo};

/// The subprotocol a client must offer.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";

/// A client whose buffer has been full this long is disconnected.
pub const STUCK_LIMIT: Duration = Duration::from_secs(5);

/// How long a client may take over its handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(2);

/// Where and for how many.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveOptions {
    pub listen: SocketAddr,
    pub max_clients: usize,
    /// Bytes queued for one client before its messages are skipped.
    pub client_buffer_bytes: usize,
}

impl Default for LiveOptions {
    fn default() -> Self {
        LiveOptions {
            listen: SocketAddr::from(([127, 0, 0, 1], 8765)),
            max_clients: 4,
            client_buffer_bytes: 8 * 1024 * 1024,
        }
    }
}

/// What the live view did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LiveStats {
    /// Clients that completed the handshake.
    pub clients: u64,
    /// Messages not sent to a client whose buffer was full.
    pub skipped: u64,
    /// Messages the live view's queue had no room for.
    pub dropped: u64,
    /// Clients refused (too many, no subprotocol, a failed handshake).
    pub refused: u64,
    /// Clients disconnected for being stuck.
    pub stuck: u64,
}

struct Frame {
    channel: usize,
    t_ns: u64,
    data: Arc<[u8]>,
}

/// The server thread and its queue.
pub struct LiveServer {
    tx: Sender<Frame>,
    stop: Arc<AtomicBool>,
    dropped: Arc<AtomicU64>,
    addr: SocketAddr,
    thread: thread::JoinHandle<LiveStats>,
}

impl LiveServer {
    /// Listens on `opts.listen` and starts serving `channels` (ids are
    /// their index + 1).
    pub fn start(
        opts: &LiveOptions,
        channels: &'static [ChannelInfo],
    ) -> std::io::Result<LiveServer> {
        let listener = TcpListener::bind(opts.listen)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let (tx, rx) = bounded(256);
        let stop = Arc::new(AtomicBool::new(false));
        let dropped = Arc::new(AtomicU64::new(0));
        let server = Server {
            listener,
            opts: opts.clone(),
            channels,
            clients: Vec::new(),
            stats: LiveStats::default(),
            next_session: 0,
        };
        let st = stop.clone();
        let thread = thread::Builder::new()
            .name("fusemap-live".into())
            .spawn(move || server.run(&rx, &st))?;
        info!(%addr, "live view listening (Foxglove: open a WebSocket connection to ws://{addr})");
        Ok(LiveServer {
            tx,
            stop,
            dropped,
            addr,
            thread,
        })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Queues one message of `ch` for the clients; never waits.
    pub fn publish(&self, ch: Channel, t_ns: u64, data: Arc<[u8]>) {
        let f = Frame {
            channel: ch as usize,
            t_ns,
            data,
        };
        if let Err(TrySendError::Full(_)) = self.tx.try_send(f) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Stops the thread (after what is queued) and says what it did.
    pub fn stop(self) -> LiveStats {
        self.stop.store(true, Ordering::Release);
        drop(self.tx);
        let mut s = self.thread.join().unwrap_or_default();
        s.dropped = self.dropped.load(Ordering::Relaxed);
        s
    }
}

struct Client {
    ws: WebSocket<TcpStream>,
    peer: SocketAddr,
    /// Subscription id → channel index.
    subs: HashMap<u32, usize>,
    stuck_since: Option<Instant>,
    dead: bool,
}

struct Server {
    listener: TcpListener,
    opts: LiveOptions,
    channels: &'static [ChannelInfo],
    clients: Vec<Client>,
    stats: LiveStats,
    next_session: u64,
}

impl Server {
    fn run(mut self, rx: &Receiver<Frame>, stop: &AtomicBool) -> LiveStats {
        loop {
            self.accept();
            self.read_clients();
            match rx.recv_timeout(Duration::from_millis(20)) {
                Ok(f) => {
                    self.deliver(&f);
                    for f in rx.try_iter().take(256) {
                        self.deliver(&f);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            for c in &mut self.clients {
                flush(c);
            }
            self.reap();
            if stop.load(Ordering::Acquire) && rx.is_empty() {
                break;
            }
        }
        for c in &mut self.clients {
            let _ = c.ws.close(None);
            flush(c);
        }
        self.stats
    }

    fn accept(&mut self) {
        loop {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    if self.clients.len() >= self.opts.max_clients {
                        self.stats.refused += 1;
                        warn!(%peer, max = self.opts.max_clients, "live view: too many clients, refused");
                        continue;
                    }
                    match self.handshake(stream, peer) {
                        Ok(c) => {
                            self.stats.clients += 1;
                            info!(%peer, "live view: client connected");
                            self.clients.push(c);
                        }
                        Err(why) => {
                            self.stats.refused += 1;
                            warn!(%peer, %why, "live view: client refused");
                        }
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                Err(e) => {
                    debug!(error = %e, "live view: accept failed");
                    return;
                }
            }
        }
    }

    fn handshake(&mut self, stream: TcpStream, peer: SocketAddr) -> Result<Client, String> {
        let io = |e: std::io::Error| e.to_string();
        stream.set_nonblocking(false).map_err(io)?;
        stream
            .set_read_timeout(Some(HANDSHAKE_TIMEOUT))
            .map_err(io)?;
        stream
            .set_write_timeout(Some(HANDSHAKE_TIMEOUT))
            .map_err(io)?;
        let _ = stream.set_nodelay(true);
        // Quirk: tungstenite panics unless the write buffer (what it
        // collects before writing to the socket) is below the maximum.
        let max = self.opts.client_buffer_bytes.max(2);
        let config = WebSocketConfig::default()
            .max_message_size(Some(64 * 1024))
            .max_frame_size(Some(64 * 1024))
            .write_buffer_size((max / 2).min(128 * 1024))
            .max_write_buffer_size(max);
        let pick = |req: &Request, mut resp: Response| -> Result<Response, ErrorResponse> {
            let offered = req
                .headers()
                .get_all("sec-websocket-protocol")
                .iter()
                .filter_map(|v| v.to_str().ok())
                .flat_map(|v| v.split(','))
                .any(|p| p.trim() == SUBPROTOCOL);
            if !offered {
                let mut e = ErrorResponse::new(Some(format!(
                    "this server speaks only the {SUBPROTOCOL} subprotocol"
                )));
                *e.status_mut() = tungstenite::http::StatusCode::BAD_REQUEST;
                return Err(e);
            }
            resp.headers_mut().insert(
                "sec-websocket-protocol",
                tungstenite::http::HeaderValue::from_static(SUBPROTOCOL),
            );
            Ok(resp)
        };
        let mut ws = tungstenite::accept_hdr_with_config(stream, pick, Some(config))
            .map_err(|e| e.to_string())?;
        self.next_session += 1;
        let info = serde_json::json!({
            "op": "serverInfo",
            "name": concat!("fusemapd ", env!("CARGO_PKG_VERSION")),
            "capabilities": [],
            "metadata": {},
            "sessionId": format!("{}-{}", std::process::id(), self.next_session),
        });
        let channels: Vec<serde_json::Value> = self
            .channels
            .iter()
            .enumerate()
            .map(|(i, c)| {
                serde_json::json!({
                    "id": i + 1,
                    "topic": c.topic,
                    "encoding": "json",
                    "schemaName": c.schema_name,
                    "schema": c.schema,
                    "schemaEncoding": "jsonschema",
                })
            })
            .collect();
        let adv = serde_json::json!({"op": "advertise", "channels": channels});
        for m in [info, adv] {
            ws.send(Message::text(m.to_string()))
                .map_err(|e| e.to_string())?;
        }
        ws.get_mut().set_nonblocking(true).map_err(io)?;
        Ok(Client {
            ws,
            peer,
            subs: HashMap::new(),
            stuck_since: None,
            dead: false,
        })
    }

    fn read_clients(&mut self) {
        let n_channels = self.channels.len();
        for c in &mut self.clients {
            // A bounded number of messages per pass: a flooding client
            // cannot hold the thread.
            for _ in 0..64 {
                match c.ws.read() {
                    Ok(Message::Text(t)) => on_request(c, t.as_str(), n_channels),
                    Ok(Message::Close(_)) => {
                        c.dead = true;
                        break;
                    }
                    Ok(_) => {}
                    Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => break,
                    Err(_) => {
                        c.dead = true;
                        break;
                    }
                }
            }
        }
    }

    fn deliver(&mut self, f: &Frame) {
        let now = Instant::now();
        for c in &mut self.clients {
            if c.dead {
                continue;
            }
            let subs: Vec<u32> = c
                .subs
                .iter()
                .filter(|(_, &ch)| ch == f.channel)
                .map(|(&id, _)| id)
                .collect();
            for id in subs {
                let mut b = Vec::with_capacity(13 + f.data.len());
                b.push(1u8);
                b.extend_from_slice(&id.to_le_bytes());
                b.extend_from_slice(&f.t_ns.to_le_bytes());
                b.extend_from_slice(&f.data);
                match c.ws.write(Message::binary(b)) {
                    Ok(()) => c.stuck_since = None,
                    Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => {
                        c.stuck_since = None;
                    }
                    Err(tungstenite::Error::WriteBufferFull(_)) => {
                        self.stats.skipped += 1;
                        let since = *c.stuck_since.get_or_insert(now);
                        if now.duration_since(since) >= STUCK_LIMIT {
                            self.stats.stuck += 1;
                            warn!(peer = %c.peer, "live view: client too slow for {} s, disconnected", STUCK_LIMIT.as_secs());
                            c.dead = true;
                        }
                    }
                    Err(_) => c.dead = true,
                }
            }
        }
    }

    fn reap(&mut self) {
        self.clients.retain(|c| {
            if c.dead {
                info!(peer = %c.peer, "live view: client gone");
            }
            !c.dead
        });
    }
}

fn flush(c: &mut Client) {
    match c.ws.flush() {
        Ok(()) => {}
        Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => {}
        Err(_) => c.dead = true,
    }
}

/// A client's JSON request: `subscribe` and `unsubscribe`; the rest is
/// ignored (this server declares no capabilities).
fn on_request(c: &mut Client, text: &str, n_channels: usize) {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else {
        return;
    };
    match v["op"].as_str() {
        Some("subscribe") => {
            for s in v["subscriptions"].as_array().into_iter().flatten() {
                let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) else {
                    continue;
                };
                let (Ok(id), Ok(ch)) = (u32::try_from(id), usize::try_from(ch)) else {
                    continue;
                };
                if (1..=n_channels).contains(&ch) && c.subs.len() < 1024 {
                    c.subs.insert(id, ch - 1);
                }
            }
        }
        Some("unsubscribe") => {
            for id in v["subscriptionIds"].as_array().into_iter().flatten() {
                if let Some(id) = id.as_u64().and_then(|i| u32::try_from(i).ok()) {
                    c.subs.remove(&id);
                }
            }
        }
        _ => {}
    }
}
