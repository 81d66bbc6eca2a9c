//! `cargo bench -p zima-models --bench gemm_layouts` — faer GEMM throughput for the three GEMMs of
//! a linear layer (forward `X·Wᵀ`, input gradient `G·W`, weight gradient `Gᵀ·X`) at the
//! reference sizes, to see which layouts need care.
#![allow(clippy::unwrap_used, missing_docs)]

use std::time::Instant;

use zima_models::engine::cpu::{gemm, MatView};
use zima_models::engine::{Cpu, Rng, Tensor};

fn main() {
    let _ = rayon::ThreadPoolBuilder::new().num_threads(2).build_global();
    let cpu = Cpu::new(2);
    let mut rng = Rng::new(0);
    let n = 4288;
    for (din, dout) in [(384, 384), (384, 1536), (1536, 384)] {
        let x = Tensor::randn(&[n, din], 1.0, &mut rng).to_vec();
        let w = Tensor::randn(&[dout, din], 1.0, &mut rng).to_vec();
        let g = Tensor::randn(&[n, dout], 1.0, &mut rng).to_vec();
        let flops = 2.0 * (n * din * dout) as f64;
        let time = |f: &mut dyn FnMut()| {
            f();
            let t0 = Instant::now();
            for _ in 0..5 {
                f();
            }
            flops * 5.0 / t0.elapsed().as_secs_f64() / 1e9
        };
        let mut y = vec![0.0; n * dout];
        let fwd = time(&mut || {
            gemm(
                &mut y,
                n,
                dout,
                dout,
                MatView::new(&x, n, din),
                MatView::new(&w, dout, din).t(),
                false,
                1.0,
                cpu.par(),
            )
            .unwrap()
        });
        let mut dx = vec![0.0; n * din];
        let bx = time(&mut || {
            gemm(&mut dx, n, din, din, MatView::new(&g, n, dout), MatView::new(&w, dout, din), false, 1.0, cpu.par())
                .unwrap()
        });
        let mut dw = vec![0.0; dout * din];
        let bw = time(&mut || {
            gemm(
                &mut dw,
                dout,
                din,
                din,
                MatView::new(&g, n, dout).t(),
                MatView::new(&x, n, din),
                false,
                1.0,
                cpu.par(),
            )
            .unwrap()
        });
        // weight gradient computed transposed: dWᵀ = Xᵀ·G  ([din, dout])
        let mut dwt = vec![0.0; dout * din];
        let bwt = time(&mut || {
            gemm(
                &mut dwt,
                din,
                dout,
                dout,
                MatView::new(&x, n, din).t(),
                MatView::new(&g, n, dout),
                false,
                1.0,
                cpu.par(),
            )
            .unwrap()
        });
        let sk =
            time(&mut || zima_models::engine::cpu::gemm_tn_splitk(&mut dw, &g, &x, dout, din, n, false, &cpu).unwrap());
        let mut gt = vec![0.0; n * dout];
        let tr = time(&mut || {
            // transpose G into [dout, n] blocks, then a plain row-major GEMM
            for r0 in (0..n).step_by(64) {
                for c in 0..dout {
                    for r in r0..(r0 + 64).min(n) {
                        gt[c * n + r] = g[r * dout + c];
                    }
                }
            }
            gemm(&mut dw, dout, din, din, MatView::new(&gt, dout, n), MatView::new(&x, n, din), false, 1.0, cpu.par())
                .unwrap()
        });
        println!("  transpose+GEMM {tr:6.1}");
        println!("din {din:5} dout {dout:5}: X·Wᵀ {fwd:6.1}  G·W {bx:6.1}  Gᵀ·X {bw:6.1}  Xᵀ·G {bwt:6.1}  Gᵀ·X split-K {sk:6.1} GFLOP/s");
    }
    // fused attention forward at the reference size (block-causal)
    let (b, t, h, dh) = (8, 536, 6, 64);
    let block: Vec<u32> = (0..t).map(|i| if i < 512 { (i / 128) as u32 } else { 3 }).collect();
    let mask = zima_models::engine::AttnMask::block_causal(block.clone(), block).unwrap();
    let allowed = mask.to_dense(t, t).iter().filter(|a| **a).count();
    let q = Tensor::randn(&[b, t, h * dh], 1.0, &mut rng).to_vec();
    let k = Tensor::randn(&[b, t, h * dh], 1.0, &mut rng).to_vec();
    let v = Tensor::randn(&[b, t, h * dh], 1.0, &mut rng).to_vec();
    let run =
        || zima_models::engine::ops::attention::attention_forward(&q, &k, &v, b, t, t, h, dh, 0.125, &mask).unwrap();
    run();
    let t0 = Instant::now();
    for _ in 0..5 {
        std::hint::black_box(run());
    }
    let dt = t0.elapsed().as_secs_f64() / 5.0;
    let fl = 4.0 * (b * h * dh * allowed) as f64;
    println!(
        "attention fwd (B={b} T={t} H={h} Dh={dh}, block-causal): {:.1} ms, {:.1} GFLOP/s",
        dt * 1e3,
        fl / dt / 1e9
    );
}
