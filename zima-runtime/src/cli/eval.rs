//! `zima eval`: closed-loop success of a policy config on the simulator's seen, video-only and
//! unseen splits, with the random policy and the scripted expert on the same scenes, through the
//! asynchronous runtime (safety projection on).

use std::path::Path;
use std::sync::Arc;

use serde_json::json;
use zima_core::plugin::Registry;

use crate::closed_loop::{
    evaluate, evaluate_expert, evaluate_source, EpisodeSettings, FastSource, RandomPolicy, SplitResult,
};
use crate::executor::{FastBranch, SlowBranch};
use crate::policy::PipelinePolicy;

/// Options of `zima eval` (its command-line flags).
#[derive(Debug, Clone, clap::Args)]
pub struct EvalOptions {
    /// Episodes per task (scene seeds `seed..seed + episodes`).
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Episodes run at once (each with its own simulator and runtime threads).
    #[arg(long, default_value_t = 4)]
    pub workers: usize,
    /// First scene seed.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Control rate (Hz; the simulator has no clock, so faster than 15 Hz is fine).
    #[arg(long, default_value_t = 60.0)]
    pub control_hz: f64,
    /// Only tasks whose name starts with this (split prefixes included: `unseen/`, `video/`).
    #[arg(long)]
    pub only: Option<String>,
    /// Only this split: seen, video_only or unseen (default: all three; the JSON line then
    /// holds that split alone).
    #[arg(long)]
    pub split: Option<String>,
    /// Committed prefix of each chunk (ticks: the inference delay the Fast head covers; its
    /// commands are handed to the head as the chunk's clean start).
    #[arg(long, default_value_t = 2)]
    pub prefix: usize,
    /// Episode length in simulator steps (default: each task's own limit).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Also run the scripted expert through the executor as a chunked policy (each chunk kept
    /// at the policy's model steps and interpolated as its chunks are): the upper bound of the
    /// policy's execution path, reported as `expert_chunked`.
    #[arg(long)]
    pub chunked_expert: bool,
}

/// Evaluates `config`; a config without `[world_model]` runs its head without guidance.
pub fn eval(registry: &Registry, config: &Path, opts: &EvalOptions) -> anyhow::Result<serde_json::Value> {
    let policy = Arc::new(PipelinePolicy::from_config(registry, config)?);
    let lineage = super::train::lineage(&zima_core::config::PipelineConfig::from_file(config)?);
    let emb = policy.parts().embodiment.as_deref().ok_or_else(|| anyhow::anyhow!("no embodiment"))?;
    let keep =
        |t: &zima_sim_tabletop::tasks::TaskSpec| opts.only.as_deref().map(|p| t.name.starts_with(p)).unwrap_or(true);
    let splits = [
        ("seen", zima_sim_tabletop::tasks::seen()),
        ("video_only", zima_sim_tabletop::tasks::video_only()),
        ("unseen", zima_sim_tabletop::tasks::unseen()),
    ]
    .map(|(n, ts)| (n, ts.into_iter().filter(keep).collect::<Vec<_>>()));
    if let Some(want) = opts.split.as_deref() {
        if !splits.iter().any(|(n, _)| *n == want) {
            anyhow::bail!("--split {want}: expected one of seen, video_only, unseen");
        }
    }
    let splits: Vec<_> = splits.into_iter().filter(|(n, _)| opts.split.as_deref().is_none_or(|w| w == *n)).collect();
    let settings = EpisodeSettings {
        executor: policy.settings().executor(opts.control_hz, 4.0, opts.prefix),
        max_steps: opts.max_steps,
        workers: opts.workers.max(1),
        ..Default::default()
    };
    let slow: Option<Arc<dyn SlowBranch>> = match policy.parts().world_model {
        Some(_) => Some(policy.clone()),
        None => None,
    };
    let fast: Arc<dyn FastBranch> = policy.clone();
    let random: Arc<dyn FastBranch> = Arc::new(RandomPolicy::new(emb, FastBranch::horizon(policy.as_ref()), opts.seed));
    let n = opts.episodes.max(1);
    let run = |s: Option<Arc<dyn SlowBranch>>, f: Arc<dyn FastBranch>, tasks: &[zima_sim_tabletop::tasks::TaskSpec]| {
        evaluate(emb, s, f, tasks, n, opts.seed, &settings, |r| {
            crate::say!(
                "  {} seed {}: success {} in {} steps, {:.3} m from the goal (from {:.3} m)",
                r.task,
                r.seed,
                r.success,
                r.steps,
                r.goal_distance,
                r.start_goal_distance
            );
        })
    };
    let chunked = match (opts.chunked_expert, policy.parts().action_head.as_ref()) {
        (false, _) => None,
        (true, Some(head)) => Some(FastSource::Expert {
            horizon: 0,
            model_steps: Some((head.horizon(), policy.settings().ticks_per_action.max(1))),
        }),
        (true, None) => anyhow::bail!(
            "{}: --chunked-expert chunks the expert as the policy's action head does, and the config has no [action_head]",
            config.display()
        ),
    };
    let (mut out, mut rand, mut expert) = (serde_json::Map::new(), serde_json::Map::new(), serde_json::Map::new());
    let mut expert_chunked = serde_json::Map::new();
    let mut first: Option<SplitResult> = None;
    for (name, tasks) in &splits {
        let p = run(slow.clone(), fast.clone(), tasks)?;
        let r = run(None, random.clone(), tasks)?;
        let e = evaluate_expert(tasks, n, opts.seed, settings.sim)?;
        if let Some(c) = &chunked {
            let x = evaluate_source(emb, None, c, tasks, n, opts.seed, &settings, |_| {})?;
            crate::say!(
                "  {name}: the expert through the executor, chunked as the policy: {:.2}",
                x.task_macro_success
            );
            expert_chunked.insert(name.to_string(), serde_json::to_value(&x)?);
        }
        crate::say!(
            "  {name}: policy {:.2} [{:.2}, {:.2}], random {:.2}, expert {:.2} over {} episodes",
            p.task_macro_success,
            p.ci95[0],
            p.ci95[1],
            r.task_macro_success,
            e.task_macro_success,
            p.episodes
        );
        first.get_or_insert_with(|| p.clone());
        out.insert(name.to_string(), serde_json::to_value(&p)?);
        rand.insert(name.to_string(), serde_json::to_value(&r)?);
        expert.insert(name.to_string(), serde_json::to_value(&e)?);
    }
    let first = first.unwrap_or_default();
    out.insert("random".into(), serde_json::Value::Object(rand));
    out.insert("expert".into(), serde_json::Value::Object(expert));
    if chunked.is_some() {
        out.insert("expert_chunked".into(), serde_json::Value::Object(expert_chunked));
    }
    out.insert("control_hz".into(), json!(first.control_hz));
    out.insert("fast_p50_ms".into(), json!(first.fast_p50_ms));
    // the training wall time behind the policy's checkpoints (null when no `zima train` run
    // folder recorded it)
    let minutes = (!lineage.is_empty()).then(|| lineage.values().sum::<f64>() / 60.0);
    out.insert("train_minutes".into(), json!(minutes));
    Ok(serde_json::Value::Object(out))
}
