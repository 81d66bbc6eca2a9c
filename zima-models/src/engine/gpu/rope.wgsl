// 3-axis RoPE on [B·T, H·Dh]; one invocation per (row, head, pair). cos/sin tables [T, Dh/2].
// P: 0 rows, 1 T, 2 H, 3 Dh
@group(0) @binding(1) var<storage, read> X: array<f32>;
@group(0) @binding(2) var<storage, read> Cs: array<f32>;
@group(0) @binding(3) var<storage, read> Sn: array<f32>;
@group(0) @binding(4) var<storage, read_write> O: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let idx = flat(wid, nwg, li, 256u);
    let rows = pu(0u); let T = pu(1u); let H = pu(2u); let dh = pu(3u);
    let c = dh / 2u;
    if (idx >= rows * H * c) { return; }
    let j = idx % c;
    let h = (idx / c) % H;
    let r = idx / (c * H);
    let tok = r % T;
    let off = r * H * dh + h * dh + 2u * j;
    let a = X[off]; let b = X[off + 1u];
    let co = Cs[tok * c + j]; let si = Sn[tok * c + j];
    O[off] = a * co - b * si;
    O[off + 1u] = a * si + b * co;
}
