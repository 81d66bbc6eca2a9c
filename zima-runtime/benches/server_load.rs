//! The policy server under load: the tiny Slow/Fast pipeline served in this process, driven by
//! stock `openpi-client` clients (`tests/python/openpi_load.py`, needs `ZIMA_PYTHON`).
//!
//! Baseline, in the same run: one client sending requests one after another. Then 100 clients
//! at once, and 100 clients beside 50 sockets that connect and never send. Prints the ratio of
//! the loaded throughput to the baseline's and ends with
//! `{"clients", "req_per_s", "p50_ms", "p99_ms", "peak_rss_mb", "errors"}` (100 clients, idle
//! sockets open).
//!
//! `ZIMA_PYTHON=… cargo bench -p zima-runtime --bench server_load`

use std::sync::Arc;
use zima_runtime::policy::PipelinePolicy;
use zima_runtime::server::{PolicyServer, ServerConfig};

fn peak_rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info.lines().find_map(|l| l.strip_prefix("model name")).map(|m| m.trim_start_matches([' ', '\t', ':']));
    format!("{} ({} CPUs)", model.unwrap_or("unknown CPU"), std::thread::available_parallelism().map_or(1, |n| n.get()))
}

#[path = "../tests/common/openpi_load.rs"]
mod openpi_load;

fn load(py: &str, port: u16, args: &[&str]) -> serde_json::Value {
    let (ok, report, text) = openpi_load::openpi_load(py, port, args);
    if !ok {
        eprintln!("{text}");
    }
    report
}

fn main() {
    let Ok(py) = std::env::var("ZIMA_PYTHON") else {
        eprintln!("server_load: set ZIMA_PYTHON to a Python with openpi-client installed");
        return;
    };
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tiny_models.toml");
    let reg = zima_runtime::core_registry().expect("registry");
    let policy = Arc::new(PipelinePolicy::from_config(&reg, std::path::Path::new(config)).expect("tiny policy"));
    let server = PolicyServer::start(policy, ServerConfig { port: 0, ..Default::default() }).expect("bind");
    let port = server.addr().port();
    println!("policy server load, tiny Slow/Fast pipeline, {}", cpu_model());
    let base = load(&py, port, &["--clients", "1", "--requests", "40"]);
    let many = load(&py, port, &["--clients", "100", "--requests", "5"]);
    let idle = load(&py, port, &["--clients", "100", "--requests", "5", "--idle", "50"]);
    for (name, r) in [("1 client (baseline)", &base), ("100 clients", &many), ("100 clients + 50 idle sockets", &idle)]
    {
        println!(
            "  {name:<31} {:>7.1} req/s  p50 {:>7.1} ms  p99 {:>7.1} ms  largest batch {}  errors {}",
            r["req_per_s"].as_f64().unwrap_or(f64::NAN),
            r["p50_ms"].as_f64().unwrap_or(f64::NAN),
            r["p99_ms"].as_f64().unwrap_or(f64::NAN),
            r["max_batch"],
            r["errors"]
        );
    }
    let ratio = |r: &serde_json::Value| {
        r["req_per_s"].as_f64().unwrap_or(f64::NAN) / base["req_per_s"].as_f64().unwrap_or(f64::NAN)
    };
    println!("  ratio req/s 100 clients / 1 client: {:.2} ({:.2} with the idle sockets)", ratio(&many), ratio(&idle));
    let rss = peak_rss_mb();
    server.stop();
    println!(
        "{{\"clients\": 100, \"req_per_s\": {:.2}, \"p50_ms\": {:.2}, \"p99_ms\": {:.2}, \"peak_rss_mb\": {:.1}, \"errors\": {}}}",
        idle["req_per_s"].as_f64().unwrap_or(f64::NAN),
        idle["p50_ms"].as_f64().unwrap_or(f64::NAN),
        idle["p99_ms"].as_f64().unwrap_or(f64::NAN),
        rss,
        idle["errors"].as_u64().unwrap_or(100 * 5)
    );
}
