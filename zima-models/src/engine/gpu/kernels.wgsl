// WGSL compute kernels of the zima engine's GPU device (forward only).
// Every kernel reads its scalar arguments from `P` (16 u32 words; floats are bitcast) and is
// dispatched as a 2-D grid of workgroups so large tensors stay under the 65535 limit.
// Legend: B batch, T tokens, D width, H heads, Dh head width, M/N/K GEMM sizes.

struct Params { u: array<vec4<u32>, 4> }
@group(0) @binding(0) var<uniform> P: Params;

fn pu(i: u32) -> u32 { return P.u[i / 4u][i % 4u]; }
fn pf(i: u32) -> f32 { return bitcast<f32>(pu(i)); }
fn flat(wid: vec3<u32>, nwg: vec3<u32>, lid: u32, size: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * size + lid;
}
