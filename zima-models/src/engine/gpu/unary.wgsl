// Unary ops. P: 0 n, 1 op (0 gelu_tanh, 1 silu, 2 affine), 2 s (f32), 3 c (f32)
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read_write> O: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    if (i >= pu(0u)) { return; }
    let x = X[i];
    let op = pu(1u);
    var r = 0.0;
    if (op == 0u) {
        let u = 0.7978846 * (x + 0.044715 * x * x * x);
        r = 0.5 * x * (1.0 + tanh(u));
    } else if (op == 1u) {
        r = x / (1.0 + exp(-x));
    } else {
        r = x * pf(2u) + pf(3u);
    }
    O[i] = r;
}
