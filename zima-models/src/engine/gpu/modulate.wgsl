// adaLN: mode 0 modulate out = x·(1 + M2[m]) + M1[m]; mode 1 gated add out = x + M1[m]·M2[i],
// with m the modulation row (per token, or per sample when mt = 1).
// P: 0 B, 1 T, 2 D, 3 mt, 4 mode
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> M1: array<f32>;
@group(0) @binding(3) var<storage, read> M2: array<f32>;
@group(0) @binding(4) var<storage, read_write> O: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = flat(wid, nwg, li, 256u);
    let Bn = pu(0u); let T = pu(1u); let D = pu(2u); let mt = pu(3u);
    if (i >= Bn * T * D) { return; }
    let j = i % D;
    let r = i / D;
    var mr = r;
    if (mt == 1u) { mr = r / T; }
    let mi = mr * D + j;
    if (pu(4u) == 0u) { O[i] = X[i] * (1.0 + M2[mi]) + M1[mi]; } else { O[i] = X[i] + M1[mi] * M2[i]; }
}
