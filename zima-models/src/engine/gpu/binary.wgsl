// Broadcast binary op over a rank-4 (left-padded) output.
// P: 0 op (0 add, 1 sub, 2 mul, 3 div), 1 n, 2..5 out dims, 6..9 a strides, 10..13 b strides
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Y: array<f32>;
@group(0) @binding(3) var<storage, read_write> O: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    if (i >= pu(1u)) { return; }
    var rem = i;
    var oa = 0u;
    var ob = 0u;
    for (var d = 3; d >= 0; d = d - 1) {
        let du = u32(d);
        let size = pu(2u + du);
        let c = rem % size;
        rem = rem / size;
        oa = oa + c * pu(6u + du);
        ob = ob + c * pu(10u + du);
    }
    let a = X[oa];
    let b = Y[ob];
    let op = pu(0u);
    var r = 0.0;
    if (op == 0u) { r = a + b; } else if (op == 1u) { r = a - b; } else if (op == 2u) { r = a * b; } else { r = a / b; }
    O[i] = r;
}
