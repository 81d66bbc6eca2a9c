// C[b, m, n] = sum_k A[b, m, k] * B[b, k, n] (+ bias[n]); 16x16 tiles in workgroup memory.
// P: 0 M, 1 N, 2 K, 3 a batch stride, 4 b batch stride, 5 ta, 6 tb, 7 has_bias
@group(0) @binding(1) var<storage, read> A: array<f32>;
@group(0) @binding(2) var<storage, read> Bm: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> C: array<f32>;
var<workgroup> ta_tile: array<array<f32, 16>, 16>;
var<workgroup> tb_tile: array<array<f32, 16>, 16>;

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let M = pu(0u); let N = pu(1u); let K = pu(2u);
    let ta = pu(5u); let tb = pu(6u);
    let b = wid.z;
    let row = wid.y * 16u + lid.y;
    let col = wid.x * 16u + lid.x;
    let aoff = b * pu(3u);
    let boff = b * pu(4u);
    var acc = 0.0;
    let tiles = (K + 15u) / 16u;
    for (var t = 0u; t < tiles; t = t + 1u) {
        let ka = t * 16u + lid.x;
        var av = 0.0;
        if (row < M && ka < K) {
            if (ta == 1u) { av = A[aoff + ka * M + row]; } else { av = A[aoff + row * K + ka]; }
        }
        ta_tile[lid.y][lid.x] = av;
        let kb = t * 16u + lid.y;
        var bv = 0.0;
        if (col < N && kb < K) {
            if (tb == 1u) { bv = Bm[boff + col * K + kb]; } else { bv = Bm[boff + kb * N + col]; }
        }
        tb_tile[lid.y][lid.x] = bv;
        workgroupBarrier();
        for (var i = 0u; i < 16u; i = i + 1u) {
            acc = acc + ta_tile[lid.y][i] * tb_tile[i][lid.x];
        }
        workgroupBarrier();
    }
    if (row < M && col < N) {
        if (pu(7u) == 1u) { acc = acc + bias[col]; }
        C[b * M * N + row * N + col] = acc;
    }
}
