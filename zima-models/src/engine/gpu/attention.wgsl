// Fused multi-head attention, streaming softmax: one invocation per (batch, head, query row)
// keeps a running max / sum and a Dh-wide accumulator (Dh <= 128), so memory is O(T·D).
// Layout [B, T, H·Dh]. Mask buffer M (u32): mode 0 none; 1 dense [Tq·Tk];
// 2 groups: [q_group (Tq) | k_group (Tk) | table (G·G)].
// P: 0 B, 1 Tq, 2 Tk, 3 H, 4 Dh, 5 scale (f32), 6 mask mode, 7 G
@group(0) @binding(1) var<storage, read> Q: array<f32>;
@group(0) @binding(2) var<storage, read> Kb: array<f32>;
@group(0) @binding(3) var<storage, read> V: array<f32>;
@group(0) @binding(4) var<storage, read> Mk: array<u32>;
@group(0) @binding(5) var<storage, read_write> O: array<f32>;

fn allowed(i: u32, j: u32) -> bool {
    let mode = pu(6u);
    if (mode == 0u) { return true; }
    let tq = pu(1u); let tk = pu(2u);
    if (mode == 1u) { return Mk[i * tk + j] != 0u; }
    let g = pu(7u);
    return Mk[tq + tk + Mk[i] * g + Mk[tq + j]] != 0u;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let idx = flat(wid, nwg, li, 64u);
    let Bn = pu(0u); let tq = pu(1u); let tk = pu(2u); let H = pu(3u); let dh = pu(4u);
    if (idx >= Bn * H * tq) { return; }
    let i = idx % tq;
    let h = (idx / tq) % H;
    let b = idx / (tq * H);
    let w = H * dh;
    let qo = (b * tq + i) * w + h * dh;
    var acc: array<f32, 128>;
    for (var c = 0u; c < dh; c = c + 1u) { acc[c] = 0.0; }
    var m = -3.4e38;
    var l = 0.0;
    let scale = pf(5u);
    for (var j = 0u; j < tk; j = j + 1u) {
        if (!allowed(i, j)) { continue; }
        let ko = (b * tk + j) * w + h * dh;
        var s = 0.0;
        for (var c = 0u; c < dh; c = c + 1u) { s = s + Q[qo + c] * Kb[ko + c]; }
        s = s * scale;
        let mn = max(m, s);
        let alpha = exp(m - mn);
        let p = exp(s - mn);
        l = l * alpha + p;
        for (var c = 0u; c < dh; c = c + 1u) { acc[c] = acc[c] * alpha + p * V[ko + c]; }
        m = mn;
    }
    var inv = 0.0;
    if (l > 0.0) { inv = 1.0 / l; }
    for (var c = 0u; c < dh; c = c + 1u) { O[qo + c] = acc[c] * inv; }
}
