// Small kernels sharing one module; the entry point picks the op.
// narrow:    P 0 outer, 1 len, 2 inner, 3 full axis size, 4 start
// place:     P 0 outer, 1 len, 2 inner, 3 full axis size, 4 start   (inverse of narrow: concat)
// reduce:    P 0 outer, 1 len, 2 inner, 3 scale (f32)           (sum/mean over an axis)
// embedding: P 0 n ids, 1 d                                     (U = ids)
// timestep:  P 0 n, 1 dim                                       (X = timesteps)
// mse:       P 0 n                                              (X pred, Y target, Z mask)
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Y: array<f32>;
@group(0) @binding(3) var<storage, read> Z: array<f32>;
@group(0) @binding(4) var<storage, read> U: array<u32>;
@group(0) @binding(5) var<storage, read_write> O: array<f32>;
var<workgroup> red: array<f32, 256>;
var<workgroup> red2: array<f32, 256>;

@compute @workgroup_size(256)
fn narrow(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    let len = pu(1u); let inner = pu(2u);
    if (i >= pu(0u) * len * inner) { return; }
    let k = i % inner;
    let l = (i / inner) % len;
    let o = i / (inner * len);
    O[i] = X[(o * pu(3u) + pu(4u) + l) * inner + k];
}

@compute @workgroup_size(256)
fn place(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    let len = pu(1u); let inner = pu(2u);
    if (i >= pu(0u) * len * inner) { return; }
    let k = i % inner;
    let l = (i / inner) % len;
    let o = i / (inner * len);
    O[(o * pu(3u) + pu(4u) + l) * inner + k] = X[i];
}

@compute @workgroup_size(256)
fn reduce(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    let len = pu(1u); let inner = pu(2u);
    if (i >= pu(0u) * inner) { return; }
    let k = i % inner;
    let o = i / inner;
    var s = 0.0;
    for (var l = 0u; l < len; l = l + 1u) { s = s + X[(o * len + l) * inner + k]; }
    O[i] = s * pf(3u);
}

@compute @workgroup_size(256)
fn embedding(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    let d = pu(1u);
    if (i >= pu(0u) * d) { return; }
    O[i] = X[U[i / d] * d + i % d];
}

@compute @workgroup_size(256)
fn timestep(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    let dim = pu(1u);
    if (i >= pu(0u) * dim) { return; }
    let half = dim / 2u;
    let j = i % dim;
    let t = X[i / dim];
    let f = pow(10000.0, -f32(j % half) / f32(half));
    if (j < half) { O[i] = cos(t * f); } else { O[i] = sin(t * f); }
}

@compute @workgroup_size(256)
fn mse(@builtin(local_invocation_index) li: u32) {
    let n = pu(0u);
    var s = 0.0;
    var c = 0.0;
    for (var i = li; i < n; i = i + 256u) { let d = X[i] - Y[i]; s = s + Z[i] * d * d; c = c + Z[i]; }
    red[li] = s;
    red2[li] = c;
    workgroupBarrier();
    for (var k = 128u; k > 0u; k = k >> 1u) {
        if (li < k) { red[li] = red[li] + red[li + k]; red2[li] = red2[li] + red2[li + k]; }
        workgroupBarrier();
    }
    if (li == 0u) {
        var r = 0.0;
        if (red2[0] > 0.0) { r = red[0] / red2[0]; }
        O[0] = r;
    }
}
