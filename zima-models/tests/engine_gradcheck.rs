//! Finite-difference gradient checks for every differentiable op of the engine.
//!
//! Method: for inputs `x_i` and an op `y = f(x)`, the scalar `L = Σ y ∘ R` (fixed random `R`) is
//! differentiated by the tape and by central differences (`h = 1e-2`, f32 forward, loss summed
//! in f64). Tolerance (stated): per element `|a − n| ≤ 3e-3 + 3e-2·max(|a|, |n|)` and for the
//! whole gradient `‖a − n‖ / max(‖a‖, ‖n‖, 1e-3) ≤ 1e-2`. Large inputs are checked on 48 random
//! elements.
#![allow(clippy::unwrap_used)]

use zima_models::engine::{AttnMask, Cpu, Graph, ParamStore, Result, Rng, Rope3d, Tensor, Var};

fn loss_of(cpu: &Cpu, inputs: &[Tensor], r: &Tensor, f: &dyn Fn(&mut Graph, &[Var]) -> Result<Var>) -> f64 {
    let mut g = Graph::no_grad(cpu);
    let vars: Vec<Var> =
        inputs.iter().enumerate().map(|(i, t)| g.constant(&format!("in{i}"), t.clone()).unwrap()).collect();
    let y = f(&mut g, &vars).unwrap();
    let yv = g.value(y).unwrap().to_vec();
    yv.iter().zip(r.to_vec()).map(|(a, b)| *a as f64 * b as f64).sum()
}

/// Check gradients of all inputs whose index is in `check` (others are constants).
fn gradcheck_sel(name: &str, inputs: Vec<Tensor>, check: &[usize], f: &dyn Fn(&mut Graph, &[Var]) -> Result<Var>) {
    let cpu = Cpu::new(1);
    let mut rng = Rng::new(99);
    // analytic
    let mut g = Graph::new(&cpu);
    let vars: Vec<Var> = inputs
        .iter()
        .enumerate()
        .map(|(i, t)| {
            if check.contains(&i) {
                g.leaf(&format!("in{i}"), t.clone()).unwrap()
            } else {
                g.constant(&format!("in{i}"), t.clone()).unwrap()
            }
        })
        .collect();
    let y = f(&mut g, &vars).unwrap();
    let yshape = g.value(y).unwrap().shape().to_vec();
    let r = Tensor::randn(&yshape, 1.0, &mut rng);
    let rv = g.constant("R", r.clone()).unwrap();
    let prod = g.mul(y, rv).unwrap();
    let loss = g.sum_all(prod).unwrap();
    let mut store = ParamStore::new();
    let grads = g.backward(loss, &mut store).unwrap();
    let h = 1e-2f32;
    for &i in check {
        let a = grads.get(vars[i]).map(|t| t.to_vec()).unwrap_or_else(|| vec![0.0; inputs[i].numel()]);
        let n = inputs[i].numel();
        let idx: Vec<usize> =
            if n <= 48 { (0..n).collect() } else { (0..48).map(|_| rng.below(n as u64) as usize).collect() };
        let (mut num2, mut diff2, mut an2) = (0.0f64, 0.0f64, 0.0f64);
        for &j in &idx {
            let mut plus = inputs.clone();
            let mut minus = inputs.clone();
            plus[i].data_mut()[j] += h;
            minus[i].data_mut()[j] -= h;
            let nd = (loss_of(&cpu, &plus, &r, f) - loss_of(&cpu, &minus, &r, f)) / (2.0 * h as f64);
            let ad = a[j] as f64;
            let tol = 3e-3 + 3e-2 * ad.abs().max(nd.abs());
            assert!((ad - nd).abs() <= tol, "{name}: input {i} element {j}: analytic {ad} vs numeric {nd}");
            num2 += nd * nd;
            an2 += ad * ad;
            diff2 += (ad - nd) * (ad - nd);
        }
        let rel = diff2.sqrt() / num2.sqrt().max(an2.sqrt()).max(1e-3);
        assert!(rel <= 1e-2, "{name}: input {i}: relative gradient error {rel}");
    }
}

fn gradcheck(name: &str, inputs: Vec<Tensor>, f: &dyn Fn(&mut Graph, &[Var]) -> Result<Var>) {
    let all: Vec<usize> = (0..inputs.len()).collect();
    gradcheck_sel(name, inputs, &all, f)
}

fn rn(shape: &[usize], seed: u64) -> Tensor {
    Tensor::randn(shape, 1.0, &mut Rng::new(seed))
}

#[test]
fn elementwise_and_broadcast() {
    gradcheck("add", vec![rn(&[2, 3, 4], 1), rn(&[3, 1], 2)], &|g, v| g.add(v[0], v[1]));
    gradcheck("sub", vec![rn(&[2, 3, 4], 1), rn(&[4], 2)], &|g, v| g.sub(v[0], v[1]));
    gradcheck("mul", vec![rn(&[2, 3, 4], 3), rn(&[2, 1, 4], 4)], &|g, v| g.mul(v[0], v[1]));
    let mut den = Tensor::rand_uniform(&[3, 4], 0.5, 2.0, &mut Rng::new(5));
    den.data_mut()[0] = -1.3;
    gradcheck("div", vec![rn(&[2, 3, 4], 6), den], &|g, v| g.div(v[0], v[1]));
    gradcheck("affine_scalar", vec![rn(&[5], 7)], &|g, v| g.affine_scalar(v[0], -1.5, 0.3));
    gradcheck("gelu_tanh", vec![Tensor::randn(&[40], 2.0, &mut Rng::new(8))], &|g, v| g.gelu_tanh(v[0]));
    gradcheck("silu", vec![Tensor::randn(&[40], 2.0, &mut Rng::new(9))], &|g, v| g.silu(v[0]));
}

#[test]
fn reductions_and_softmax() {
    gradcheck("sum axis", vec![rn(&[2, 3, 4], 10)], &|g, v| g.sum(v[0], 1, false));
    gradcheck("mean axis keepdim", vec![rn(&[2, 3, 4], 11)], &|g, v| g.mean(v[0], -1, true));
    gradcheck("sum_all", vec![rn(&[3, 4], 12)], &|g, v| g.sum_all(v[0]));
    gradcheck("mean_all", vec![rn(&[3, 4], 13)], &|g, v| g.mean_all(v[0]));
    gradcheck("softmax", vec![Tensor::randn(&[3, 7], 2.0, &mut Rng::new(14))], &|g, v| g.softmax(v[0]));
}

#[test]
fn shape_ops() {
    gradcheck("reshape", vec![rn(&[2, 6], 20)], &|g, v| g.reshape(v[0], &[3, 4]));
    gradcheck("permute", vec![rn(&[2, 3, 4], 21)], &|g, v| g.permute(v[0], &[2, 0, 1]));
    gradcheck("narrow", vec![rn(&[2, 5, 3], 22)], &|g, v| g.narrow(v[0], 1, 1, 3));
    gradcheck("concat", vec![rn(&[2, 2, 3], 23), rn(&[2, 1, 3], 24)], &|g, v| g.concat(&[v[0], v[1]], 1));
    gradcheck("broadcast_to", vec![rn(&[3, 1], 25)], &|g, v| g.broadcast_to(v[0], &[2, 3, 4]));
}

#[test]
fn matmul_all_transposes_and_linear() {
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let a = if ta { rn(&[2, 5, 3], 30) } else { rn(&[2, 3, 5], 30) };
        let b = if tb { rn(&[2, 4, 5], 31) } else { rn(&[2, 5, 4], 31) };
        gradcheck(&format!("bmm ta={ta} tb={tb}"), vec![a, b], &move |g, v| g.matmul(v[0], v[1], ta, tb));
    }
    gradcheck("matmul shared rhs", vec![rn(&[3, 2, 5], 32), rn(&[5, 4], 33)], &|g, v| {
        g.matmul(v[0], v[1], false, false)
    });
    gradcheck("matmul 2d", vec![rn(&[3, 5], 34), rn(&[5, 2], 35)], &|g, v| g.matmul(v[0], v[1], false, false));
    gradcheck("linear+bias", vec![rn(&[2, 3, 5], 36), rn(&[4, 5], 37), rn(&[4], 38)], &|g, v| {
        g.linear(v[0], v[1], Some(v[2]))
    });
    gradcheck("linear", vec![rn(&[7, 5], 39), rn(&[4, 5], 40)], &|g, v| g.linear(v[0], v[1], None));
}

#[test]
fn norms() {
    gradcheck("layer_norm affine", vec![rn(&[2, 3, 8], 50), rn(&[8], 51), rn(&[8], 52)], &|g, v| {
        g.layer_norm(v[0], Some(v[1]), Some(v[2]), 1e-6)
    });
    gradcheck("layer_norm plain", vec![rn(&[4, 8], 53)], &|g, v| g.layer_norm(v[0], None, None, 1e-6));
    gradcheck("rms_norm affine", vec![rn(&[2, 3, 8], 54), rn(&[8], 55)], &|g, v| g.rms_norm(v[0], Some(v[1]), 1e-6));
    gradcheck("rms_norm plain", vec![rn(&[4, 8], 56)], &|g, v| g.rms_norm(v[0], None, 1e-6));
}

#[test]
fn modulation_embedding_mse() {
    gradcheck("modulate per-token", vec![rn(&[2, 3, 4], 60), rn(&[2, 3, 4], 61), rn(&[2, 3, 4], 62)], &|g, v| {
        g.modulate(v[0], v[1], v[2])
    });
    gradcheck("modulate per-sample", vec![rn(&[2, 3, 4], 63), rn(&[2, 1, 4], 64), rn(&[2, 1, 4], 65)], &|g, v| {
        g.modulate(v[0], v[1], v[2])
    });
    gradcheck("gated_add per-token", vec![rn(&[2, 3, 4], 66), rn(&[2, 3, 4], 67), rn(&[2, 3, 4], 68)], &|g, v| {
        g.gated_add(v[0], v[1], v[2])
    });
    gradcheck("gated_add per-sample", vec![rn(&[2, 3, 4], 69), rn(&[2, 1, 4], 70), rn(&[2, 3, 4], 71)], &|g, v| {
        g.gated_add(v[0], v[1], v[2])
    });
    gradcheck("adaln_chunk", vec![rn(&[2, 3, 6, 4], 75), rn(&[1, 6, 4], 76)], &|g, v| g.adaln_chunk(v[0], v[1], 4));
    gradcheck("adaln_chunk per-sample", vec![rn(&[2, 1, 6, 4], 77), rn(&[1, 6, 4], 78)], &|g, v| {
        g.adaln_chunk(v[0], v[1], 0)
    });
    for (label, te) in [("per-token", 3), ("per-sample", 1)] {
        gradcheck(
            &format!("adaln_modulate {label}"),
            vec![rn(&[2, 3, 4], 90), rn(&[2, te, 6, 4], 91), rn(&[1, 6, 4], 92)],
            &|g, v| g.adaln_modulate(v[0], v[1], v[2], 3, 1e-6),
        );
        gradcheck(
            &format!("adaln_gated_add {label}"),
            vec![rn(&[2, 3, 4], 93), rn(&[2, te, 6, 4], 94), rn(&[1, 6, 4], 95), rn(&[2, 3, 4], 96)],
            &|g, v| g.adaln_gated_add(v[0], v[1], v[2], 5, v[3]),
        );
    }
    gradcheck("embedding", vec![rn(&[5, 3], 72)], &|g, v| g.embedding(v[0], &[4, 0, 4, 2], &[2, 2]));
    let mut mask = Tensor::ones(&[2, 3, 1]);
    mask.data_mut()[1] = 0.0;
    gradcheck("masked_mse", vec![rn(&[2, 3, 4], 73), rn(&[2, 3, 4], 74)], &move |g, v| {
        let l = g.masked_mse(v[0], v[1], &mask)?;
        g.reshape(l, &[1])
    });
}

#[test]
fn rope_3axis() {
    let pos = Rope3d::grid_positions(2, 2, 3);
    let rope = Rope3d::new(&pos, 12, 10000.0).unwrap();
    gradcheck("rope", vec![rn(&[2, 12, 24], 80)], &move |g, v| g.rope(v[0], 2, &rope));
}

fn attn_inputs(b: usize, tq: usize, tk: usize, w: usize, seed: u64) -> Vec<Tensor> {
    vec![rn(&[b, tq, w], seed), rn(&[b, tk, w], seed + 1), rn(&[b, tk, w], seed + 2)]
}

#[test]
fn attention_unmasked_and_dense() {
    gradcheck("attention none", attn_inputs(2, 5, 5, 8, 90), &|g, v| {
        g.attention(v[0], v[1], v[2], 2, &AttnMask::None, None)
    });
    // few keys (a cross-attention's text): 300 queries in one query tile, forward and backward
    gradcheck("attention few keys", attn_inputs(1, 300, 3, 4, 95), &|g, v| {
        g.attention(v[0], v[1], v[2], 2, &AttnMask::None, None)
    });
    let mut rng = Rng::new(3);
    let mut allowed: Vec<bool> = (0..6 * 9).map(|_| rng.uniform() < 0.6).collect();
    // one fully masked query row: output 0, no gradient
    for j in 0..9 {
        allowed[2 * 9 + j] = false;
    }
    let mask = AttnMask::dense(allowed, 6, 9).unwrap();
    gradcheck("attention dense cross", attn_inputs(2, 6, 9, 8, 93), &move |g, v| {
        g.attention(v[0], v[1], v[2], 2, &mask, Some(0.5))
    });
}

#[test]
fn attention_block_causal_multi_tile() {
    // 70 video + 6 action tokens (> one 64-wide tile, partial tiles on both axes).
    let t = 76;
    let q_block: Vec<u32> = (0..t).map(|i| if i < 70 { (i / 20) as u32 } else { 3 }).collect();
    let mask = AttnMask::block_causal(q_block.clone(), q_block).unwrap();
    gradcheck("attention block-causal", attn_inputs(1, t, t, 8, 100), &move |g, v| {
        g.attention(v[0], v[1], v[2], 2, &mask, None)
    });
}

#[test]
fn attention_cross_source_kv() {
    // Queries of one model attend to a cached K/V of another (Tk != Tq), with group mask.
    let (tq, tk) = (7, 11);
    let qg: Vec<u32> = (0..tq).map(|i| (i % 2) as u32).collect();
    let kg: Vec<u32> = (0..tk).map(|j| (j % 3 == 0) as u32).collect();
    let mask = AttnMask::groups(qg, kg, 2, vec![true, false, true, true]).unwrap();
    let m2 = mask.clone();
    gradcheck("attention cross-source", attn_inputs(2, tq, tk, 12, 110), &move |g, v| {
        g.attention(v[0], v[1], v[2], 3, &mask, None)
    });
    // K/V frozen (constants): only q gets a gradient, and it is still correct.
    gradcheck_sel("attention frozen kv", attn_inputs(2, tq, tk, 12, 120), &[0], &move |g, v| {
        g.attention(v[0], v[1], v[2], 3, &m2, None)
    });
}

#[test]
fn attention_matches_naive_softmax() {
    // Fused streaming attention equals softmax(QKᵀ/√d + mask)·V computed with plain ops:
    // keys in one tile (≤ 1024: the forward scores them at once), and 1100 keys in nine tiles
    // of 128 with blocks straddling tile edges (the running-max rescaling across tiles).
    let causal = |t: usize, block: usize| {
        let q_block: Vec<u32> = (0..t).map(|i| (i / block) as u32).collect();
        AttnMask::block_causal(q_block.clone(), q_block).unwrap()
    };
    naive_attention_case(70, causal(70, 30));
    naive_attention_case(1100, causal(1100, 275));
    // groups whose allowed keys are not one span (group 1 skips its own keys; group 3 sees none)
    let ids: Vec<u32> = (0..70).map(|i| [0, 1, 2, 1, 3][i % 5]).collect();
    #[rustfmt::skip]
    let table = vec![
        true, false, false, false,
        true, false, true, false,
        true, true, true, false,
        false, false, false, false,
    ];
    naive_attention_case(70, AttnMask::groups(ids.clone(), ids, 4, table).unwrap());
    // a cross-attention's few keys, no mask: 600 queries go in runs longer than one query
    // tile (the span path sizes runs by the key count), and 600 queries over 700 keys
    naive_attention_qk(600, 16, AttnMask::None);
    naive_attention_qk(600, 700, AttnMask::None);
}

fn naive_attention_case(t: usize, mask: AttnMask) {
    naive_attention_qk(t, t, mask);
}

/// The fused attention of `tq` queries over `tk` keys against the f64 reference.
fn naive_attention_qk(tq: usize, tk: usize, mask: AttnMask) {
    let (b, w, h) = (2, 8, 2);
    let dense = mask.to_dense(tq, tk);
    let ins = attn_inputs(b, tq, tk, w, 130);
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let v: Vec<Var> = ins.iter().map(|x| g.constant("x", x.clone()).unwrap()).collect();
    let fused = g.attention(v[0], v[1], v[2], h, &mask, None).unwrap();
    let fused = g.value(fused).unwrap().to_vec();
    let (q, k, vv) = (ins[0].to_vec(), ins[1].to_vec(), ins[2].to_vec());
    let dh = w / h;
    for bi in 0..b {
        for hh in 0..h {
            for i in 0..tq {
                let mut s: Vec<f64> = (0..tk)
                    .map(|j| {
                        if !dense[i * tk + j] {
                            return f64::NEG_INFINITY;
                        }
                        (0..dh)
                            .map(|c| {
                                q[(bi * tq + i) * w + hh * dh + c] as f64 * k[(bi * tk + j) * w + hh * dh + c] as f64
                            })
                            .sum::<f64>()
                            / (dh as f64).sqrt()
                    })
                    .collect();
                let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s
                    .iter_mut()
                    .map(|x| {
                        *x = (*x - m).exp();
                        *x
                    })
                    .sum();
                for c in 0..dh {
                    // a query that sees no key outputs 0 (as flash kernels do)
                    let o: f64 = if m == f64::NEG_INFINITY {
                        0.0
                    } else {
                        (0..tk).map(|j| s[j] / z * vv[(bi * tk + j) * w + hh * dh + c] as f64).sum()
                    };
                    let f = fused[(bi * tq + i) * w + hh * dh + c] as f64;
                    assert!((o - f).abs() < 1e-5, "tq{tq} tk{tk} b{bi} h{hh} q{i} c{c}: {o} vs {f}");
                }
            }
        }
    }
}

#[test]
fn dit_block_end_to_end() {
    use zima_models::engine::blocks::{BlockInputs, DitBlock, DitBlockConfig};
    let cfg = DitBlockConfig { dim: 12, heads: 2, ffn_dim: 16, context_dim: 8, eps: 1e-6, cross_attn_norm: true };
    let mut store = ParamStore::new();
    let blk = DitBlock::init(&mut store, "blocks.0", cfg, &mut Rng::new(1)).unwrap();
    // parameters are checked against PyTorch in the parity test; here they act as constants
    store.freeze_prefix("", true);
    let rope = Rope3d::new(&Rope3d::grid_positions(2, 1, 3), 6, 10000.0).unwrap();
    let qb: Vec<u32> = vec![0, 0, 0, 1, 1, 1];
    let smask = AttnMask::block_causal(qb.clone(), qb).unwrap();
    let cmask = AttnMask::None;
    let f = move |g: &mut Graph, v: &[Var]| {
        let inp = BlockInputs { rope: &rope, self_mask: &smask, cross_mask: &cmask };
        blk.forward(g, &store, v[0], v[1], v[2], &inp)
    };
    gradcheck(
        "dit block",
        vec![rn(&[2, 6, 12], 140), Tensor::randn(&[2, 6, 6, 12], 0.3, &mut Rng::new(141)), rn(&[2, 4, 8], 142)],
        &f,
    );
}

#[test]
fn attention_memory_is_linear_in_tokens() {
    // Live tensor bytes during forward + backward of a block-causal attention: doubling T twice
    // must grow memory ~4× (O(T·D)), not ~16× (O(T²)).
    let peak = |t: usize| {
        let cpu = Cpu::new(1);
        let blocks: Vec<u32> = (0..t).map(|i| (i / 64) as u32).collect();
        let mask = AttnMask::block_causal(blocks.clone(), blocks).unwrap();
        let mut store = ParamStore::new();
        let mut g = Graph::new(&cpu);
        let v: Vec<Var> = attn_inputs(1, t, t, 16, 7).into_iter().map(|x| g.leaf("x", x).unwrap()).collect();
        cpu.pool().reset_peak();
        let y = g.attention(v[0], v[1], v[2], 2, &mask, None).unwrap();
        let l = g.sum_all(y).unwrap();
        g.backward(l, &mut store).unwrap();
        cpu.pool().outstanding_bytes().1
    };
    let (a, b) = (peak(256), peak(1024));
    let ratio = b as f64 / a as f64;
    assert!(ratio < 6.0, "memory grew {ratio:.1}x for 4x tokens ({a} -> {b} bytes)");
}

/// The output's values, then each input's gradient.
type Outputs = Vec<Vec<f32>>;

/// Values and gradients of the tape's op and of the same function written with other ops.
fn values_and_grads(inputs: &[Tensor], f: &dyn Fn(&mut Graph, &[Var]) -> Result<Var>) -> Outputs {
    let cpu = Cpu::new(2);
    let mut g = Graph::new(&cpu);
    let vars: Vec<Var> =
        inputs.iter().enumerate().map(|(i, t)| g.leaf(&format!("in{i}"), t.clone()).unwrap()).collect();
    let y = f(&mut g, &vars).unwrap();
    let mut out = vec![g.value(y).unwrap().to_vec()];
    let r = Tensor::randn(g.value(y).unwrap().shape(), 1.0, &mut Rng::new(5));
    let rv = g.constant("R", r).unwrap();
    let prod = g.mul(y, rv).unwrap();
    let loss = g.sum_all(prod).unwrap();
    let grads = g.backward(loss, &mut ParamStore::new()).unwrap();
    out.extend(vars.iter().map(|v| grads.get(*v).unwrap().to_vec()));
    out
}

#[test]
fn fused_adaln_ops_equal_their_unfused_sequences() {
    // sizes past one parallel task so the row-parallel paths run
    for te in [300, 1] {
        let x = rn(&[2, 300, 40], 1);
        let e = rn(&[2, te, 6, 40], 2);
        let m = rn(&[1, 6, 40], 3);
        let y = rn(&[2, 300, 40], 4);
        let pairs: [(&str, Outputs, Outputs); 2] = [
            (
                "adaln_modulate",
                values_and_grads(&[x.clone(), e.clone(), m.clone()], &|g, v| {
                    g.adaln_modulate(v[0], v[1], v[2], 0, 1e-6)
                }),
                values_and_grads(&[x.clone(), e.clone(), m.clone()], &|g, v| {
                    let sh = g.adaln_chunk(v[1], v[2], 0)?;
                    let sc = g.adaln_chunk(v[1], v[2], 1)?;
                    let n = g.layer_norm(v[0], None, None, 1e-6)?;
                    g.modulate(n, sh, sc)
                }),
            ),
            (
                "adaln_gated_add",
                values_and_grads(&[x.clone(), e.clone(), m.clone(), y.clone()], &|g, v| {
                    g.adaln_gated_add(v[0], v[1], v[2], 2, v[3])
                }),
                values_and_grads(&[x.clone(), e.clone(), m.clone(), y.clone()], &|g, v| {
                    let gate = g.adaln_chunk(v[1], v[2], 2)?;
                    g.gated_add(v[0], gate, v[3])
                }),
            ),
        ];
        for (name, fused, plain) in pairs {
            for (k, (a, b)) in fused.iter().zip(&plain).enumerate() {
                assert_eq!(a.len(), b.len(), "{name} te={te} output {k}");
                for (j, (p, q)) in a.iter().zip(b).enumerate() {
                    assert!((p - q).abs() <= 1e-4 * (1.0 + q.abs()), "{name} te={te} output {k}[{j}]: {p} vs {q}");
                }
            }
        }
    }
}

#[test]
fn fused_adaln_ops_refuse_bad_shapes() {
    let cpu = Cpu::new(1);
    let mut g = Graph::no_grad(&cpu);
    let x = g.constant("x", rn(&[2, 3, 4], 1)).unwrap();
    let e = g.constant("e", rn(&[2, 3, 6, 4], 2)).unwrap();
    let e_bad = g.constant("e_bad", rn(&[2, 2, 6, 4], 3)).unwrap();
    let m = g.constant("m", rn(&[1, 6, 4], 4)).unwrap();
    let y = g.constant("y", rn(&[2, 3, 5], 5)).unwrap();
    let msg = |r: Result<Var>| r.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(msg(g.adaln_modulate(x, e_bad, m, 0, 1e-6)).contains("adaln_modulate"));
    assert!(msg(g.adaln_modulate(x, e, m, 5, 1e-6)).contains("chunks 5..7 of 6"));
    assert!(msg(g.adaln_gated_add(x, e, m, 2, y)).contains("y"));
    assert!(msg(g.adaln_gated_add(x, e, x, 2, x)).contains("modulation"));
    // zero width: a typed error naming the op and `x` (not a zero-width chunking in the table
    // gradient), with every input needing a gradient
    let mut g = Graph::new(&cpu);
    let z = |g: &mut Graph, n: &str, s: &[usize]| g.leaf(n, Tensor::zeros(s)).unwrap();
    let (x0, y0) = (z(&mut g, "x", &[1, 2, 0]), z(&mut g, "y", &[1, 2, 0]));
    let (e0, m0) = (z(&mut g, "e", &[1, 2, 1, 0]), z(&mut g, "m", &[1, 1, 0]));
    let e2 = z(&mut g, "e2", &[1, 2, 2, 0]);
    let m2 = z(&mut g, "m2", &[1, 2, 0]);
    for (op, r) in [
        ("adaln_gated_add", g.adaln_gated_add(x0, e0, m0, 0, y0)),
        ("adaln_modulate", g.adaln_modulate(x0, e2, m2, 0, 1e-6)),
    ] {
        let m = msg(r);
        assert!(m.contains(op) && m.contains("`x`"), "{m}");
    }
}
