//! Scenario tests of the simulator: experts, determinism, perturbations, bad input.

use zima_core::observation::{CameraRole, Canvas, CanvasSpec, ViewMask};
use zima_core::{Embodiment, Registry};
use zima_sim_tabletop::{run_episode, tasks, Expert, Perturbations, SimConfig, SimError, TabletopSim, TaskSpec};

const SEEDS: u64 = 24;

fn sim() -> TabletopSim {
    TabletopSim::new(SimConfig::default()).expect("sim")
}

fn success_rates(split: &[TaskSpec]) -> Vec<(String, f64)> {
    let mut s = sim();
    split
        .iter()
        .map(|t| {
            let ok = (0..SEEDS).filter(|&seed| run_episode(&mut s, t, seed).expect("episode").success).count();
            (t.name.clone(), ok as f64 / SEEDS as f64)
        })
        .collect()
}

#[test]
fn expert_succeeds_on_seen_tasks() {
    for (name, rate) in success_rates(&tasks::seen()) {
        println!("{name}: {:.1}%", rate * 100.0);
        assert!(rate >= 0.95, "{name}: expert success {rate}");
    }
}

#[test]
fn expert_succeeds_on_unseen_tasks() {
    for (name, rate) in success_rates(&tasks::unseen()) {
        println!("{name}: {:.1}%", rate * 100.0);
        assert!(rate >= 0.95, "{name}: expert success {rate}");
    }
}

#[test]
fn expert_succeeds_on_video_only_tasks() {
    for (name, rate) in success_rates(&tasks::video_only()) {
        println!("{name}: {:.1}%", rate * 100.0);
        assert!(rate >= 0.95, "{name}: expert success {rate}");
    }
}

#[test]
fn no_task_starts_solved_and_idling_does_not_solve() {
    let mut s = sim();
    for t in tasks::all() {
        for seed in 0..SEEDS {
            s.reset(&t, seed);
            assert!(!s.success(), "{} seed {seed} starts solved", t.name);
            let hold = s.state().iter().take(7).copied().chain([0.0]).collect::<Vec<_>>();
            for _ in 0..5 {
                assert!(!s.step(&hold).expect("step").success, "{} seed {seed} solved by idling", t.name);
            }
        }
    }
}

#[test]
fn goal_distance_falls_as_the_expert_works() {
    let mut s = sim();
    for t in tasks::all() {
        for seed in 0..4 {
            s.reset(&t, seed);
            let d0 = s.goal_distance();
            assert!(d0.is_finite() && d0 > 0.0, "{} seed {seed}: start distance {d0}", t.name);
            let mut e = Expert::new();
            while !s.success() && s.steps() < t.max_steps {
                let a = e.act(&s).expect("act");
                s.step(&a).expect("step");
            }
            let d1 = s.goal_distance();
            assert!(s.success(), "{} seed {seed}: the expert failed", t.name);
            assert!(d1 < 0.5 * d0, "{} seed {seed}: distance {d0:.3} → {d1:.3} at success", t.name);
        }
    }
}

/// Runs the expert for `steps` steps, returning the commands it sent.
fn drive(s: &mut TabletopSim, steps: usize) -> Vec<Vec<f64>> {
    let mut e = Expert::new();
    (0..steps)
        .map(|_| {
            let a = e.act(s).expect("act");
            s.step(&a).expect("step");
            a
        })
        .collect()
}

#[test]
fn rendering_is_deterministic_per_seed() {
    for t in [tasks::seen()[4].clone(), tasks::unseen()[3].clone(), tasks::seen()[9].clone()] {
        let (mut a, mut b) = (sim(), sim());
        a.reset(&t, 11);
        b.reset(&t, 11);
        for k in 0..4 {
            let (oa, ob) = (a.observe().expect("obs"), b.observe().expect("obs"));
            assert_eq!(oa, ob, "{} frame {k}", t.name);
            drive(&mut a, 10);
            drive(&mut b, 10);
        }
        // Another seed gives another picture.
        b.reset(&t, 12);
        a.reset(&t, 11);
        assert_ne!(a.observe().expect("obs").views, b.observe().expect("obs").views);
    }
}

#[test]
fn perturbations_change_pixels_not_physics() {
    let flags = [
        Perturbations { lighting: true, ..Default::default() },
        Perturbations { background: true, ..Default::default() },
        Perturbations { distractors: 3, ..Default::default() },
        Perturbations { camera_jitter: true, ..Default::default() },
        Perturbations::all(2),
    ];
    let mut clean = sim();
    let mut pert = sim();
    for base in tasks::seen() {
        let plain = base.clone().perturbed(Perturbations::default());
        for (k, p) in flags.iter().enumerate() {
            let seed = 5 + k as u64;
            let t = base.clone().perturbed(*p);
            clean.reset(&plain, seed);
            pert.reset(&t, seed);
            assert_eq!(clean.world(), pert.world(), "{} {p:?}: scene differs", base.name);
            assert_eq!(clean.state(), pert.state());
            let (vc, vp) = (clean.render_views().expect("views"), pert.render_views().expect("views"));
            let changed = vc.iter().zip(&vp).filter(|(a, b)| a.image != b.image).count();
            assert!(changed >= 1, "{} {p:?}: no pixel changed", base.name);
            // Same actions (the expert's, computed on the perturbed sim) → same physics.
            let mut e = Expert::new();
            for _ in 0..t.max_steps {
                let a = e.act(&pert).expect("act");
                let ip = pert.step(&a).expect("step");
                let ic = clean.step(&a).expect("step");
                assert_eq!(ip, ic);
                assert_eq!(clean.world(), pert.world());
                if ip.done {
                    break;
                }
            }
            assert_eq!(clean.success(), pert.success());
            assert!(pert.success(), "{} {p:?}: expert failed", base.name);
        }
    }
}

#[test]
fn bad_commands_are_typed_errors() {
    let mut s = sim();
    let before = s.state();
    assert_eq!(s.step(&[0.0; 7]), Err(SimError::CommandLength { expected: 8, got: 7 }));
    assert_eq!(s.step(&[]), Err(SimError::CommandLength { expected: 8, got: 0 }));
    let mut c = before.clone();
    c[7] = 0.0;
    c[3] = f64::NAN;
    assert_eq!(s.step(&c), Err(SimError::NonFinite { index: 3 }));
    c[3] = 0.0;
    c[7] = f64::INFINITY;
    assert_eq!(s.step(&c), Err(SimError::NonFinite { index: 7 }));
    assert_eq!(s.state(), before, "a rejected command changes nothing");
    assert_eq!(s.steps(), 0);
    // Huge but finite: clamped to limits, rate-limited.
    let emb = s.arm().embodiment();
    let lim = emb.limits().dims;
    let dt = 1.0 / emb.control_rate_hz();
    s.step(&[1e9, -1e9, 1e9, 1e9, -1e9, 1e9, 1e9, 7.0]).expect("step");
    for (i, (q0, q1)) in before.iter().zip(s.state()).enumerate().take(7) {
        assert!((q1 - q0).abs() <= lim[i].velocity * dt + 1e-12, "joint {i} moved {}", q1 - q0);
        assert!(q1 >= lim[i].lower && q1 <= lim[i].upper);
    }
    for _ in 0..200 {
        s.step(&[1e9, -1e9, 1e9, 1e9, -1e9, 1e9, 1e9, -3.0]).expect("step");
    }
    for (i, q) in s.state().iter().enumerate().take(7) {
        assert!(*q >= lim[i].lower - 1e-12 && *q <= lim[i].upper + 1e-12, "joint {i} = {q}");
    }
    assert!((s.state()[7] - 0.04).abs() < 1e-12, "gripper command clamped to open");
    assert!(s.observe().is_ok());
    for bad in [
        SimConfig { width: 0, ..SimConfig::default() },
        SimConfig { height: 5000, ..SimConfig::default() },
        SimConfig { substeps: 0, ..SimConfig::default() },
    ] {
        assert!(matches!(TabletopSim::new(bad), Err(SimError::Config { .. })));
    }
}

#[test]
fn observation_matches_the_embodiment() {
    let mut s = TabletopSim::new(SimConfig { width: 48, height: 32, substeps: 4 }).expect("sim");
    let t = &tasks::seen()[7];
    s.reset(t, 3);
    drive(&mut s, 12);
    let obs = s.observe().expect("obs");
    assert_eq!(obs.instruction, "stack the yellow cube on the purple cube");
    let roles: Vec<CameraRole> = obs.views.iter().map(|v| v.role).collect();
    assert_eq!(roles, [CameraRole::Exterior1, CameraRole::Exterior2, CameraRole::Wrist]);
    for v in &obs.views {
        assert_eq!((v.image.width, v.image.height, v.image.data.len()), (48, 32, 48 * 32 * 3));
        assert_eq!(v.name, v.role.name());
    }
    assert!((obs.stamp.as_secs_f64() - 12.0 / 15.0).abs() < 1e-6);
    let canvas = Canvas::pack(CanvasSpec { width: 32, row_height: 32, pad_value: -1.0 }, &obs.views).expect("canvas");
    assert_eq!(canvas.view_mask, ViewMask::ALL);
    let emb = s.arm().embodiment();
    assert_eq!(emb.name(), "franka_droid");
    assert_eq!(emb.state_names().len(), obs.state.len());
    let unified = emb.encode_state(&obs.state).expect("encode");
    let tcp = s.tcp().translation.vector;
    for k in 0..3 {
        assert!((unified.values[k] as f64 - tcp[k]).abs() < 1e-5, "EEF slot = FK of the TCP");
    }
}

#[test]
fn plugin_registers_nothing_but_needs_the_builtins() {
    let reg = Registry::with_plugins(vec![
        Box::new(zima_embodiments::BuiltinEmbodiments),
        Box::new(zima_sim_tabletop::TabletopPlugin),
    ])
    .expect("registry");
    assert_eq!(reg.plugins(), ["builtin-embodiments", "tabletop-sim"]);
    assert!(Registry::with_plugins(vec![Box::new(zima_sim_tabletop::TabletopPlugin)]).is_err());
}

/// The demo's robot decodes arm joints by IK of the predicted EEF pose, step by step. Decoding
/// the experts' own chunks (through the chunk-relative 100-D form, as training sees them) must
/// give back joints on the same branch of the arm's solutions: a restart of the IK from another
/// seed once turned these into jumps of up to 5.8 rad.
#[test]
fn expert_chunks_decode_from_eef_on_the_same_ik_branch() {
    use zima_core::config::PipelineConfig;
    use zima_core::embodiment::NativeChunk;
    let reg = Registry::with_plugins(vec![Box::new(zima_embodiments::BuiltinEmbodiments)]).expect("registry");
    let cfg = PipelineConfig::from_str_named(
        "[embodiment]\ncomponent = \"franka_droid\"\ndecode_from = \"eef\"\n",
        "eef.toml",
    )
    .expect("cfg");
    let emb = reg.build_pipeline(&cfg).expect("pipeline").embodiment.expect("embodiment");
    let h = 24;
    let mut s = sim();
    let mut worst = (0.0f64, String::new());
    // every seen task on two scenes, and the scene where the restart showed up
    let mut cases: Vec<(TaskSpec, u64)> = tasks::seen().into_iter().flat_map(|t| [(t.clone(), 0), (t, 1)]).collect();
    cases.push((tasks::by_name("push/blue_cylinder/yellow_target").expect("task"), 7));
    for (task, seed) in cases {
        s.reset(&task, seed);
        let mut expert = Expert::new();
        let (mut states, mut actions) = (Vec::new(), Vec::new());
        loop {
            states.push(s.observe().expect("observe").state);
            let a = expert.act(&s).expect("act");
            actions.push(a.clone());
            if s.step(&a).expect("step").done {
                break;
            }
        }
        for start in (0..actions.len().saturating_sub(h)).step_by(h / 2) {
            let d = actions[start].len();
            let native = NativeChunk { dim: d, values: actions[start..start + h].concat() };
            let rel = emb.encode_actions_relative(&native, &states[start]).expect("encode");
            let back = emb.decode_actions_relative(&rel, &states[start]).expect("decode");
            for (k, (a, b)) in back.values.iter().zip(&native.values).enumerate() {
                // arm joints only (the gripper is decoded from its own slot)
                if k % d < 7 && (a - b).abs() > worst.0 {
                    worst = (
                        (a - b).abs(),
                        format!("{} seed {seed}, chunk at step {start}, step {}, joint {}", task.name, k / d, k % d),
                    );
                }
            }
        }
    }
    assert!(worst.0 < 0.5, "decoded joints left the expert's branch by {:.3} rad ({})", worst.0, worst.1);
}

/// The built-in `franka_droid` workspace box (with its table floor) admits every expert
/// trajectory of every split: the projection never has to move a demonstration, and a policy
/// that imitates one is not cut off by the box.
#[test]
fn expert_trajectories_stay_inside_the_franka_workspace_box() {
    let emb = zima_embodiments::builtin::builtin("franka_droid").expect("franka_droid");
    let limits = emb.limits();
    let kin = emb.kinematics().expect("kinematics");
    let (chain, aabb) = limits.workspace.first().expect("a workspace box").clone();
    assert!(aabb.min[2] >= 0.0, "the table floor raises the box's bottom to the table top or above: {aabb:?}");
    let mut s = sim();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for t in tasks::seen().iter().chain(&tasks::video_only()).chain(&tasks::unseen()) {
        for seed in 0..6 {
            s.reset(t, seed);
            let mut expert = Expert::new();
            loop {
                let cmd = expert.act(&s).expect("expert");
                // the commanded targets (what the projection sees) and the reached TCP
                let mut q = cmd[..7].to_vec();
                q.push(0.04);
                let target = kin.fk(&chain, &q).expect("fk").p;
                let info = s.step(&cmd).expect("step");
                let tcp = s.tcp().translation.vector;
                for a in 0..3 {
                    for p in [target[a], tcp[a]] {
                        lo[a] = lo[a].min(p);
                        hi[a] = hi[a].max(p);
                        assert!(
                            p >= aabb.min[a] && p <= aabb.max[a],
                            "{} seed {seed}: axis {a} at {p:.3} outside [{:.3}, {:.3}]",
                            t.name,
                            aabb.min[a],
                            aabb.max[a]
                        );
                    }
                }
                if info.done {
                    break;
                }
            }
        }
    }
    println!("expert TCP range: {lo:.3?} … {hi:.3?} inside {aabb:?}");
}
