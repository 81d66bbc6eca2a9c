//! The linear layers' GEMMs of the engine bench (4288 rows = batch 8 × 536 tokens; the block's
//! q/k/v/o, FFN in and out widths), best of 5, 2 threads, in GFLOP/s: forward `X·Wᵀ`, `dX = G·W`,
//! `dW = Gᵀ·X` (split-K as the engine runs it, faer parallel, and the transposed product),
//! the forward again after a cache flush, and `Graph::linear` with its bias. The ceiling the
//! engine's linears can reach on this machine.
//! `cargo run --release -p zima-models --example gemm_probe`
#![allow(clippy::unwrap_used, missing_docs)]
use faer::Par;
use std::time::Instant;
use zima_models::engine::cpu::{gemm, gemm_tn_splitk, MatView};
use zima_models::engine::{Cpu, Graph, Rng, Tensor};

fn best<F: FnMut()>(mut f: F) -> f64 {
    let mut b = f64::MAX;
    for _ in 0..5 {
        let t = Instant::now();
        f();
        b = b.min(t.elapsed().as_secs_f64());
    }
    b
}

fn main() {
    let _ = rayon::ThreadPoolBuilder::new().num_threads(2).build_global();
    let cpu = Cpu::new(2);
    let mut rng = Rng::new(0);
    let n = 4288;
    let par = Par::rayon(2);
    for (din, dout) in [(384, 1152), (384, 384), (384, 1536), (1536, 384)] {
        let x = Tensor::randn(&[n, din], 1.0, &mut rng).to_vec();
        let w = Tensor::randn(&[dout, din], 1.0, &mut rng).to_vec();
        let g = Tensor::randn(&[n, dout], 1.0, &mut rng).to_vec();
        let fl = 2.0 * (n * din * dout) as f64 / 1e9;
        let mut y = vec![0f32; n * dout];
        let tf = best(|| {
            gemm(&mut y, n, dout, dout, MatView::new(&x, n, din), MatView::new(&w, dout, din).t(), false, 1.0, par)
                .unwrap()
        });
        let mut dx = vec![0f32; n * din];
        let tdx = best(|| {
            gemm(&mut dx, n, din, din, MatView::new(&g, n, dout), MatView::new(&w, dout, din), false, 1.0, par).unwrap()
        });
        let mut dw = vec![0f32; dout * din];
        let tdw = best(|| gemm_tn_splitk(&mut dw, &g, &x, dout, din, n, false, &cpu).unwrap());
        let tdw2 = best(|| {
            gemm(&mut dw, dout, din, din, MatView::new(&g, n, dout).t(), MatView::new(&x, n, din), false, 1.0, par)
                .unwrap()
        });
        let mut dwt = vec![0f32; dout * din];
        let tdwt = best(|| {
            gemm(&mut dwt, din, dout, dout, MatView::new(&x, n, din).t(), MatView::new(&g, n, dout), false, 1.0, par)
                .unwrap()
        });
        let (xt, wt, bt) = (
            Tensor::from_vec(x.clone(), &[8, n / 8, din]).unwrap(),
            Tensor::from_vec(w.clone(), &[dout, din]).unwrap(),
            Tensor::zeros(&[dout]),
        );
        let tlin = best(|| {
            let mut gr = Graph::no_grad(&cpu);
            let (a, b, c) = (
                gr.constant("x", xt.clone()).unwrap(),
                gr.constant("w", wt.clone()).unwrap(),
                gr.constant("b", bt.clone()).unwrap(),
            );
            let y = gr.linear(a, b, Some(c)).unwrap();
            std::hint::black_box(gr.value(y).unwrap().numel());
        });
        // the same forward GEMM with the caches flushed first (a 64 MB sweep between calls)
        let mut junk = vec![1f32; 16 << 20];
        let mut tcold = f64::MAX;
        for _ in 0..5 {
            for v in junk.iter_mut() {
                *v += 1.0;
            }
            std::hint::black_box(&junk);
            let t = Instant::now();
            gemm(&mut y, n, dout, dout, MatView::new(&x, n, din), MatView::new(&w, dout, din).t(), false, 1.0, par)
                .unwrap();
            tcold = tcold.min(t.elapsed().as_secs_f64());
        }
        println!("  fwd after a cache flush {:6.1} GFLOP/s", fl / tcold);
        println!("  Graph::linear with bias {:6.1} GFLOP/s", fl / tlin);
        println!(
            "{din:>4}->{dout:<4} fwd {:6.1}  dx {:6.1}  dw splitk {:6.1}  dw par {:6.1}  dwT par {:6.1} GFLOP/s",
            fl / tf,
            fl / tdx,
            fl / tdw,
            fl / tdw2,
            fl / tdwt
        );
    }
}
