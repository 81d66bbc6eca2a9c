//! `cargo bench -p zima-models --bench engine` — the engine's reference benchmark.
//!
//! Config (issue 3): width 384, 6 heads, 8 layers, MLP ratio 4, 512 video + 24 action tokens with
//! a block-causal mask (4 temporal blocks of 128 video tokens; actions in the last block), 16 text
//! tokens for cross-attention, batch 8, f32, 2 threads.
//!
//! Prints: forward time, train-step time (forward + backward + clip + AdamW), achieved GFLOP/s
//! (model FLOPs counted analytically: linears `2·N·Din·Dout`, attention `4·B·H·Dh·(allowed pairs)`,
//! backward = 2× forward), faer GEMM GFLOP/s measured in the same run, the CPU's FMA peak
//! (measured with an AVX-512/AVX2 FMA loop), peak RSS, and, when `torch` is importable, the
//! PyTorch twin (`parity/engine_block_twin.py bench`) on the same config with the ratios.
//! Times are the best of `ZIMA_BENCH_REPS` runs after a warm-up, for both engines. Ends with one
//! JSON line. Environment: `ZIMA_BENCH_REPS` (default 3), `ZIMA_TORCH_PYTHON`
//! (python with torch; default tries `/work/venv-torch/bin/python`, then `python3`),
//! `ZIMA_BENCH_NO_TORCH=1` to skip the twin, `ZIMA_BENCH_PROFILE=1` to print per-op forward /
//! backward times of two training steps instead.
//!
//! The FMA-peak probe uses AVX-512 intrinsics (Rust ≥ 1.89), so this bench target needs a newer
//! toolchain than the library's MSRV (1.85).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::incompatible_msrv, missing_docs)]

use std::time::Instant;

use zima_models::engine::blocks::{BlockInputs, DitStack, DitStackConfig};
use zima_models::engine::cpu::{gemm, MatView};
use zima_models::engine::optim::{clip_grad_norm, AdamW, AdamWConfig};
use zima_models::engine::{AttnMask, Cpu, Graph, ParamStore, Rng, Rope3d, Tensor};

const THREADS: usize = 2;
const B: usize = 8;
const TV: usize = 512;
const TA: usize = 24;
const TC: usize = 16;

/// Minor page faults of this process so far (Linux `/proc/self/stat`; 0 elsewhere): a step
/// that reuses its buffers faults no fresh pages in.
fn minor_faults() -> u64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // the fields after the parenthesised command name; minflt is the 10th field overall
    s.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(7)).and_then(|v| v.parse().ok()).unwrap_or(0)
}

fn peak_rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// FMA peak GFLOP/s on `threads` threads (register-resident independent FMA chains).
fn fma_peak(threads: usize) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        #[target_feature(enable = "avx512f")]
        unsafe fn avx512(iters: usize) -> f32 {
            let mut acc = [_mm512_set1_ps(0.0); 12];
            let a = _mm512_set1_ps(0.999_999);
            let b = _mm512_set1_ps(1e-7);
            for _ in 0..iters {
                for v in acc.iter_mut() {
                    *v = _mm512_fmadd_ps(*v, a, b);
                }
            }
            let mut s = 0.0;
            for v in acc {
                s += _mm512_reduce_add_ps(v);
            }
            s
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(iters: usize) -> f32 {
            let mut acc = [_mm256_set1_ps(0.0); 12];
            let a = _mm256_set1_ps(0.999_999);
            let b = _mm256_set1_ps(1e-7);
            for _ in 0..iters {
                for v in acc.iter_mut() {
                    *v = _mm256_fmadd_ps(*v, a, b);
                }
            }
            let mut out = [0.0f32; 8];
            let mut s = 0.0;
            for v in acc {
                // SAFETY: `out` has room for the 8 f32 lanes written.
                unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
                s += out.iter().sum::<f32>();
            }
            s
        }
        let (lanes, f): (usize, fn(usize) -> f32) = if is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked above).
            (16, |n| unsafe { avx512(n) })
        } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA (checked above).
            (8, |n| unsafe { avx2(n) })
        } else {
            return f64::NAN;
        };
        let iters = 20_000_000;
        let t0 = Instant::now();
        let s: f32 = std::thread::scope(|sc| {
            let hs: Vec<_> = (0..threads).map(|_| sc.spawn(move || f(iters))).collect();
            hs.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
        });
        let dt = t0.elapsed().as_secs_f64();
        std::hint::black_box(s);
        (threads * iters * 12 * lanes * 2) as f64 / dt / 1e9
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = threads;
        f64::NAN
    }
}

/// faer GEMM throughput on the shapes of the model's linears (N = B·T rows).
fn gemm_gflops(cpu: &Cpu) -> f64 {
    let n = B * (TV + TA);
    let shapes = [(n, 384, 384), (n, 1536, 384), (n, 384, 1536)];
    let mut rng = Rng::new(1);
    let mut flops = 0.0;
    let mut secs = 0.0;
    for (m, nn, k) in shapes {
        let a = Tensor::randn(&[m, k], 1.0, &mut rng).to_vec();
        let b = Tensor::randn(&[nn, k], 1.0, &mut rng).to_vec();
        let mut c = vec![0.0f32; m * nn];
        gemm(&mut c, m, nn, nn, MatView::new(&a, m, k), MatView::new(&b, nn, k).t(), false, 1.0, cpu.par()).unwrap();
        let reps = 5;
        let t0 = Instant::now();
        for _ in 0..reps {
            gemm(&mut c, m, nn, nn, MatView::new(&a, m, k), MatView::new(&b, nn, k).t(), false, 1.0, cpu.par())
                .unwrap();
        }
        secs += t0.elapsed().as_secs_f64();
        flops += (reps * 2 * m * nn * k) as f64;
    }
    flops / secs / 1e9
}

fn model_flops(cfg: &DitStackConfig, allowed_pairs: usize) -> f64 {
    let d = cfg.block.dim as f64;
    let f = cfg.block.ffn_dim as f64;
    let n = (B * (TV + TA)) as f64;
    let nc = (B * TC) as f64;
    let per_layer = 2.0 * n * d * d * 4.0 // self q,k,v,o
        + 2.0 * n * d * d * 2.0 // cross q,o
        + 2.0 * nc * d * d * 2.0 // cross k,v
        + 2.0 * n * d * f * 2.0 // ffn
        + 4.0 * (B as f64) * d * allowed_pairs as f64 // self-attn QK and PV (all heads)
        + 4.0 * n * d * TC as f64; // cross-attn
    let embed = 2.0 * n * (cfg.in_dim as f64 * d * 2.0 + cfg.freq_dim as f64 * d + d * d + 6.0 * d * d);
    per_layer * cfg.layers as f64 + embed
}

fn torch_twin() -> Option<(f64, f64)> {
    if std::env::var("ZIMA_BENCH_NO_TORCH").is_ok() {
        return None;
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/parity/engine_block_twin.py");
    let mut candidates = vec![];
    if let Ok(p) = std::env::var("ZIMA_TORCH_PYTHON") {
        candidates.push(p);
    }
    candidates.push("/work/venv-torch/bin/python".into());
    candidates.push("python3".into());
    for py in candidates {
        let ok = std::process::Command::new(&py)
            .args(["-c", "import torch"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        if !ok {
            continue;
        }
        let reps = std::env::var("ZIMA_BENCH_REPS").unwrap_or_else(|_| "3".into());
        let out = std::process::Command::new(&py)
            .args([script, "bench", "--threads", &THREADS.to_string(), "--reps", &reps])
            .output()
            .ok()?;
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text.lines().rev().find(|l| l.starts_with('{'))?;
        let v: serde_json::Value = serde_json::from_str(line).ok()?;
        return Some((v["torch_fwd_ms"].as_f64()?, v["torch_train_step_ms"].as_f64()?));
    }
    None
}

fn main() {
    let _ = rayon::ThreadPoolBuilder::new().num_threads(THREADS).build_global();
    let reps: usize = std::env::var("ZIMA_BENCH_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    let cpu = Cpu::new(THREADS);
    let cfg = DitStackConfig::bench();
    let mut store = ParamStore::new();
    let mut rng = Rng::new(0);
    let model = DitStack::init(&mut store, cfg, &mut rng).unwrap();
    let t = TV + TA;
    let mut pos = Rope3d::grid_positions(4, 8, 16);
    pos.extend((0..TA).map(|i| [3.0, 0.0, i as f32]));
    let rope = Rope3d::new(&pos, cfg.block.dim / cfg.block.heads, 10000.0).unwrap();
    let block: Vec<u32> = (0..t).map(|i| if i < TV { (i / 128) as u32 } else { 3 }).collect();
    let smask = AttnMask::block_causal(block.clone(), block).unwrap();
    let allowed = smask.to_dense(t, t).iter().filter(|a| **a).count();
    let cmask = AttnMask::None;
    let inp = BlockInputs { rope: &rope, self_mask: &smask, cross_mask: &cmask };
    let x = Tensor::randn(&[B, t, cfg.in_dim], 1.0, &mut rng);
    let ctx = Tensor::randn(&[B, TC, cfg.block.dim], 1.0, &mut rng);
    let target = Tensor::randn(&[B, t, cfg.in_dim], 1.0, &mut rng);
    let ts: Vec<f32> = (0..B * t).map(|_| rng.uniform_range(0.0, 1000.0)).collect();
    let mask = Tensor::ones(&[B, t, 1]);

    let forward = |store: &ParamStore| {
        let mut g = Graph::no_grad(&cpu);
        let xv = g.constant("x", x.clone()).unwrap();
        let cv = g.constant("context", ctx.clone()).unwrap();
        let y = model.forward(&mut g, store, xv, &ts, cv, &inp).unwrap();
        std::hint::black_box(g.value(y).unwrap().numel());
    };
    let mut opt = AdamW::new(AdamWConfig::default());
    let mut train = |store: &mut ParamStore| {
        store.zero_grad();
        let mut g = Graph::new(&cpu);
        let xv = g.constant("x", x.clone()).unwrap();
        let cv = g.constant("context", ctx.clone()).unwrap();
        let tv = g.constant("target", target.clone()).unwrap();
        let y = model.forward(&mut g, store, xv, &ts, cv, &inp).unwrap();
        let loss = g.masked_mse(y, tv, &mask).unwrap();
        g.backward(loss, store).unwrap();
        clip_grad_norm(store, 1.0).unwrap();
        opt.step(store, 1e-4).unwrap();
    };

    if std::env::var("ZIMA_BENCH_PROFILE").is_ok() {
        for _ in 0..2 {
            store.zero_grad();
            let mut g = Graph::new(&cpu);
            g.enable_profile();
            let xv = g.constant("x", x.clone()).unwrap();
            let cv = g.constant("context", ctx.clone()).unwrap();
            let tv = g.constant("target", target.clone()).unwrap();
            let t0 = Instant::now();
            let y = model.forward(&mut g, &store, xv, &ts, cv, &inp).unwrap();
            let loss = g.masked_mse(y, tv, &mask).unwrap();
            let t1 = Instant::now();
            let (_, prof) = g.backward_profiled(loss, Tensor::scalar(1.0), &mut store).unwrap();
            let t2 = Instant::now();
            println!("fwd {:.1} ms, bwd {:.1} ms", (t1 - t0).as_secs_f64() * 1e3, (t2 - t1).as_secs_f64() * 1e3);
            if let Some(p) = prof {
                println!("{}", p.table());
            }
        }
        let mut g = Graph::no_grad(&cpu);
        g.enable_profile();
        let t0 = Instant::now();
        let xv = g.constant("x", x.clone()).unwrap();
        let cv = g.constant("context", ctx.clone()).unwrap();
        let _y = model.forward(&mut g, &store, xv, &ts, cv, &inp).unwrap();
        println!("no-grad forward {:.1} ms", t0.elapsed().as_secs_f64() * 1e3);
        if let Some(p) = g.profile() {
            println!("{}", p.table());
        }
        // the second step of a fresh optimiser: the first also allocates its moments
        let mut opt = AdamW::new(AdamWConfig::default());
        opt.step(&mut store, 1e-4).unwrap();
        let t0 = Instant::now();
        clip_grad_norm(&mut store, 1.0).unwrap();
        let t1 = Instant::now();
        opt.step(&mut store, 1e-4).unwrap();
        println!("clip {:.1} ms + AdamW {:.1} ms", (t1 - t0).as_secs_f64() * 1e3, t1.elapsed().as_secs_f64() * 1e3);
        return;
    }
    // best of `reps` timed runs after one warm-up (robust to other processes on a shared box;
    // the torch twin reports its best run the same way)
    forward(&store);
    let mut fwd_ms = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        forward(&store);
        fwd_ms = fwd_ms.min(t0.elapsed().as_secs_f64() * 1e3);
    }
    train(&mut store);
    let (fresh0, _) = cpu.pool().stats();
    let faults0 = minor_faults();
    let mut train_ms = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        train(&mut store);
        train_ms = train_ms.min(t0.elapsed().as_secs_f64() * 1e3);
    }
    let (fresh1, reused1) = cpu.pool().stats();
    let faults = minor_faults() - faults0;
    // measured after the model so the AVX-512 probe cannot lower the clock during model timing
    let gemm = gemm_gflops(&cpu);
    let peak = fma_peak(THREADS);
    let flops = model_flops(&cfg, allowed);
    let fwd_gflops = flops / (fwd_ms * 1e-3) / 1e9;
    let train_gflops = 3.0 * flops / (train_ms * 1e-3) / 1e9;
    let rss = peak_rss_mb();
    println!("engine bench: B={B} T={t} (video {TV} + action {TA}, block-causal, {:.1}% pairs allowed) Tc={TC} D={} H={} L={} threads={THREADS}",
        100.0 * allowed as f64 / (t * t) as f64, cfg.block.dim, cfg.block.heads, cfg.layers);
    println!("  FMA peak           {peak:8.1} GFLOP/s");
    println!("  faer GEMM          {gemm:8.1} GFLOP/s ({:.0}% of peak)", 100.0 * gemm / peak);
    println!(
        "  forward            {fwd_ms:8.1} ms  {fwd_gflops:7.1} GFLOP/s ({:.0}% of GEMM)",
        100.0 * fwd_gflops / gemm
    );
    println!(
        "  train step         {train_ms:8.1} ms  {train_gflops:7.1} GFLOP/s ({:.0}% of GEMM)",
        100.0 * train_gflops / gemm
    );
    println!("  model GFLOP        fwd {:.1}, train {:.1}", flops / 1e9, 3.0 * flops / 1e9);
    println!(
        "  buffer pool        {} fresh allocations during {reps} steady train steps ({} reuses), {} minor page faults",
        fresh1 - fresh0,
        reused1,
        faults
    );
    println!("  peak RSS           {rss:8.1} MB");
    let torch = torch_twin();
    match torch {
        Some((tf, tt)) => {
            println!("  torch forward      {tf:8.1} ms  -> zima/torch = {:.2}", fwd_ms / tf);
            println!("  torch train step   {tt:8.1} ms  -> zima/torch = {:.2}", train_ms / tt);
        }
        None => println!("  torch              not importable (set ZIMA_TORCH_PYTHON)"),
    }
    let json = serde_json::json!({
        "train_step_ms": train_ms,
        "fwd_ms": fwd_ms,
        "torch_train_step_ms": torch.map(|t| t.1),
        "torch_fwd_ms": torch.map(|t| t.0),
        "gemm_gflops": gemm,
        "train_gflops": train_gflops,
        "fwd_gflops": fwd_gflops,
        "fma_peak_gflops": peak,
        "peak_rss_mb": rss,
    });
    println!("{json}");
}
