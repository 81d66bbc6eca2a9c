//! The zima tensor engine: trains on the CPU (faer GEMM), runs on the CPU or a GPU (wgpu).
//!
//! Dimension legend (all compute files): `B` batch, `T` tokens (`Tq` queries, `Tk` keys,
//! `Tc` text tokens), `D` width, `H` heads, `Dh = D/H` head width, `F` FFN width, `L` layers,
//! `N = B·T` rows folded into GEMMs.
//!
//! # Pieces
//! * [`Tensor`] — f32 values in `Arc`'d storage with shape/strides/offset; views (reshape,
//!   permute, narrow, broadcast) and concat; deterministic [`Rng`] (seeded normal/uniform).
//!   [`dtype`] converts to/from bf16/f16 storage.
//! * [`Graph`] — a tape for reverse-mode autodiff (see [`autodiff`] for the design); ops are
//!   methods on it, grouped in [`ops`]. Inference uses [`Graph::no_grad`].
//! * [`ParamStore`] — named parameters, `frozen` flags, gradients in contiguous buckets that a
//!   data-parallel all-reduce can average in place; accumulation across backward calls.
//! * [`optim`] — AdamW (decoupled decay, bias correction), global-norm clipping, LR schedules,
//!   optimiser state save/load.
//! * [`cpu`] — faer GEMM with rayon, fast `exp`, the [`BufferPool`] that makes steady-state steps
//!   allocation-free for tensor buffers.
//! * [`io`] — safetensors load/save with dtype conversion and strict key/shape checks.
//! * [`blocks`] — the Wan-style DiT block (adaLN, self-attn with qk-RMSNorm + 3-axis RoPE,
//!   cross-attn, GELU FFN) reused by the models.
//! * `gpu` (feature `gpu`) — the wgpu device: WGSL kernels for every forward op.
//!
//! # Performance notes
//! * Linears fold `B·T` into the GEMM `M` dimension; the weight gradient `Gᵀ·X` (long inner
//!   dimension, small output) splits `K` across threads ([`cpu::gemm_tn_splitk`]).
//! * Attention is tiled 128×128 per (batch, head) with faer GEMMs on strided views; rayon runs the
//!   `B·H` heads in parallel. Tiles fully masked by a block mask are skipped.
//! * Elementwise loops dispatch at run time to AVX2+FMA builds of the same code ([`cpu::simd`]);
//!   `exp`/`tanh` use a vectorisable polynomial ([`cpu::fast_exp`]).
//! * Every kernel output comes from the [`BufferPool`]; after the first step a training step
//!   allocates no tensor buffers (`BufferPool::stats`), and `BufferPool::outstanding_bytes`
//!   reports live activation bytes (attention keeps O(T·D) — tested).
//!
//! # Tests and benchmark
//! * `cargo test -p zima-models` — finite-difference checks of every op (`tests/engine_gradcheck.rs`),
//!   PyTorch parity of a 2-layer DiT stack from a committed fixture (`tests/engine_parity.rs`,
//!   twin script `parity/engine_block_twin.py`), typed errors on bad input (`tests/engine_errors.rs`).
//! * `cargo test -p zima-models --features gpu` — also wgpu = CPU for every forward op and the
//!   stack (`tests/engine_gpu.rs`; lavapipe in CI; fails instead of skipping when `CI=true`).
//! * `cargo bench -p zima-models --bench engine` — the reference benchmark (see the bench's docs);
//!   ends with one JSON line. `--bench gemm_layouts` measures the GEMM layouts and attention alone.
//!
//! # Example
//! ```
//! use zima_models::engine::{Cpu, Graph, ParamStore, Tensor};
//! let cpu = Cpu::new(1);
//! let mut store = ParamStore::new();
//! let w = store.add("w", Tensor::from_vec(vec![2.0], &[1, 1]).unwrap()).unwrap();
//! let mut g = Graph::new(&cpu);
//! let x = g.constant("x", Tensor::from_vec(vec![3.0], &[1, 1]).unwrap()).unwrap();
//! let wv = g.param(&store, w).unwrap();
//! let y = g.linear(x, wv, None).unwrap();
//! let loss = g.sum_all(y).unwrap();
//! g.backward(loss, &mut store).unwrap();
//! assert_eq!(store.grad(w).unwrap(), &[3.0]);
//! ```

pub mod autodiff;
pub mod blocks;
pub mod cpu;
pub mod device;
pub mod dtype;
pub mod error;
pub mod io;
pub mod ops;
pub mod optim;
pub mod param;
pub mod rng;
pub mod tensor;

#[cfg(feature = "gpu")]
pub mod gpu;

pub use autodiff::{BackCtx, Grads, Graph, Profile, Var};
pub use cpu::{BufferPool, Cpu};
pub use device::Device;
pub use error::{EngineError, Result};
pub use ops::attention::AttnMask;
pub use ops::misc::timestep_embedding;
pub use ops::rope::Rope3d;
pub use param::{ParamId, ParamStore};
pub use rng::Rng;
pub use tensor::Tensor;
