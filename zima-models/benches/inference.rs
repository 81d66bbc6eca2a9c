//! `cargo bench -p zima-models --bench inference` — Slow rollout and Fast chunk latency.
//!
//! Preset `small` (issue 4): Slow width 256, 4 heads, 8 layers, FFN 1024; Fast width 128,
//! 4 heads, 4 layers, FFN 512, 4 guidance layers; three 64×64 views, tokenizer stride 4×8×8,
//! 16 latent channels, patch 1×2×2 (48 video tokens per latent frame); K = 2 chunks (17 frames),
//! H = 24 actions (12 per Slow transition); text 8 tokens of width 256. 2 CPU threads, f32.
//!
//! A Slow rollout denoises one transition (96 video + 12 action tokens) from one observed latent
//! frame (48 tokens) with UniPC; a Fast chunk denoises 24 actions from the latest observation,
//! the state and the Slow cache of the rollout (144 guidance tokens per layer). Each figure is the
//! median of `ZIMA_BENCH_RUNS` (default 20; Fast at least 50) runs after a warm-up. The baseline
//! measured in the same run is one full-sequence model evaluation (the Slow/Fast pass without the
//! static-token cache); the ratio `per step / full pass` shows what the cache saves.
//!
//! With `--features gpu` it also times one Slow and one Fast pass on the wgpu adapter (lavapipe
//! in CI; for information). Ends with one JSON line.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::time::Instant;

use zima_core::array::Array;
use zima_core::model::{ActionHead, FastRequest, SlowRequest, WorldModel};
use zima_core::observation::{Timestamp, ViewMask};
use zima_core::slots::{Mask, Slot};
use zima_core::vectors::StateVec;
use zima_models::config::Config;
use zima_models::engine::{Cpu, Graph, Rng, Tensor};
use zima_models::models::slow::{geometry, layout_timesteps};
use zima_models::models::{FastActionHead, FastDit, SlowDit, SlowInputs, SlowWorldModel};
use zima_models::schedulers::UniPcScheduler;
use zima_models::sequence::Stream;

const THREADS: usize = 2;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..runs)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

fn randn(shape: Vec<usize>, seed: u64) -> Array {
    let n = shape.iter().product();
    let mut rng = Rng::new(seed);
    Array::new(shape, (0..n).map(|_| rng.normal() as f32).collect()).unwrap()
}

fn main() {
    let runs: usize = std::env::var("ZIMA_BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let cfg = Config::small();
    let geo = geometry(&cfg);
    let slow_dit = SlowDit::new(&cfg, 1).unwrap();
    let fast_dit = FastDit::from_slow(&slow_dit).unwrap();
    let slow = SlowWorldModel::new("slow-dit", slow_dit.clone(), THREADS);
    let fast = FastActionHead::new("fast-dit", fast_dit, THREADS);
    let text = randn(vec![8, cfg.slow.text_dim], 2);
    let ctx = randn(vec![geo.channels, 1, geo.height, geo.width], 3);
    let mut state = StateVec::zeros(Mask::from_slot(Slot::of_index(0).unwrap()));
    state.values[0] = 0.5;
    let sched = UniPcScheduler::new(5.0).unwrap();
    let slow_req = |steps| SlowRequest {
        context: &ctx,
        view_mask: ViewMask::ALL,
        state: Some(&state),
        text: &text,
        steps,
        seed: 7,
        observed_at: Timestamp(0),
    };
    let mut out = None;
    let slow_2 = time_ms(runs, || out = Some(slow.rollout(&slow_req(2), &sched).unwrap()));
    let slow_8 = time_ms(runs, || {
        slow.rollout(&slow_req(8), &sched).unwrap();
    });
    let guidance = out.unwrap().guidance;
    let fast_req = |steps| FastRequest {
        observation: &ctx,
        view_mask: ViewMask::ALL,
        state: &state,
        text: &text,
        guidance: Some(&guidance),
        prefix: &[],
        steps,
        seed: 9,
    };
    let fast_runs = runs.max(50);
    let fast_2 = time_ms(fast_runs, || {
        fast.predict(&fast_req(2), &sched).unwrap();
    });
    let fast_8 = time_ms(fast_runs, || {
        fast.predict(&fast_req(8), &sched).unwrap();
    });

    // baseline: one uncached full-sequence Slow evaluation
    let layout = slow_dit.rollout_layout(1, true, &[true; 3]).unwrap();
    let tv = layout.stream_len(Stream::Context) + layout.stream_len(Stream::Target);
    let na = layout.stream_len(Stream::Action);
    let ts = layout_timesteps(&layout, |s, _| if s == Stream::Context || s == Stream::State { 0.0 } else { 0.5 });
    let cpu = Cpu::new(THREADS);
    let inputs = SlowInputs {
        layout: &layout,
        video: Tensor::from_vec(randn(vec![tv * geo.token_dim()], 4).into_data(), &[1, tv, geo.token_dim()]).unwrap(),
        state: Some(Tensor::zeros(&[1, 1, 200])),
        action: Some(Tensor::zeros(&[1, na, 200])),
        timesteps: &ts,
        text: Tensor::from_vec(text.data().to_vec(), &[1, 8, cfg.slow.text_dim]).unwrap(),
    };
    let slow_pass = time_ms(runs, || {
        let mut g = Graph::no_grad(&cpu);
        slow_dit.forward(&mut g, &inputs, cfg.guidance_layers).unwrap();
    });
    let fast_pass = {
        let layout = fast.dit().layout(cfg.action.horizon, &[true; 3]).unwrap();
        let ts = layout_timesteps(&layout, |s, _| if s == Stream::Action { 0.5 } else { 0.0 });
        let fg = zima_models::models::FastGuidance::from_guidance(&guidance, 0).unwrap();
        let fi = zima_models::models::FastInputs {
            layout: &layout,
            obs: Tensor::zeros(&[1, geo.tokens_per_frame(), geo.token_dim()]),
            state: Tensor::zeros(&[1, 1, 200]),
            action: Tensor::zeros(&[1, cfg.action.horizon, 200]),
            timesteps: &ts,
            text: inputs.text.clone(),
        };
        time_ms(fast_runs, || {
            let mut g = Graph::no_grad(&cpu);
            fast.dit().forward(&mut g, &fi, Some(&fg)).unwrap();
        })
    };
    println!("preset small, {THREADS} threads, median of {runs} (Fast: {fast_runs}) runs");
    println!(
        "slow rollout: 2 steps {slow_2:.1} ms, 8 steps {slow_8:.1} ms (target 2-step ≤ 500 ms: {:.2}× of target); one full Slow pass {slow_pass:.1} ms (per-step/pass {:.2})",
        slow_2 / 500.0,
        slow_8 / 8.0 / slow_pass
    );
    println!(
        "fast chunk:   2 steps {fast_2:.2} ms, 8 steps {fast_8:.2} ms (target 2-step ≤ 10 ms: {:.2}× of target); one full Fast pass {fast_pass:.2} ms (per-step/pass {:.2})",
        fast_2 / 10.0,
        fast_8 / 8.0 / fast_pass
    );
    #[cfg_attr(not(feature = "gpu"), allow(unused_mut))]
    let mut json = serde_json::json!({
        "preset": "small",
        "threads": THREADS,
        "slow_2step_ms": slow_2,
        "slow_8step_ms": slow_8,
        "fast_2step_ms": fast_2,
        "fast_8step_ms": fast_8,
        "slow_pass_ms": slow_pass,
        "fast_pass_ms": fast_pass,
    });
    #[cfg(feature = "gpu")]
    gpu_section(&mut json, &slow_dit, fast.dit(), &inputs, &guidance, runs);
    println!("{json}");
}

#[cfg(feature = "gpu")]
fn gpu_section(
    json: &mut serde_json::Value,
    slow: &SlowDit,
    fast: &FastDit,
    inputs: &SlowInputs<'_>,
    guidance: &zima_core::model::Guidance,
    runs: usize,
) {
    use zima_models::engine::gpu::{GpuDevice, GpuGraph, GpuWeights};
    use zima_models::models::{FastGuidance, FastInputs};
    let dev = match GpuDevice::new() {
        Ok(d) => d,
        Err(e) => {
            println!("wgpu: no adapter ({e})");
            return;
        }
    };
    let sw = GpuWeights::upload(&dev, slow.store()).unwrap();
    let slow_ms = time_ms(runs.min(5), || {
        let mut g = GpuGraph::new(&dev, &sw);
        let p = slow.forward(&mut g, inputs, slow.config().guidance_layers).unwrap();
        g.value(p.video.unwrap()).unwrap();
    });
    let cfg = fast.config();
    let layout = fast.layout(cfg.action.horizon, &[true; 3]).unwrap();
    let geo = fast.geometry();
    let to = geo.tokens_per_frame();
    let ts = layout_timesteps(&layout, |s, _| if s == Stream::Action { 0.5 } else { 0.0 });
    let fi = FastInputs {
        layout: &layout,
        obs: Tensor::zeros(&[1, to, geo.token_dim()]),
        state: Tensor::zeros(&[1, 1, 200]),
        action: Tensor::zeros(&[1, cfg.action.horizon, 200]),
        timesteps: &ts,
        text: inputs.text.clone(),
    };
    let fg = FastGuidance::from_guidance(guidance, 0).unwrap();
    let fw = GpuWeights::upload(&dev, fast.store()).unwrap();
    let fast_ms = time_ms(runs.min(10), || {
        let mut g = GpuGraph::new(&dev, &fw);
        let v = fast.forward(&mut g, &fi, Some(&fg)).unwrap();
        g.value(v).unwrap();
    });
    println!(
        "wgpu ({}): one full Slow pass {slow_ms:.1} ms, one full Fast pass {fast_ms:.1} ms (for information)",
        dev.info()
    );
    json["wgpu_adapter"] = serde_json::json!(dev.info());
    json["wgpu_slow_pass_ms"] = serde_json::json!(slow_ms);
    json["wgpu_fast_pass_ms"] = serde_json::json!(fast_ms);
}
