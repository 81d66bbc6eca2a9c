// Softmax over rows of width c; one workgroup per row. P: 0 rows, 1 c
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read_write> O: array<f32>;
var<workgroup> red: array<f32, 256>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let row = wid.y * nwg.x + wid.x;
    if (row >= pu(0u)) { return; }
    let c = pu(1u);
    let base = row * c;
    var m = -3.4e38;
    for (var j = li; j < c; j = j + 256u) { m = max(m, X[base + j]); }
    red[li] = m;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s = s >> 1u) {
        if (li < s) { red[li] = max(red[li], red[li + s]); }
        workgroupBarrier();
    }
    m = red[0];
    workgroupBarrier();
    var z = 0.0;
    for (var j = li; j < c; j = j + 256u) { z = z + exp(X[base + j] - m); }
    red[li] = z;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s = s >> 1u) {
        if (li < s) { red[li] = red[li] + red[li + s]; }
        workgroupBarrier();
    }
    z = red[0];
    for (var j = li; j < c; j = j + 256u) { O[base + j] = exp(X[base + j] - m) / z; }
}
