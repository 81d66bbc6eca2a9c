//! The `robot` role: robot I/O registered by a plugin outside the runtime drives a policy
//! through the executor exactly as the built-in ones do; `--robot` or the config's `[robot]`
//! section chooses it (its keys are the factory's parameters); an unknown name lists the
//! registered ones.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zima_core::plugin::{Plugin, Registry, RegistryError};
use zima_runtime::cli::run::{run, RunOptions};
use zima_runtime::closed_loop::projector_for;
use zima_runtime::error::RuntimeError;
use zima_runtime::executor::Executor;
use zima_runtime::recorder::RecordSink;
use zima_runtime::robot_io::{report_json, RobotIo, RobotSession};
use zima_runtime::sim::SimRobot;
use zima_sim_tabletop::TabletopSim;

/// A third party's robot I/O: the tabletop scene `scene` held under the policy for `seconds`.
struct Bench {
    scene: u64,
    seconds: f64,
}

impl RobotIo for Bench {
    fn run(&self, s: RobotSession<'_>) -> Result<serde_json::Value, RuntimeError> {
        let task = zima_sim_tabletop::tasks::seen().into_iter().next().ok_or_else(|| RuntimeError::robot("no task"))?;
        let mut sim = TabletopSim::new(Default::default())?;
        sim.reset(&task, self.scene);
        let robot = SimRobot::new(Arc::new(Mutex::new(sim)));
        let safety = projector_for(s.embodiment)?;
        let exec = Executor::start_recording(robot, s.slow, s.fast, safety, s.executor, RecordSink::none())?;
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < self.seconds.min(s.seconds) {
            std::thread::sleep(Duration::from_millis(10));
        }
        let (_robot, report) = exec.stop()?;
        let mut out = report_json(&report);
        out["robot"] = "bench".into();
        out["scene"] = self.scene.into();
        Ok(out)
    }
}

struct BenchPlugin;

impl Plugin for BenchPlugin {
    fn name(&self) -> &str {
        "bench-robot"
    }
    fn build(&self, r: &mut Registry) -> Result<(), RegistryError> {
        r.register::<dyn RobotIo>("bench", |p, _| {
            Ok(Box::new(Bench { scene: p.get_or("scene", 0)?, seconds: p.get_or("seconds", 1.0)? }))
        })
    }
}

fn registry() -> Registry {
    let mut plugins = zima_runtime::core_plugins();
    plugins.push(Box::new(BenchPlugin));
    Registry::with_plugins(plugins).expect("registry")
}

fn root(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

/// The tiny pipeline (random weights, no files) with `extra` appended, in a temporary file.
fn config(name: &str, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(root("configs/tiny_models.toml")).expect("tiny config");
    let dir = std::env::temp_dir().join(format!("zima-robot-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, format!("{text}\n{extra}")).expect("write");
    p
}

fn options(config: PathBuf, robot: Option<&str>) -> RunOptions {
    RunOptions {
        config,
        robot: robot.map(str::to_string),
        task: None,
        seed: 0,
        control_hz: 30.0,
        slow_hz: 4.0,
        prefix: 2,
        seconds: 5.0,
        wait_s: 1.0,
        record: None,
        slow_only: false,
    }
}

#[test]
fn a_plugins_robot_io_drives_the_policy_and_is_listed() {
    let reg = registry();
    assert_eq!(reg.names::<dyn RobotIo>(), ["bench", "ros2", "sim"]);
    assert!(reg.catalogue().contains(&("robot", "bench".to_string(), "bench-robot".to_string())));
    assert!(reg.catalogue().contains(&("robot", "sim".to_string(), "zima-robot-io".to_string())));
    // chosen by the [robot] section, with its parameters
    let cfg = config("bench", "[robot]\ncomponent = \"bench\"\nscene = 3\nseconds = 1.0\n");
    let out = run(&reg, &options(cfg.clone(), None)).expect("bench run");
    assert_eq!(out["robot"], "bench", "{out}");
    assert_eq!(out["scene"], 3, "{out}");
    assert!(out["ticks"].as_u64().expect("ticks") > 5, "{out}");
    assert!(out["chunks"].as_u64().expect("chunks") > 0, "the policy acted: {out}");
    assert_eq!(out["model_errors"], 0, "{out}");
    // --robot overrides the section: the built-in simulator's episode (its own report)
    let out = run(&reg, &options(cfg, Some("sim"))).expect("sim run");
    assert!(out.get("success").is_some() && out.get("robot").is_none(), "{out}");
}

#[test]
fn an_unknown_robot_names_the_registered_ones() {
    let reg = registry();
    let cfg = config("unknown", "");
    let err = run(&reg, &options(cfg, Some("warp-drive"))).expect_err("no such robot");
    let m = format!("{err:#}");
    assert!(m.contains("warp-drive") && m.contains("robot") && m.contains("bench") && m.contains("sim"), "{m}");
}
