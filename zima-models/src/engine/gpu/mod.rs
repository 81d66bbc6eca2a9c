//! The GPU device on wgpu: WGSL compute kernels for every forward op, buffers resident on the
//! device, weights uploaded once ([`GpuWeights`]), and [`GpuGraph`], a forward-only context that
//! implements [`ForwardOps`] so the same block code runs on the GPU.
//!
//! Legend: `B` batch, `T` tokens, `D` width, `H` heads, `Dh` head width.
//!
//! Backward is not implemented on the GPU (training runs on the CPU). Kernels are written for
//! clarity and portability (they run on lavapipe, Mesa's software Vulkan, in CI): a 16×16 tiled
//! matmul, one-workgroup-per-row norms/softmax, and a streaming-softmax attention with one
//! invocation per query row (`Dh ≤ 128`). wgpu validation errors are captured and returned as
//! [`EngineError::Gpu`] instead of panicking.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use super::blocks::ForwardOps;
use super::error::{invalid, shape_err, EngineError, Result};
use super::ops::attention::AttnMask;
use super::ops::rope::Rope3d;
use super::param::{ParamId, ParamStore};
use super::tensor::{broadcast_shapes, contiguous_strides, numel_of, Tensor};
use super::Var;

const PRELUDE: &str = include_str!("kernels.wgsl");
const SOURCES: [(&str, &str, &str); 11] = [
    ("matmul", include_str!("matmul.wgsl"), "main"),
    ("binary", include_str!("binary.wgsl"), "main"),
    ("unary", include_str!("unary.wgsl"), "main"),
    ("norm", include_str!("norm.wgsl"), "main"),
    ("softmax", include_str!("softmax.wgsl"), "main"),
    ("attention", include_str!("attention.wgsl"), "main"),
    ("rope", include_str!("rope.wgsl"), "main"),
    ("modulate", include_str!("modulate.wgsl"), "main"),
    ("narrow", include_str!("misc.wgsl"), "narrow"),
    ("reduce", include_str!("misc.wgsl"), "reduce"),
    ("embedding", include_str!("misc.wgsl"), "embedding"),
];
const EXTRA: [(&str, &str); 3] = [("timestep", "timestep"), ("mse", "mse"), ("place", "place")];

/// A tensor resident in GPU memory (f32, contiguous row-major).
#[derive(Clone, Debug)]
pub struct GpuTensor {
    buf: Arc<wgpu::Buffer>,
    shape: Vec<usize>,
}

impl GpuTensor {
    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel_of(&self.shape)
    }
}

/// A wgpu device with the engine's compiled kernels.
pub struct GpuDevice {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipelines: HashMap<&'static str, wgpu::ComputePipeline>,
    errors: Arc<Mutex<Vec<String>>>,
    info: String,
}

impl std::fmt::Debug for GpuDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuDevice({})", self.info)
    }
}

fn gpu_err(e: impl std::fmt::Display) -> EngineError {
    EngineError::Gpu(e.to_string())
}

impl GpuDevice {
    /// Open the first adapter wgpu finds (env `WGPU_BACKEND` etc. respected). Errors if none.
    pub fn new() -> Result<Self> {
        pollster::block_on(Self::new_async())
    }

    async fn new_async() -> Result<Self> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = instance.request_adapter(&wgpu::RequestAdapterOptions::default()).await.map_err(|e| {
            EngineError::Gpu(format!("no GPU adapter found ({e}); on Debian install mesa-vulkan-drivers for lavapipe"))
        })?;
        let ai = adapter.get_info();
        let info = format!("{} ({:?}, {:?})", ai.name, ai.backend, ai.device_type);
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("zima"),
                required_limits: adapter.limits(),
                ..Default::default()
            })
            .await
            .map_err(gpu_err)?;
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap_or_else(|p| p.into_inner()).push(e.to_string());
        }));
        let mut pipelines = HashMap::new();
        let mut build = |name: &'static str, src: &str, entry: &str| {
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(name),
                source: wgpu::ShaderSource::Wgsl(format!("{PRELUDE}\n{src}").into()),
            });
            let p = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(name),
                layout: None,
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
            pipelines.insert(name, p);
        };
        for (name, src, entry) in SOURCES {
            build(name, src, entry);
        }
        for (name, entry) in EXTRA {
            build(name, include_str!("misc.wgsl"), entry);
        }
        let dev = Self { device, queue, pipelines, errors, info };
        dev.check_errors("compiling kernels")?;
        Ok(dev)
    }

    /// Adapter name, backend and type (e.g. "llvmpipe (LLVM 15) (Vulkan, Cpu)").
    pub fn info(&self) -> &str {
        &self.info
    }

    fn check_errors(&self, ctx: &str) -> Result<()> {
        let mut e = self.errors.lock().unwrap_or_else(|p| p.into_inner());
        if e.is_empty() {
            Ok(())
        } else {
            let msg = e.join("; ");
            e.clear();
            Err(EngineError::Gpu(format!("{ctx}: {msg}")))
        }
    }

    fn storage(&self, bytes: &[u8]) -> Arc<wgpu::Buffer> {
        let pad = [0u8; 4];
        let contents = if bytes.is_empty() { &pad[..] } else { bytes };
        Arc::new(self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        }))
    }

    fn empty(&self, n: usize, shape: &[usize]) -> GpuTensor {
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: (n.max(1) * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        GpuTensor { buf: Arc::new(buf), shape: shape.to_vec() }
    }

    /// Copy a tensor to the device.
    pub fn upload(&self, t: &Tensor) -> GpuTensor {
        let v = t.to_vec();
        GpuTensor { buf: self.storage(bytemuck::cast_slice(&v)), shape: t.shape().to_vec() }
    }

    fn upload_u32(&self, v: &[u32]) -> Arc<wgpu::Buffer> {
        self.storage(bytemuck::cast_slice(v))
    }

    /// Copy a tensor back to the host.
    pub fn download(&self, t: &GpuTensor) -> Result<Tensor> {
        let n = t.numel();
        let size = (n.max(1) * 4) as u64;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&t.buf, 0, &staging, 0, size);
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(gpu_err)?;
        rx.recv().map_err(gpu_err)?.map_err(gpu_err)?;
        let data: Vec<f32> = {
            let view = slice.get_mapped_range().map_err(gpu_err)?;
            bytemuck::cast_slice::<u8, f32>(&view[..n * 4]).to_vec()
        };
        staging.unmap();
        self.check_errors("download")?;
        Tensor::from_vec(data, &t.shape)
    }

    /// Run `kernel` with scalar params and `(binding, buffer)` pairs over `groups` workgroups
    /// (split into a 2-D grid when above 65535) — or an explicit 3-D grid when `grid` is given.
    fn dispatch(
        &self,
        kernel: &str,
        params: [u32; 16],
        binds: &[(u32, &wgpu::Buffer)],
        groups: usize,
        grid: Option<[u32; 3]>,
    ) -> Result<()> {
        let pipe = self.pipelines.get(kernel).ok_or_else(|| EngineError::Gpu(format!("no kernel {kernel}")))?;
        let pbuf = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: bytemuck::cast_slice(&params),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: pbuf.as_entire_binding() }];
        for (b, buf) in binds {
            entries.push(wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() });
        }
        let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipe.get_bind_group_layout(0),
            entries: &entries,
        });
        let [x, y, z] = grid.unwrap_or_else(|| {
            let g = groups.max(1);
            let x = g.min(65535);
            [x as u32, g.div_ceil(x) as u32, 1]
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(pipe);
            pass.set_bind_group(0, &bg, &[]);
            pass.dispatch_workgroups(x, y, z);
        }
        self.queue.submit([enc.finish()]);
        self.check_errors(kernel)
    }
}

fn params(vals: &[u32]) -> [u32; 16] {
    let mut p = [0u32; 16];
    for (d, v) in p.iter_mut().zip(vals) {
        *d = *v;
    }
    p
}

fn u(x: usize) -> u32 {
    x as u32
}

/// Weights resident on the device, uploaded once from a [`ParamStore`].
#[derive(Debug, Default)]
pub struct GpuWeights {
    map: HashMap<ParamId, GpuTensor>,
}

impl GpuWeights {
    /// Upload every parameter of `store`.
    pub fn upload(dev: &GpuDevice, store: &ParamStore) -> Result<Self> {
        let mut map = HashMap::new();
        for id in store.ids() {
            map.insert(id, dev.upload(store.value(id)?));
        }
        Ok(Self { map })
    }

    /// Bytes held on the device.
    pub fn nbytes(&self) -> usize {
        self.map.values().map(|t| t.numel() * 4).sum()
    }
}

/// Forward-only evaluation context on the GPU. Values are indexed by [`Var`] like the CPU tape.
pub struct GpuGraph<'a> {
    dev: &'a GpuDevice,
    weights: &'a GpuWeights,
    vals: Vec<GpuTensor>,
}

impl<'a> GpuGraph<'a> {
    /// A context over `dev` with resident `weights`.
    pub fn new(dev: &'a GpuDevice, weights: &'a GpuWeights) -> Self {
        Self { dev, weights, vals: Vec::with_capacity(512) }
    }

    fn get(&self, v: Var) -> Result<&GpuTensor> {
        self.vals.get(v.0).ok_or(EngineError::UnknownVar(v.0))
    }

    fn push(&mut self, t: GpuTensor) -> Var {
        self.vals.push(t);
        Var(self.vals.len() - 1)
    }

    /// Download a value.
    pub fn value(&self, v: Var) -> Result<Tensor> {
        self.dev.download(self.get(v)?)
    }

    /// An input already on the device.
    pub fn input(&mut self, t: GpuTensor) -> Var {
        self.push(t)
    }

    fn elementwise_groups(n: usize) -> usize {
        n.div_ceil(256)
    }

    /// Batched matmul (see [`super::Graph::matmul`]).
    ///
    /// # Shapes
    /// as [`super::Graph::matmul`].
    pub fn matmul(&mut self, a: Var, b: Var, ta: bool, tb: bool) -> Result<Var> {
        let (sa, sb) = (self.get(a)?.shape.clone(), self.get(b)?.shape.clone());
        let split = |s: &[usize], name: &str| -> Result<(Option<usize>, usize, usize)> {
            match s {
                [r, c] => Ok((None, *r, *c)),
                [bt, r, c] => Ok((Some(*bt), *r, *c)),
                _ => Err(shape_err("gpu matmul", name, "rank 2 or 3", s)),
            }
        };
        let (ba, ar, ac) = split(&sa, "a")?;
        let (bb, br, bc) = split(&sb, "b")?;
        let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
        let (k2, n) = if tb { (bc, br) } else { (br, bc) };
        if k != k2 || matches!((ba, bb), (Some(x), Some(y)) if x != y) {
            return Err(shape_err("gpu matmul", "b", format!("inner {k} / matching batch (a is {sa:?})"), &sb));
        }
        let bt = ba.or(bb);
        let nb = bt.unwrap_or(1);
        let out_shape = match bt {
            Some(x) => vec![x, m, n],
            None => vec![m, n],
        };
        let out = self.dev.empty(nb * m * n, &out_shape);
        let (abuf, bbuf) = (self.get(a)?.buf.clone(), self.get(b)?.buf.clone());
        let astep = if ba.is_some() { ar * ac } else { 0 };
        let bstep = if bb.is_some() { br * bc } else { 0 };
        let p = params(&[u(m), u(n), u(k), u(astep), u(bstep), ta as u32, tb as u32, 0]);
        self.dev.dispatch(
            "matmul",
            p,
            &[(1, &abuf), (2, &bbuf), (3, &bbuf), (4, &out.buf)],
            0,
            Some([u(n.div_ceil(16)), u(m.div_ceil(16)), u(nb)]),
        )?;
        Ok(self.push(out))
    }

    fn binary(&mut self, op: u32, a: Var, b: Var) -> Result<Var> {
        let (ta, tb) = (self.get(a)?.clone(), self.get(b)?.clone());
        let shape = broadcast_shapes(&ta.shape, &tb.shape)
            .ok_or_else(|| shape_err("gpu binary", "rhs", format!("broadcastable with {:?}", ta.shape), &tb.shape))?;
        if shape.len() > 4 {
            return Err(invalid("gpu binary", "rank > 4"));
        }
        let pad =
            |s: &[usize]| -> Vec<usize> { std::iter::repeat_n(1, 4 - s.len()).chain(s.iter().copied()).collect() };
        let out4 = pad(&shape);
        let strides = |s: &[usize]| -> Vec<u32> {
            let s4 = pad(s);
            let cs = contiguous_strides(&s4);
            (0..4).map(|i| if s4[i] == 1 && out4[i] != 1 { 0 } else { u(cs[i]) }).collect()
        };
        let (sa, sb) = (strides(&ta.shape), strides(&tb.shape));
        let n = numel_of(&shape);
        let mut pv = vec![op, u(n)];
        pv.extend(out4.iter().map(|d| u(*d)));
        pv.extend(sa);
        pv.extend(sb);
        let out = self.dev.empty(n, &shape);
        self.dev.dispatch(
            "binary",
            params(&pv),
            &[(1, &ta.buf), (2, &tb.buf), (3, &out.buf)],
            Self::elementwise_groups(n),
            None,
        )?;
        Ok(self.push(out))
    }

    /// `a − b` (broadcast).
    pub fn sub(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary(1, a, b)
    }

    /// `a · b` (broadcast).
    pub fn mul(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary(2, a, b)
    }

    /// `a / b` (broadcast).
    pub fn div(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary(3, a, b)
    }

    fn unary(&mut self, op: u32, x: Var, s: f32, c: f32) -> Result<Var> {
        let t = self.get(x)?.clone();
        let n = t.numel();
        let out = self.dev.empty(n, &t.shape);
        self.dev.dispatch(
            "unary",
            params(&[u(n), op, s.to_bits(), c.to_bits()]),
            &[(1, &t.buf), (2, &out.buf)],
            Self::elementwise_groups(n),
            None,
        )?;
        Ok(self.push(out))
    }

    /// `x·s + c`.
    pub fn affine_scalar(&mut self, x: Var, s: f32, c: f32) -> Result<Var> {
        self.unary(2, x, s, c)
    }

    /// Softmax over the last axis.
    pub fn softmax(&mut self, x: Var) -> Result<Var> {
        let t = self.get(x)?.clone();
        let c = *t.shape.last().ok_or_else(|| shape_err("gpu softmax", "x", "rank >= 1", &t.shape))?;
        let rows = t.numel() / c.max(1);
        let out = self.dev.empty(t.numel(), &t.shape);
        self.dev.dispatch("softmax", params(&[u(rows), u(c)]), &[(1, &t.buf), (2, &out.buf)], rows, None)?;
        Ok(self.push(out))
    }

    /// Sum (`mean = false`) or mean over `axis`, dropping it.
    pub fn reduce(&mut self, x: Var, axis: usize, mean: bool) -> Result<Var> {
        let t = self.get(x)?.clone();
        if axis >= t.shape.len() {
            return Err(invalid("gpu reduce", format!("axis {axis} out of range")));
        }
        let outer: usize = t.shape[..axis].iter().product();
        let len = t.shape[axis];
        let inner: usize = t.shape[axis + 1..].iter().product();
        let scale = if mean { 1.0 / len.max(1) as f32 } else { 1.0 };
        let shape: Vec<usize> = t.shape.iter().enumerate().filter(|(i, _)| *i != axis).map(|(_, d)| *d).collect();
        let out = self.dev.empty(outer * inner, &shape);
        self.dev.dispatch(
            "reduce",
            params(&[u(outer), u(len), u(inner), scale.to_bits()]),
            &[(1, &t.buf), (5, &out.buf)],
            Self::elementwise_groups(outer * inner),
            None,
        )?;
        Ok(self.push(out))
    }

    /// Embedding lookup (ids checked against the table size).
    fn gpu_embedding(&mut self, table: Var, ids: &[usize], ids_shape: &[usize]) -> Result<Var> {
        let t = self.get(table)?.clone();
        let [v, d] = t.shape[..] else {
            return Err(shape_err("gpu embedding", "table", "[V, D]", &t.shape));
        };
        if let Some(bad) = ids.iter().find(|i| **i >= v) {
            return Err(invalid("gpu embedding", format!("id {bad} out of range for {v} rows")));
        }
        if ids_shape.iter().product::<usize>() != ids.len() {
            return Err(shape_err(
                "gpu embedding",
                "ids",
                format!("{} ids", ids_shape.iter().product::<usize>()),
                &[ids.len()],
            ));
        }
        let idb = self.dev.upload_u32(&ids.iter().map(|i| u(*i)).collect::<Vec<_>>());
        let mut shape = ids_shape.to_vec();
        shape.push(d);
        let out = self.dev.empty(ids.len() * d, &shape);
        self.dev.dispatch(
            "embedding",
            params(&[u(ids.len()), u(d)]),
            &[(1, &t.buf), (4, &idb), (5, &out.buf)],
            Self::elementwise_groups(ids.len() * d),
            None,
        )?;
        Ok(self.push(out))
    }

    /// Sinusoidal timestep embedding computed on the device (f32).
    pub fn timestep_embedding(&mut self, t: &[f32], dim: usize) -> Result<Var> {
        if dim == 0 || !dim.is_multiple_of(2) {
            return Err(invalid("gpu timestep_embedding", "dim must be even and > 0"));
        }
        let tb = self.dev.upload(&Tensor::from_vec(t.to_vec(), &[t.len()])?);
        let out = self.dev.empty(t.len() * dim, &[t.len(), dim]);
        self.dev.dispatch(
            "timestep",
            params(&[u(t.len()), u(dim)]),
            &[(1, &tb.buf), (5, &out.buf)],
            Self::elementwise_groups(t.len() * dim),
            None,
        )?;
        Ok(self.push(out))
    }

    /// Masked MSE (mask broadcast on the host to the prediction's shape).
    pub fn masked_mse(&mut self, pred: Var, target: Var, mask: &Tensor) -> Result<Var> {
        let (p, t) = (self.get(pred)?.clone(), self.get(target)?.clone());
        if p.shape != t.shape {
            return Err(shape_err("gpu masked_mse", "target", format!("{:?}", p.shape), &t.shape));
        }
        let m = mask.broadcast_to(&p.shape).map_err(|_| {
            shape_err("gpu masked_mse", "mask", format!("broadcastable to {:?}", p.shape), mask.shape())
        })?;
        let mb = self.dev.upload(&m.contiguous());
        let out = self.dev.empty(1, &[]);
        self.dev.dispatch(
            "mse",
            params(&[u(p.numel())]),
            &[(1, &p.buf), (2, &t.buf), (3, &mb.buf), (5, &out.buf)],
            1,
            None,
        )?;
        Ok(self.push(out))
    }

    fn norm(&mut self, x: Var, w: Option<Var>, b: Option<Var>, eps: f32, center: bool) -> Result<Var> {
        let t = self.get(x)?.clone();
        let d = *t.shape.last().ok_or_else(|| shape_err("gpu norm", "x", "rank >= 1", &t.shape))?;
        let wt = w.map(|w| self.get(w).cloned()).transpose()?;
        let bt = b.map(|b| self.get(b).cloned()).transpose()?;
        for (name, p) in [("weight", &wt), ("bias", &bt)] {
            if let Some(p) = p {
                if p.shape != [d] {
                    return Err(shape_err("gpu norm", name, format!("[{d}]"), &p.shape));
                }
            }
        }
        let rows = t.numel() / d.max(1);
        let out = self.dev.empty(t.numel(), &t.shape);
        let wb = wt.as_ref().map(|x| x.buf.clone()).unwrap_or_else(|| t.buf.clone());
        let bb = bt.as_ref().map(|x| x.buf.clone()).unwrap_or_else(|| t.buf.clone());
        let p = params(&[u(rows), u(d), eps.to_bits(), center as u32, wt.is_some() as u32, bt.is_some() as u32]);
        self.dev.dispatch("norm", p, &[(1, &t.buf), (2, &wb), (3, &bb), (4, &out.buf)], rows, None)?;
        Ok(self.push(out))
    }

    fn modulation(&mut self, mode: u32, x: Var, m1: Var, m2: Var) -> Result<Var> {
        let (tx, t1, t2) = (self.get(x)?.clone(), self.get(m1)?.clone(), self.get(m2)?.clone());
        let [b, t, d] = tx.shape[..] else {
            return Err(shape_err("gpu modulate", "x", "[B, T, D]", &tx.shape));
        };
        let mt = match t1.shape[..] {
            [mb, mt, md] if mb == b && md == d && (mt == t || mt == 1) => mt,
            _ => return Err(shape_err("gpu modulate", "shift/gate", format!("[{b}, {t} or 1, {d}]"), &t1.shape)),
        };
        let want2 = if mode == 0 { t1.shape.clone() } else { tx.shape.clone() };
        if t2.shape != want2 {
            return Err(shape_err("gpu modulate", "scale/y", format!("{want2:?}"), &t2.shape));
        }
        let out = self.dev.empty(tx.numel(), &tx.shape);
        self.dev.dispatch(
            "modulate",
            params(&[u(b), u(t), u(d), u(mt), mode]),
            &[(1, &tx.buf), (2, &t1.buf), (3, &t2.buf), (4, &out.buf)],
            Self::elementwise_groups(tx.numel()),
            None,
        )?;
        Ok(self.push(out))
    }
}

impl ForwardOps for GpuGraph<'_> {
    fn param(&mut self, store: &ParamStore, id: ParamId) -> Result<Var> {
        let t = self
            .weights
            .map
            .get(&id)
            .cloned()
            .ok_or_else(|| EngineError::UnknownParam(store.name(id).map(|s| s.to_string()).unwrap_or_default()))?;
        Ok(self.push(t))
    }
    fn constant(&mut self, name: &str, t: Tensor) -> Result<Var> {
        t.check_finite(name, "gpu input")?;
        let g = self.dev.upload(&t);
        Ok(self.push(g))
    }
    fn shape_of(&self, v: Var) -> Result<Vec<usize>> {
        Ok(self.get(v)?.shape.clone())
    }
    fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Result<Var> {
        let (tx, tw) = (self.get(x)?.clone(), self.get(w)?.clone());
        let [dout, din] = tw.shape[..] else {
            return Err(shape_err("gpu linear", "weight", "[Dout, Din]", &tw.shape));
        };
        if tx.shape.last() != Some(&din) {
            return Err(shape_err("gpu linear", "input", format!("[.., {din}]"), &tx.shape));
        }
        let bt = b.map(|b| self.get(b).cloned()).transpose()?;
        if let Some(bt) = &bt {
            if bt.shape != [dout] {
                return Err(shape_err("gpu linear", "bias", format!("[{dout}]"), &bt.shape));
            }
        }
        let n = tx.numel() / din.max(1);
        let mut shape = tx.shape.clone();
        if let Some(l) = shape.last_mut() {
            *l = dout;
        }
        let out = self.dev.empty(n * dout, &shape);
        let bb = bt.as_ref().map(|t| t.buf.clone()).unwrap_or_else(|| tw.buf.clone());
        let p = params(&[u(n), u(dout), u(din), 0, 0, 0, 1, bt.is_some() as u32]);
        self.dev.dispatch(
            "matmul",
            p,
            &[(1, &tx.buf), (2, &tw.buf), (3, &bb), (4, &out.buf)],
            0,
            Some([u(dout.div_ceil(16)), u(n.div_ceil(16)), 1]),
        )?;
        Ok(self.push(out))
    }
    fn layer_norm(&mut self, x: Var, w: Option<Var>, b: Option<Var>, eps: f32) -> Result<Var> {
        self.norm(x, w, b, eps, true)
    }
    fn rms_norm(&mut self, x: Var, w: Option<Var>, eps: f32) -> Result<Var> {
        self.norm(x, w, None, eps, false)
    }
    fn modulate(&mut self, x: Var, shift: Var, scale: Var) -> Result<Var> {
        self.modulation(0, x, shift, scale)
    }
    fn gated_add(&mut self, x: Var, gate: Var, y: Var) -> Result<Var> {
        self.modulation(1, x, gate, y)
    }
    fn rope(&mut self, x: Var, heads: usize, rope: &Rope3d) -> Result<Var> {
        let t = self.get(x)?.clone();
        let [b, tt, w] = t.shape[..] else {
            return Err(shape_err("gpu rope", "x", "[B, T, H·Dh]", &t.shape));
        };
        if tt != rope.tokens() || heads == 0 || w != heads * rope.head_dim() {
            return Err(shape_err(
                "gpu rope",
                "x",
                format!("[B, {}, {heads}·{}]", rope.tokens(), rope.head_dim()),
                &t.shape,
            ));
        }
        let cs = self.dev.upload(&Tensor::from_vec(rope.cos().to_vec(), &[rope.cos().len()])?);
        let sn = self.dev.upload(&Tensor::from_vec(rope.sin().to_vec(), &[rope.sin().len()])?);
        let out = self.dev.empty(t.numel(), &t.shape);
        let n = b * tt * heads * rope.head_dim() / 2;
        self.dev.dispatch(
            "rope",
            params(&[u(b * tt), u(tt), u(heads), u(rope.head_dim())]),
            &[(1, &t.buf), (2, &cs.buf), (3, &sn.buf), (4, &out.buf)],
            Self::elementwise_groups(n),
            None,
        )?;
        Ok(self.push(out))
    }
    fn attention(&mut self, q: Var, k: Var, v: Var, heads: usize, mask: &AttnMask, scale: Option<f32>) -> Result<Var> {
        let (tq, tk, tv) = (self.get(q)?.clone(), self.get(k)?.clone(), self.get(v)?.clone());
        let [b, nq, w] = tq.shape[..] else {
            return Err(shape_err("gpu attention", "q", "[B, Tq, H·Dh]", &tq.shape));
        };
        if heads == 0 || w % heads != 0 || w / heads > 128 {
            return Err(invalid("gpu attention", format!("width {w} must split into {heads} heads of at most 128")));
        }
        let dh = w / heads;
        let nk = match tk.shape[..] {
            [kb, nk, kw] if kb == b && kw == w => nk,
            _ => return Err(shape_err("gpu attention", "k", format!("[{b}, Tk, {w}]"), &tk.shape)),
        };
        if tv.shape != tk.shape {
            return Err(shape_err("gpu attention", "v", format!("{:?}", tk.shape), &tv.shape));
        }
        let (mode, groups, words): (u32, usize, Vec<u32>) = match mask {
            AttnMask::None => (0, 0, vec![0]),
            AttnMask::Dense { tq: a, tk: c, allowed } => {
                if *a != nq || *c != nk {
                    return Err(invalid("gpu attention", "mask does not match Tq, Tk"));
                }
                (1, 0, allowed.iter().map(|x| *x as u32).collect())
            }
            AttnMask::Groups { q_group, k_group, groups, table } => {
                if q_group.len() != nq || k_group.len() != nk {
                    return Err(invalid("gpu attention", "mask does not match Tq, Tk"));
                }
                let mut v: Vec<u32> = q_group.to_vec();
                v.extend(k_group.iter());
                v.extend(table.iter().map(|x| *x as u32));
                (2, *groups, v)
            }
        };
        let mb = self.dev.upload_u32(&words);
        let scale = scale.unwrap_or(1.0 / (dh as f32).sqrt());
        let out = self.dev.empty(tq.numel(), &tq.shape);
        let p = params(&[u(b), u(nq), u(nk), u(heads), u(dh), scale.to_bits(), mode, u(groups)]);
        self.dev.dispatch(
            "attention",
            p,
            &[(1, &tq.buf), (2, &tk.buf), (3, &tv.buf), (4, &mb), (5, &out.buf)],
            (b * heads * nq).div_ceil(64),
            None,
        )?;
        Ok(self.push(out))
    }
    fn add(&mut self, a: Var, b: Var) -> Result<Var> {
        self.binary(0, a, b)
    }
    fn sub(&mut self, a: Var, b: Var) -> Result<Var> {
        GpuGraph::sub(self, a, b)
    }
    fn mul(&mut self, a: Var, b: Var) -> Result<Var> {
        GpuGraph::mul(self, a, b)
    }
    fn narrow(&mut self, x: Var, axis: isize, start: usize, len: usize) -> Result<Var> {
        let t = self.get(x)?.clone();
        let r = t.shape.len() as isize;
        let a = if axis < 0 { axis + r } else { axis };
        if a < 0 || a >= r {
            return Err(invalid("gpu narrow", format!("axis {axis} out of range")));
        }
        let a = a as usize;
        if start + len > t.shape[a] {
            return Err(invalid("gpu narrow", "range out of bounds"));
        }
        let outer: usize = t.shape[..a].iter().product();
        let inner: usize = t.shape[a + 1..].iter().product();
        let mut shape = t.shape.clone();
        shape[a] = len;
        let out = self.dev.empty(outer * len * inner, &shape);
        self.dev.dispatch(
            "narrow",
            params(&[u(outer), u(len), u(inner), u(t.shape[a]), u(start)]),
            &[(1, &t.buf), (5, &out.buf)],
            Self::elementwise_groups(outer * len * inner),
            None,
        )?;
        Ok(self.push(out))
    }
    fn embedding(&mut self, table: Var, ids: &[usize], ids_shape: &[usize]) -> Result<Var> {
        self.gpu_embedding(table, ids, ids_shape)
    }
    fn concat(&mut self, xs: &[Var], axis: isize) -> Result<Var> {
        let ts: Vec<GpuTensor> = xs.iter().map(|v| self.get(*v).cloned()).collect::<Result<_>>()?;
        let Some(first) = ts.first() else {
            return Err(invalid("gpu concat", "no inputs"));
        };
        let r = first.shape.len() as isize;
        let a = if axis < 0 { axis + r } else { axis };
        if a < 0 || a >= r {
            return Err(invalid("gpu concat", format!("axis {axis} out of range")));
        }
        let a = a as usize;
        let mut shape = first.shape.clone();
        shape[a] = 0;
        for t in &ts {
            let ok = t.shape.len() == first.shape.len()
                && t.shape.iter().zip(&first.shape).enumerate().all(|(i, (x, y))| i == a || x == y);
            if !ok {
                return Err(shape_err("gpu concat", "xs", format!("{:?} outside axis {a}", first.shape), &t.shape));
            }
            shape[a] += t.shape[a];
        }
        let outer: usize = shape[..a].iter().product();
        let inner: usize = shape[a + 1..].iter().product();
        let out = self.dev.empty(numel_of(&shape), &shape);
        let mut start = 0;
        for t in &ts {
            let len = t.shape[a];
            if len > 0 && outer * inner > 0 {
                self.dev.dispatch(
                    "place",
                    params(&[u(outer), u(len), u(inner), u(shape[a]), u(start)]),
                    &[(1, &t.buf), (5, &out.buf)],
                    Self::elementwise_groups(outer * len * inner),
                    None,
                )?;
            }
            start += len;
        }
        Ok(self.push(out))
    }
    fn reshape(&mut self, x: Var, shape: &[usize]) -> Result<Var> {
        let t = self.get(x)?.clone();
        if numel_of(shape) != t.numel() {
            return Err(shape_err("gpu reshape", "x", format!("{} elements", numel_of(shape)), &t.shape));
        }
        Ok(self.push(GpuTensor { buf: t.buf, shape: shape.to_vec() }))
    }
    fn gelu_tanh(&mut self, x: Var) -> Result<Var> {
        self.unary(0, x, 0.0, 0.0)
    }
    fn silu(&mut self, x: Var) -> Result<Var> {
        self.unary(1, x, 0.0, 0.0)
    }
    fn adaln_chunk(&mut self, e: Var, modulation: Var, i: usize) -> Result<Var> {
        let es = self.get(e)?.shape.clone();
        let [b, t, c, d] = es[..] else {
            return Err(shape_err("gpu adaln_chunk", "e", "[B, T, C, D]", &es));
        };
        if self.get(modulation)?.shape != [1, c, d] || i >= c {
            return Err(shape_err(
                "gpu adaln_chunk",
                "modulation",
                format!("[1, {c}, {d}], chunk < {c}"),
                &self.get(modulation)?.shape.clone(),
            ));
        }
        let ec = self.narrow(e, 2, i, 1)?;
        let ec = self.reshape(ec, &[b, t, d])?;
        let mc = self.narrow(modulation, 1, i, 1)?;
        self.add(ec, mc)
    }
}
