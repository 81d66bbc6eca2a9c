//! `zima replay <file.mcap> --config <policy.toml>`: re-runs a policy on a recording and checks
//! that it produces the recorded actions.
//!
//! A recording made through the executor (see [`crate::recorder`]) holds everything a model
//! call depended on: the observation of each call (state, velocity, every camera frame and the
//! instruction at that time, by log time), the noise seed the executor derived for it
//! ([`crate::executor::slow_seed`], [`crate::executor::fast_seed`]), the guidance sequence a
//! Fast chunk read, the committed prefix it was given, and what came out (raw chunk after the
//! prefix, and the chunk after the safety projection). Replay rebuilds the branch the session
//! record names (`pipeline` = Slow+Fast, `slow_only`) from the config, then, in recorded order:
//! every Slow rollout on its observation and seed (giving guidance by sequence number), every
//! Fast chunk on its observation, guidance, prefix and seed, and the safety projection of it
//! (the same [`crate::executor::project_suffix`] the executor ran). Timing does not matter: the
//! asynchronous interleaving is fixed by what was recorded.
//!
//! The report names every chunk that differs by more than the tolerance (absolute, native
//! units) and the ones that cannot be checked (e.g. their guidance's rollout record was dropped
//! by a recorder under load).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use serde::Serialize;
use zima_core::embodiment::NativeChunk;
use zima_core::model::Guidance;
use zima_core::observation::{CameraRole, Timestamp};
use zima_core::plugin::Registry;
use zima_train::data::ros2::{JointTrajectory, RosString};
use zima_train::data::{load_episodes, McapIndex, TopicMap};

use crate::executor::{project_suffix, FastBranch, RobotObservation, SlowBranch};
use crate::policy::{PipelinePolicy, SlowOnly};

/// One chunk that did not reproduce.
#[derive(Debug, Clone, Serialize)]
pub struct Mismatch {
    /// Tick the chunk started at.
    pub start_tick: u64,
    /// What differed.
    pub what: String,
    /// Largest absolute difference.
    pub max_diff: f64,
}

/// What `zima replay` found.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// The recording.
    pub file: String,
    /// The Fast branch the session used.
    pub branch: String,
    /// Slow rollouts re-run.
    pub rollouts: usize,
    /// Fast chunks in the recording.
    pub chunks: usize,
    /// Chunks re-run and compared.
    pub compared: usize,
    /// Chunks that could not be checked, with why.
    pub unverifiable: Vec<String>,
    /// Largest raw-chunk difference over the compared chunks.
    pub max_raw_diff: f64,
    /// Largest projected-chunk difference.
    pub max_projected_diff: f64,
    /// Tolerance used.
    pub tolerance: f64,
    /// The chunks beyond it.
    pub mismatches: Vec<Mismatch>,
    /// Whether every compared chunk matched (and at least one was compared).
    pub matched: bool,
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    a.iter().zip(b).map(|(x, y)| if x == y { 0.0 } else { (x - y).abs() }).fold(0.0, |m, d| {
        if d.is_nan() {
            f64::INFINITY
        } else {
            m.max(d)
        }
    })
}

fn points(t: &JointTrajectory) -> Vec<f64> {
    t.points.iter().flat_map(|p| p.positions.iter().copied()).collect()
}

struct ChunkCall {
    start_tick: u64,
    seed: u64,
    obs_t_ns: u64,
    guidance: Option<u64>,
    prefix: Vec<Vec<f64>>,
    raw: Vec<f64>,
    projected: Vec<f64>,
}

fn field_u64(v: &serde_json::Value, key: &str, what: &str) -> anyhow::Result<u64> {
    v.get(key)
        .and_then(|x| x.as_u64())
        .with_context(|| format!("{what} record lacks '{key}' (recorded by an older zima?)"))
}

/// A recorded Fast chunk's metadata: start tick, seed, observation stamp, guidance sequence,
/// committed prefix.
type ChunkMeta = (u64, u64, u64, Option<u64>, Vec<Vec<f64>>);

/// What a recording's `/zima/timing` topic holds.
struct TimingRecords {
    /// The session record.
    session: serde_json::Value,
    /// Slow rollouts: (sequence, seed, obs_t_ns).
    rollouts: Vec<(u64, u64, u64)>,
    /// One per Fast chunk, in order.
    chunk_meta: Vec<ChunkMeta>,
}

/// The session, rollout and chunk records of `/zima/timing`.
fn read_timing(index: &McapIndex, file: &Path) -> anyhow::Result<TimingRecords> {
    let timing_topic = "/zima/timing";
    let timing = index
        .topic(timing_topic)
        .with_context(|| format!("{}: no {timing_topic} topic (not a zima recording)", file.display()))?;
    let mut session = None;
    let mut rollouts: Vec<(u64, u64, u64)> = Vec::new(); // (sequence, seed, obs_t_ns)
    let mut chunk_meta = Vec::new();
    for i in 0..timing.len() {
        let msg: RosString = index.decode(timing_topic, i)?;
        let v: serde_json::Value = serde_json::from_str(&msg.data)
            .with_context(|| format!("{}: {timing_topic} message {i} is not JSON", file.display()))?;
        if let Some(s) = v.get("session") {
            session = Some(s.clone());
        } else if let Some(r) = v.get("slow_rollout") {
            rollouts.push((
                field_u64(r, "sequence", "slow_rollout")?,
                field_u64(r, "seed", "slow_rollout")?,
                field_u64(r, "obs_t_ns", "slow_rollout")?,
            ));
        } else if let Some(c) = v.get("fast_chunk") {
            let prefix: Vec<Vec<f64>> = serde_json::from_value(v.get("prefix").cloned().unwrap_or_default())
                .with_context(|| format!("{}: fast_chunk record {i}: bad 'prefix'", file.display()))?;
            chunk_meta.push((
                field_u64(c, "start_tick", "fast_chunk")?,
                field_u64(&v, "seed", "fast_chunk")?,
                field_u64(&v, "obs_t_ns", "fast_chunk")?,
                c.get("guidance_sequence").and_then(|g| g.as_u64()),
                prefix,
            ));
        }
    }
    let session = session.with_context(|| format!("{}: no session record on {timing_topic}", file.display()))?;
    Ok(TimingRecords { session, rollouts, chunk_meta })
}

/// The recorded chunks, raw and projected, with their metadata.
fn read_chunks(index: &McapIndex, file: &Path, chunk_meta: Vec<ChunkMeta>) -> anyhow::Result<Vec<ChunkCall>> {
    let (raw_n, proj_n) = (
        index.topic("/zima/chunk_raw").map(|t| t.len()).unwrap_or(0),
        index.topic("/zima/chunk_projected").map(|t| t.len()).unwrap_or(0),
    );
    if raw_n != chunk_meta.len() || proj_n != chunk_meta.len() {
        bail!("{}: {} chunk records but {raw_n} raw and {proj_n} projected chunks", file.display(), chunk_meta.len());
    }
    let mut calls = Vec::with_capacity(chunk_meta.len());
    for (k, (start_tick, seed, obs_t_ns, guidance, prefix)) in chunk_meta.into_iter().enumerate() {
        let raw: JointTrajectory = index.decode("/zima/chunk_raw", k)?;
        let projected: JointTrajectory = index.decode("/zima/chunk_projected", k)?;
        calls.push(ChunkCall {
            start_tick,
            seed,
            obs_t_ns,
            guidance,
            prefix,
            raw: points(&raw),
            projected: points(&projected),
        });
    }
    Ok(calls)
}

/// Replays `file` with the policy of `config`.
pub fn replay(registry: &Registry, config: &Path, file: &Path, tolerance: f64) -> anyhow::Result<ReplayReport> {
    let index = McapIndex::open(file).with_context(|| format!("opening {}", file.display()))?;
    let TimingRecords { session, mut rollouts, chunk_meta } = read_timing(&index, file)?;
    let branch = session.get("fast").and_then(|f| f.as_str()).unwrap_or("custom").to_string();
    let uses_slow = session.get("slow").and_then(|s| s.as_bool()).unwrap_or(false);
    let mut topics = TopicMap::default();
    for c in session.get("cameras").and_then(|c| c.as_array()).cloned().unwrap_or_default() {
        let name = c.get("name").and_then(|n| n.as_str()).context("session camera without a name")?;
        let role: CameraRole = serde_json::from_value(c.get("role").cloned().unwrap_or_default())
            .with_context(|| format!("session camera '{name}': bad role"))?;
        topics = topics.with_camera(name, role);
    }

    let calls = read_chunks(&index, file, chunk_meta)?;

    let set =
        load_episodes(file, &topics).with_context(|| format!("reading the observations of {}", file.display()))?;
    let episode = set.episodes.first().with_context(|| format!("{}: no complete episode", file.display()))?;
    let observation = |t_ns: u64| -> anyhow::Result<RobotObservation> {
        let t = Timestamp(t_ns);
        let i = episode.joints.index_at(t).context("recording has no joint states")?;
        if episode.joints.stamps[i] != t {
            bail!("no observation recorded at t = {t_ns} ns");
        }
        let j = episode.joints.names.len();
        let velocity = episode.joints.velocities.as_ref().map(|v| v[i * j..(i + 1) * j].to_vec());
        let views = episode.cameras.iter().map(|c| episode.frame_at(&c.name, t)).collect::<Result<Vec<_>, _>>()?;
        let instruction = episode.instruction_at(t).map(|x| x.text.clone()).unwrap_or_default();
        Ok(RobotObservation { views, state: episode.joints.position(i).to_vec(), velocity, instruction, stamp: t })
    };

    let policy = Arc::new(PipelinePolicy::from_config(registry, config)?);
    let fast: Arc<dyn FastBranch> = match branch.as_str() {
        "pipeline" => policy.clone(),
        "slow_only" => Arc::new(SlowOnly(policy.clone())),
        other => {
            bail!("{}: the session used Fast branch '{other}', which a policy config cannot rebuild", file.display())
        }
    };
    let emb = policy.parts().embodiment.as_deref().context("no embodiment")?;
    let mut safety = crate::closed_loop::projector_for(emb)?;

    let mut guidance: BTreeMap<u64, Arc<Guidance>> = BTreeMap::new();
    if uses_slow {
        rollouts.sort_by_key(|r| r.0);
        for (seq, seed, t) in &rollouts {
            let obs = observation(*t).with_context(|| format!("slow rollout {seq}"))?;
            let mut g = SlowBranch::rollout(policy.as_ref(), &obs, *seed)
                .map_err(|e| anyhow::anyhow!("slow rollout {seq}: {e}"))?;
            g.sequence = *seq;
            g.observed_at = obs.stamp;
            guidance.insert(*seq, Arc::new(g));
        }
    }

    let mut report = ReplayReport {
        file: file.display().to_string(),
        branch,
        rollouts: guidance.len(),
        chunks: calls.len(),
        compared: 0,
        unverifiable: Vec::new(),
        max_raw_diff: 0.0,
        max_projected_diff: 0.0,
        tolerance,
        mismatches: Vec::new(),
        matched: false,
    };
    for c in &calls {
        let g = match c.guidance {
            Some(seq) => match guidance.get(&seq) {
                Some(g) => Some(g.clone()),
                None => {
                    report
                        .unverifiable
                        .push(format!("chunk at tick {}: guidance {seq} was not recorded", c.start_tick));
                    continue;
                }
            },
            None => None,
        };
        let obs = observation(c.obs_t_ns).with_context(|| format!("chunk at tick {}", c.start_tick))?;
        let chunk: NativeChunk = fast
            .chunk(&obs, g.as_deref(), &c.prefix, c.seed)
            .map_err(|e| anyhow::anyhow!("chunk at tick {}: {e}", c.start_tick))?;
        let (suffix, projected) = project_suffix(&mut safety, &chunk, &c.prefix, &obs);
        let projected = projected.with_context(|| format!("projecting the chunk at tick {}", c.start_tick))?;
        report.compared += 1;
        for (what, got, want, max) in [
            ("raw chunk", &suffix.values, &c.raw, &mut report.max_raw_diff),
            ("projected chunk", &projected.chunk.values, &c.projected, &mut report.max_projected_diff),
        ] {
            let d = max_abs_diff(got, want);
            *max = max.max(d);
            if d > tolerance {
                report.mismatches.push(Mismatch { start_tick: c.start_tick, what: what.into(), max_diff: d });
            }
        }
    }
    report.matched = report.compared > 0 && report.mismatches.is_empty();
    Ok(report)
}
