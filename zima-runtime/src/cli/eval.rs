//! `zima eval`: closed-loop success of a policy config on the simulator's seen and unseen
//! splits, with the random baseline, through the asynchronous runtime (safety projection on).

use std::path::Path;
use std::sync::Arc;

use serde_json::json;
use zima_core::plugin::Registry;

use crate::closed_loop::{evaluate, EpisodeSettings, RandomPolicy};
use crate::executor::{ExecutorConfig, FastBranch, SlowBranch};
use crate::policy::PipelinePolicy;

/// Evaluates `config` (`episodes` per task from scene seed `seed`); `only` filters task names,
/// `max_steps` overrides the tasks' episode lengths.
pub fn eval(
    registry: &Registry,
    config: &Path,
    episodes: usize,
    seed: u64,
    control_hz: f64,
    only: Option<&str>,
    max_steps: Option<usize>,
) -> anyhow::Result<serde_json::Value> {
    let policy = Arc::new(PipelinePolicy::from_config(registry, config)?);
    let emb = policy.parts().embodiment.as_deref().ok_or_else(|| anyhow::anyhow!("no embodiment"))?;
    let keep = |t: &zima_sim_tabletop::tasks::TaskSpec| only.map(|p| t.name.starts_with(p)).unwrap_or(true);
    let seen: Vec<_> = zima_sim_tabletop::tasks::seen().into_iter().filter(keep).collect();
    let unseen: Vec<_> = zima_sim_tabletop::tasks::unseen().into_iter().filter(keep).collect();
    let settings = EpisodeSettings {
        executor: ExecutorConfig { control_hz, slow_hz: 4.0, prefix_steps: 2, replan_ticks: policy.settings().replan_ticks, seed: policy.settings().seed },
        max_steps,
        ..Default::default()
    };
    let slow: Arc<dyn SlowBranch> = policy.clone();
    let fast: Arc<dyn FastBranch> = policy.clone();
    let random: Arc<dyn FastBranch> = Arc::new(RandomPolicy::new(emb, FastBranch::horizon(policy.as_ref()), seed));
    let n = episodes.max(1);
    let run = |s: Option<Arc<dyn SlowBranch>>, f: Arc<dyn FastBranch>, tasks: &[zima_sim_tabletop::tasks::TaskSpec]| {
        evaluate(emb, s, f, tasks, n, seed, &settings, |r| {
            crate::say!("  {} seed {}: success {} in {} steps, {:.3} m from the goal (from {:.3} m)", r.task, r.seed, r.success, r.steps, r.goal_distance, r.start_goal_distance);
        })
    };
    let s = run(Some(slow.clone()), fast.clone(), &seen)?;
    let u = run(Some(slow), fast, &unseen)?;
    let rs = run(None, random.clone(), &seen)?;
    let ru = run(None, random, &unseen)?;
    Ok(json!({
        "seen": {"task_macro_success": s.task_macro_success, "tasks": s.tasks},
        "unseen": {"task_macro_success": u.task_macro_success, "tasks": u.tasks},
        "random": {
            "seen": {"task_macro_success": rs.task_macro_success, "tasks": rs.tasks},
            "unseen": {"task_macro_success": ru.task_macro_success, "tasks": ru.tasks},
        },
        "control_hz": s.control_hz,
        "fast_p50_ms": s.fast_p50_ms,
    }))
}
