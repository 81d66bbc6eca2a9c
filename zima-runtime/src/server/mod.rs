//! The policy server: a websocket server speaking the openpi protocol, so that the
//! `openpi-client` Python package's `WebsocketClientPolicy` drives a zima policy unchanged.
//!
//! # Protocol (as `openpi-client` 0.1.2 implements it)
//! - The client connects (`ws://host:port`, optional `Authorization: Api-Key <key>` header).
//! - The server sends one binary frame: the **metadata**, a msgpack map with
//!   `observation_spec` (key → `{shape, dtype}`, dtype `uint8` / `float32` / `str`),
//!   `action_shape` `[H, D]`, and descriptive fields (`embodiment`, `policy`, `zima_version`).
//! - Then, repeatedly: one binary frame with the observation (a msgpack map) → one binary frame
//!   with `{actions: ndarray float32 [H, D], server_timing: {infer_ms, queue_ms, batch, total_ms}}`.
//! - numpy arrays travel as msgpack maps with binary keys `__ndarray__` (true), `data` (raw
//!   bytes), `dtype` (numpy dtype string such as `<f4`, `|u1`) and `shape`; numpy scalars as
//!   `__npgeneric__`, `data`, `dtype`.
//! - A malformed or non-conforming request is answered with a **text** frame carrying the error
//!   (the client raises `RuntimeError` with it) and the connection is closed; the server keeps
//!   serving everyone else.
//! - `GET /healthz` (a plain HTTP request on the same port) answers `200 OK`.
//!
//! # Capacity
//! Each connection has its own thread and has [`ServerLimits::handshake_timeout_ms`] to finish
//! its handshake, so sockets that connect and never send free their slot; the accept loop never
//! waits on a client. Requests queue, in arrival order, for a fixed pool of inference workers
//! (the `queue` module), which hand every waiting request to [`ServedPolicy::infer_batch`] at once. At
//! most [`ServerLimits::max_clients`] connections are open (others get HTTP 503), idle clients
//! are closed after [`ServerLimits::idle_timeout_s`], and messages above
//! [`ServerLimits::max_message_bytes`] are refused by the websocket layer.

pub(crate) mod queue;

use rmpv::{Value, ValueRef};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::Message;

/// The dtype of one observation entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SpecDtype {
    /// `uint8` arrays (images).
    Uint8,
    /// `float32` arrays (states); float64 arrays are accepted and converted.
    Float32,
    /// A string (the prompt).
    Str,
}

impl SpecDtype {
    fn name(self) -> &'static str {
        match self {
            SpecDtype::Uint8 => "uint8",
            SpecDtype::Float32 => "float32",
            SpecDtype::Str => "str",
        }
    }
}

/// Shape and dtype of one observation entry (`shape` empty for strings).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArraySpec {
    /// Expected shape.
    pub shape: Vec<usize>,
    /// Expected dtype.
    pub dtype: SpecDtype,
}

/// What the metadata frame announces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServerMetadata {
    /// Inputs the served embodiment expects.
    pub observation_spec: BTreeMap<String, ArraySpec>,
    /// `[H, D]` of the returned actions.
    pub action_shape: [usize; 2],
    /// Embodiment name.
    pub embodiment: String,
    /// Policy description (pipeline name, preset).
    pub policy: String,
}

/// A decoded observation entry.
#[derive(Debug, Clone, PartialEq)]
pub enum ObsValue {
    /// A uint8 array.
    U8 {
        /// Shape.
        shape: Vec<usize>,
        /// Row-major data.
        data: Vec<u8>,
    },
    /// A float array (converted to f32).
    F32 {
        /// Shape.
        shape: Vec<usize>,
        /// Row-major data.
        data: Vec<f32>,
    },
    /// A string.
    Str(String),
}

/// A policy the server can serve.
pub trait ServedPolicy: Send + Sync {
    /// The metadata frame.
    fn metadata(&self) -> ServerMetadata;
    /// One request: validated observation → actions `[H, D]` row-major.
    fn infer(&self, obs: &BTreeMap<String, ObsValue>) -> Result<Vec<f32>, crate::error::RuntimeError>;

    /// Several queued requests (from different clients) at once, one result per request in
    /// order. The default answers them one by one; a policy whose model can run them as one
    /// batch overrides it.
    fn infer_batch(&self, obs: &[&BTreeMap<String, ObsValue>]) -> Vec<Result<Vec<f32>, crate::error::RuntimeError>> {
        obs.iter().map(|o| self.infer(o)).collect()
    }
}

/// Capacity and timeouts of the server: the `[server]` table of a policy config, every key
/// optional.
///
/// ```toml
/// [server]
/// max_clients = 256           # open connections; beyond it new ones get HTTP 503
/// workers = 0                 # inference workers (0: one per CPU)
/// max_batch = 16              # queued requests one worker answers in one infer_batch call
/// handshake_timeout_ms = 2000 # to finish the websocket handshake after connecting
/// idle_timeout_s = 60.0       # a connected client that sends nothing is closed (0: never)
/// max_message_bytes = 16777216
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerLimits {
    /// Most open connections, handshaking or served; a connection beyond it gets HTTP 503.
    pub max_clients: usize,
    /// Inference workers; requests wait for them in arrival order (0: one per CPU).
    pub workers: usize,
    /// Most queued requests a worker answers in one [`ServedPolicy::infer_batch`] call.
    pub max_batch: usize,
    /// Time a new connection has to complete its websocket handshake (or its `/healthz`
    /// request), so that sockets which connect and never send free their slot.
    pub handshake_timeout_ms: u64,
    /// A connected client that sends nothing for this long is closed (0: never).
    pub idle_timeout_s: f64,
    /// Largest accepted message (bytes); a larger one is refused with a text frame and a close.
    pub max_message_bytes: usize,
}

impl Default for ServerLimits {
    fn default() -> ServerLimits {
        ServerLimits {
            max_clients: 256,
            workers: 0,
            max_batch: 16,
            handshake_timeout_ms: 2000,
            idle_timeout_s: 60.0,
            max_message_bytes: 16 << 20,
        }
    }
}

impl ServerLimits {
    /// The `[server]` table of a policy config (defaults without one); unknown keys are refused.
    pub fn from_config(path: &std::path::Path) -> Result<ServerLimits, crate::error::RuntimeError> {
        let cfg = zima_core::config::PipelineConfig::from_file(path).map_err(crate::error::RuntimeError::policy)?;
        let limits: ServerLimits = match cfg.section("server") {
            Some(p) => p.parse().map_err(crate::error::RuntimeError::policy)?,
            None => ServerLimits::default(),
        };
        limits
            .validate()
            .map_err(|e| crate::error::RuntimeError::Policy(format!("{}: [server] {e}", path.display())))?;
        Ok(limits)
    }

    /// Refuses limits the server cannot apply: a handshake timeout over an hour, an idle timeout
    /// that is not a finite number of seconds ≥ 0 (0 turns it off).
    pub fn validate(&self) -> Result<(), String> {
        if self.handshake_timeout_ms > 3_600_000 {
            return Err(format!("handshake_timeout_ms = {} is over an hour", self.handshake_timeout_ms));
        }
        if !(self.idle_timeout_s.is_finite() && self.idle_timeout_s >= 0.0) {
            return Err(format!("idle_timeout_s = {} must be a finite number of seconds ≥ 0", self.idle_timeout_s));
        }
        Ok(())
    }

    fn worker_count(&self) -> usize {
        match self.workers {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }
}

/// Server settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServerConfig {
    /// Address to bind (default `127.0.0.1`).
    pub host: String,
    /// Port (0 = any free port).
    pub port: u16,
    /// Required API key, if any.
    pub api_key: Option<String>,
    /// Capacity and timeouts.
    pub limits: ServerLimits,
}

impl Default for ServerConfig {
    fn default() -> ServerConfig {
        ServerConfig { host: "127.0.0.1".into(), port: 8000, api_key: None, limits: ServerLimits::default() }
    }
}

/// A running server; dropping it (or [`PolicyServer::stop`]) stops accepting.
pub struct PolicyServer {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl PolicyServer {
    /// Binds and starts serving in a background thread.
    pub fn start(policy: Arc<dyn ServedPolicy>, config: ServerConfig) -> std::io::Result<PolicyServer> {
        config.limits.validate().map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
        let listener = TcpListener::bind((config.host.as_str(), config.port))?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let thread = std::thread::spawn(move || accept_loop(listener, policy, config, st));
        Ok(PolicyServer { addr, stop, thread: Some(thread) })
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops accepting new connections and joins the accept thread.
    pub fn stop(mut self) {
        self.shutdown();
    }

    /// Blocks until the server stops (it runs until the process ends otherwise).
    pub fn wait(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for PolicyServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Refusals (HTTP 503) being written at once; beyond it an over-limit connection is closed
/// without a reply.
const MAX_REFUSING: usize = 32;

/// Accepts connections without ever blocking on one: each accepted connection gets its own
/// thread for its handshake and requests; refusals are written from short-lived threads.
fn accept_loop(listener: TcpListener, policy: Arc<dyn ServedPolicy>, config: ServerConfig, stop: Arc<AtomicBool>) {
    let active = Arc::new(AtomicUsize::new(0));
    let refusing = Arc::new(AtomicUsize::new(0));
    let queue = queue::InferenceQueue::start(policy.clone(), config.limits.worker_count(), config.limits.max_batch);
    let meta = Arc::new(policy.metadata());
    let config = Arc::new(config);
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _peer)) => {
                let _ = stream.set_nonblocking(false);
                if active.load(Ordering::Relaxed) >= config.limits.max_clients {
                    if refusing.fetch_add(1, Ordering::Relaxed) < MAX_REFUSING {
                        let r = refusing.clone();
                        std::thread::spawn(move || {
                            let _ = http_reply(stream, "503 Service Unavailable", "too many clients\n");
                            r.fetch_sub(1, Ordering::Relaxed);
                        });
                    } else {
                        refusing.fetch_sub(1, Ordering::Relaxed);
                    }
                    continue;
                }
                active.fetch_add(1, Ordering::Relaxed);
                let (q, m, c, a, s) = (queue.clone(), meta.clone(), config.clone(), active.clone(), stop.clone());
                let spawned = std::thread::Builder::new().spawn(move || {
                    handle(stream, &q, &m, &c, &s);
                    a.fetch_sub(1, Ordering::Relaxed);
                });
                if spawned.is_err() {
                    active.fetch_sub(1, Ordering::Relaxed);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(2)),
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn http_reply(mut stream: TcpStream, status: &str, body: &str) -> std::io::Result<()> {
    drain_request_head(&mut stream);
    write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )?;
    stream.flush()?;
    stream.shutdown(std::net::Shutdown::Write)
}

/// Reads the request head (to its blank line, at most 8 KiB) before a plain HTTP reply: closing
/// a socket with unread bytes makes the kernel reset the connection, and the client can then
/// lose the reply ("connection reset by peer").
fn drain_request_head(stream: &mut TcpStream) {
    use std::io::Read;
    // bounded: a client that sends nothing cannot hold the caller
    let _ = stream.set_read_timeout(Some(Duration::from_secs(1)));
    let (mut buf, mut seen) = ([0u8; 1024], Vec::new());
    while seen.len() < 8192 {
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => return,
            Ok(n) => {
                seen.extend_from_slice(&buf[..n]);
                if seen.windows(4).any(|w| w == b"\r\n\r\n") {
                    return;
                }
            }
        }
    }
}

type Socket = tungstenite::WebSocket<TcpStream>;

/// The websocket handshake (or a `/healthz` reply), finished within the handshake timeout
/// however slowly the peer sends.
fn open(stream: TcpStream, config: &ServerConfig) -> Option<Socket> {
    let deadline = Instant::now() + Duration::from_millis(config.limits.handshake_timeout_ms.max(1));
    let remaining = || deadline.checked_duration_since(Instant::now()).filter(|d| !d.is_zero());
    // A plain `GET /healthz` (no websocket upgrade) gets a 200 without consuming a handshake.
    let mut head = [0u8; 512];
    let _ = stream.set_read_timeout(remaining());
    if let Ok(n) = stream.peek(&mut head) {
        let text = String::from_utf8_lossy(&head[..n]).to_ascii_lowercase();
        if text.starts_with("get /healthz") && !text.contains("upgrade: websocket") {
            let _ = http_reply(stream, "200 OK", "OK\n");
            return None;
        }
    }
    let key = config.api_key.clone();
    let check = move |req: &Request, resp: Response| -> Result<Response, ErrorResponse> {
        if let Some(k) = &key {
            let given = req.headers().get("authorization").and_then(|v| v.to_str().ok()).unwrap_or("");
            if given != format!("Api-Key {k}") {
                let mut r = ErrorResponse::new(Some("invalid or missing API key\n".into()));
                *r.status_mut() = tungstenite::http::StatusCode::UNAUTHORIZED;
                return Err(r);
            }
        }
        Ok(resp)
    };
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(config.limits.max_message_bytes))
        .max_frame_size(Some(config.limits.max_message_bytes));
    let mut attempt = tungstenite::accept_hdr_with_config(stream, check, Some(ws_config));
    loop {
        match attempt {
            Ok(ws) => return Some(ws),
            Err(tungstenite::HandshakeError::Interrupted(mid)) => {
                let left = remaining()?;
                let _ = mid.get_ref().get_ref().set_read_timeout(Some(left));
                attempt = mid.handshake();
            }
            Err(tungstenite::HandshakeError::Failure(_)) => return None,
        }
    }
}

/// Sends a text frame with the error, closes, and waits (briefly) for the close handshake.
fn refuse(ws: &mut Socket, text: String) {
    let _ = ws.send(Message::text(text));
    let _ = ws.close(None);
    let _ = ws.flush();
    for _ in 0..20 {
        if ws.read().is_err() {
            break;
        }
    }
}

fn handle(
    stream: TcpStream,
    queue: &queue::InferenceQueue,
    meta: &ServerMetadata,
    config: &ServerConfig,
    stop: &AtomicBool,
) {
    let Some(mut ws) = open(stream, config) else { return };
    let _ = ws.get_mut().set_read_timeout(Some(Duration::from_millis(500)));
    if ws.send(Message::binary(encode_metadata(meta))).is_err() {
        return;
    }
    let idle = (config.limits.idle_timeout_s > 0.0).then(|| Duration::from_secs_f64(config.limits.idle_timeout_s));
    let mut last = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
            {
                if idle.is_some_and(|d| last.elapsed() > d) {
                    refuse(&mut ws, "zima: idle timeout, closing".into());
                    return;
                }
                continue;
            }
            Err(tungstenite::Error::Capacity(e)) => {
                refuse(&mut ws, format!("zima: message refused: {e}"));
                return;
            }
            Err(_) => return,
        };
        last = Instant::now();
        let data = match msg {
            Message::Binary(b) => b,
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
            Message::Close(_) => return,
            Message::Text(_) => {
                refuse(&mut ws, "zima: expected a binary msgpack frame, got text".into());
                return;
            }
        };
        match answer(queue, meta, &data, last) {
            Ok(bytes) => {
                if ws.send(Message::binary(bytes)).is_err() {
                    return;
                }
            }
            Err(e) => {
                refuse(&mut ws, format!("zima: {e}"));
                return;
            }
        }
        last = Instant::now();
    }
}

fn answer(
    queue: &queue::InferenceQueue,
    meta: &ServerMetadata,
    data: &[u8],
    t0: Instant,
) -> Result<Vec<u8>, RequestError> {
    let obs = decode_observation(data, &meta.observation_spec)?;
    let answer = queue.infer(obs);
    let actions = answer.actions.map_err(|e| RequestError::Policy(e.to_string()))?;
    let [h, d] = meta.action_shape;
    if actions.len() != h * d {
        return Err(RequestError::Policy(format!("policy returned {} values, expected {h}x{d}", actions.len())));
    }
    if let Some(i) = actions.iter().position(|v| !v.is_finite()) {
        return Err(RequestError::Policy(format!("policy produced a non-finite action at index {i}")));
    }
    let total_ms = t0.elapsed().as_secs_f64() * 1e3;
    let resp = Value::Map(vec![
        (Value::from("actions"), ndarray_f32(&actions, &[h, d])),
        (
            Value::from("server_timing"),
            Value::Map(vec![
                (Value::from("infer_ms"), Value::from(answer.infer_ms)),
                (Value::from("queue_ms"), Value::from(answer.queue_ms)),
                (Value::from("batch"), Value::from(answer.batch as u64)),
                (Value::from("total_ms"), Value::from(total_ms)),
            ]),
        ),
    ]);
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &resp).map_err(|e| RequestError::Encode(e.to_string()))?;
    Ok(out)
}

/// msgpack of the metadata frame.
pub fn encode_metadata(meta: &ServerMetadata) -> Vec<u8> {
    let spec: Vec<(Value, Value)> = meta
        .observation_spec
        .iter()
        .map(|(k, s)| {
            (
                Value::from(k.as_str()),
                Value::Map(vec![
                    (Value::from("shape"), Value::Array(s.shape.iter().map(|&x| Value::from(x as u64)).collect())),
                    (Value::from("dtype"), Value::from(s.dtype.name())),
                ]),
            )
        })
        .collect();
    let v = Value::Map(vec![
        (Value::from("observation_spec"), Value::Map(spec)),
        (Value::from("action_shape"), Value::Array(meta.action_shape.iter().map(|&x| Value::from(x as u64)).collect())),
        (Value::from("embodiment"), Value::from(meta.embodiment.as_str())),
        (Value::from("policy"), Value::from(meta.policy.as_str())),
        (Value::from("zima_version"), Value::from(env!("CARGO_PKG_VERSION"))),
    ]);
    let mut out = Vec::new();
    // Writing to a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, &v);
    out
}

/// A numpy-style float32 array value.
pub fn ndarray_f32(data: &[f32], shape: &[usize]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(bytes)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&x| Value::from(x as u64)).collect())),
    ])
}

/// Why a request was refused: the text sent back to the client (`zima: …`) before the server
/// closes the connection.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    /// The frame is not one msgpack map.
    #[error("request {0}")]
    Frame(String),
    /// An observation key's value is malformed or disagrees with the spec.
    #[error("`{key}`: {problem}")]
    Key {
        /// The observation key.
        key: String,
        /// What is wrong with its value.
        problem: String,
    },
    /// A key of the observation spec is absent.
    #[error("missing observation key `{key}` (expected {expected})")]
    Missing {
        /// The observation key.
        key: String,
        /// Its spec: dtype and shape.
        expected: String,
    },
    /// The policy failed on a well-formed observation, or its actions are unusable.
    #[error("{0}")]
    Policy(String),
    /// The response could not be encoded.
    #[error("encoding the response: {0}")]
    Encode(String),
}

impl RequestError {
    fn key(key: &str, problem: impl Into<String>) -> Self {
        Self::Key { key: key.to_string(), problem: problem.into() }
    }
}

fn key_str<'a>(k: &'a ValueRef<'a>) -> Option<&'a str> {
    match k {
        ValueRef::String(s) => s.as_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn decode_value(key: &str, v: &ValueRef<'_>) -> Result<ObsValue, RequestError> {
    match v {
        ValueRef::String(s) => s
            .as_str()
            .map(|s| ObsValue::Str(s.to_string()))
            .ok_or_else(|| RequestError::key(key, "string is not UTF-8".to_string())),
        ValueRef::Map(entries) => {
            let mut nd = false;
            let mut data: Option<&[u8]> = None;
            let mut dtype: Option<&str> = None;
            let mut shape: Option<Vec<usize>> = None;
            let mut scalar: Option<&ValueRef<'_>> = None;
            for (k, val) in entries {
                match key_str(k) {
                    Some("__ndarray__") => nd = true,
                    Some("__npgeneric__") => nd = false,
                    Some("data") => match val {
                        ValueRef::Binary(b) => data = Some(b),
                        other => scalar = Some(other),
                    },
                    Some("dtype") => dtype = key_str(val),
                    Some("shape") => {
                        let ValueRef::Array(dims) = val else {
                            return Err(RequestError::key(key, "shape is not an array".to_string()));
                        };
                        let mut s = Vec::with_capacity(dims.len());
                        for d in dims {
                            let n = d.as_u64().ok_or_else(|| {
                                RequestError::key(key, "shape entries must be non-negative integers".to_string())
                            })?;
                            s.push(
                                usize::try_from(n)
                                    .map_err(|_| RequestError::key(key, "shape entry too large".to_string()))?,
                            );
                        }
                        shape = Some(s);
                    }
                    _ => {}
                }
            }
            let dtype = dtype.ok_or_else(|| RequestError::key(key, "array without dtype".to_string()))?;
            if !nd {
                // numpy scalar
                let s = scalar.ok_or_else(|| RequestError::key(key, "scalar without data".to_string()))?;
                let x = match s {
                    ValueRef::F64(x) => *x,
                    ValueRef::F32(x) => *x as f64,
                    ValueRef::Integer(i) => {
                        i.as_f64().ok_or_else(|| RequestError::key(key, "scalar is not a number".to_string()))?
                    }
                    ValueRef::Boolean(b) => f64::from(u8::from(*b)),
                    _ => return Err(RequestError::key(key, "scalar is not a number".to_string())),
                };
                return Ok(ObsValue::F32 { shape: vec![], data: vec![x as f32] });
            }
            let data = data.ok_or_else(|| RequestError::key(key, "array without data".to_string()))?;
            let shape = shape.ok_or_else(|| RequestError::key(key, "array without shape".to_string()))?;
            let count = shape
                .iter()
                .try_fold(1usize, |a, &d| a.checked_mul(d))
                .ok_or_else(|| RequestError::key(key, "shape overflows".to_string()))?;
            let need = |w: usize| -> Result<(), RequestError> {
                if count.checked_mul(w) == Some(data.len()) {
                    Ok(())
                } else {
                    Err(RequestError::key(
                        key,
                        format!(
                            "shape {shape:?} of {dtype} needs {} bytes, got {}",
                            count.saturating_mul(w),
                            data.len()
                        ),
                    ))
                }
            };
            match dtype {
                "|u1" | "u1" | "uint8" => {
                    need(1)?;
                    Ok(ObsValue::U8 { shape, data: data.to_vec() })
                }
                "<f4" | "float32" => {
                    need(4)?;
                    Ok(ObsValue::F32 {
                        shape,
                        data: data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
                    })
                }
                "<f8" | "float64" => {
                    need(8)?;
                    let v = data
                        .chunks_exact(8)
                        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
                        .collect();
                    Ok(ObsValue::F32 { shape, data: v })
                }
                other => Err(RequestError::key(key, format!("unsupported dtype {other} (expected |u1, <f4 or <f8)"))),
            }
        }
        ValueRef::F32(x) => Ok(ObsValue::F32 { shape: vec![], data: vec![*x] }),
        ValueRef::F64(x) => Ok(ObsValue::F32 { shape: vec![], data: vec![*x as f32] }),
        other => Err(RequestError::key(key, format!("unsupported value {other}"))),
    }
}

/// Decodes and validates an observation frame against the spec: every spec key present, with
/// its dtype and shape; other keys are ignored. Errors name the key.
pub fn decode_observation(
    data: &[u8],
    spec: &BTreeMap<String, ArraySpec>,
) -> Result<BTreeMap<String, ObsValue>, RequestError> {
    let mut cursor = data;
    let root = rmpv::decode::read_value_ref(&mut cursor)
        .map_err(|e| RequestError::Frame(format!("not valid msgpack: {e}")))?;
    if !cursor.is_empty() {
        return Err(RequestError::Frame(format!("{} trailing bytes after the msgpack value", cursor.len())));
    }
    let ValueRef::Map(entries) = root else {
        return Err(RequestError::Frame("not a msgpack map of observation keys".into()));
    };
    let mut out = BTreeMap::new();
    for (k, v) in &entries {
        let Some(name) = key_str(k) else { continue };
        let Some(s) = spec.get(name) else { continue };
        let val = decode_value(name, v)?;
        let ok = match (&val, s.dtype) {
            (ObsValue::U8 { shape, .. }, SpecDtype::Uint8) | (ObsValue::F32 { shape, .. }, SpecDtype::Float32) => {
                if shape != &s.shape {
                    return Err(RequestError::key(name, format!("shape {shape:?}, expected {:?}", s.shape)));
                }
                true
            }
            (ObsValue::Str(_), SpecDtype::Str) => true,
            _ => false,
        };
        if !ok {
            return Err(RequestError::key(name, format!("expected {} {:?}", s.dtype.name(), s.shape)));
        }
        if let ObsValue::F32 { data, .. } = &val {
            if let Some(i) = data.iter().position(|x| !x.is_finite()) {
                return Err(RequestError::key(name, format!("non-finite value at index {i}")));
            }
        }
        out.insert(name.to_string(), val);
    }
    for (k, s) in spec {
        if !out.contains_key(k) {
            return Err(RequestError::Missing {
                key: k.clone(),
                expected: format!("{} {:?}", s.dtype.name(), s.shape),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> BTreeMap<String, ArraySpec> {
        BTreeMap::from([
            ("observation/state".to_string(), ArraySpec { shape: vec![3], dtype: SpecDtype::Float32 }),
            ("prompt".to_string(), ArraySpec { shape: vec![], dtype: SpecDtype::Str }),
        ])
    }

    fn obs(state: Value) -> Vec<u8> {
        let v = Value::Map(vec![
            (Value::from("observation/state"), state),
            (Value::from("prompt"), Value::from("go")),
            (Value::from("extra"), Value::from(1)),
        ]);
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, &v).expect("encode");
        out
    }

    #[test]
    fn decodes_numpy_arrays_and_checks_the_spec() {
        let ok = decode_observation(&obs(ndarray_f32(&[1.0, 2.0, 3.0], &[3])), &spec()).expect("ok");
        assert_eq!(ok["observation/state"], ObsValue::F32 { shape: vec![3], data: vec![1.0, 2.0, 3.0] });
        assert_eq!(ok["prompt"], ObsValue::Str("go".into()));
        let e = decode_observation(&obs(ndarray_f32(&[1.0, 2.0], &[2])), &spec()).expect_err("shape").to_string();
        assert!(e.contains("`observation/state`: shape [2], expected [3]"), "{e}");
        let e =
            decode_observation(&obs(ndarray_f32(&[1.0, f32::NAN, 3.0], &[3])), &spec()).expect_err("nan").to_string();
        assert!(e.contains("non-finite"), "{e}");
        let e = decode_observation(&obs(Value::from("nope")), &spec()).expect_err("type").to_string();
        assert!(e.contains("expected float32"), "{e}");
        let e = decode_observation(b"\xc1garbage", &spec()).expect_err("msgpack").to_string();
        assert!(e.contains("trailing bytes") || e.contains("not valid msgpack"), "{e}");
        let e = decode_observation(b"\x92\x01", &spec()).expect_err("truncated").to_string();
        assert!(e.contains("not valid msgpack"), "{e}");
        // A length prefix far beyond the data must not allocate or panic.
        let e = decode_observation(b"\x81\xa1k\xc6\xff\xff\xff\xff", &spec()).expect_err("huge").to_string();
        assert!(e.contains("not valid msgpack"), "{e}");
        let mut bad = obs(ndarray_f32(&[1.0, 2.0, 3.0], &[3]));
        bad.truncate(bad.len() - 3);
        assert!(decode_observation(&bad, &spec()).is_err());
        let mut missing = Vec::new();
        rmpv::encode::write_value(&mut missing, &Value::Map(vec![(Value::from("prompt"), Value::from("x"))]))
            .expect("enc");
        let e = decode_observation(&missing, &spec()).expect_err("missing");
        assert!(matches!(&e, RequestError::Missing { key, .. } if key == "observation/state"), "{e}");
        assert!(e.to_string().contains("missing observation key `observation/state`"), "{e}");
    }

    #[test]
    fn unusable_limits_are_refused_before_serving() {
        struct Never;
        impl ServedPolicy for Never {
            fn metadata(&self) -> ServerMetadata {
                ServerMetadata {
                    observation_spec: BTreeMap::new(),
                    action_shape: [1, 1],
                    embodiment: String::new(),
                    policy: String::new(),
                }
            }
            fn infer(&self, _: &BTreeMap<String, ObsValue>) -> Result<Vec<f32>, crate::error::RuntimeError> {
                Ok(vec![0.0])
            }
        }
        for limits in [
            ServerLimits { idle_timeout_s: f64::INFINITY, ..Default::default() },
            ServerLimits { idle_timeout_s: -1.0, ..Default::default() },
            ServerLimits { idle_timeout_s: f64::NAN, ..Default::default() },
            ServerLimits { handshake_timeout_ms: u64::MAX, ..Default::default() },
        ] {
            let config = ServerConfig { port: 0, limits, ..Default::default() };
            let e = PolicyServer::start(Arc::new(Never), config).err().map(|e| e.kind());
            assert_eq!(e, Some(std::io::ErrorKind::InvalidInput));
        }
        assert!(ServerLimits::default().validate().is_ok());
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut seed = 9u64;
        let base = obs(ndarray_f32(&[1.0, 2.0, 3.0], &[3]));
        for _ in 0..20_000 {
            let mut m = base.clone();
            for _ in 0..3 {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let i = (seed >> 33) as usize % m.len();
                m[i] = (seed >> 13) as u8;
            }
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
            m.truncate(((seed >> 33) as usize % (m.len() + 1)).max(1));
            let _ = decode_observation(&m, &spec());
        }
    }
}
