//! The built-in model plugin: registers every model-side component of this crate by name.
//!
//! | section | component | keys (all optional) |
//! |---|---|---|
//! | `[world_model]` | `slow-dit` | `preset` (tiny\|mini\|small\|paper, default small), `checkpoint`, `wan_checkpoint` (list of shards), `seed`, `threads`, `video_prediction` (`velocity` default \| `clean`: what the video head regresses, [`crate::config::VideoPrediction`]) |
//! | `[action_head]` | `fast-dit` | `preset`, `checkpoint`, `init` (`from_slow` default \| `random`), `slow_checkpoint`, `seed`, `threads`, `state_input` (default true: the head reads the robot state), `obs_tokens` (default true: the observation's patch tokens are in the head's sequence; false: it sees the observation through `conv_stem`/`keypoints` alone), `keypoints` (keypoints per view of the spatial-softmax encoder, [`crate::models::keypoints`]; default none), `keypoint_channels`, `conv_stem` (widths of the conv stem, [`crate::models::conv_stem`]; default none), `conv_channels`, `conv_tokens` (the stem's per-cell features added to the observation tokens; default false), `noise_scale` (the sampler's initial noise scale in [0, 1], default 1; serving only) |
//! | `[action_head]` | `flow-head` | `preset`, `checkpoint`, `seed`, `threads` (a small guidance-free flow-matching transformer, [`crate::models::flow_head`]) |
//! | `[tokenizer]` | `patch` | `stride` (`[t, h, w]`, default `[4, 8, 8]`) |
//! | `[tokenizer]` | `causal-vae` | `preset`, `hidden`, `checkpoint`, `seed`, `threads` (default: rayon's pool) |
//! | `[text_encoder]` | `byte-text` | `preset` (width = the preset's text width), `checkpoint`, `seed` |
//! | `[text_encoder]` | `precomputed-text` | `path` (required) |
//!
//! Paths are relative to the config file. A `checkpoint` carries its own configuration; a
//! `preset` given with it must agree. `paper` without a checkpoint is refused (random 5B
//! weights would allocate ~20 GB for nothing). `fast-dit` with `init = "from_slow"` starts from
//! the Slow DiT of the same preset and seed (or `slow_checkpoint`), as docs/design.md §4 prescribes, and
//! checks the pipeline's world model exports as many guidance layers as it reads.

use std::path::PathBuf;

use zima_core::config::{ComponentParams, ConfigError};
use zima_core::model::{ActionHead, TextEncoder, Tokenizer, WorldModel};
use zima_core::plugin::{BuildContext, Plugin, Registry, RegistryError};

use crate::config::{Config, VideoPrediction};
use crate::models::{FastActionHead, FastDit, FlowActionHead, FlowHead, FlowHeadConfig, SlowDit, SlowWorldModel};
use crate::text::{ByteTextConfig, ByteTextEncoder, PrecomputedText};
use crate::tokenizers::{CausalVae, PatchTokenizer, VaeConfig};

/// Plugin name.
pub const PLUGIN_NAME: &str = "builtin-models";

/// Registers `slow-dit`, `fast-dit`, `flow-head`, `patch`, `causal-vae`, `byte-text`,
/// `precomputed-text`.
#[derive(Debug, Default, Clone, Copy)]
pub struct ModelsPlugin;

fn preset(p: &ComponentParams) -> Result<Config, ConfigError> {
    let name: String = p.get_or("preset", crate::config::DEFAULT_PRESET.to_string())?;
    Config::preset(&name).map_err(|e| p.invalid("preset", e))
}

fn threads(p: &ComponentParams) -> Result<usize, ConfigError> {
    let t: usize = p.get_or("threads", 2)?;
    if t == 0 {
        return Err(p.invalid("threads", "must be ≥ 1"));
    }
    Ok(t)
}

fn path(p: &ComponentParams, key: &str) -> Result<Option<PathBuf>, ConfigError> {
    Ok(p.opt::<String>(key)?.map(|s| p.resolve_path(&s)))
}

/// The configuration a checkpoint brings, checked against an explicit `preset`.
fn agree(p: &ComponentParams, loaded: &Config) -> Result<(), ConfigError> {
    if let Some(name) = p.opt::<String>("preset")? {
        if name != loaded.name {
            return Err(p.invalid(
                "preset",
                format!("'{name}' disagrees with the checkpoint's configuration '{}'", loaded.name),
            ));
        }
    }
    Ok(())
}

fn refuse_paper(p: &ComponentParams, cfg: &Config) -> Result<(), ConfigError> {
    if cfg.name == "paper" {
        return Err(
            p.invalid("preset", "'paper' needs a trained `checkpoint` (random 5B weights would allocate ~20 GB)")
        );
    }
    Ok(())
}

/// The Slow DiT a `[world_model]` section of component `slow-dit` describes (also used by the
/// trainers, which need the network rather than the inference wrapper).
pub fn build_slow_dit(p: &ComponentParams) -> Result<SlowDit, ConfigError> {
    p.check_keys(&["preset", "checkpoint", "wan_checkpoint", "seed", "threads", "video_prediction"])?;
    let prediction = match p.opt::<String>("video_prediction")?.as_deref() {
        None => None,
        Some("velocity") => Some(VideoPrediction::Velocity),
        Some("clean") => Some(VideoPrediction::Clean),
        Some(other) => return Err(p.invalid("video_prediction", format!("'{other}' (expected velocity or clean)"))),
    };
    let mut dit = match path(p, "checkpoint")? {
        Some(ck) => {
            let d = SlowDit::load(&ck).map_err(|e| p.invalid("checkpoint", e))?;
            agree(p, d.config())?;
            if prediction.is_some_and(|want| want != d.config().video_prediction) {
                return Err(p.invalid("video_prediction", "disagrees with the checkpoint's configuration"));
            }
            d
        }
        None => {
            let mut cfg = preset(p)?;
            refuse_paper(p, &cfg)?;
            if let Some(want) = prediction {
                cfg.video_prediction = want;
            }
            SlowDit::new(&cfg, p.get_or("seed", 0u64)?).map_err(|e| p.invalid("preset", e))?
        }
    };
    if let Some(shards) = p.opt::<Vec<String>>("wan_checkpoint")? {
        let paths: Vec<PathBuf> = shards.iter().map(|s| p.resolve_path(s)).collect();
        let refs: Vec<&std::path::Path> = paths.iter().map(|p| p.as_path()).collect();
        dit.load_wan(&refs).map_err(|e| p.invalid("wan_checkpoint", e))?;
    }
    Ok(dit)
}

/// The keypoint encoder of `k` keypoints per view reading the last `channels` latent
/// channels (`0`: all; hidden width: the default's).
fn keypoint_config(k: usize, channels: usize) -> crate::config::KeypointConfig {
    crate::config::KeypointConfig { keypoints: k, channels, ..Default::default() }
}

/// `conv_stem = [widths]` and `conv_channels` of a `fast-dit` section: add the stem to a new
/// head, or check a checkpoint has the same one.
fn conv_stem(p: &ComponentParams, dit: &mut FastDit) -> Result<(), ConfigError> {
    let channels = p.opt::<usize>("conv_channels")?;
    let tokens = p.opt::<bool>("conv_tokens")?;
    let Some(widths) = p.opt::<Vec<usize>>("conv_stem")? else {
        return match (channels, tokens) {
            (Some(_), _) => Err(p.invalid("conv_channels", "needs `conv_stem`")),
            (_, Some(_)) => Err(p.invalid("conv_tokens", "needs `conv_stem`")),
            (None, None) => Ok(()),
        };
    };
    let want =
        crate::config::ConvStemConfig { widths, channels: channels.unwrap_or(0), tokens: tokens.unwrap_or(false) };
    if path(p, "checkpoint")?.is_some() {
        let have = dit.config().fast_conv.as_ref();
        if have.map(|c| &c.widths) != Some(&want.widths)
            || (channels.is_some() && have.map(|c| c.channels) != channels)
            || (tokens.is_some() && have.map(|c| c.tokens) != tokens)
        {
            return Err(p.invalid("conv_stem", "disagrees with the checkpoint's configuration"));
        }
        return Ok(());
    }
    dit.enable_conv_stem(want, p.get_or("seed", 0u64)?.wrapping_add(2)).map_err(|e| p.invalid("conv_stem", e))
}

/// The Fast DiT an `[action_head]` section of component `fast-dit` describes.
pub fn build_fast_dit(p: &ComponentParams, ctx: &BuildContext<'_>) -> Result<FastDit, ConfigError> {
    p.check_keys(&[
        "preset",
        "checkpoint",
        "init",
        "slow_checkpoint",
        "seed",
        "threads",
        "state_input",
        "obs_tokens",
        "keypoints",
        "keypoint_channels",
        "conv_stem",
        "conv_channels",
        "conv_tokens",
        "noise_scale",
    ])?;
    let mut dit = match path(p, "checkpoint")? {
        Some(ck) => {
            let d = FastDit::load(&ck).map_err(|e| p.invalid("checkpoint", e))?;
            agree(p, d.config())?;
            d
        }
        None => {
            let init: String = p.get_or("init", "from_slow".to_string())?;
            match init.as_str() {
                "from_slow" => {
                    let slow = match path(p, "slow_checkpoint")? {
                        Some(ck) => SlowDit::load(&ck).map_err(|e| p.invalid("slow_checkpoint", e))?,
                        None => {
                            let cfg = preset(p)?;
                            refuse_paper(p, &cfg)?;
                            SlowDit::new(&cfg, p.get_or("seed", 0u64)?).map_err(|e| p.invalid("preset", e))?
                        }
                    };
                    FastDit::from_slow(&slow).map_err(|e| p.invalid("init", e))?
                }
                "random" => {
                    let cfg = preset(p)?;
                    refuse_paper(p, &cfg)?;
                    FastDit::new(&cfg, p.get_or("seed", 0u64)?).map_err(|e| p.invalid("preset", e))?
                }
                other => return Err(p.invalid("init", format!("'{other}': expected from_slow or random"))),
            }
        }
    };
    let kp_channels = p.opt::<usize>("keypoint_channels")?;
    if kp_channels.is_some() && p.opt::<usize>("keypoints")?.is_none() {
        return Err(p.invalid("keypoint_channels", "needs `keypoints`"));
    }
    if let Some(k) = p.opt::<usize>("keypoints")? {
        let channels = kp_channels.unwrap_or(0);
        if path(p, "checkpoint")?.is_some() {
            let have = dit.config().fast_keypoints;
            if have.map(|c| c.keypoints) != Some(k)
                || (kp_channels.is_some() && have.map(|c| c.channels) != Some(channels))
            {
                return Err(p.invalid("keypoints", "disagrees with the checkpoint's configuration"));
            }
        } else {
            let kc = keypoint_config(k, channels);
            dit.enable_keypoints(kc, p.get_or("seed", 0u64)?.wrapping_add(1)).map_err(|e| p.invalid("keypoints", e))?;
        }
    }
    conv_stem(p, &mut dit)?;
    if let Some(on) = p.opt::<bool>("state_input")? {
        if path(p, "checkpoint")?.is_some() && on != dit.config().action.state_input {
            return Err(p.invalid("state_input", "disagrees with the checkpoint's configuration"));
        }
        dit.set_state_input(on);
    }
    if let Some(on) = p.opt::<bool>("obs_tokens")? {
        if path(p, "checkpoint")?.is_some() && on != dit.config().action.obs_tokens {
            return Err(p.invalid("obs_tokens", "disagrees with the checkpoint's configuration"));
        }
        dit.set_obs_tokens(on).map_err(|e| p.invalid("obs_tokens", e))?;
    }
    if let Some(wm) = ctx.world_model {
        if wm.guidance_layers() != dit.config().guidance_layers {
            return Err(p.invalid(
                "preset",
                format!(
                    "reads {} guidance layers but the world model '{}' exports {}",
                    dit.config().guidance_layers,
                    wm.name(),
                    wm.guidance_layers()
                ),
            ));
        }
    }
    Ok(dit)
}

/// The causal VAE a `[tokenizer]` section of component `causal-vae` describes (also used by
/// the tokenizer's training stage, which needs the trainable network).
pub fn build_causal_vae(p: &ComponentParams) -> Result<CausalVae, ConfigError> {
    p.check_keys(&["preset", "hidden", "checkpoint", "seed", "threads"])?;
    let mut vae = match path(p, "checkpoint")? {
        Some(ck) => CausalVae::load(&ck).map_err(|e| p.invalid("checkpoint", e))?,
        None => {
            let cfg = preset(p)?;
            let hidden: usize = p.get_or("hidden", 256)?;
            let vc = VaeConfig::for_video(&cfg.video, hidden).map_err(|e| p.invalid("preset", e))?;
            CausalVae::new(vc, p.get_or("seed", 0u64)?).map_err(|e| p.invalid("preset", e))?
        }
    };
    if p.opt::<usize>("threads")?.is_some() {
        vae.set_threads(threads(p)?);
    }
    Ok(vae)
}

impl Plugin for ModelsPlugin {
    fn name(&self) -> &str {
        PLUGIN_NAME
    }

    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError> {
        registry.register::<dyn WorldModel>("slow-dit", |p, _ctx| {
            let dit = build_slow_dit(p)?;
            Ok(Box::new(SlowWorldModel::new("slow-dit", dit, threads(p)?)))
        })?;
        registry.register::<dyn ActionHead>("fast-dit", |p, ctx| {
            let dit = build_fast_dit(p, ctx)?;
            let head = FastActionHead::new("fast-dit", dit, threads(p)?)
                .with_noise_scale(p.get_or("noise_scale", 1.0f32)?)
                .map_err(|e| p.invalid("noise_scale", e))?;
            Ok(Box::new(head))
        })?;
        registry.register::<dyn ActionHead>("flow-head", |p, _ctx| {
            p.check_keys(&["preset", "checkpoint", "seed", "threads"])?;
            let head = match path(p, "checkpoint")? {
                Some(ck) => {
                    let h = FlowHead::load(&ck).map_err(|e| p.invalid("checkpoint", e))?;
                    agree(p, h.family())?;
                    h
                }
                None => {
                    let cfg = preset(p)?;
                    let fc = FlowHeadConfig::for_config(&cfg);
                    FlowHead::new(&fc, &cfg, p.get_or("seed", 0u64)?).map_err(|e| p.invalid("preset", e))?
                }
            };
            Ok(Box::new(FlowActionHead::new("flow-head", head, threads(p)?)))
        })?;
        registry.register::<dyn Tokenizer>("patch", |p, _ctx| {
            p.check_keys(&["stride"])?;
            let stride: [usize; 3] = p.get_or("stride", [4, 8, 8])?;
            Ok(Box::new(PatchTokenizer::new(stride).map_err(|e| p.invalid("stride", e))?))
        })?;
        registry.register::<dyn Tokenizer>("causal-vae", |p, _ctx| Ok(Box::new(build_causal_vae(p)?)))?;
        registry.register::<dyn TextEncoder>("byte-text", |p, _ctx| {
            p.check_keys(&["preset", "checkpoint", "seed"])?;
            if let Some(ck) = path(p, "checkpoint")? {
                return Ok(Box::new(ByteTextEncoder::load(&ck).map_err(|e| p.invalid("checkpoint", e))?));
            }
            let cfg = preset(p)?;
            let tc = ByteTextConfig::with_width(cfg.slow.text_dim);
            let enc = ByteTextEncoder::new(tc, p.get_or("seed", 0u64)?).map_err(|e| p.invalid("preset", e))?;
            Ok(Box::new(enc))
        })?;
        registry.register::<dyn TextEncoder>("precomputed-text", |p, _ctx| {
            p.check_keys(&["path"])?;
            let file = p.resolve_path(&p.get::<String>("path")?);
            Ok(Box::new(PrecomputedText::load(&file).map_err(|e| p.invalid("path", e))?))
        })?;
        Ok(())
    }
}
