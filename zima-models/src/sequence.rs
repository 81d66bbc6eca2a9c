//! Token sequences of the Slow and Fast DiTs and their self-attention masks
//! (docs/design.md §3–4; paper, Appendix "Attention Masks").
//!
//! Legend: `T` tokens of one sequence, `K` transitions (temporal chunks), `V` canvas views
//! (rows of the vertical canvas), `Hv`×`W` token grid of one view in one latent frame,
//! `H` action horizon, `G` mask groups, `Ts` Slow video tokens exported as guidance K/V.
//!
//! # Streams and blocks
//! Every self-attention token belongs to a [`Stream`] and a block (transition) index:
//! * `c_i` — clean video context: the clean copy of latent block `B_i`;
//! * `z_i` — noised video target of transition `i`: the noised copy of latent block `B_{i+1}`
//!   (so the "clean outcome" of transition `i` is `c_{i+1}`);
//! * `s_i` — the state at the start of transition `i` (one token: 100 values + 100 mask bits);
//! * `a_i` — the noised action sub-chunk that drives transition `i` (`H / K` tokens).
//!
//! Latent block `B_0` is the first latent frame(s) (the conditioning image of Wan's `1 + 4n`
//! temporal layout); `B_1..B_K` hold the chunks. Text is not in the sequence: it enters by
//! cross-attention in every block. Video tokens are ordered `(frame, row, col)` as Wan flattens
//! its patch grid; the canvas stacks the views vertically, so the view of a token is
//! `row / Hv`.
//!
//! # Slow rule (docs/design.md §3)
//! * `c_i` → `c_j` for `j ≤ i`.
//! * `z_i`, `a_i` → `c_j` (`j ≤ i`), `s_i`, `z_i`, `a_i`. Never another block's `z`/`a`/`s`, never
//!   `c_{>i}` (that would leak the clean outcome of transition `i` or later).
//! * `s_i` — **decision**: the paper says state tokens "serve purely as conditioning inputs"
//!   and its figure is missing from the source. By default ([`StateAttention::CleanHistory`])
//!   `s_i` → `c_{≤i}`, `s_i`: it may read the already-observed clean history (no leak, and the
//!   targets then read a context-aware state), never any target. [`StateAttention::Local`]
//!   (`s_i` → `s_i` only, as the Fast state queries) is available for ablations.
//! * Video-only pre-training: the `s`/`a` segments are simply absent.
//! * Padded views: their tokens are in a padding group that no query sees and whose queries see
//!   nothing (the engine outputs 0 for such rows); [`SequenceLayout::query_valid`] also gives
//!   the loss mask. The engine shares one mask per batch, so samples with different view
//!   validity need separate layouts (calls), or a batch grouped by validity pattern.
//! * An optional clean `c_K` ([`SlowSpec::include_final_context`]) is attended by nobody but
//!   itself (teacher-forcing "clean future target" of the paper's Stage II text); off by default.
//!
//! # Fast rule (docs/design.md §4)
//! Streams `c` (updated observation latents), `s` (current state), `a` (the prefix-conditioned
//! action chunk, non-causal). Action queries → `c`, `s`, `a` (all valid tokens); observation
//! queries → `c`; state queries → `s`. Action positions beyond the trajectory (RTC offset
//! padding) are padding: neither keys nor queries. The read-only Slow video K/V is a second key
//! source: [`SequenceLayout::fast_mask_with_guidance`] builds the mask over the keys
//! `[Fast tokens ; Slow video tokens]` (one joint softmax, as the paper fuses them inside the
//! self-attention layer); only action queries see the guidance keys.
//!
//! # Example
//! ```
//! use zima_models::sequence::{SequenceLayout, SlowSpec, VideoGrid};
//! let spec = SlowSpec::new(VideoGrid { views: 1, view_rows: 1, cols: 2 }, 2, Some(2));
//! let layout = SequenceLayout::slow(&spec).unwrap();
//! let m = layout.group_mask().unwrap();
//! assert_eq!(layout.dense_mask().unwrap().to_dense(layout.len(), layout.len()),
//!            m.mask.to_dense(layout.len(), layout.len()));
//! ```

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::engine::AttnMask;

/// Errors of layout construction and mask building.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SequenceError {
    /// A size that must be positive is 0.
    #[error("sequence layout: `{field}` must be > 0")]
    Zero {
        /// The offending field.
        field: &'static str,
    },
    /// `view_valid` does not have one entry per canvas view.
    #[error("sequence layout: view_valid has {got} entries, the canvas has {views} views")]
    ViewCount {
        /// Views of the grid.
        views: usize,
        /// Entries given.
        got: usize,
    },
    /// A segment that does not fit the branch or the grid.
    #[error("sequence layout: {0}")]
    Invalid(String),
    /// A token index past the end.
    #[error("token index {index} is out of range (the sequence has {len} tokens)")]
    TokenOutOfRange {
        /// Index asked for.
        index: usize,
        /// Sequence length.
        len: usize,
    },
    /// The engine refused the mask.
    #[error("attention mask: {0}")]
    Mask(String),
}

/// Result of this module.
pub type Result<T> = std::result::Result<T, SequenceError>;

/// Which DiT the sequence feeds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Branch {
    /// The world model (block-causal over transitions).
    Slow,
    /// The action head (local obs/state, fusing action queries).
    Fast,
}

/// The stream a token belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stream {
    /// Clean video context `c_i` (Fast: the updated observation latents).
    Context,
    /// Noised video target `z_i` (Slow only).
    Target,
    /// State token `s_i`.
    State,
    /// Noised action tokens `a_i`.
    Action,
}

impl Stream {
    /// The paper's letter: `c`, `z`, `s`, `a`.
    pub fn letter(self) -> &'static str {
        match self {
            Stream::Context => "c",
            Stream::Target => "z",
            Stream::State => "s",
            Stream::Action => "a",
        }
    }

    /// Whether tokens of this stream are video latents (carry a canvas view).
    pub fn is_video(self) -> bool {
        matches!(self, Stream::Context | Stream::Target)
    }
}

/// Who the Slow state tokens attend to (see the module docs for the decision).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateAttention {
    /// `s_i` → `c_{≤i}`, `s_i` (default).
    #[default]
    CleanHistory,
    /// `s_i` → `s_i` only.
    Local,
}

/// Token grid of the video canvas in one latent frame, after tokenizer and patchify.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct VideoGrid {
    /// Canvas views `V` (rows of the vertical canvas).
    pub views: usize,
    /// Token rows of one view `Hv`.
    pub view_rows: usize,
    /// Token columns `W`.
    pub cols: usize,
}

impl VideoGrid {
    /// Tokens of one latent frame: `V·Hv·W`.
    pub fn tokens_per_frame(&self) -> usize {
        self.views * self.view_rows * self.cols
    }

    fn check(&self) -> Result<()> {
        for (field, v) in [("views", self.views), ("view_rows", self.view_rows), ("cols", self.cols)] {
            if v == 0 {
                return Err(SequenceError::Zero { field });
            }
        }
        Ok(())
    }
}

/// How many tokens a segment holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentKind {
    /// Whole latent frames of the canvas: `frames · V·Hv·W` tokens.
    Video {
        /// Absolute latent frame index of the first frame (for RoPE time positions).
        first_frame: usize,
        /// Latent frames in the segment.
        frames: usize,
    },
    /// `len` vector tokens (state or action steps); the first `valid` are real, the rest padding.
    Vector {
        /// Tokens.
        len: usize,
        /// Leading valid tokens (`≤ len`).
        valid: usize,
    },
}

/// A run of consecutive tokens of one stream and block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    /// Stream of every token in the run.
    pub stream: Stream,
    /// Block / transition index `i`.
    pub block: u32,
    /// Size and kind.
    pub kind: SegmentKind,
}

impl Segment {
    fn len(&self, grid: &VideoGrid) -> usize {
        match self.kind {
            SegmentKind::Video { frames, .. } => frames * grid.tokens_per_frame(),
            SegmentKind::Vector { len, .. } => len,
        }
    }
}

/// Everything known about one token.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TokenInfo {
    /// Stream.
    pub stream: Stream,
    /// Block / transition index.
    pub block: u32,
    /// Whether the token is real (not a padded view nor a padded action step).
    pub valid: bool,
    /// Index inside its segment.
    pub index: usize,
    /// Canvas view (video tokens).
    pub view: Option<usize>,
    /// Absolute latent frame (video tokens).
    pub frame: Option<usize>,
    /// Token row on the canvas (video tokens).
    pub row: Option<usize>,
    /// Token column (video tokens).
    pub col: Option<usize>,
}

/// A mask group, in human terms.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GroupLabel {
    /// The valid tokens of one stream and block, e.g. `z_1`.
    Tokens {
        /// Stream.
        stream: Stream,
        /// Block.
        block: u32,
    },
    /// The Slow video K/V imported by the Fast branch.
    Guidance,
    /// Padded tokens (padded views, padded action steps): seen by nobody, see nothing.
    Padding,
}

impl fmt::Display for GroupLabel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GroupLabel::Tokens { stream, block } => write!(f, "{}_{block}", stream.letter()),
            GroupLabel::Guidance => write!(f, "K_slow"),
            GroupLabel::Padding => write!(f, "pad"),
        }
    }
}

/// The compact mask and the meaning of its groups.
#[derive(Clone, Debug)]
pub struct GroupMask {
    /// `AttnMask::Groups` (O(Tq + Tk + G²) memory).
    pub mask: AttnMask,
    /// `[G]` — label of each group id.
    pub labels: Vec<GroupLabel>,
}

/// The Slow sequence: `c_0..c_{K−1}` (and `c_K` if asked), then `z_i, s_i, a_i` per transition.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlowSpec {
    /// Canvas token grid.
    pub grid: VideoGrid,
    /// Transitions `K`.
    pub transitions: usize,
    /// Latent frames of `B_0` (1 in Wan's `1 + 4n` layout).
    pub first_block_frames: usize,
    /// Latent frames of each of `B_1..B_K`.
    pub frames_per_block: usize,
    /// Action tokens per transition (`H / K`); `None` = video-only mode (no `s`, no `a`).
    pub action_tokens_per_block: Option<usize>,
    /// Also place the clean `c_K` (attended by nobody else).
    pub include_final_context: bool,
    /// `[V]` — which canvas views hold a real camera.
    pub view_valid: Vec<bool>,
    /// Who state queries see.
    pub state_attention: StateAttention,
}

impl SlowSpec {
    /// Defaults: `B_0` one frame, blocks of 2 latent frames, all views valid, no `c_K`.
    pub fn new(grid: VideoGrid, transitions: usize, action_tokens_per_block: Option<usize>) -> Self {
        Self {
            grid,
            transitions,
            first_block_frames: 1,
            frames_per_block: 2,
            action_tokens_per_block,
            include_final_context: false,
            view_valid: vec![true; grid.views],
            state_attention: StateAttention::default(),
        }
    }
}

/// The Fast sequence: `c` (observation frames), `s`, then the `H` action tokens.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FastSpec {
    /// Canvas token grid.
    pub grid: VideoGrid,
    /// Latent frames of the observation (1 by default; 0: no observation tokens, the head
    /// sees the observation through its perception encoders only).
    pub obs_frames: usize,
    /// Action horizon `H`.
    pub horizon: usize,
    /// Leading valid action steps (`H − δ` after an RTC offset δ; `H` at inference).
    pub action_valid: usize,
    /// `[V]` — which canvas views hold a real camera.
    pub view_valid: Vec<bool>,
}

impl FastSpec {
    /// One observation frame, every action step and view valid.
    pub fn new(grid: VideoGrid, horizon: usize) -> Self {
        Self { grid, obs_frames: 1, horizon, action_valid: horizon, view_valid: vec![true; grid.views] }
    }
}

/// Part of a layout: its own layout (for assembling tokens) and the indices of its tokens in
/// the parent layout. See [`SequenceLayout::split_static`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SubLayout {
    /// The part as a layout of its own.
    pub layout: SequenceLayout,
    /// `[T_part]` token indices in the parent.
    pub rows: Vec<usize>,
}

/// A declarative token sequence: segments in order, the grid, view validity and the branch rule.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SequenceLayout {
    branch: Branch,
    grid: VideoGrid,
    view_valid: Vec<bool>,
    state_attention: StateAttention,
    segments: Vec<Segment>,
    /// `[segments + 1]` prefix sums of segment lengths.
    offsets: Vec<usize>,
}

/// The attention rule on (query group, key group) of valid tokens.
fn rule(branch: Branch, state: StateAttention, q: (Stream, u32), k: (Stream, u32)) -> bool {
    use Stream::*;
    let ((qs, qi), (ks, ki)) = (q, k);
    match branch {
        Branch::Slow => match qs {
            Context => ks == Context && ki <= qi,
            Target | Action => (ks == Context && ki <= qi) || (matches!(ks, Target | Action | State) && ki == qi),
            State => match state {
                StateAttention::CleanHistory => (ks == Context && ki <= qi) || (ks == State && ki == qi),
                StateAttention::Local => ks == State && ki == qi,
            },
        },
        Branch::Fast => match qs {
            Action => matches!(ks, Context | State | Action),
            Context => ks == Context,
            State => ks == State,
            Target => false,
        },
    }
}

impl SequenceLayout {
    /// A layout from explicit segments (validated against the branch and the grid).
    pub fn from_segments(
        branch: Branch,
        grid: VideoGrid,
        view_valid: Vec<bool>,
        state_attention: StateAttention,
        segments: Vec<Segment>,
    ) -> Result<Self> {
        grid.check()?;
        if view_valid.len() != grid.views {
            return Err(SequenceError::ViewCount { views: grid.views, got: view_valid.len() });
        }
        let mut offsets = Vec::with_capacity(segments.len() + 1);
        offsets.push(0usize);
        for (n, s) in segments.iter().enumerate() {
            match (s.stream.is_video(), s.kind) {
                (true, SegmentKind::Video { frames, .. }) if frames > 0 => {}
                (false, SegmentKind::Vector { len, valid }) if len > 0 && valid <= len => {}
                _ => {
                    return Err(SequenceError::Invalid(format!(
                        "segment {n} ({}_{}) has kind {:?}: video streams need ≥ 1 frame, \
                         vector streams ≥ 1 token with valid ≤ len",
                        s.stream.letter(),
                        s.block,
                        s.kind
                    )))
                }
            }
            if branch == Branch::Fast && s.stream == Stream::Target {
                return Err(SequenceError::Invalid(format!(
                    "segment {n}: the Fast branch has no noised video target stream"
                )));
            }
            let last = offsets[offsets.len() - 1];
            offsets.push(last + s.len(&grid));
        }
        Ok(Self { branch, grid, view_valid, state_attention, segments, offsets })
    }

    /// The Slow layout of docs/design.md §3 (see the module docs for the order and the rule).
    pub fn slow(spec: &SlowSpec) -> Result<Self> {
        for (field, v) in [
            ("transitions", spec.transitions),
            ("first_block_frames", spec.first_block_frames),
            ("frames_per_block", spec.frames_per_block),
        ] {
            if v == 0 {
                return Err(SequenceError::Zero { field });
            }
        }
        if spec.action_tokens_per_block == Some(0) {
            return Err(SequenceError::Zero { field: "action_tokens_per_block" });
        }
        let start = |b: usize| {
            if b == 0 {
                0
            } else {
                spec.first_block_frames + (b - 1) * spec.frames_per_block
            }
        };
        let frames = |b: usize| {
            if b == 0 {
                spec.first_block_frames
            } else {
                spec.frames_per_block
            }
        };
        let video = |stream, block: usize, latent: usize| Segment {
            stream,
            block: block as u32,
            kind: SegmentKind::Video { first_frame: start(latent), frames: frames(latent) },
        };
        let k = spec.transitions;
        let mut segs = Vec::new();
        let clean = if spec.include_final_context { k + 1 } else { k };
        for i in 0..clean {
            segs.push(video(Stream::Context, i, i));
        }
        for i in 0..k {
            segs.push(video(Stream::Target, i, i + 1));
            if let Some(na) = spec.action_tokens_per_block {
                segs.push(Segment {
                    stream: Stream::State,
                    block: i as u32,
                    kind: SegmentKind::Vector { len: 1, valid: 1 },
                });
                segs.push(Segment {
                    stream: Stream::Action,
                    block: i as u32,
                    kind: SegmentKind::Vector { len: na, valid: na },
                });
            }
        }
        Self::from_segments(Branch::Slow, spec.grid, spec.view_valid.clone(), spec.state_attention, segs)
    }

    /// The Fast layout of docs/design.md §4: `c`, `s`, `a_0..a_{H−1}` (all block 0).
    pub fn fast(spec: &FastSpec) -> Result<Self> {
        if spec.horizon == 0 {
            return Err(SequenceError::Zero { field: "horizon" });
        }
        if spec.action_valid > spec.horizon {
            return Err(SequenceError::Invalid(format!(
                "action_valid = {} exceeds the horizon {}",
                spec.action_valid, spec.horizon
            )));
        }
        let mut segs = Vec::with_capacity(3);
        if spec.obs_frames > 0 {
            segs.push(Segment {
                stream: Stream::Context,
                block: 0,
                kind: SegmentKind::Video { first_frame: 0, frames: spec.obs_frames },
            });
        }
        segs.extend([
            Segment { stream: Stream::State, block: 0, kind: SegmentKind::Vector { len: 1, valid: 1 } },
            Segment {
                stream: Stream::Action,
                block: 0,
                kind: SegmentKind::Vector { len: spec.horizon, valid: spec.action_valid },
            },
        ]);
        Self::from_segments(Branch::Fast, spec.grid, spec.view_valid.clone(), StateAttention::Local, segs)
    }

    /// The branch whose rule applies.
    pub fn branch(&self) -> Branch {
        self.branch
    }

    /// The canvas grid.
    pub fn grid(&self) -> VideoGrid {
        self.grid
    }

    /// `[V]` which canvas views are real.
    pub fn view_valid(&self) -> &[bool] {
        &self.view_valid
    }

    /// Splits the tokens into the **static** ones — clean context and state (σ = 0), whose
    /// queries see only static keys in both branches — and the **dynamic** rest (noised
    /// targets and actions). During one denoising loop the static tokens' hidden states and
    /// K/V never change, so a sampler computes them once and runs only the dynamic tokens per
    /// step. Returns `(static, dynamic)` sub-layouts (for assembling their tokens) with the
    /// indices of their tokens in `self`. Fails if the rule would let a static query see a
    /// dynamic key (never for the built-in rules; checked).
    pub fn split_static(&self) -> Result<(SubLayout, SubLayout)> {
        let is_static = |s: &Segment| matches!(s.stream, Stream::Context | Stream::State);
        let tokens = self.tokens();
        for q in tokens.iter().filter(|t| matches!(t.stream, Stream::Context | Stream::State)) {
            if let Some(k) =
                tokens.iter().find(|k| !matches!(k.stream, Stream::Context | Stream::State) && self.allows(q, k))
            {
                return Err(SequenceError::Invalid(format!(
                    "static query {}_{} may attend to dynamic key {}_{}",
                    q.stream.letter(),
                    q.block,
                    k.stream.letter(),
                    k.block
                )));
            }
        }
        let part = |keep: bool| -> Result<SubLayout> {
            let mut segs = Vec::new();
            let mut rows = Vec::new();
            for (n, s) in self.segments.iter().enumerate() {
                if is_static(s) == keep {
                    segs.push(*s);
                    rows.extend(self.offsets[n]..self.offsets[n + 1]);
                }
            }
            let layout =
                Self::from_segments(self.branch, self.grid, self.view_valid.clone(), self.state_attention, segs)?;
            Ok(SubLayout { layout, rows })
        };
        Ok((part(true)?, part(false)?))
    }

    /// The segments in sequence order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// `[segments + 1]` — first token of each segment, then `T`.
    pub fn offsets(&self) -> &[usize] {
        &self.offsets
    }

    /// Tokens `T`.
    pub fn len(&self) -> usize {
        self.offsets.last().copied().unwrap_or(0)
    }

    /// No tokens at all.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Tokens of one stream (all blocks).
    pub fn stream_len(&self, stream: Stream) -> usize {
        self.segments.iter().filter(|s| s.stream == stream).map(|s| s.len(&self.grid)).sum()
    }

    /// Everything about token `t`.
    pub fn token(&self, t: usize) -> Result<TokenInfo> {
        let len = self.len();
        if t >= len {
            return Err(SequenceError::TokenOutOfRange { index: t, len });
        }
        // offsets is sorted; the segment is the last one starting at or before t.
        let n = self.offsets.partition_point(|&o| o <= t) - 1;
        let seg = &self.segments[n];
        let local = t - self.offsets[n];
        Ok(self.info(seg, local))
    }

    fn info(&self, seg: &Segment, local: usize) -> TokenInfo {
        match seg.kind {
            SegmentKind::Video { first_frame, .. } => {
                let tpf = self.grid.tokens_per_frame();
                let r = local % tpf;
                let (row, col) = (r / self.grid.cols, r % self.grid.cols);
                let view = row / self.grid.view_rows;
                TokenInfo {
                    stream: seg.stream,
                    block: seg.block,
                    valid: self.view_valid.get(view).copied().unwrap_or(false),
                    index: local,
                    view: Some(view),
                    frame: Some(first_frame + local / tpf),
                    row: Some(row),
                    col: Some(col),
                }
            }
            SegmentKind::Vector { valid, .. } => TokenInfo {
                stream: seg.stream,
                block: seg.block,
                valid: local < valid,
                index: local,
                view: None,
                frame: None,
                row: None,
                col: None,
            },
        }
    }

    /// `[T]` — every token in order.
    pub fn tokens(&self) -> Vec<TokenInfo> {
        let mut v = Vec::with_capacity(self.len());
        for seg in &self.segments {
            for local in 0..seg.len(&self.grid) {
                v.push(self.info(seg, local));
            }
        }
        v
    }

    /// `[T]` — real tokens (queries that produce output and get loss).
    pub fn query_valid(&self) -> Vec<bool> {
        self.tokens().iter().map(|t| t.valid).collect()
    }

    /// `[Ts]` — validity of this (Slow) layout's video tokens in sequence order: the key
    /// validity of the guidance K/V it exports (the cache holds its video tokens only).
    pub fn video_token_validity(&self) -> Vec<bool> {
        self.tokens().iter().filter(|t| t.stream.is_video()).map(|t| t.valid).collect()
    }

    /// May query token `q` attend to key token `k` (token-level rule)?
    pub fn allows(&self, q: &TokenInfo, k: &TokenInfo) -> bool {
        q.valid && k.valid && rule(self.branch, self.state_attention, (q.stream, q.block), (k.stream, k.block))
    }

    /// The mask expanded token by token (O(T²); tests and small problems).
    pub fn dense_mask(&self) -> Result<AttnMask> {
        let toks = self.tokens();
        let t = toks.len();
        let mut allowed = vec![false; t * t];
        for (i, q) in toks.iter().enumerate() {
            for (j, k) in toks.iter().enumerate() {
                allowed[i * t + j] = self.allows(q, k);
            }
        }
        AttnMask::dense(allowed, t, t).map_err(|e| SequenceError::Mask(e.to_string()))
    }

    /// Group ids of every token and the labels (padding is the last group).
    fn group_ids(&self) -> (Vec<u32>, Vec<GroupLabel>) {
        let mut labels: Vec<GroupLabel> = Vec::new();
        for s in &self.segments {
            let l = GroupLabel::Tokens { stream: s.stream, block: s.block };
            if !labels.contains(&l) {
                labels.push(l);
            }
        }
        let pad = labels.len() as u32;
        labels.push(GroupLabel::Padding);
        let ids = self
            .tokens()
            .iter()
            .map(|t| {
                if !t.valid {
                    return pad;
                }
                let l = GroupLabel::Tokens { stream: t.stream, block: t.block };
                labels.iter().position(|x| *x == l).unwrap_or(pad as usize) as u32
            })
            .collect();
        (ids, labels)
    }

    fn label_allows(&self, q: GroupLabel, k: GroupLabel) -> bool {
        match (q, k) {
            (GroupLabel::Tokens { stream: qs, block: qb }, GroupLabel::Tokens { stream: ks, block: kb }) => {
                rule(self.branch, self.state_attention, (qs, qb), (ks, kb))
            }
            (GroupLabel::Tokens { stream, .. }, GroupLabel::Guidance) => {
                self.branch == Branch::Fast && stream == Stream::Action
            }
            _ => false,
        }
    }

    fn table(&self, labels: &[GroupLabel]) -> Vec<bool> {
        let g = labels.len();
        let mut table = vec![false; g * g];
        for (a, &ql) in labels.iter().enumerate() {
            for (b, &kl) in labels.iter().enumerate() {
                table[a * g + b] = self.label_allows(ql, kl);
            }
        }
        table
    }

    /// The compact group mask: one group per (stream, block) plus a padding group.
    /// O(T + G²) memory; `G ≤ 4K + 2` for the Slow layout (c, z, s, a per block, `c_K`, padding).
    pub fn group_mask(&self) -> Result<GroupMask> {
        let (ids, labels) = self.group_ids();
        let g = labels.len();
        let table = self.table(&labels);
        let mask = AttnMask::groups(ids.clone(), ids, g, table).map_err(|e| SequenceError::Mask(e.to_string()))?;
        Ok(GroupMask { mask, labels })
    }

    /// Fast only: the mask over keys `[Fast tokens (T) ; Slow video tokens (Ts)]`, queries the
    /// `T` Fast tokens. `guidance_valid` `[Ts]` is the Slow layout's
    /// [`video_token_validity`](Self::video_token_validity). Only valid action queries see
    /// the valid guidance keys.
    pub fn fast_mask_with_guidance(&self, guidance_valid: &[bool]) -> Result<GroupMask> {
        if self.branch != Branch::Fast {
            return Err(SequenceError::Invalid("fast_mask_with_guidance needs a Fast layout".into()));
        }
        let (q_ids, mut labels) = self.group_ids();
        let pad = (labels.len() - 1) as u32;
        let guid = labels.len() as u32;
        labels.push(GroupLabel::Guidance);
        let mut k_ids = q_ids.clone();
        k_ids.extend(guidance_valid.iter().map(|&v| if v { guid } else { pad }));
        let g = labels.len();
        let table = self.table(&labels);
        let mask = AttnMask::groups(q_ids, k_ids, g, table).map_err(|e| SequenceError::Mask(e.to_string()))?;
        Ok(GroupMask { mask, labels })
    }

    /// The key groups query `q` may attend to, e.g. `[c_0, c_1, z_1, s_1, a_1]` (empty for a
    /// padded query).
    pub fn allowed_keys(&self, q: usize) -> Result<Vec<GroupLabel>> {
        let qi = self.token(q)?;
        if !qi.valid {
            return Ok(Vec::new());
        }
        let ql = GroupLabel::Tokens { stream: qi.stream, block: qi.block };
        let (_, mut labels) = self.group_ids();
        if self.branch == Branch::Fast {
            labels.push(GroupLabel::Guidance);
        }
        Ok(labels.into_iter().filter(|&k| self.label_allows(ql, k)).collect())
    }

    /// One line for error messages and tests, e.g.
    /// `query 12 (z_1, view 0, frame 3) may attend to: c_0, c_1, z_1, s_1, a_1`.
    pub fn describe_query(&self, q: usize) -> Result<String> {
        let t = self.token(q)?;
        let mut head = format!("query {q} ({}_{}", t.stream.letter(), t.block);
        if let (Some(v), Some(f)) = (t.view, t.frame) {
            head.push_str(&format!(", view {v}, frame {f}"));
        } else {
            head.push_str(&format!(", step {}", t.index));
        }
        head.push(')');
        if !t.valid {
            return Ok(format!("{head} is padding and attends to nothing"));
        }
        let keys: Vec<String> = self.allowed_keys(q)?.iter().map(|l| l.to_string()).collect();
        Ok(format!("{head} may attend to: {}", keys.join(", ")))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may panic
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::BTreeSet;
    use Stream::*;

    fn grid() -> VideoGrid {
        VideoGrid { views: 3, view_rows: 1, cols: 2 }
    }

    /// The set of (query stream/block, key stream/block) pairs with at least one allowed
    /// token pair, from the dense mask.
    type Pair = ((Stream, u32), (Stream, u32));

    fn pairs(layout: &SequenceLayout) -> BTreeSet<Pair> {
        let toks = layout.tokens();
        let t = toks.len();
        let d = layout.dense_mask().unwrap().to_dense(t, t);
        let mut s = BTreeSet::new();
        for (i, q) in toks.iter().enumerate() {
            for (j, k) in toks.iter().enumerate() {
                if d[i * t + j] {
                    s.insert(((q.stream, q.block), (k.stream, k.block)));
                }
            }
        }
        s
    }

    fn set(v: &[Pair]) -> BTreeSet<Pair> {
        v.iter().copied().collect()
    }

    #[test]
    fn slow_k2_every_pair_matches_hand_table() {
        let layout = SequenceLayout::slow(&SlowSpec::new(grid(), 2, Some(3))).unwrap();
        // Hand-written from docs/design.md §3 (K = 2): rows are queries.
        let expect = set(&[
            // c_0 → c_0;  c_1 → c_0, c_1
            ((Context, 0), (Context, 0)),
            ((Context, 1), (Context, 0)),
            ((Context, 1), (Context, 1)),
            // transition 0: z_0, a_0 → c_0, z_0, s_0, a_0
            ((Target, 0), (Context, 0)),
            ((Target, 0), (Target, 0)),
            ((Target, 0), (State, 0)),
            ((Target, 0), (Action, 0)),
            ((Action, 0), (Context, 0)),
            ((Action, 0), (Target, 0)),
            ((Action, 0), (State, 0)),
            ((Action, 0), (Action, 0)),
            // s_0 → c_0, s_0 (decision: clean history + itself)
            ((State, 0), (Context, 0)),
            ((State, 0), (State, 0)),
            // transition 1: z_1, a_1 → c_0, c_1, z_1, s_1, a_1
            ((Target, 1), (Context, 0)),
            ((Target, 1), (Context, 1)),
            ((Target, 1), (Target, 1)),
            ((Target, 1), (State, 1)),
            ((Target, 1), (Action, 1)),
            ((Action, 1), (Context, 0)),
            ((Action, 1), (Context, 1)),
            ((Action, 1), (Target, 1)),
            ((Action, 1), (State, 1)),
            ((Action, 1), (Action, 1)),
            ((State, 1), (Context, 0)),
            ((State, 1), (Context, 1)),
            ((State, 1), (State, 1)),
        ]);
        assert_eq!(pairs(&layout), expect);
        // Within an allowed pair every token pair is allowed (no partial groups without padding).
        let t = layout.len();
        let d = layout.dense_mask().unwrap().to_dense(t, t);
        let toks = layout.tokens();
        for (i, q) in toks.iter().enumerate() {
            for (j, k) in toks.iter().enumerate() {
                let p = ((q.stream, q.block), (k.stream, k.block));
                assert_eq!(d[i * t + j], expect.contains(&p), "{p:?}");
            }
        }
        assert_eq!(
            layout.describe_query(layout.offsets()[5]).unwrap(),
            "query 34 (z_1, view 0, frame 3) may attend to: c_0, c_1, z_1, s_1, a_1"
        );
    }

    #[test]
    fn slow_k3_no_leak_and_local_state() {
        let mut spec = SlowSpec::new(grid(), 3, Some(2));
        spec.include_final_context = true;
        spec.state_attention = StateAttention::Local;
        let layout = SequenceLayout::slow(&spec).unwrap();
        let p = pairs(&layout);
        let mut expect = BTreeSet::new();
        for i in 0..4u32 {
            for j in 0..=i {
                expect.insert(((Context, i), (Context, j)));
            }
        }
        for i in 0..3u32 {
            for q in [Target, Action] {
                for j in 0..=i {
                    expect.insert(((q, i), (Context, j)));
                }
                for k in [Target, State, Action] {
                    expect.insert(((q, i), (k, i)));
                }
            }
            expect.insert(((State, i), (State, i)));
        }
        assert_eq!(p, expect);
        // Explicit leak checks: no target sees c_{>i}, no cross-block targets.
        for ((qs, qb), (ks, kb)) in &p {
            if matches!(qs, Target | Action) {
                assert!(!(*ks == Context && kb > qb));
                assert!(!(matches!(ks, Target | Action | State) && kb != qb));
            }
        }
        // c_3 (the final clean outcome) is seen only by itself.
        assert!(p.iter().all(|(q, k)| *k != (Context, 3) || *q == (Context, 3)));
    }

    #[test]
    fn video_only_mode() {
        let layout = SequenceLayout::slow(&SlowSpec::new(grid(), 2, None)).unwrap();
        assert_eq!(layout.stream_len(State), 0);
        assert_eq!(layout.stream_len(Action), 0);
        let expect = set(&[
            ((Context, 0), (Context, 0)),
            ((Context, 1), (Context, 0)),
            ((Context, 1), (Context, 1)),
            ((Target, 0), (Context, 0)),
            ((Target, 0), (Target, 0)),
            ((Target, 1), (Context, 0)),
            ((Target, 1), (Context, 1)),
            ((Target, 1), (Target, 1)),
        ]);
        assert_eq!(pairs(&layout), expect);
        // tokens: c_0 1 frame, c_1 2, z_0 2, z_1 2 → 7 frames · 6 tokens.
        assert_eq!(layout.len(), 7 * 6);
        // z_0 covers latent frames 1..3 (the clean outcome block B_1).
        let z0 = layout.token(layout.offsets()[2]).unwrap();
        assert_eq!((z0.stream, z0.frame), (Target, Some(1)));
    }

    #[test]
    fn padded_views_are_masked_both_ways() {
        let mut spec = SlowSpec::new(grid(), 2, Some(2));
        spec.view_valid = vec![true, false, true];
        let layout = SequenceLayout::slow(&spec).unwrap();
        let t = layout.len();
        let gm = layout.group_mask().unwrap();
        let d = gm.mask.to_dense(t, t);
        let toks = layout.tokens();
        let mut padded = 0;
        for (i, q) in toks.iter().enumerate() {
            if q.view == Some(1) {
                padded += 1;
                assert!(!q.valid);
                assert!((0..t).all(|j| !d[i * t + j]), "padded query {i} sees something");
                assert!((0..t).all(|j| !d[j * t + i]), "padded key {i} is seen");
                assert_eq!(
                    layout.describe_query(i).unwrap(),
                    format!(
                        "query {i} ({}_{}, view 1, frame {}) is padding and attends to nothing",
                        q.stream.letter(),
                        q.block,
                        q.frame.unwrap()
                    )
                );
            }
        }
        // one of the three views in every video frame (7 frames · 2 tokens).
        assert_eq!(padded, 7 * 2);
        assert_eq!(layout.query_valid().iter().filter(|v| !**v).count(), padded);
        assert_eq!(gm.labels.last(), Some(&GroupLabel::Padding));
        // valid tokens still follow the rule
        assert_eq!(pairs(&layout), pairs(&SequenceLayout::slow(&SlowSpec::new(grid(), 2, Some(2))).unwrap()));
    }

    #[test]
    fn fast_layout_and_guidance() {
        let mut spec = FastSpec::new(grid(), 6);
        spec.action_valid = 4; // RTC offset δ = 2
        spec.view_valid = vec![true, true, false];
        let layout = SequenceLayout::fast(&spec).unwrap();
        assert_eq!(layout.len(), 6 + 1 + 6);
        let expect = set(&[
            ((Context, 0), (Context, 0)),
            ((State, 0), (State, 0)),
            ((Action, 0), (Context, 0)),
            ((Action, 0), (State, 0)),
            ((Action, 0), (Action, 0)),
        ]);
        assert_eq!(pairs(&layout), expect);
        // padded action steps are neither keys nor queries
        let t = layout.len();
        let d = layout.dense_mask().unwrap().to_dense(t, t);
        for a in 11..13 {
            assert!((0..t).all(|j| !d[a * t + j] && !d[j * t + a]));
        }
        // the action chunk is non-causal: step 0 sees step 3
        assert!(d[7 * t + 10]);
        // guidance keys: Slow video tokens of a K = 2 layout with view 0 padded
        let mut ss = SlowSpec::new(grid(), 2, Some(3));
        ss.view_valid = vec![false, true, true];
        let slow = SequenceLayout::slow(&ss).unwrap();
        let gv = slow.video_token_validity();
        assert_eq!(gv.len(), 7 * 6);
        let gm = layout.fast_mask_with_guidance(&gv).unwrap();
        let tk = t + gv.len();
        let full = gm.mask.to_dense(t, tk);
        for (i, q) in layout.tokens().iter().enumerate() {
            for (j, &v) in gv.iter().enumerate() {
                let want = q.valid && q.stream == Action && v;
                assert_eq!(full[i * tk + t + j], want, "q {i} guidance key {j}");
            }
            for j in 0..t {
                assert_eq!(full[i * tk + j], d[i * t + j]);
            }
        }
        assert_eq!(layout.describe_query(7).unwrap(), "query 7 (a_0, step 0) may attend to: c_0, s_0, a_0, K_slow");
        assert_eq!(layout.describe_query(6).unwrap(), "query 6 (s_0, step 0) may attend to: s_0");
        assert!(slow.fast_mask_with_guidance(&gv).is_err());
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut spec = SlowSpec::new(grid(), 2, Some(2));
        spec.view_valid = vec![true];
        assert!(matches!(SequenceLayout::slow(&spec), Err(SequenceError::ViewCount { views: 3, got: 1 })));
        assert!(SequenceLayout::slow(&SlowSpec::new(grid(), 0, None)).is_err());
        assert!(SequenceLayout::slow(&SlowSpec::new(grid(), 2, Some(0))).is_err());
        let mut f = FastSpec::new(grid(), 4);
        f.action_valid = 5;
        assert!(SequenceLayout::fast(&f).is_err());
        let l = SequenceLayout::fast(&FastSpec::new(grid(), 4)).unwrap();
        assert!(matches!(l.token(l.len()), Err(SequenceError::TokenOutOfRange { .. })));
        assert!(SequenceLayout::from_segments(
            Branch::Fast,
            grid(),
            vec![true; 3],
            StateAttention::Local,
            vec![Segment { stream: Target, block: 0, kind: SegmentKind::Video { first_frame: 0, frames: 1 } }]
        )
        .is_err());
    }

    fn arb_slow() -> impl Strategy<Value = SlowSpec> {
        (
            1usize..4,
            1usize..3,
            1usize..3,
            1usize..4,
            1usize..3,
            proptest::option::of(1usize..4),
            any::<bool>(),
            proptest::collection::vec(any::<bool>(), 3),
            any::<bool>(),
        )
            .prop_map(|(k, views, rows, cols, fpb, na, fin, vv, local)| SlowSpec {
                grid: VideoGrid { views, view_rows: rows, cols },
                transitions: k,
                first_block_frames: 1,
                frames_per_block: fpb,
                action_tokens_per_block: na,
                include_final_context: fin,
                view_valid: vv[..views].to_vec(),
                state_attention: if local { StateAttention::Local } else { StateAttention::CleanHistory },
            })
    }

    proptest! {
        #[test]
        fn slow_dense_equals_group_expansion(spec in arb_slow()) {
            let l = SequenceLayout::slow(&spec).unwrap();
            let t = l.len();
            let g = l.group_mask().unwrap();
            prop_assert_eq!(l.dense_mask().unwrap().to_dense(t, t), g.mask.to_dense(t, t));
            prop_assert!(g.labels.len() <= 4 * spec.transitions + 2);
            // allowed_keys agrees with the dense mask for every valid query
            let toks = l.tokens();
            let d = g.mask.to_dense(t, t);
            for (i, q) in toks.iter().enumerate() {
                let keys = l.allowed_keys(i).unwrap();
                for (j, k) in toks.iter().enumerate() {
                    let lab = GroupLabel::Tokens { stream: k.stream, block: k.block };
                    prop_assert_eq!(d[i * t + j], q.valid && k.valid && keys.contains(&lab));
                }
            }
        }

        #[test]
        fn fast_dense_equals_group_expansion(
            h in 1usize..8, cut in 0usize..8, views in 1usize..4,
            vv in proptest::collection::vec(any::<bool>(), 3), frames in 1usize..3,
        ) {
            let mut spec = FastSpec::new(VideoGrid { views, view_rows: 1, cols: 2 }, h);
            spec.action_valid = cut.min(h);
            spec.obs_frames = frames;
            spec.view_valid = vv[..views].to_vec();
            let l = SequenceLayout::fast(&spec).unwrap();
            let t = l.len();
            prop_assert_eq!(
                l.dense_mask().unwrap().to_dense(t, t),
                l.group_mask().unwrap().mask.to_dense(t, t)
            );
        }
    }
}
