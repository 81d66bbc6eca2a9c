//! Builds pipelines from TOML with small test implementations of every core trait, to show
//! that the traits are implementable and object-safe, and that config mistakes are reported with
//! the file, the key and the expectation — never a panic.

use std::path::PathBuf;
use std::sync::Arc;
use zima_core::array::Array;
use zima_core::config::{ComponentParams, ConfigError, PipelineConfig};
use zima_core::distill::{Branch, DistillReport, DistillSchedule, Distiller, TrainBatch};
use zima_core::embodiment::{
    check_native, ActionKind, ActionSpec, DimLimit, Embodiment, EmbodimentError, Limits, NativeChunk,
};
use zima_core::model::{
    ActionHead, FastRequest, Guidance, LayerKv, ModelError, SlowOutput, SlowRequest, TextEncoder, Tokenizer, WorldModel,
};
use zima_core::observation::{CameraRole, Timestamp, ViewMask};
use zima_core::plugin::{BuildContext, Plugin, Registry, RegistryError};
use zima_core::scheduler::{self, check_velocity, SamplerRun, Scheduler, SchedulerError};
use zima_core::slots::{Slot, SlotUse, SLOT_DIM};
use zima_core::vectors::{ActionChunk, StateVec};

// ---------- test components ----------

/// Two revolute joints in the left-arm slot plus a gripper.
struct Planar2 {
    rate: f64,
}

impl Embodiment for Planar2 {
    fn name(&self) -> &str {
        "planar2"
    }
    fn slot_uses(&self) -> Vec<SlotUse> {
        vec![SlotUse::prefix(Slot::LeftArm, 2), SlotUse::full(Slot::LeftGripper)]
    }
    fn camera_roles(&self) -> Vec<CameraRole> {
        vec![CameraRole::Exterior1, CameraRole::Wrist]
    }
    fn control_rate_hz(&self) -> f64 {
        self.rate
    }
    fn state_names(&self) -> Vec<String> {
        vec!["j1".into(), "j2".into(), "grip".into()]
    }
    fn action_spec(&self) -> ActionSpec {
        ActionSpec {
            dims: vec![
                ActionKind::JointPosition { joint: "j1".into() },
                ActionKind::JointPosition { joint: "j2".into() },
                ActionKind::Gripper { gripper: "grip".into() },
            ],
        }
    }
    fn encode_state(&self, native: &[f64]) -> Result<StateVec, EmbodimentError> {
        check_native("planar2", "state", native, 3)?;
        let mut s = StateVec::zeros(self.mask());
        s.values[20] = native[0] as f32;
        s.values[21] = native[1] as f32;
        s.values[9] = native[2] as f32;
        Ok(s)
    }
    fn decode_state(&self, s: &StateVec) -> Result<Vec<f64>, EmbodimentError> {
        Ok(vec![s.values[20] as f64, s.values[21] as f64, s.values[9] as f64])
    }
    fn encode_actions(&self, native: &NativeChunk, _cur: &[f64]) -> Result<ActionChunk, EmbodimentError> {
        let states: Result<Vec<_>, _> = (0..native.horizon()).map(|h| self.encode_state(native.step(h))).collect();
        ActionChunk::from_states(&states?)
            .map_err(|e| EmbodimentError::Other { embodiment: "planar2".into(), message: e.to_string() })
    }
    fn decode_actions(&self, c: &ActionChunk, _cur: &[f64]) -> Result<NativeChunk, EmbodimentError> {
        let mut values = Vec::new();
        for h in 0..c.horizon() {
            values.extend(self.decode_state(&c.step_state(h))?);
        }
        Ok(NativeChunk { dim: 3, values })
    }
    fn limits(&self) -> Limits {
        let lim = |n: &str, lo: f64, hi: f64| DimLimit {
            name: n.into(),
            lower: lo,
            upper: hi,
            velocity: 1.0,
            acceleration: 5.0,
        };
        Limits { dims: vec![lim("j1", -3.0, 3.0), lim("j2", -2.0, 2.0), lim("grip", 0.0, 1.0)], workspace: vec![] }
    }
}

/// Spatial average pooling by `stride`, no temporal stride, 3 latent channels.
struct Pool {
    stride: usize,
}

impl Tokenizer for Pool {
    fn name(&self) -> &str {
        "pool"
    }
    fn strides(&self) -> (usize, usize, usize) {
        (1, self.stride, self.stride)
    }
    fn latent_channels(&self) -> usize {
        3
    }
    fn encode(&self, video: &Array) -> Result<Array, ModelError> {
        let s = video.shape();
        let bad = || ModelError::Shape {
            model: "pool".into(),
            input: "video".into(),
            got: s.to_vec(),
            expected: format!("[T, 3, H, W] with H, W divisible by {}", self.stride),
        };
        if s.len() != 4 || s[1] != 3 || !s[2].is_multiple_of(self.stride) || !s[3].is_multiple_of(self.stride) {
            return Err(bad());
        }
        let (t, h, w, k) = (s[0], s[2] / self.stride, s[3] / self.stride, self.stride);
        let mut out = Array::zeros(&[3, t, h, w]);
        let d = video.data();
        for f in 0..t {
            for c in 0..3 {
                for y in 0..h * k {
                    for x in 0..w * k {
                        let v = d[((f * 3 + c) * s[2] + y) * s[3] + x];
                        out.data_mut()[((c * t + f) * h + y / k) * w + x / k] += v / (k * k) as f32;
                    }
                }
            }
        }
        Ok(out)
    }
    fn decode(&self, latents: &Array) -> Result<Array, ModelError> {
        let s = latents.shape().to_vec();
        let (t, h, w, k) = (s[1], s[2], s[3], self.stride);
        let mut out = Array::zeros(&[t, 3, h * k, w * k]);
        for f in 0..t {
            for c in 0..3 {
                for y in 0..h * k {
                    for x in 0..w * k {
                        out.data_mut()[((f * 3 + c) * h * k + y) * w * k + x] =
                            latents.data()[((c * t + f) * h + y / k) * w + x / k];
                    }
                }
            }
        }
        Ok(out)
    }
}

/// One 4-D embedding per byte.
struct Bytes;

impl TextEncoder for Bytes {
    fn name(&self) -> &str {
        "bytes"
    }
    fn width(&self) -> usize {
        4
    }
    fn encode(&self, text: &str) -> Result<Array, ModelError> {
        let mut data = Vec::new();
        for b in text.bytes() {
            data.extend([b as f32 / 255.0, (b % 2) as f32, 1.0, 0.0]);
        }
        Array::new(vec![text.len(), 4], data)
            .map_err(|e| ModelError::Backend { model: "bytes".into(), message: e.to_string() })
    }
}

/// Predicts "nothing changes"; exports the context as every layer's K/V.
struct Persistence {
    layers: usize,
}

impl WorldModel for Persistence {
    fn name(&self) -> &str {
        "persistence"
    }
    fn guidance_layers(&self) -> usize {
        self.layers
    }
    fn horizon(&self) -> usize {
        4
    }
    fn rollout(&self, req: &SlowRequest<'_>, sched: &dyn Scheduler) -> Result<SlowOutput, ModelError> {
        let target = req.context.data().to_vec();
        // Flow matching towards the context: v = ε − x₀ with x₀ = context.
        let mut x: Vec<f32> =
            (0..target.len()).map(|i| ((i * 7919 + req.seed as usize) % 13) as f32 / 6.0 - 1.0).collect();
        let mut steps = Vec::new();
        scheduler::sample(sched, req.steps, &mut x, |xt, sigma| {
            let kv = Array::new(vec![1, xt.len()], xt.to_vec()).map_err(|e| e.to_string())?;
            steps.push(vec![LayerKv { k: kv.clone(), v: kv }; self.layers]);
            // ε̂ from x_t = (1−σ)x₀ + σε  →  v = (x_t − x₀)/σ
            Ok(xt.iter().zip(&target).map(|(a, b)| (a - b) / sigma.max(1e-6)).collect())
        })
        .map_err(|e| ModelError::Backend { model: "persistence".into(), message: e.to_string() })?;
        let video = Array::new(req.context.shape().to_vec(), x)
            .map_err(|e| ModelError::Backend { model: "persistence".into(), message: e.to_string() })?;
        Ok(SlowOutput {
            video,
            actions: None,
            guidance: Arc::new(Guidance {
                model: "persistence".into(),
                steps,
                positions: vec![],
                valid: vec![],
                observed_at: req.observed_at,
                sequence: 0,
            }),
        })
    }
}

/// Holds the state (zero relative action) after the committed prefix.
struct Hold;

impl ActionHead for Hold {
    fn name(&self) -> &str {
        "hold"
    }
    fn horizon(&self) -> usize {
        4
    }
    fn uses_guidance(&self) -> bool {
        true
    }
    fn predict(&self, req: &FastRequest<'_>, _s: &dyn Scheduler) -> Result<ActionChunk, ModelError> {
        if let Some(g) = req.guidance {
            if g.model != "persistence" {
                return Err(ModelError::Invalid {
                    model: "hold".into(),
                    message: format!("guidance from {}", g.model),
                });
            }
        }
        let mut c = ActionChunk::zeros(self.horizon(), req.state.mask);
        for (h, p) in req.prefix.iter().enumerate().take(self.horizon()) {
            c.step_mut(h).copy_from_slice(&p.values);
        }
        Ok(c)
    }
}

/// Euler on a linear σ grid.
struct Euler;

struct EulerRun {
    sigmas: Vec<f32>,
    i: usize,
}

impl Scheduler for Euler {
    fn name(&self) -> &str {
        "euler"
    }
    fn sigmas(&self, steps: usize) -> Vec<f32> {
        (0..=steps).map(|i| 1.0 - i as f32 / steps.max(1) as f32).collect()
    }
    fn start(&self, steps: usize) -> Result<Box<dyn SamplerRun>, SchedulerError> {
        if steps == 0 {
            return Err(SchedulerError::NoSteps { scheduler: "euler".into() });
        }
        Ok(Box::new(EulerRun { sigmas: self.sigmas(steps), i: 0 }))
    }
}

impl SamplerRun for EulerRun {
    fn sigma(&self) -> Option<f32> {
        (self.i + 1 < self.sigmas.len()).then(|| self.sigmas[self.i])
    }
    fn steps_done(&self) -> usize {
        self.i
    }
    fn step(&mut self, v: &[f32], x: &mut [f32]) -> Result<(), SchedulerError> {
        if self.i + 1 >= self.sigmas.len() {
            return Err(SchedulerError::Finished { scheduler: "euler".into(), steps: self.i });
        }
        check_velocity("euler", self.i, v, x)?;
        let dt = self.sigmas[self.i + 1] - self.sigmas[self.i];
        for (xi, vi) in x.iter_mut().zip(v) {
            *xi += dt * vi;
        }
        self.i += 1;
        Ok(())
    }
}

/// Counts updates.
struct Copy {
    step: u64,
}

impl Distiller for Copy {
    fn name(&self) -> &str {
        "copy"
    }
    fn branch(&self) -> Branch {
        Branch::Slow
    }
    fn schedule(&self) -> DistillSchedule {
        DistillSchedule::default()
    }
    fn update(&mut self, batch: &TrainBatch) -> Result<DistillReport, ModelError> {
        self.step += 1;
        Ok(DistillReport { step: self.step, generator_loss: batch.samples.len() as f32, fake_score_loss: 0.0 })
    }
}

// ---------- plugins ----------

struct ModelsPlugin;
impl Plugin for ModelsPlugin {
    fn name(&self) -> &str {
        "test-models"
    }
    fn dependencies(&self) -> Vec<String> {
        vec!["test-robots".into()]
    }
    fn build(&self, r: &mut Registry) -> Result<(), RegistryError> {
        // Declared dependency: the robots plugin must have run first.
        if r.names::<dyn Embodiment>().is_empty() {
            return Err(RegistryError::Build { plugin: "test-models".into(), message: "robots missing".into() });
        }
        r.register::<dyn Tokenizer>("pool", |p: &ComponentParams, _: &BuildContext<'_>| {
            p.check_keys(&["stride"])?;
            let stride: usize = p.get_or("stride", 2)?;
            if stride == 0 {
                return Err(p.invalid("stride", "must be at least 1"));
            }
            Ok(Box::new(Pool { stride }))
        })?;
        r.register::<dyn TextEncoder>("bytes", |_, _| Ok(Box::new(Bytes)))?;
        r.register::<dyn WorldModel>("persistence", |p, ctx| {
            // The world model sees the tokenizer built before it.
            if ctx.tokenizer.is_none() {
                return Err(p.invalid("component", "persistence needs a [tokenizer]"));
            }
            Ok(Box::new(Persistence { layers: p.get("layers")? }))
        })?;
        r.register::<dyn ActionHead>("hold", |_, _| Ok(Box::new(Hold)))?;
        r.register::<dyn Scheduler>("euler", |p, _| {
            p.check_keys(&["steps"])?;
            let _steps: usize = p.get("steps")?;
            Ok(Box::new(Euler))
        })?;
        r.register::<dyn Distiller>("copy", |_, _| Ok(Box::new(Copy { step: 0 })))
    }
}

struct RobotsPlugin;
impl Plugin for RobotsPlugin {
    fn name(&self) -> &str {
        "test-robots"
    }
    fn build(&self, r: &mut Registry) -> Result<(), RegistryError> {
        r.register::<dyn Embodiment>("planar2", |p, _| Ok(Box::new(Planar2 { rate: p.get_or("rate_hz", 10.0)? })))
    }
}

fn registry() -> Registry {
    // Listed in the "wrong" order: dependency order must come from the declaration.
    Registry::with_plugins(vec![Box::new(ModelsPlugin), Box::new(RobotsPlugin)]).expect("plugins")
}

fn config(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/configs").join(name)
}

// ---------- tests ----------

#[test]
fn builds_every_role_from_toml_and_runs_it() {
    let reg = registry();
    assert_eq!(reg.plugins(), ["test-robots", "test-models"]);
    assert_eq!(reg.provider::<dyn Scheduler>("euler"), Some("test-models"));
    assert_eq!(reg.catalogue().len(), 7);

    let cfg = PipelineConfig::from_file(&config("good.toml")).expect("config");
    assert_eq!(cfg.name, "toy");
    assert!(cfg.check_sections(&["runtime"]).is_ok());
    assert!(matches!(cfg.check_sections(&[]), Err(ConfigError::UnknownKey { ref key, .. }) if key == "runtime"));
    assert_eq!(cfg.section("runtime").expect("runtime").get::<u32>("control_hz").expect("hz"), 30);

    let mut p = reg.build_pipeline(&cfg).expect("pipeline");
    let emb = p.require(&p.embodiment, "embodiment", "test").expect("embodiment");
    assert_eq!(emb.control_rate_hz(), 15.0);
    assert_eq!(emb.mask().count(), 3);
    let native = [0.3, -0.2, 0.7];
    let s = emb.encode_state(&native).expect("encode");
    assert_eq!(
        emb.decode_state(&s).expect("decode"),
        vec![0.30000001192092896, -0.20000000298023224, 0.699999988079071]
    );
    assert!(matches!(emb.encode_state(&[0.0, f64::NAN, 0.0]), Err(EmbodimentError::NonFinite { index: 1, .. })));
    // Relative round trip through the provided methods.
    let chunk = NativeChunk { dim: 3, values: vec![0.5, 0.1, 1.0, 0.6, 0.0, 1.0] };
    let rel = emb.encode_actions_relative(&chunk, &native).expect("rel");
    assert!((rel.step(0)[20] - 0.2).abs() < 1e-6, "joint delta q_h − q0");
    assert_eq!(rel.step(0)[9], 1.0, "gripper absolute");
    let back = emb.decode_actions_relative(&rel, &native).expect("back");
    for (a, b) in back.values.iter().zip(&chunk.values) {
        assert!((a - b).abs() < 1e-6);
    }

    let tok = p.tokenizer.as_deref().expect("tokenizer");
    let video = Array::new(vec![2, 3, 4, 4], (0..96).map(|i| i as f32 / 96.0).collect()).expect("video");
    let lat = tok.encode(&video).expect("encode");
    assert_eq!(lat.shape(), &[3, 2, 2, 2]);
    assert_eq!(tok.decode(&lat).expect("decode").shape(), video.shape());
    assert_eq!(tok.latent_frames(9), 9);
    assert!(tok.encode(&Array::zeros(&[1, 3, 3, 4])).is_err());

    let text = p.text_encoder.as_deref().expect("text").encode("pick").expect("text");
    let wm = p.world_model.as_deref().expect("wm");
    let sched = p.scheduler.as_deref().expect("scheduler");
    let out = wm
        .rollout(
            &SlowRequest {
                context: &lat,
                view_mask: ViewMask::ALL,
                state: Some(&s),
                text: &text,
                steps: 4,
                seed: 1,
                observed_at: Timestamp(5),
            },
            sched,
        )
        .expect("rollout");
    // Euler on the exact velocity field lands on the target.
    for (a, b) in out.video.data().iter().zip(lat.data()) {
        assert!((a - b).abs() < 1e-5);
    }
    assert_eq!(out.guidance.steps.len(), 4);
    assert_eq!(out.guidance.layers(), 3);
    assert_eq!(out.guidance.for_step(10).map(|l| l.len()), Some(3));

    let head = p.action_head.as_deref().expect("head");
    let prefix = vec![s.clone()];
    let chunk = head
        .predict(
            &FastRequest {
                observation: &lat,
                view_mask: ViewMask::ALL,
                state: &s,
                text: &text,
                guidance: Some(&out.guidance),
                prefix: &prefix,
                steps: 2,
                seed: 0,
            },
            sched,
        )
        .expect("predict");
    assert_eq!(chunk.horizon(), 4);
    assert_eq!(chunk.step(0), &s.values[..], "committed prefix kept");
    assert_eq!(chunk.step(1).len(), SLOT_DIM);

    let d = p.distiller.as_mut().expect("distiller");
    assert_eq!(d.update(&TrainBatch::default()).expect("update").step, 1);
    assert_eq!(d.schedule().student_steps, 2);
}

fn err_of(name: &str) -> ConfigError {
    let reg = registry();
    match PipelineConfig::from_file(&config(name)) {
        Err(e) => e,
        Ok(cfg) => match reg.build_pipeline(&cfg) {
            Err(e) => e,
            Ok(_) => panic!("{name} should fail"),
        },
    }
}

#[test]
fn unknown_component_lists_the_registered_ones() {
    let e = err_of("unknown_component.toml");
    let msg = e.to_string();
    assert!(
        matches!(e, ConfigError::UnknownComponent { ref name, ref registered, .. }
        if name == "unipc" && registered == &["euler".to_string()]),
        "{msg}"
    );
    assert!(msg.contains("unknown_component.toml") && msg.contains("`scheduler.component`"), "{msg}");
    assert!(msg.contains("registered: [euler]"), "{msg}");
}

#[test]
fn wrong_type_names_file_key_and_expectation() {
    let e = err_of("wrong_type.toml");
    let msg = e.to_string();
    assert!(matches!(e, ConfigError::WrongType { ref key, .. } if key == "scheduler.steps"), "{msg}");
    assert!(msg.contains("wrong_type.toml") && msg.contains("usize") && msg.contains("\"four\""), "{msg}");
}

#[test]
fn missing_keys_and_sections() {
    let e = err_of("missing_key.toml");
    assert!(matches!(e, ConfigError::MissingKey { ref key, .. } if key == "world_model.layers"), "{e}");
    let e = err_of("missing_component.toml");
    assert!(matches!(e, ConfigError::MissingKey { ref key, .. } if key == "tokenizer.component"), "{e}");
    // The world model refuses to build without a tokenizer (context check).
    let cfg = PipelineConfig::from_str_named("[world_model]\ncomponent = \"persistence\"\nlayers = 1\n", "wm.toml")
        .expect("parse");
    let e = registry().build_pipeline(&cfg).err().expect("needs tokenizer");
    assert!(e.to_string().contains("persistence needs a [tokenizer]"), "{e}");
    // A command requiring a role the config lacks.
    let p =
        registry().build_pipeline(&PipelineConfig::from_str_named("", "empty.toml").expect("parse")).expect("empty");
    let e = p.require(&p.action_head, "action_head", "`zima run` needs a Fast head").err().expect("missing");
    assert!(e.to_string().contains("empty.toml: missing key `action_head`"), "{e}");
}

#[test]
fn unknown_keys_syntax_and_io_errors() {
    let e = err_of("unknown_key.toml");
    assert!(matches!(e, ConfigError::UnknownKey { ref key, .. } if key == "scheduler.stpes"), "{e}");
    let e = err_of("syntax.toml");
    assert!(matches!(e, ConfigError::Syntax { line: 3 | 4, .. }), "{e}");
    let e = err_of("does_not_exist.toml");
    assert!(matches!(e, ConfigError::Io { .. }) && e.to_string().contains("does_not_exist.toml"), "{e}");
}

struct Named(&'static str, Vec<String>);
impl Plugin for Named {
    fn name(&self) -> &str {
        self.0
    }
    fn dependencies(&self) -> Vec<String> {
        self.1.clone()
    }
    fn build(&self, r: &mut Registry) -> Result<(), RegistryError> {
        if self.0 == "dup" {
            r.register::<dyn Scheduler>("euler", |_, _| Ok(Box::new(Euler)))?;
        }
        Ok(())
    }
}

#[test]
fn plugin_dependency_errors() {
    let e = Registry::with_plugins(vec![Box::new(Named("a", vec!["zz".into()]))]).err().expect("missing dep");
    assert!(matches!(e, RegistryError::MissingDependency { ref dependency, .. } if dependency == "zz"), "{e}");
    let e = Registry::with_plugins(vec![
        Box::new(Named("a", vec!["b".into()])),
        Box::new(Named("b", vec!["c".into()])),
        Box::new(Named("c", vec!["a".into()])),
    ])
    .err()
    .expect("cycle");
    assert_eq!(e, RegistryError::DependencyCycle(vec!["a".into(), "b".into(), "c".into(), "a".into()]));
    let e =
        Registry::with_plugins(vec![Box::new(Named("a", vec![])), Box::new(Named("a", vec![]))]).err().expect("dup");
    assert_eq!(e, RegistryError::DuplicatePlugin("a".into()));
    let mut reg = registry();
    let e = reg.add_plugins(vec![Box::new(Named("dup", vec!["test-models".into()]))]).expect_err("dup component");
    assert!(
        matches!(e, RegistryError::DuplicateComponent { kind: "scheduler", ref first, .. } if first == "test-models"),
        "{e}"
    );
}

// ---------- extension roles ----------

/// A role this test crate defines (as the runtime defines its robot I/O).
trait Probe: Send + Sync {
    fn id(&self) -> u32;
}

impl zima_core::plugin::ComponentKind for dyn Probe {
    const KIND: &'static str = "probe";
    fn factories(r: &Registry) -> Option<&zima_core::plugin::Factories<Self>> {
        r.extension::<Self>()
    }
    fn factories_mut(r: &mut Registry) -> Option<&mut zima_core::plugin::Factories<Self>> {
        r.extension_mut::<Self>()
    }
}

/// A second one, to show that two extension roles do not share factories.
trait Gauge: Send + Sync {}

impl zima_core::plugin::ComponentKind for dyn Gauge {
    const KIND: &'static str = "gauge";
    fn factories(r: &Registry) -> Option<&zima_core::plugin::Factories<Self>> {
        r.extension::<Self>()
    }
    fn factories_mut(r: &mut Registry) -> Option<&mut zima_core::plugin::Factories<Self>> {
        r.extension_mut::<Self>()
    }
}

struct FixedProbe(u32);
impl Probe for FixedProbe {
    fn id(&self) -> u32 {
        self.0
    }
}

struct ProbePlugin;
impl Plugin for ProbePlugin {
    fn name(&self) -> &str {
        "probes"
    }
    fn build(&self, r: &mut Registry) -> Result<(), RegistryError> {
        r.register::<dyn Probe>("fixed", |p, _| Ok(Box::new(FixedProbe(p.get_or("id", 7)?))))
    }
}

#[test]
fn an_extension_role_registers_builds_and_lists_like_a_core_role() -> Result<(), Box<dyn std::error::Error>> {
    let mut reg = Registry::with_plugins(vec![Box::new(ProbePlugin)])?;
    assert_eq!(reg.names::<dyn Probe>(), ["fixed"]);
    assert!(reg.names::<dyn Gauge>().is_empty(), "another extension role sees no probe");
    assert_eq!(reg.provider::<dyn Probe>("fixed"), Some("probes"));
    assert!(reg.catalogue().contains(&("probe", "fixed".to_string(), "probes".to_string())));
    let table: toml::Table = "component = \"fixed\"\nid = 3".parse()?;
    let built = reg.build::<dyn Probe>(&ComponentParams::new("t.toml", "probe", table), &BuildContext::default())?;
    assert_eq!(built.id(), 3);
    // an unknown name names the role and what is registered
    let table: toml::Table = "component = \"laser\"".parse()?;
    match reg.build::<dyn Probe>(&ComponentParams::new("t.toml", "probe", table), &BuildContext::default()) {
        Err(e @ ConfigError::UnknownComponent { .. }) => {
            let m = e.to_string();
            assert!(m.contains("probe") && m.contains("laser") && m.contains("fixed"), "{m}");
        }
        Err(e) => return Err(format!("wrong error: {e}").into()),
        Ok(_) => return Err("an unknown probe was built".into()),
    }
    // a second factory of one name is refused, naming both registrants
    let again = reg.register::<dyn Probe>("fixed", |_, _| Ok(Box::new(FixedProbe(0))));
    assert!(matches!(again, Err(RegistryError::DuplicateComponent { kind: "probe", .. })), "{again:?}");
    Ok(())
}
