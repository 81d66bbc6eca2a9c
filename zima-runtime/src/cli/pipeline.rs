//! `zima plugins` and `zima check`: what is registered, and whether a config builds.

use anyhow::Context;
use serde_json::json;
use std::path::Path;
use zima_core::config::PipelineConfig;
use zima_core::plugin::Registry;

/// The registry's catalogue as JSON: `{"plugins": [...], "components": [{role, name, plugin}]}`.
pub fn plugins_report(registry: &Registry) -> serde_json::Value {
    let components: Vec<_> = registry
        .catalogue()
        .into_iter()
        .map(|(role, name, plugin)| json!({"role": role, "name": name, "plugin": plugin}))
        .collect();
    json!({"plugins": registry.plugins(), "components": components})
}

/// Builds every role of the config and reports what was built.
pub fn check_report(registry: &Registry, config: &Path) -> anyhow::Result<serde_json::Value> {
    let cfg = PipelineConfig::from_file(config)?;
    let p = registry.build_pipeline(&cfg).with_context(|| format!("building pipeline '{}'", cfg.name))?;
    let name = |present: bool, section: &str| -> serde_json::Value {
        if present {
            cfg.section(section).and_then(|s| s.component().ok().map(|c| json!(c))).unwrap_or(serde_json::Value::Null)
        } else {
            serde_json::Value::Null
        }
    };
    Ok(json!({
        "pipeline": p.name,
        "file": cfg.file,
        "embodiment": name(p.embodiment.is_some(), "embodiment"),
        "tokenizer": name(p.tokenizer.is_some(), "tokenizer"),
        "text_encoder": name(p.text_encoder.is_some(), "text_encoder"),
        "world_model": name(p.world_model.is_some(), "world_model"),
        "action_head": name(p.action_head.is_some(), "action_head"),
        "scheduler": name(p.scheduler.is_some(), "scheduler"),
        "distiller": name(p.distiller.is_some(), "distiller"),
        "mask_count": p.embodiment.as_ref().map(|e| e.mask().count()),
    }))
}

/// `zima stats`: fits the normaliser of the config's embodiment over MCAP files and saves it.
pub fn stats(
    registry: &Registry,
    config: &Path,
    files: &[std::path::PathBuf],
    horizon: usize,
    out: &Path,
) -> anyhow::Result<serde_json::Value> {
    use zima_core::embodiment::Embodiment;
    let cfg = PipelineConfig::from_file(config)?;
    let params = cfg.require("embodiment", "the robot whose statistics are fitted")?;
    let emb = registry.build::<dyn Embodiment>(&params, &zima_core::plugin::BuildContext::default())?;
    let topics = zima_train::data::TopicMap::from_config(&cfg)?;
    let report = zima_train::data::fit_normalizer_files(files, &topics, emb.as_ref(), horizon, Default::default())?;
    report.normalizer.save(out)?;
    Ok(json!({
        "embodiment": emb.name(),
        "episodes": report.episodes,
        "states": report.states,
        "chunks": report.chunks,
        "warnings": report.warnings,
        "out": out.display().to_string(),
    }))
}
