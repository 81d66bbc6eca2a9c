//! The policy server driven by the real `openpi-client` Python package.
//!
//! Needs `ZIMA_PYTHON` pointing at a Python with `openpi-client` (and `typing_extensions`)
//! installed — `.ci/run` makes one. Without it the test fails in CI (`CI` set) and is skipped
//! with a message elsewhere.

use std::collections::BTreeMap;
use std::sync::Arc;
use zima_runtime::error::RuntimeError;
use zima_runtime::server::{ArraySpec, ObsValue, PolicyServer, ServedPolicy, ServerConfig, ServerMetadata, SpecDtype};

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
    use std::io::{BufRead, BufReader};
    let Some(py) = python() else { return };
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tiny_models.toml");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_zima"))
        .args(["serve", "--config", config, "--port", "0", "--api-key", "k3y"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start zima serve");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).expect("read");
    let port = line.trim().rsplit(':').next().unwrap_or("").to_string();
    if port.parse::<u16>().is_err() {
        let _ = child.kill();
        let mut err = String::new();
        if let Some(mut e) = child.stderr.take() {
            use std::io::Read;
            let _ = e.read_to_string(&mut err);
        }
        panic!("zima serve did not start: {line} {err}");
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/openpi_client_check.py");
    let out = std::process::Command::new(py).args([script, "127.0.0.1", &port, "k3y"]).output().expect("run python");
    let _ = child.kill();
    let _ = child.wait();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "openpi-client against zima serve failed:\n{text}");
    assert!(text.contains("openpi-client check passed"), "{text}");
}
