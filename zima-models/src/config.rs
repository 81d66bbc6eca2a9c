//! Model configurations of the Slow and Fast DiTs (presets `tiny`, `small`, `paper`) and the
//! parameter count by shape only (nothing is allocated).
//!
//! Legend: `D` width, `H` heads, `Dh = D/H`, `F` FFN width, `L` layers, `Cz` latent channels,
//! `P = pt·ph·pw` patch volume, `Ct` text width (umT5: 4096), `Cf` sinusoidal frequency width,
//! `A = 100` unified state/action width, `K` chunks, `N` guidance layers.
//!
//! # Parameter layout
//! Names and shapes follow the Wan2.2 checkpoint keys (`wan/modules/model.py`, PyTorch
//! `Linear` weights are `[out, in]`), so a Wan-layout checkpoint loads by name and shape:
//! ```text
//! patch_embedding.{weight [D, Cz, pt, ph, pw], bias [D]}            Conv3d, stride = kernel
//! text_embedding.0 Linear Ct→D, GELU(tanh), text_embedding.2 Linear D→D
//! time_embedding.0 Linear Cf→D, SiLU, time_embedding.2 Linear D→D
//! time_projection.1 Linear D→6D (after a SiLU)
//! blocks.{l}.modulation [1, 6, D]
//! blocks.{l}.norm1 / norm2 (LayerNorm, no affine: no parameters)
//! blocks.{l}.self_attn.{q,k,v,o} Linear D→D (+bias), .norm_q/.norm_k.weight [D] (RMSNorm)
//! blocks.{l}.norm3.{weight,bias} [D] (affine LayerNorm before cross-attn; Wan2.2 5B has it)
//! blocks.{l}.cross_attn.{q,k,v,o} Linear D→D (+bias), .norm_q/.norm_k.weight [D]
//! blocks.{l}.ffn.0 Linear D→F, GELU(tanh), blocks.{l}.ffn.2 Linear F→D
//! head.norm (no affine), head.head Linear D→Cz·P, head.modulation [1, 2, D]
//! ```
//! Ours (not in Wan; initialised fresh, documented here):
//! ```text
//! state_embedding.0 Linear 2A→D, GELU(tanh), state_embedding.2 Linear D→D
//!     input: the 100 state values (invalid slots zeroed) ‖ the 100-bit validity mask
//! action_embedding.0 Linear 2A→D, GELU(tanh), action_embedding.2 Linear D→D
//!     input: the 100 noised action values ‖ the validity mask (one token per horizon step)
//! action_head.modulation [1, 2, D], action_head.head Linear D→A   (Wan Head form, LN no affine)
//! ```
//! The noise level of every token (video, action; 0 for clean context, state and an RTC
//! prefix) enters through the shared per-token adaLN (`time_embedding`/`time_projection`).
//!
//! # Fast branch (docs/design.md §4)
//! `L_fast = N = 12` blocks initialised from the first 12 Slow blocks with weights linearly
//! interpolated along channel dims. **Decision**: width `D = 1536` (half of 3072), `F = 7168`
//! (half of 14336), and the **same head count** as Slow (24), so `Dh = 64`: every Fast head is
//! initialised from the matching Slow head, and a per-layer, per-head guidance adapter
//! `blocks.{l}.guidance.{k,v}.weight [H, Dh_fast, Dh_slow]` maps the Slow cache (pre-RoPE keys
//! after `norm_k`, and values) into the Fast head space; it is initialised with the same
//! interpolation operator and costs 0.4M per layer. RoPE is then applied with the Slow tokens'
//! positions. The Fast model has no video head. With these choices Fast ≈ 0.52B (see
//! `model_info("paper")`). Fast shares the Slow text width (same umT5 features).
//!
//! # Example
//! ```
//! let info = zima_models::config::model_info("paper").unwrap();
//! let slow = info["slow_params"].as_u64().unwrap() as f64;
//! assert!((slow / 5.0e9 - 1.0).abs() < 0.02);
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::sequence::{FastSpec, SlowSpec, StateAttention, VideoGrid};

/// Width of the unified state/action space (docs/design.md §1).
pub const UNIFIED_DIM: usize = 100;

/// The preset a model section without `preset` (and `zima model info` without `--preset`)
/// uses.
pub const DEFAULT_PRESET: &str = "small";

/// The preset names.
pub const PRESETS: [&str; 12] = [
    "tiny",
    "mini",
    "mini-px",
    "mini-px8",
    "mini-px64",
    "mini-px-g16",
    "mini-px64-g16",
    "wide-px",
    "mini-px-f128",
    "base",
    "small",
    "paper",
];

/// Configuration errors, naming the key and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// A value that breaks a constraint.
    #[error("config `{key}`: expected {expected}, got {got}")]
    Invalid {
        /// Dotted key, e.g. `slow.heads`.
        key: String,
        /// What was expected.
        expected: String,
        /// What was found.
        got: String,
    },
    /// Not one of [`PRESETS`].
    #[error("unknown model preset `{0}` (known: {known})", known = PRESETS.join(", "))]
    UnknownPreset(String),
    /// The JSON text did not parse into a [`Config`].
    #[error("config JSON: {0}")]
    Parse(String),
}

fn invalid(key: impl Into<String>, expected: impl Into<String>, got: impl ToString) -> ConfigError {
    ConfigError::Invalid { key: key.into(), expected: expected.into(), got: got.to_string() }
}

/// One Wan-style DiT tower.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DitConfig {
    /// Width `D`.
    pub dim: usize,
    /// Attention heads `H`.
    pub heads: usize,
    /// Blocks `L`.
    pub layers: usize,
    /// FFN width `F`.
    pub ffn_dim: usize,
    /// Text feature width `Ct` (input of `text_embedding`).
    pub text_dim: usize,
    /// Sinusoidal timestep width `Cf`.
    pub freq_dim: usize,
    /// LayerNorm / RMSNorm epsilon.
    pub eps: f32,
    /// RoPE base.
    pub rope_theta: f64,
}

impl DitConfig {
    /// Head width `Dh = D / H`.
    pub fn head_dim(&self) -> usize {
        self.dim / self.heads.max(1)
    }

    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        for (k, v) in [
            ("dim", self.dim),
            ("heads", self.heads),
            ("layers", self.layers),
            ("ffn_dim", self.ffn_dim),
            ("text_dim", self.text_dim),
            ("freq_dim", self.freq_dim),
        ] {
            if v == 0 {
                return Err(invalid(format!("{prefix}.{k}"), "a positive integer", 0));
            }
        }
        if !self.dim.is_multiple_of(self.heads) {
            return Err(invalid(
                format!("{prefix}.dim"),
                format!("a multiple of {prefix}.heads = {}", self.heads),
                self.dim,
            ));
        }
        let hd = self.head_dim();
        // 3-axis RoPE: the Dh/2 pairs split into (c − 2⌊c/3⌋, ⌊c/3⌋, ⌊c/3⌋); each axis needs ≥ 1.
        if !hd.is_multiple_of(2) || hd / 2 < 3 {
            return Err(invalid(
                format!("{prefix}.heads"),
                "a head width dim/heads that is even and ≥ 6 (3-axis RoPE split)",
                format!("head width {hd}"),
            ));
        }
        if !self.freq_dim.is_multiple_of(2) {
            return Err(invalid(format!("{prefix}.freq_dim"), "an even number", self.freq_dim));
        }
        if !(self.eps > 0.0 && self.eps.is_finite()) {
            return Err(invalid(format!("{prefix}.eps"), "a finite value > 0", self.eps));
        }
        if !(self.rope_theta > 1.0 && self.rope_theta.is_finite()) {
            return Err(invalid(format!("{prefix}.rope_theta"), "a finite value > 1", self.rope_theta));
        }
        Ok(())
    }
}

/// Video canvas and tokenizer geometry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoConfig {
    /// Canvas views `V` (one per row of the vertical canvas).
    pub views: usize,
    /// Pixel height of one view.
    pub view_height: usize,
    /// Pixel width of a view.
    pub view_width: usize,
    /// Latent channels `Cz` of the tokenizer.
    pub latent_channels: usize,
    /// Tokenizer stride `[t, h, w]`.
    pub stride: [usize; 3],
    /// DiT patch `[pt, ph, pw]` (`pt` must be 1: `B_0` is one latent frame).
    pub patch: [usize; 3],
    /// Temporal chunks `K` (transitions); the clip has `frames_per_chunk·K + 1` frames.
    pub chunks: usize,
    /// Pixel frames per chunk (8 in the paper).
    pub frames_per_chunk: usize,
}

impl VideoConfig {
    /// Frames of a clip: `frames_per_chunk·K + 1`.
    pub fn clip_frames(&self) -> usize {
        self.frames_per_chunk * self.chunks + 1
    }

    /// Latent frames per chunk block.
    pub fn latent_frames_per_chunk(&self) -> usize {
        self.frames_per_chunk / self.stride[0].max(1)
    }

    /// Latent frames of a clip: `1 + K·frames_per_chunk/stride_t`.
    pub fn latent_frames(&self) -> usize {
        1 + self.chunks * self.latent_frames_per_chunk()
    }

    /// The DiT token grid of one latent frame.
    pub fn grid(&self) -> VideoGrid {
        VideoGrid {
            views: self.views,
            view_rows: self.view_height / (self.stride[1] * self.patch[1]).max(1),
            cols: self.view_width / (self.stride[2] * self.patch[2]).max(1),
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        for (k, v) in [
            ("views", self.views),
            ("view_height", self.view_height),
            ("view_width", self.view_width),
            ("latent_channels", self.latent_channels),
            ("chunks", self.chunks),
            ("frames_per_chunk", self.frames_per_chunk),
        ] {
            if v == 0 {
                return Err(invalid(format!("video.{k}"), "a positive integer", 0));
            }
        }
        if self.stride.contains(&0) || self.patch.contains(&0) {
            return Err(invalid(
                "video.stride / video.patch",
                "positive entries",
                format!("{:?} / {:?}", self.stride, self.patch),
            ));
        }
        if self.patch[0] != 1 {
            return Err(invalid("video.patch[0]", "1 (the first latent block is a single frame)", self.patch[0]));
        }
        if !self.frames_per_chunk.is_multiple_of(self.stride[0]) {
            return Err(invalid(
                "video.frames_per_chunk",
                format!("a multiple of the temporal stride {}", self.stride[0]),
                self.frames_per_chunk,
            ));
        }
        for (k, px, s, p) in [
            ("video.view_height", self.view_height, self.stride[1], self.patch[1]),
            ("video.view_width", self.view_width, self.stride[2], self.patch[2]),
        ] {
            if px % (s * p) != 0 {
                return Err(invalid(k, format!("a multiple of stride·patch = {}", s * p), px));
            }
        }
        Ok(())
    }
}

/// Unified action space and horizon.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    /// Unified slot width `A` (100, docs/design.md §1).
    pub dim: usize,
    /// Action horizon `H` of a clip (24); the Slow branch gives each transition `H / K` steps,
    /// the Fast branch predicts all `H`.
    pub horizon: usize,
    /// Whether the Fast head reads the robot state token. `false`: the state token is zero in
    /// training and at inference, so the chunk depends on the observation (and text, guidance)
    /// alone — a recorded trajectory cannot be recalled from the start pose.
    #[serde(default = "state_input_default")]
    pub state_input: bool,
    /// Whether the Fast head's sequence holds the observation's patch tokens. `false`: only the
    /// state token and the actions (plus text and guidance) are attended to, and the
    /// observation reaches the head through its perception encoders alone (conv stem or
    /// keypoints on the state token) — a fraction of the tokens, so several times the samples
    /// per second.
    #[serde(default = "state_input_default")]
    pub obs_tokens: bool,
}

fn state_input_default() -> bool {
    true
}

/// Sizes of the Fast head's keypoint encoder ([`crate::models::keypoints`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeypointConfig {
    /// Hidden channels `C1` of the first convolution.
    pub hidden: usize,
    /// Keypoints `K` per view (channels of the second convolution).
    pub keypoints: usize,
    /// Latent channels the first convolution reads: the last `channels` of each cell, `0` for
    /// all. The `patch` tokenizer lays a latent frame's `st` pixel frames out oldest first, so
    /// its last `3·sh·sw` channels are the newest frame alone.
    #[serde(default)]
    pub channels: usize,
}

impl Default for KeypointConfig {
    fn default() -> Self {
        Self { hidden: 32, keypoints: 16, channels: 0 }
    }
}

impl KeypointConfig {
    /// Both sizes positive.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.hidden == 0 || self.keypoints < 2 {
            return Err(format!("keypoint encoder: hidden ≥ 1 and keypoints ≥ 2, got {self:?}"));
        }
        Ok(())
    }
}

/// Sizes of the Fast head's convolutional stem ([`crate::models::conv_stem`]).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvStemConfig {
    /// Output channels of each 3×3 convolution: the first has stride 1, every later one stride 2.
    pub widths: Vec<usize>,
    /// Latent channels the first convolution reads: the last `channels` of each cell, `0` for
    /// all (as [`KeypointConfig::channels`]).
    #[serde(default)]
    pub channels: usize,
    /// Whether the stem also feeds every observation token: the map of the first layer on the
    /// tokens' grid, projected per cell and added to that token's patch embedding.
    #[serde(default)]
    pub tokens: bool,
}

impl Default for ConvStemConfig {
    fn default() -> Self {
        Self { widths: vec![32, 64, 128], channels: 0, tokens: false }
    }
}

impl ConvStemConfig {
    /// At least one layer, every width positive.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.widths.is_empty() || self.widths.contains(&0) {
            return Err(format!("conv stem: at least one layer, every width ≥ 1, got {:?}", self.widths));
        }
        Ok(())
    }
}

/// The whole model family: Slow, Fast and the geometry they share.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Preset or user name.
    pub name: String,
    /// The Slow world model.
    pub slow: DitConfig,
    /// The Fast action head.
    pub fast: DitConfig,
    /// Video geometry.
    pub video: VideoConfig,
    /// Action geometry.
    pub action: ActionConfig,
    /// Slow layers whose video K/V are exported to Fast (`N`; one per Fast block).
    pub guidance_layers: usize,
    /// Text tokens the models see: a shorter instruction embedding is zero-padded to this
    /// length (as Wan pads its umT5 features to 512, with no cross-attention mask), a longer
    /// one truncated, so training batches and inference see the same context. 0 = as given.
    #[serde(default)]
    pub text_len: usize,
    /// The Fast head's keypoint encoder of the latest observation; `None`: the head sees the
    /// observation through its patch tokens only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fast_keypoints: Option<KeypointConfig>,
    /// The Fast head's convolutional stem over the latest observation; `None`: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fast_conv: Option<ConvStemConfig>,
    /// What the Slow's video head outputs ([`VideoPrediction`]; default the velocity).
    #[serde(default, skip_serializing_if = "VideoPrediction::is_velocity")]
    pub video_prediction: VideoPrediction,
}

/// What the Slow DiT's video head regresses. Either way the network's video output is a
/// flow-matching velocity `v̂ = ε − x` (the losses, samplers and distillers are unchanged); with
/// [`VideoPrediction::Clean`] the head predicts the clean target `x̂` and the velocity follows
/// from the noised input as `v̂ = (x_σ − x̂) / max(σ, σ_min)` ([`CLEAN_SIGMA_MIN`]).
///
/// A token of raw-pixel latents holds hundreds of values (768 for `mini-px`) and the towers
/// are a few dozen wide: a velocity carries the token's noise, which no narrow network can pass
/// through, while the clean frame lies near a low-dimensional set the network can reach (Li &
/// He, "Back to Basics: Let Denoising Generative Models Denoise", 2025).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VideoPrediction {
    /// The head outputs the velocity `ε − x` (Wan's parameterisation).
    #[default]
    Velocity,
    /// The head outputs the clean target `x̂`.
    Clean,
}

/// The σ below which [`VideoPrediction::Clean`] divides by this floor instead (the velocity
/// of a nearly clean token would amplify the head's error without bound).
pub const CLEAN_SIGMA_MIN: f32 = 0.05;

impl VideoPrediction {
    /// Whether this is the default [`VideoPrediction::Velocity`].
    pub fn is_velocity(&self) -> bool {
        *self == VideoPrediction::Velocity
    }
}

impl Config {
    /// Test-sized: CPU train steps take milliseconds (31 Slow tokens, 12 Fast tokens).
    pub fn tiny() -> Self {
        Self {
            name: "tiny".into(),
            slow: DitConfig {
                dim: 32,
                heads: 2,
                layers: 2,
                ffn_dim: 64,
                text_dim: 16,
                freq_dim: 32,
                eps: 1e-6,
                rope_theta: 10000.0,
            },
            fast: DitConfig {
                dim: 16,
                heads: 2,
                layers: 1,
                ffn_dim: 32,
                text_dim: 16,
                freq_dim: 32,
                eps: 1e-6,
                rope_theta: 10000.0,
            },
            video: VideoConfig {
                views: 3,
                view_height: 16,
                view_width: 16,
                latent_channels: 4,
                stride: [4, 8, 8],
                patch: [1, 2, 2],
                chunks: 2,
                frames_per_chunk: 8,
            },
            action: ActionConfig { dim: UNIFIED_DIM, horizon: 8, state_input: true, obs_tokens: true },
            guidance_layers: 1,
            text_len: 16,
            fast_keypoints: None,
            fast_conv: None,
            video_prediction: VideoPrediction::Velocity,
        }
    }

    /// The demo's size: [`Config::tiny`]'s Slow with a Fast head as wide as the Slow and one
    /// block per Slow layer (32 wide, 2 layers, FFN 64; guidance from both Slow layers), on
    /// 32×32 views at tokenizer stride 4×4×4 (4×4 tokens per view and latent frame).
    /// The `tiny` Fast (16 × 1) does not fit the demo's action flow (its loss stalls near 0.2
    /// where the Slow's reaches 0.08), and `tiny`'s 16×16 views at stride 8 give one token per
    /// view: a 4 cm target disc is about a pixel, and the reach policies never found it.
    pub fn mini() -> Self {
        let mut c = Self::tiny();
        c.name = "mini".into();
        c.fast = DitConfig { dim: 32, heads: 2, layers: 2, ffn_dim: 64, ..c.fast };
        c.guidance_layers = 2;
        c.video.view_height = 32;
        c.video.view_width = 32;
        c.video.stride = [4, 4, 4];
        c
    }

    /// [`Config::mini`] on raw pixels: the latents are those of the parameter-free `patch`
    /// tokenizer (space-to-depth at stride 4×4×4, `3·4·4·4 = 192` channels), so the towers see
    /// every pixel of the 32×32 views — a learned tokenizer this small drops objects of a pixel
    /// or two.
    pub fn mini_px() -> Self {
        let mut c = Self::mini();
        c.name = "mini-px".into();
        c.video.latent_channels = 3 * 4 * 4 * 4;
        c
    }

    /// [`Config::mini_px`] with 1×1 DiT patches: 8×8 tokens per view and latent frame, each
    /// 4×4 pixels (192 values), 4× the tokens of `mini-px`.
    pub fn mini_px8() -> Self {
        let mut c = Self::mini_px();
        c.name = "mini-px8".into();
        c.video.patch = [1, 1, 1];
        c
    }

    /// [`Config::mini_px`] on 64×64 views: `patch` stride 4×8×8 (`3·4·8·8 = 768` channels), the
    /// same 4×4 tokens per view and latent frame.
    pub fn mini_px64() -> Self {
        let mut c = Self::mini_px();
        c.name = "mini-px64".into();
        c.video.view_height = 64;
        c.video.view_width = 64;
        c.video.stride = [4, 8, 8];
        c.video.latent_channels = 3 * 4 * 8 * 8;
        c
    }

    /// [`Config::mini_px`] with a 16×16 latent grid per view: `patch` stride 4×2×2 (`3·4·2·2 =
    /// 48` channels) and 4×4 DiT patches, so the towers see the same 4×4 tokens of 768 values
    /// per view and latent frame while the Fast head's keypoint encoder convolves cells of 2×2
    /// pixels instead of 4×4.
    pub fn mini_px_g16() -> Self {
        let mut c = Self::mini_px();
        c.name = "mini-px-g16".into();
        c.video.stride = [4, 2, 2];
        c.video.latent_channels = 3 * 4 * 2 * 2;
        c.video.patch = [1, 4, 4];
        c
    }

    /// [`Config::mini_px`] on 64×64 views at `patch` stride 4×4×4 (192 channels, a 16×16
    /// latent grid per view) with 4×4 DiT patches: the same 4×4 tokens per view and latent
    /// frame as `mini-px` (3,072 values each), keypoints on cells of 4×4 pixels of the full
    /// render.
    pub fn mini_px64_g16() -> Self {
        let mut c = Self::mini_px();
        c.name = "mini-px64-g16".into();
        c.video.view_height = 64;
        c.video.view_width = 64;
        c.video.patch = [1, 4, 4];
        c
    }

    /// [`Config::mini_px`] with both towers 64 wide (4 heads of 16, FFN 256), still 2 blocks
    /// deep: about 4× `mini-px`'s compute per token, on the same 32×32 raw-pixel views.
    pub fn wide_px() -> Self {
        let mut c = Self::mini_px();
        c.name = "wide-px".into();
        c.slow = DitConfig { dim: 64, heads: 4, layers: 2, ffn_dim: 256, ..c.slow };
        c.fast = DitConfig { dim: 64, heads: 4, layers: 2, ffn_dim: 256, ..c.fast };
        c
    }

    /// [`Config::mini_px`] with a Fast tower 128 wide (2 heads of 64, FFN 512, 2 blocks) beside
    /// the 32-wide Slow: the head's width where its sequence is short (`obs_tokens = false`:
    /// the state token, the actions, the text), and its guidance adapters map the Slow's 2
    /// heads of 16 onto 2 heads of 64.
    pub fn mini_px_f128() -> Self {
        let mut c = Self::mini_px();
        c.name = "mini-px-f128".into();
        c.fast = DitConfig { dim: 128, heads: 2, layers: 2, ffn_dim: 512, ..c.fast };
        c
    }

    /// [`Config::mini`]'s geometry (32×32 views, stride 4, text width 16) with both towers 64
    /// wide and 4 blocks deep (4 heads of 16, FFN 256; guidance from all 4 Slow layers): about
    /// 8× `mini`'s compute per token, still CPU-trainable in minutes.
    pub fn base() -> Self {
        let mut c = Self::mini();
        c.name = "base".into();
        c.slow = DitConfig { dim: 64, heads: 4, layers: 4, ffn_dim: 256, ..c.slow };
        c.fast = DitConfig { dim: 64, heads: 4, layers: 4, ffn_dim: 256, ..c.fast };
        c.guidance_layers = 4;
        c
    }

    /// Workstation-sized (fixed by the issue): Slow 256 wide, 4 heads, 8 layers, FFN 1024;
    /// Fast 128 wide, 4 layers; three 64×64 views; stride 4×8×8; K = 2 (17 frames); H = 24.
    /// Decisions: 16 latent channels, text width 256, Fast FFN 512 and 4 heads.
    pub fn small() -> Self {
        Self {
            name: "small".into(),
            slow: DitConfig {
                dim: 256,
                heads: 4,
                layers: 8,
                ffn_dim: 1024,
                text_dim: 256,
                freq_dim: 256,
                eps: 1e-6,
                rope_theta: 10000.0,
            },
            fast: DitConfig {
                dim: 128,
                heads: 4,
                layers: 4,
                ffn_dim: 512,
                text_dim: 256,
                freq_dim: 256,
                eps: 1e-6,
                rope_theta: 10000.0,
            },
            video: VideoConfig {
                views: 3,
                view_height: 64,
                view_width: 64,
                latent_channels: 16,
                stride: [4, 8, 8],
                patch: [1, 2, 2],
                chunks: 2,
                frames_per_chunk: 8,
            },
            action: ActionConfig { dim: UNIFIED_DIM, horizon: 24, state_input: true, obs_tokens: true },
            guidance_layers: 4,
            text_len: 32,
            fast_keypoints: None,
            fast_conv: None,
            video_prediction: VideoPrediction::Velocity,
        }
    }

    /// The paper: Slow = Wan2.2-TI2V-5B dims (3072 wide, 24 heads, 30 layers, FFN 14336,
    /// 48 latent channels, patch 1×2×2, umT5 4096, Cf 256, VAE stride 4×16×16); Fast = 12
    /// layers at width 1536 (see the module docs). K = 4 (33 frames), H = 24, N = 12.
    /// View size 256×320 is our choice (the paper does not state it).
    pub fn paper() -> Self {
        Self {
            name: "paper".into(),
            slow: DitConfig {
                dim: 3072,
                heads: 24,
                layers: 30,
                ffn_dim: 14336,
                text_dim: 4096,
                freq_dim: 256,
                eps: 1e-6,
                rope_theta: 10000.0,
            },
            fast: DitConfig {
                dim: 1536,
                heads: 24,
                layers: 12,
                ffn_dim: 7168,
                text_dim: 4096,
                freq_dim: 256,
                eps: 1e-6,
                rope_theta: 10000.0,
            },
            video: VideoConfig {
                views: 3,
                view_height: 256,
                view_width: 320,
                latent_channels: 48,
                stride: [4, 16, 16],
                patch: [1, 2, 2],
                chunks: 4,
                frames_per_chunk: 8,
            },
            action: ActionConfig { dim: UNIFIED_DIM, horizon: 24, state_input: true, obs_tokens: true },
            guidance_layers: 12,
            text_len: 512,
            fast_keypoints: None,
            fast_conv: None,
            video_prediction: VideoPrediction::Velocity,
        }
    }

    /// A preset by name, validated.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        let c = match name {
            "tiny" => Self::tiny(),
            "mini" => Self::mini(),
            "mini-px" => Self::mini_px(),
            "mini-px8" => Self::mini_px8(),
            "mini-px64" => Self::mini_px64(),
            "mini-px-g16" => Self::mini_px_g16(),
            "mini-px64-g16" => Self::mini_px64_g16(),
            "wide-px" => Self::wide_px(),
            "mini-px-f128" => Self::mini_px_f128(),
            "base" => Self::base(),
            "small" => Self::small(),
            "paper" => Self::paper(),
            other => return Err(ConfigError::UnknownPreset(other.to_string())),
        };
        c.validate()?;
        Ok(c)
    }

    /// Parse JSON and validate.
    pub fn from_json(text: &str) -> Result<Self, ConfigError> {
        let c: Self = serde_json::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Check every constraint; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.slow.validate("slow")?;
        self.fast.validate("fast")?;
        self.video.validate()?;
        if let Some(k) = &self.fast_keypoints {
            k.validate().map_err(|e| invalid("fast_keypoints", "hidden ≥ 1, keypoints ≥ 2", e))?;
        }
        if let Some(c) = &self.fast_conv {
            c.validate().map_err(|e| invalid("fast_conv", "at least one width, each ≥ 1", e))?;
        }
        if self.action.dim == 0 || self.action.horizon == 0 {
            return Err(invalid(
                "action.dim / action.horizon",
                "positive integers",
                format!("{} / {}", self.action.dim, self.action.horizon),
            ));
        }
        if !self.action.horizon.is_multiple_of(self.video.chunks) {
            return Err(invalid(
                "action.horizon",
                format!("a multiple of video.chunks = {}", self.video.chunks),
                self.action.horizon,
            ));
        }
        if self.fast.layers > self.slow.layers {
            return Err(invalid(
                "fast.layers",
                format!("≤ slow.layers = {} (Fast starts from the first Slow blocks)", self.slow.layers),
                self.fast.layers,
            ));
        }
        if self.guidance_layers != self.fast.layers {
            return Err(invalid(
                "guidance_layers",
                format!("= fast.layers = {} (one Slow cache layer per Fast block)", self.fast.layers),
                self.guidance_layers,
            ));
        }
        if self.fast.heads != self.slow.heads {
            return Err(invalid(
                "fast.heads",
                format!("= slow.heads = {} (per-head guidance adapter)", self.slow.heads),
                self.fast.heads,
            ));
        }
        // no width constraint between the towers: the guidance adapters map each Slow head onto
        // a Fast head of any width, and `from_slow` resamples either way
        if self.fast.text_dim != self.slow.text_dim {
            return Err(invalid(
                "fast.text_dim",
                format!("= slow.text_dim = {} (shared text encoder)", self.slow.text_dim),
                self.fast.text_dim,
            ));
        }
        Ok(())
    }

    /// The Slow sequence spec of a training clip (`video_only`: no state/action streams).
    pub fn slow_spec(&self, video_only: bool) -> SlowSpec {
        SlowSpec {
            grid: self.video.grid(),
            transitions: self.video.chunks,
            first_block_frames: 1,
            frames_per_block: self.video.latent_frames_per_chunk(),
            action_tokens_per_block: if video_only {
                None
            } else {
                Some(self.action.horizon / self.video.chunks.max(1))
            },
            include_final_context: false,
            view_valid: vec![true; self.video.views],
            state_attention: StateAttention::default(),
        }
    }

    /// The Fast sequence spec (one observation frame, the whole horizon valid).
    pub fn fast_spec(&self) -> FastSpec {
        let mut spec = FastSpec::new(self.video.grid(), self.action.horizon);
        spec.obs_frames = usize::from(self.action.obs_tokens);
        spec
    }
}

/// One named parameter tensor and its shape.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct ParamShape {
    /// Checkpoint key, e.g. `blocks.0.self_attn.q.weight`.
    pub name: String,
    /// Shape (PyTorch order).
    pub shape: Vec<usize>,
    /// Group for the breakdown (`blocks`, `head`, `text_embedding`, …).
    pub group: &'static str,
}

impl ParamShape {
    /// Element count.
    pub fn numel(&self) -> u64 {
        self.shape.iter().map(|&d| d as u64).product()
    }
}

struct Shapes(Vec<ParamShape>);

impl Shapes {
    fn add(&mut self, group: &'static str, name: String, shape: &[usize]) {
        self.0.push(ParamShape { name, shape: shape.to_vec(), group });
    }
    fn linear(&mut self, group: &'static str, name: &str, din: usize, dout: usize) {
        self.add(group, format!("{name}.weight"), &[dout, din]);
        self.add(group, format!("{name}.bias"), &[dout]);
    }
}

/// The parts every tower shares: embeddings, blocks, our state/action modules.
fn tower(s: &mut Shapes, d: &DitConfig, v: &VideoConfig, a: &ActionConfig) {
    let dim = d.dim;
    let [pt, ph, pw] = v.patch;
    s.add("patch_embedding", "patch_embedding.weight".into(), &[dim, v.latent_channels, pt, ph, pw]);
    s.add("patch_embedding", "patch_embedding.bias".into(), &[dim]);
    s.linear("text_embedding", "text_embedding.0", d.text_dim, dim);
    s.linear("text_embedding", "text_embedding.2", dim, dim);
    s.linear("time_embedding", "time_embedding.0", d.freq_dim, dim);
    s.linear("time_embedding", "time_embedding.2", dim, dim);
    s.linear("time_projection", "time_projection.1", dim, 6 * dim);
    for l in 0..d.layers {
        let p = format!("blocks.{l}");
        s.add("blocks", format!("{p}.modulation"), &[1, 6, dim]);
        for att in ["self_attn", "cross_attn"] {
            for n in ["q", "k", "v", "o"] {
                s.linear("blocks", &format!("{p}.{att}.{n}"), dim, dim);
            }
            s.add("blocks", format!("{p}.{att}.norm_q.weight"), &[dim]);
            s.add("blocks", format!("{p}.{att}.norm_k.weight"), &[dim]);
            if att == "self_attn" {
                s.add("blocks", format!("{p}.norm3.weight"), &[dim]);
                s.add("blocks", format!("{p}.norm3.bias"), &[dim]);
            }
        }
        s.linear("blocks", &format!("{p}.ffn.0"), dim, d.ffn_dim);
        s.linear("blocks", &format!("{p}.ffn.2"), d.ffn_dim, dim);
    }
    s.linear("state_embedding", "state_embedding.0", 2 * a.dim, dim);
    s.linear("state_embedding", "state_embedding.2", dim, dim);
    s.linear("action_embedding", "action_embedding.0", 2 * a.dim, dim);
    s.linear("action_embedding", "action_embedding.2", dim, dim);
    s.add("action_head", "action_head.modulation".into(), &[1, 2, dim]);
    s.linear("action_head", "action_head.head", dim, a.dim);
}

/// Every named Slow parameter with its shape (Wan2.2 layout + our state/action modules).
pub fn slow_param_shapes(cfg: &Config) -> Vec<ParamShape> {
    let mut s = Shapes(Vec::new());
    tower(&mut s, &cfg.slow, &cfg.video, &cfg.action);
    let d = cfg.slow.dim;
    let out = cfg.video.latent_channels * cfg.video.patch.iter().product::<usize>();
    s.linear("head", "head.head", d, out);
    s.add("head", "head.modulation".into(), &[1, 2, d]);
    s.0
}

/// Every named Fast parameter with its shape (no video head; per-head guidance adapters).
pub fn fast_param_shapes(cfg: &Config) -> Vec<ParamShape> {
    let mut s = Shapes(Vec::new());
    tower(&mut s, &cfg.fast, &cfg.video, &cfg.action);
    let (h, dhf, dhs) = (cfg.fast.heads, cfg.fast.head_dim(), cfg.slow.head_dim());
    for l in 0..cfg.fast.layers {
        for n in ["k", "v"] {
            s.add("guidance_adapter", format!("blocks.{l}.guidance.{n}.weight"), &[h, dhf, dhs]);
        }
    }
    if let Some(k) = &cfg.fast_keypoints {
        let cz = cfg.video.latent_channels;
        for (n, out, inp) in [
            ("conv1", k.hidden, 9 * if k.channels == 0 { cz } else { k.channels }),
            ("conv2", k.keypoints, 9 * k.hidden),
            ("proj", cfg.fast.dim, cfg.video.views * 2 * k.keypoints),
        ] {
            s.add("obs_keypoints", format!("obs_keypoints.{n}.weight"), &[out, inp]);
            s.add("obs_keypoints", format!("obs_keypoints.{n}.bias"), &[out]);
        }
    }
    if let Some(c) = &cfg.fast_conv {
        let v = &cfg.video;
        let (mut h, mut w) = (v.view_height / v.stride[1].max(1), v.view_width / v.stride[2].max(1));
        let mut inp = if c.channels == 0 { v.latent_channels } else { c.channels };
        for (i, &out) in c.widths.iter().enumerate() {
            s.add("obs_conv", format!("obs_conv.{i}.weight"), &[out, 9 * inp]);
            s.add("obs_conv", format!("obs_conv.{i}.bias"), &[out]);
            if i > 0 {
                (h, w) = ((h.max(1) - 1) / 2 + 1, (w.max(1) - 1) / 2 + 1);
            }
            inp = out;
        }
        s.add("obs_conv", "obs_conv.proj.weight".to_string(), &[cfg.fast.dim, v.views * h * w * inp]);
        s.add("obs_conv", "obs_conv.proj.bias".to_string(), &[cfg.fast.dim]);
    }
    s.0
}

/// A parameter total and its per-group breakdown.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct ParamCount {
    /// All parameters.
    pub total: u64,
    /// Parameters per group.
    pub groups: BTreeMap<String, u64>,
    /// Parameters of one block (`blocks` / layers; excludes guidance adapters).
    pub per_block: u64,
}

/// Sum shapes by group.
pub fn count(shapes: &[ParamShape], layers: usize) -> ParamCount {
    let mut groups = BTreeMap::new();
    for p in shapes {
        *groups.entry(p.group.to_string()).or_insert(0u64) += p.numel();
    }
    let blocks = groups.get("blocks").copied().unwrap_or(0);
    ParamCount { total: shapes.iter().map(ParamShape::numel).sum(), per_block: blocks / layers.max(1) as u64, groups }
}

/// Model facts for `zima model info --preset NAME`: parameter counts (total, per group, per
/// block, the Wan-only part of Slow) and sequence lengths. Allocates nothing but the JSON.
pub fn model_info(preset: &str) -> Result<serde_json::Value, ConfigError> {
    let cfg = Config::preset(preset)?;
    config_info(&cfg)
}

/// [`model_info`] for any validated configuration.
pub fn config_info(cfg: &Config) -> Result<serde_json::Value, ConfigError> {
    cfg.validate()?;
    let slow = count(&slow_param_shapes(cfg), cfg.slow.layers);
    let fast = count(&fast_param_shapes(cfg), cfg.fast.layers);
    let ours = ["state_embedding", "action_embedding", "action_head"];
    let wan: u64 = slow.groups.iter().filter(|(k, _)| !ours.contains(&k.as_str())).map(|(_, v)| *v).sum();
    let seq_err = |e: crate::sequence::SequenceError| invalid("video", "a valid token layout", e);
    let slow_tokens = crate::sequence::SequenceLayout::slow(&cfg.slow_spec(false)).map_err(seq_err)?.len();
    let slow_video_only = crate::sequence::SequenceLayout::slow(&cfg.slow_spec(true)).map_err(seq_err)?.len();
    let fast_tokens = crate::sequence::SequenceLayout::fast(&cfg.fast_spec()).map_err(seq_err)?.len();
    let config = serde_json::to_value(cfg).map_err(|e| ConfigError::Parse(e.to_string()))?;
    Ok(serde_json::json!({
        "preset": cfg.name,
        "slow_params": slow.total,
        "fast_params": fast.total,
        "slow_wan_params": wan,
        "slow_groups": slow.groups,
        "fast_groups": fast.groups,
        "slow_block_params": slow.per_block,
        "fast_block_params": fast.per_block,
        "slow_tensors": slow_param_shapes(cfg).len(),
        "fast_tensors": fast_param_shapes(cfg).len(),
        "tokens": {
            "clip_frames": cfg.video.clip_frames(),
            "latent_frames": cfg.video.latent_frames(),
            "video_tokens_per_latent_frame": cfg.video.grid().tokens_per_frame(),
            "slow": slow_tokens,
            "slow_video_only": slow_video_only,
            "fast": fast_tokens,
        },
        "config": config,
    }))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may panic
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for p in PRESETS {
            let c = Config::preset(p).unwrap();
            let text = serde_json::to_string(&c).unwrap();
            assert_eq!(Config::from_json(&text).unwrap(), c);
        }
        assert!(matches!(Config::preset("huge"), Err(ConfigError::UnknownPreset(_))));
    }

    #[test]
    fn paper_counts() {
        let c = Config::paper();
        let slow = count(&slow_param_shapes(&c), 30);
        let fast = count(&fast_param_shapes(&c), 12);
        // Wan2.2-TI2V-5B by hand: 30·163,656,704 + 592,896 + 22,026,240 + 10,229,760
        // + 56,641,536 + 596,160 = 4,999,787,712.
        assert_eq!(slow.per_block, 163_656_704);
        let info = model_info("paper").unwrap();
        assert_eq!(info["slow_wan_params"].as_u64().unwrap(), 4_999_787_712);
        assert!((slow.total as f64 / 5.0e9 - 1.0).abs() < 0.02, "{}", slow.total);
        assert!((fast.total as f64 / 0.5e9 - 1.0).abs() < 0.1, "{}", fast.total);
        assert_eq!(info["slow_params"].as_u64().unwrap(), slow.total);
        assert_eq!(info["fast_params"].as_u64().unwrap(), fast.total);
        // names follow Wan keys
        let names: Vec<String> = slow_param_shapes(&c).into_iter().map(|p| p.name).collect();
        for k in [
            "patch_embedding.weight",
            "text_embedding.2.bias",
            "time_projection.1.weight",
            "blocks.0.self_attn.q.weight",
            "blocks.29.cross_attn.norm_k.weight",
            "blocks.0.norm3.bias",
            "blocks.7.ffn.2.weight",
            "head.head.weight",
            "head.modulation",
        ] {
            assert!(names.iter().any(|n| n == k), "{k}");
        }
        let unique: std::collections::BTreeSet<_> = names.iter().collect();
        assert_eq!(unique.len(), names.len());
        let pe = slow_param_shapes(&c).into_iter().find(|p| p.name == "patch_embedding.weight").unwrap();
        assert_eq!(pe.shape, vec![3072, 48, 1, 2, 2]);
    }

    #[test]
    fn print_counts() {
        // `cargo test -p zima-models --lib config::tests::print_counts -- --nocapture`
        for p in PRESETS {
            let i = model_info(p).unwrap();
            println!(
                "{p}: slow {} (Wan part {}), fast {}, tokens {}",
                i["slow_params"], i["slow_wan_params"], i["fast_params"], i["tokens"]
            );
        }
    }

    #[test]
    fn small_and_tiny_geometry() {
        let s = Config::small();
        assert_eq!(s.video.clip_frames(), 17);
        assert_eq!(s.video.latent_frames(), 5);
        assert_eq!(s.video.grid().tokens_per_frame(), 3 * 4 * 4);
        let info = model_info("small").unwrap();
        // 5 latent frames of c/z (1 + 2 + 2 + 2 = 7 frames) · 48 + 2 · (1 + 12)
        assert_eq!(info["tokens"]["slow"].as_u64().unwrap(), 7 * 48 + 26);
        let t = model_info("tiny").unwrap();
        assert_eq!(t["tokens"]["slow"].as_u64().unwrap(), 31);
        assert!(t["slow_params"].as_u64().unwrap() < 200_000);
    }

    #[test]
    fn validation_names_the_key() {
        let mut c = Config::tiny();
        c.slow.heads = 3;
        match c.validate() {
            Err(ConfigError::Invalid { key, .. }) => assert_eq!(key, "slow.dim"),
            other => panic!("{other:?}"),
        }
        let mut c = Config::tiny();
        c.fast.heads = 4; // Dh = 4: RoPE split impossible (and heads differ)
        c.slow.heads = 4;
        c.slow.dim = 16;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("slow.heads") && e.contains("RoPE"), "{e}");
        let mut c = Config::tiny();
        c.action.horizon = 7;
        assert!(c.validate().unwrap_err().to_string().contains("action.horizon"));
        let mut c = Config::tiny();
        c.video.view_height = 20;
        assert!(c.validate().unwrap_err().to_string().contains("video.view_height"));
        let mut c = Config::tiny();
        c.guidance_layers = 2;
        assert!(c.validate().unwrap_err().to_string().contains("guidance_layers"));
        assert!(matches!(Config::from_json("{\"name\": 1}"), Err(ConfigError::Parse(_))));
    }
}
