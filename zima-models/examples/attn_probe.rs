//! The fused attention's forward at the engine bench's self-attention shape (B 8, T 536 =
//! 512 video + 24 action tokens, block-causal in 4 blocks, 6 heads of 64, 2 threads): best of
//! 10 calls. `cargo run --release -p zima-models --example attn_probe`
#![allow(clippy::unwrap_used, missing_docs)]
use std::time::Instant;

use zima_models::engine::{AttnMask, Cpu, Graph, Rng, Tensor};

fn main() {
    let _ = rayon::ThreadPoolBuilder::new().num_threads(2).build_global();
    let cpu = Cpu::new(2);
    let mut rng = Rng::new(0);
    let (b, t, w, h) = (8, 536, 384, 6);
    let q = Tensor::randn(&[b, t, w], 1.0, &mut rng);
    let k = Tensor::randn(&[b, t, w], 1.0, &mut rng);
    let v = Tensor::randn(&[b, t, w], 1.0, &mut rng);
    let block: Vec<u32> = (0..t).map(|i| if i < 512 { (i / 128) as u32 } else { 3 }).collect();
    let mask = AttnMask::block_causal(block.clone(), block).unwrap();
    let mut best = f64::MAX;
    for _ in 0..10 {
        let mut g = Graph::no_grad(&cpu);
        let qv = g.constant("q", q.clone()).unwrap();
        let kv = g.constant("k", k.clone()).unwrap();
        let vv = g.constant("v", v.clone()).unwrap();
        let t0 = Instant::now();
        let a = g.attention(qv, kv, vv, h, &mask, None).unwrap();
        best = best.min(t0.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(g.value(a).unwrap().numel());
    }
    println!("attention forward, best of 10: {best:.2} ms");
    // the cross-attention of the same blocks: every query against 16 text tokens, no mask
    let kc = Tensor::randn(&[b, 16, w], 1.0, &mut rng);
    let vc = Tensor::randn(&[b, 16, w], 1.0, &mut rng);
    let mut best = f64::MAX;
    let reps = std::env::var("PROBE_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    for _ in 0..reps {
        let mut g = Graph::no_grad(&cpu);
        let qv = g.constant("q", q.clone()).unwrap();
        let kv = g.constant("k", kc.clone()).unwrap();
        let vv = g.constant("v", vc.clone()).unwrap();
        let t0 = Instant::now();
        let a = g.attention(qv, kv, vv, h, &AttnMask::None, None).unwrap();
        best = best.min(t0.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(g.value(a).unwrap().numel());
    }
    println!("cross-attention forward (16 keys), best of 10: {best:.2} ms");
}
