//! The policy server under load: the tiny Slow/Fast pipeline served in this process, driven by
//! stock `openpi-client` clients (`tests/python/openpi_load.py`, needs `ZIMA_PYTHON`).
//!
//! First, without the network: the model time per request of 16 queued requests answered one by
//! one (`infer`) against one batch (`infer_batch`), and their ratio. Then the load; its
//! baseline, in the same run: one client sending requests one after another. Then 100 clients
//! at once, and 100 clients beside 50 sockets that connect and never send. Prints the ratio of
//! the loaded throughput to the baseline's and ends with
//! `{"clients", "req_per_s", "p50_ms", "p99_ms", "peak_rss_mb", "errors"}` (100 clients, idle
//! sockets open). A last run sends the 100 clients to a server that answers each queued
//! request alone (`max_batch = 1`) and prints the batched/one-by-one throughput ratio.
//!
//! `ZIMA_PYTHON=… cargo bench -p zima-runtime --bench server_load`

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;
use zima_runtime::policy::PipelinePolicy;
use zima_runtime::server::{ObsValue, PolicyServer, ServedPolicy, ServerConfig, ServerLimits};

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

/// A served observation of the policy's metadata (client `i`'s images, state and prompt).
fn observation(policy: &PipelinePolicy, i: usize) -> BTreeMap<String, ObsValue> {
    let mut obs = BTreeMap::new();
    for (key, spec) in policy.metadata().observation_spec {
        let n: usize = spec.shape.iter().product();
        let value = match key.as_str() {
            "prompt" => ObsValue::Str("put the red block in the bowl".into()),
            "observation/state" => {
                ObsValue::F32 { shape: spec.shape, data: (0..n).map(|k| 0.1 * ((i + k) as f32).sin()).collect() }
            }
            _ => ObsValue::U8 { shape: spec.shape, data: (0..n).map(|k| ((k * 7 + i * 31) % 256) as u8).collect() },
        };
        obs.insert(key, value);
    }
    obs
}

/// Model time per request of 16 queued requests answered one by one and as one batch (ms),
/// medians of `rounds`, alternating.
fn model_time(policy: &PipelinePolicy, rounds: usize) -> (f64, f64) {
    let obs: Vec<_> = (0..16).map(|i| observation(policy, i)).collect();
    let refs: Vec<_> = obs.iter().collect();
    let (mut single, mut batched) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let t = Instant::now();
        for o in &obs {
            policy.infer(o).expect("infer");
        }
        single.push(t.elapsed().as_secs_f64() * 1e3 / 16.0);
        let t = Instant::now();
        assert!(policy.infer_batch(&refs).iter().all(|r| r.is_ok()));
        batched.push(t.elapsed().as_secs_f64() * 1e3 / 16.0);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (median(&mut single), median(&mut batched))
}

fn main() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/tiny_models.toml");
    let reg = zima_runtime::core_registry().expect("registry");
    let policy = Arc::new(PipelinePolicy::from_config(&reg, std::path::Path::new(config)).expect("tiny policy"));
    let (one, batch) = model_time(&policy, 15);
    println!("policy model time, tiny Slow/Fast pipeline, {}", cpu_model());
    println!(
        "  16 queued requests: one by one {one:.2} ms/request, as one batch {batch:.2} ms/request: ratio {:.2}",
        one / batch
    );
    let Ok(py) = std::env::var("ZIMA_PYTHON") else {
        eprintln!("server_load: set ZIMA_PYTHON to a Python with openpi-client installed for the load runs");
        return;
    };
    let server = PolicyServer::start(policy.clone(), ServerConfig { port: 0, ..Default::default() }).expect("bind");
    let port = server.addr().port();
    println!("policy server load, tiny Slow/Fast pipeline, {}", cpu_model());
    let base = load(&py, port, &["--clients", "1", "--requests", "40"]);
    let many = load(&py, port, &["--clients", "100", "--requests", "5"]);
    let idle = load(&py, port, &["--clients", "100", "--requests", "5", "--idle", "50"]);
    // the same load on a server that answers each queued request alone (`max_batch = 1`)
    let single = {
        let limits = ServerLimits { max_batch: 1, ..ServerLimits::default() };
        let server =
            PolicyServer::start(policy.clone(), ServerConfig { port: 0, limits, ..Default::default() }).expect("bind");
        let r = load(&py, server.addr().port(), &["--clients", "100", "--requests", "5"]);
        server.stop();
        r
    };
    for (name, r) in [
        ("1 client (baseline)", &base),
        ("100 clients", &many),
        ("100 clients + 50 idle sockets", &idle),
        ("100 clients, max_batch = 1", &single),
    ] {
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
    println!(
        "  ratio req/s 100 clients batched / one by one (max_batch 16 / 1): {:.2}",
        many["req_per_s"].as_f64().unwrap_or(f64::NAN) / single["req_per_s"].as_f64().unwrap_or(f64::NAN)
    );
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
