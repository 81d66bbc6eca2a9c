//! A model from outside zima trained by `zima train`'s runner: a plugin registers a trainer
//! (role `trainer`) under its component's name, and a stage config naming that component in
//! `[action_head]` trains it — data, checkpoints, exact resume and the written model come from
//! the runner. A component without a trainer is refused with the registered trainers named.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{rows, sim_data};
use std::path::{Path, PathBuf};
use zima_core::plugin::{Plugin, Registry, RegistryError};
use zima_models::config::Config;
use zima_models::engine::optim::{AdamW, AdamWConfig};
use zima_models::engine::{Cpu, Graph, ParamStore, Tensor};
use zima_train::data::PackedClip;
use zima_train::train::runner::RunnerError;
use zima_train::train::{ModelTrainer, Stage, StageSetup, StageTrainer, StepData, StepResult};

/// A linear map from the normalised state to the first action of the chunk (behaviour cloning
/// in its smallest form), with its own weights, loss and file format.
struct LinearBc {
    store: ParamStore,
    opt: AdamW,
    lr: f32,
    cpu: Cpu,
}

const D: usize = zima_core::slots::SLOT_DIM;

impl LinearBc {
    fn new(lr: f32) -> LinearBc {
        let mut store = ParamStore::new();
        store.add("w", Tensor::zeros(&[D, D])).expect("w");
        store.add("b", Tensor::zeros(&[D])).expect("b");
        LinearBc { store, opt: AdamW::new(AdamWConfig::default()), lr, cpu: Cpu::new(1) }
    }
}

struct LinearBcModel {
    lr: f32,
}

impl ModelTrainer for LinearBcModel {
    fn stages(&self) -> &'static [Stage] {
        &[Stage::Fast]
    }
    fn start(self: Box<Self>, _setup: &StageSetup<'_, '_>) -> Result<Box<dyn StageTrainer>, RunnerError> {
        Ok(Box::new(LinearBc::new(self.lr)))
    }
}

impl StageTrainer for LinearBc {
    fn model_config(&self) -> Config {
        Config::tiny()
    }
    fn groups(&mut self) -> Vec<(&'static str, &mut ParamStore, &mut AdamW)> {
        vec![("linear_bc", &mut self.store, &mut self.opt)]
    }
    fn step(&mut self, clips: &[PackedClip], data: &StepData<'_, '_>, _step: u64) -> StepResult {
        let (mut x, mut y, mut m) = (Vec::new(), Vec::new(), Vec::new());
        for c in clips {
            let s = data.encoder.fast_sample(c, 0, data.frames_per_chunk)?;
            x.extend_from_slice(&s.state.values);
            y.extend_from_slice(s.actions.step(0));
            m.extend((0..D).map(|i| if s.actions.mask.get(i) { 1.0 } else { 0.0 }));
        }
        let b = clips.len();
        let err = |e: zima_models::engine::EngineError| RunnerError::Engine(e);
        self.store.zero_grad();
        let mut g = Graph::new(&self.cpu);
        let xv = g.constant("x", Tensor::from_vec(x, &[b, D]).map_err(err)?).map_err(err)?;
        let yv = g.constant("y", Tensor::from_vec(y, &[b, D]).map_err(err)?).map_err(err)?;
        let w = g.param_named(&self.store, "w").map_err(err)?;
        let bias = g.param_named(&self.store, "b").map_err(err)?;
        let pred = g.linear(xv, w, Some(bias)).map_err(err)?;
        let l = g.masked_mse(pred, yv, &Tensor::from_vec(m, &[b, D]).map_err(err)?).map_err(err)?;
        let loss = g.value(l).map_err(err)?.item().map_err(err)?;
        g.backward(l, &mut self.store).map_err(err)?;
        self.opt.step(&mut self.store, self.lr).map_err(err)?;
        Ok((loss, serde_json::json!({ "loss": loss })))
    }
    fn save_model(&self, dir: &Path) -> Result<PathBuf, RunnerError> {
        let p = dir.join("linear_bc.safetensors");
        self.store.save(&p, zima_models::engine::dtype::DType::F32, None).map_err(RunnerError::Engine)?;
        Ok(p)
    }
}

struct LinearBcPlugin;

impl Plugin for LinearBcPlugin {
    fn name(&self) -> &str {
        "linear-bc"
    }
    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError> {
        registry.register::<dyn ModelTrainer>("linear-bc", |p, _| {
            let lr = p.opt::<f64>("lr")?.unwrap_or(1e-2);
            if !(lr.is_finite() && lr > 0.0) {
                return Err(p.invalid("lr", "a positive learning rate"));
            }
            Ok(Box::new(LinearBcModel { lr: lr as f32 }))
        })
    }
}

fn registry() -> Registry {
    let mut plugins = zima_runtime::core_plugins();
    plugins.push(Box::new(LinearBcPlugin));
    Registry::with_plugins(plugins).expect("registry")
}

fn config(dir: &Path, name: &str, head: &str, steps: u64, files: &[PathBuf]) -> PathBuf {
    common::stage_config(
        dir,
        name,
        head,
        &format!("stage = \"fast\"\nsteps = {steps}\ncheckpoint_every = 4\nseed = 2"),
        files,
    )
}

fn losses(run: &Path) -> Vec<f64> {
    rows(run).iter().map(|r| r["loss"].as_f64().expect("loss")).collect()
}

#[test]
fn a_registered_trainer_trains_its_component_from_config_and_resumes_exactly() {
    let dir = std::env::temp_dir().join(format!("zima-third-party-trainer-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let files = sim_data(&dir);
    let reg = registry();
    assert!(reg
        .catalogue()
        .iter()
        .any(|(role, name, plugin)| *role == "trainer" && name == "linear-bc" && plugin == "linear-bc"));
    assert!(reg.names::<dyn ModelTrainer>().contains(&"fast-dit".to_string()), "zima's own trainers stay registered");
    let head = "[action_head]\ncomponent = \"linear-bc\"\nlr = 0.01\n";

    let a = config(&dir, "bc_a", head, 12, &files);
    let summary = zima_runtime::cli::train::train(&reg, &a, false).expect("train");
    assert_eq!(summary.steps, 12);
    assert!(dir.join("bc_a/linear_bc.safetensors").exists(), "{}", summary.model);
    let want = losses(&dir.join("bc_a"));
    assert_eq!(want.len(), 12);
    let (head_mean, tail_mean) = (want[..3].iter().sum::<f64>() / 3.0, want[9..].iter().sum::<f64>() / 3.0);
    assert!(tail_mean < head_mean, "the loss does not fall: {want:?}");

    // the same run in two processes' worth: 8 steps, then resumed from the checkpoint to 12
    let b = config(&dir, "bc_b", head, 8, &files);
    zima_runtime::cli::train::train(&reg, &b, false).expect("first part");
    let b = config(&dir, "bc_b", head, 12, &files);
    let resumed = zima_runtime::cli::train::train(&reg, &b, false).expect("resumed");
    assert_eq!(resumed.resumed_from, 8);
    assert_eq!(losses(&dir.join("bc_b")), want, "the resumed run differs from the uninterrupted one");

    // a bad key of the component is the factory's error, named
    let bad = config(&dir, "bc_bad", "[action_head]\ncomponent = \"linear-bc\"\nlr = -1.0\n", 2, &files);
    let e = format!("{:#}", zima_runtime::cli::train::train(&reg, &bad, false).expect_err("negative lr"));
    assert!(e.contains("action_head.lr"), "{e}");
    // a stage the trainer does not run
    let post = common::stage_config(
        &dir,
        "bc_post",
        "[world_model]\ncomponent = \"linear-bc\"\n",
        "stage = \"post\"\nsteps = 2",
        &files,
    );
    let e = format!("{:#}", zima_runtime::cli::train::train(&reg, &post, false).expect_err("post"));
    assert!(e.contains("trains stages") && e.contains("post"), "{e}");
    // a component nothing registered a trainer for: the error lists the trainers
    let flow = config(&dir, "bc_flow", "[action_head]\ncomponent = \"flow-head\"\n", 2, &files);
    let e = format!("{:#}", zima_runtime::cli::train::train(&reg, &flow, false).expect_err("no trainer"));
    assert!(e.contains("flow-head") && e.contains("linear-bc") && e.contains("fast-dit"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
