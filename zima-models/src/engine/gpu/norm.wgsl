// LayerNorm / RMSNorm over rows of width d; one workgroup per row.
// P: 0 rows, 1 d, 2 eps (f32), 3 center (1 = LayerNorm), 4 has_w, 5 has_b
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> W: array<f32>;
@group(0) @binding(3) var<storage, read> Bb: array<f32>;
@group(0) @binding(4) var<storage, read_write> O: array<f32>;
var<workgroup> red: array<f32, 256>;

fn reduce(li: u32, v: f32) -> f32 {
    red[li] = v;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s = s >> 1u) {
        if (li < s) { red[li] = red[li] + red[li + s]; }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let row = wid.y * nwg.x + wid.x;
    if (row >= pu(0u)) { return; }
    let d = pu(1u);
    let base = row * d;
    var s = 0.0;
    for (var j = li; j < d; j = j + 256u) { s = s + X[base + j]; }
    var mean = 0.0;
    if (pu(3u) == 1u) { mean = reduce(li, s) / f32(d); }
    var q = 0.0;
    for (var j = li; j < d; j = j + 256u) { let c = X[base + j] - mean; q = q + c * c; }
    let rstd = 1.0 / sqrt(reduce(li, q) / f32(d) + pf(2u));
    for (var j = li; j < d; j = j + 256u) {
        var v = (X[base + j] - mean) * rstd;
        if (pu(4u) == 1u) { v = v * W[j]; }
        if (pu(5u) == 1u) { v = v + Bb[j]; }
        O[base + j] = v;
    }
}
