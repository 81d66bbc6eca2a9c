//! The policy server driven by the real `openpi-client` Python package.
//!
//! Needs `ZIMA_PYTHON` pointing at a Python with `openpi-client` (and `typing_extensions`)
//! installed — `.ci/run` makes one. Without it the test fails in CI (`CI` set) and is skipped
//! with a message elsewhere.

use std::collections::BTreeMap;
use std::sync::Arc;
use zima_runtime::error::RuntimeError;
use zima_runtime::server::{
    ArraySpec, ObsValue, PolicyServer, ServedPolicy, ServerConfig, ServerLimits, ServerMetadata, SpecDtype,
};

/// Echoes the state into every action step (a deterministic test policy).
struct Echo;

impl ServedPolicy for Echo {
    fn metadata(&self) -> ServerMetadata {
        ServerMetadata {
            observation_spec: BTreeMap::from([
                ("observation/image".into(), ArraySpec { shape: vec![16, 16, 3], dtype: SpecDtype::Uint8 }),
                ("observation/state".into(), ArraySpec { shape: vec![8], dtype: SpecDtype::Float32 }),
                ("prompt".into(), ArraySpec { shape: vec![], dtype: SpecDtype::Str }),
            ]),
            action_shape: [24, 8],
            embodiment: "test".into(),
            policy: "echo".into(),
        }
    }
    fn infer(&self, obs: &BTreeMap<String, ObsValue>) -> Result<Vec<f32>, RuntimeError> {
        let Some(ObsValue::F32 { data, .. }) = obs.get("observation/state") else {
            return Err(RuntimeError::Policy("no state".into()));
        };
        Ok((0..24).flat_map(|_| data.iter().copied()).collect())
    }
}

fn python() -> Option<String> {
    match std::env::var("ZIMA_PYTHON") {
        Ok(p) if !p.is_empty() => Some(p),
        _ => {
            assert!(std::env::var("CI").is_err(), "ZIMA_PYTHON must point at a Python with openpi-client in CI");
            eprintln!("skipping: set ZIMA_PYTHON to a Python with openpi-client installed");
            None
        }
    }
}

fn run_check(api_key: Option<&str>) {
    let Some(py) = python() else { return };
    let server = PolicyServer::start(
        Arc::new(Echo),
        ServerConfig { port: 0, api_key: api_key.map(String::from), ..Default::default() },
    )
    .expect("bind");
    let port = server.addr().port().to_string();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/openpi_client_check.py");
    let mut args = vec![script.to_string(), "127.0.0.1".into(), port];
    if let Some(k) = api_key {
        args.push(k.into());
    }
    let out = std::process::Command::new(py).args(&args).output().expect("run python");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "openpi-client check failed:\n{text}");
    assert!(text.contains("openpi-client check passed"), "{text}");
    server.stop();
}

#[test]
fn openpi_client_drives_the_server() {
    run_check(None);
}

#[test]
fn openpi_client_with_api_key() {
    run_check(Some("s3cret"));
}

/// `zima serve` with the shipped tiny Slow/Fast pipeline, driven by the real client.
#[test]
fn openpi_client_drives_zima_serve_with_the_tiny_model() {
    let Some(py) = python() else { return };
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tiny_models.toml");
    let (mut child, port) = common::serve(config, &["--api-key", "k3y"]);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/openpi_client_check.py");
    let out = std::process::Command::new(py).args([script, "127.0.0.1", &port, "k3y"]).output().expect("run python");
    let _ = child.kill();
    let _ = child.wait();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "openpi-client against zima serve failed:\n{text}");
    assert!(text.contains("openpi-client check passed"), "{text}");
}

mod common;
#[path = "common/openpi_load.rs"]
mod openpi_load;

/// The load driver's report, asserting that it passed.
fn load(py: &str, port: u16, args: &[&str]) -> serde_json::Value {
    let (ok, report, text) = openpi_load::openpi_load(py, port, args);
    assert!(ok, "openpi load failed:\n{text}");
    report
}

/// 100 stock clients at once, beside 50 sockets that never send and 4 connections flooding
/// malformed, text and over-size frames: every valid request is answered, every bad frame gets
/// a clean close, and requests that arrive together are batched.
#[test]
fn a_hundred_openpi_clients_are_served_beside_idle_sockets_and_a_malformed_flood() {
    let Some(py) = python() else { return };
    let limits = ServerLimits { max_message_bytes: 1 << 20, handshake_timeout_ms: 1000, ..Default::default() };
    let server =
        PolicyServer::start(Arc::new(Echo), ServerConfig { port: 0, limits, ..Default::default() }).expect("bind");
    let r = load(
        &py,
        server.addr().port(),
        &["--clients", "100", "--requests", "5", "--idle", "50", "--flood", "4", "--oversize", "2000000"],
    );
    assert_eq!(r["errors"], 0, "{r}");
    assert_eq!(r["requests"], 500, "{r}");
    assert_eq!(r["flood_unanswered"], 0, "{r}");
    assert!(r["flood_closes"].as_u64().unwrap_or(0) > 0, "the flood never ran: {r}");
    assert!(r["max_batch"].as_u64().unwrap_or(0) > 1, "no request was batched with another: {r}");
    server.stop();
}

/// Sockets that connect and never send fill every slot only until the handshake timeout.
#[test]
fn silent_sockets_free_their_slots_after_the_handshake_timeout() {
    let Some(py) = python() else { return };
    let limits = ServerLimits { max_clients: 8, handshake_timeout_ms: 300, ..Default::default() };
    let server =
        PolicyServer::start(Arc::new(Echo), ServerConfig { port: 0, limits, ..Default::default() }).expect("bind");
    let silent: Vec<std::net::TcpStream> =
        (0..8).map(|_| std::net::TcpStream::connect(server.addr()).expect("connect")).collect();
    std::thread::sleep(std::time::Duration::from_millis(900));
    let r = load(&py, server.addr().port(), &["--clients", "8", "--requests", "2"]);
    assert_eq!(r["errors"], 0, "{r}");
    drop(silent);
    server.stop();
}

/// A client that connects and then sends nothing is closed after the idle timeout, with a
/// text frame saying why.
#[test]
fn an_idle_client_is_closed_after_the_idle_timeout() {
    let limits = ServerLimits { idle_timeout_s: 0.3, ..Default::default() };
    let server =
        PolicyServer::start(Arc::new(Echo), ServerConfig { port: 0, limits, ..Default::default() }).expect("bind");
    let stream = std::net::TcpStream::connect(server.addr()).expect("connect");
    let (mut ws, _) = tungstenite::client(format!("ws://{}", server.addr()), stream).expect("handshake");
    let t = std::time::Instant::now();
    assert!(matches!(ws.read().expect("metadata"), tungstenite::Message::Binary(_)));
    let reason = loop {
        match ws.read() {
            Ok(tungstenite::Message::Text(t)) => break t.to_string(),
            Ok(_) => continue,
            Err(e) => panic!("closed without a reason: {e}"),
        }
    };
    assert!(reason.contains("idle timeout"), "{reason}");
    assert!(t.elapsed() < std::time::Duration::from_secs(5), "{:?}", t.elapsed());
    server.stop();
}
