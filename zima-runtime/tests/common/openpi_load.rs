//! Runs the openpi load driver (`tests/python/openpi_load.py`); shared by `server_python.rs`
//! and the `server_load` bench.

/// Runs the driver with `python` against `127.0.0.1:port` and `args`: whether it passed, its
/// JSON report (`Null` when it printed none) and everything it printed.
pub fn openpi_load(python: &str, port: u16, args: &[&str]) -> (bool, serde_json::Value, String) {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/openpi_load.py");
    let port = port.to_string();
    let mut all = vec![script, "127.0.0.1", port.as_str()];
    all.extend_from_slice(args);
    let out = match std::process::Command::new(python).args(&all).output() {
        Ok(o) => o,
        Err(e) => return (false, serde_json::Value::Null, format!("running {python}: {e}")),
    };
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let report = serde_json::from_str(stdout.lines().last().unwrap_or("")).unwrap_or(serde_json::Value::Null);
    (out.status.success(), report, format!("{stdout}{}", String::from_utf8_lossy(&out.stderr)))
}
