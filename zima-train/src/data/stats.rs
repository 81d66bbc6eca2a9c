//! Dataset statistics: the normaliser fit behind `zima stats` (docs/design.md §1: per-embodiment robust
//! percentile bounds of unified states and chunk-relative actions).
//!
//! For every episode: each joint-state sample is reordered into the embodiment's native state
//! order (by joint name), mapped with [`Embodiment::encode_state`] and observed; every window
//! of `horizon` consecutive native actions starting at action `a` is mapped with
//! [`Embodiment::encode_actions_relative`], anchored at the last joint state at or before action
//! `a`'s time (or the first one), and observed. Episodes shorter than the horizon contribute
//! states only.

use super::episode::{load_episodes, Episode, TopicMap};
use super::DataError;
use std::path::{Path, PathBuf};
use zima_core::embodiment::NativeChunk;
use zima_core::normalizer::{FitConfig, Normalizer, NormalizerFitter};
use zima_core::Embodiment;

/// What a fit over files saw.
#[derive(Debug, Clone)]
pub struct FitReport {
    /// The fitted normaliser.
    pub normalizer: Normalizer,
    /// Episodes used.
    pub episodes: usize,
    /// State samples observed.
    pub states: u64,
    /// Action chunks observed.
    pub chunks: u64,
    /// Files with damage or incomplete episodes (their complete episodes were used).
    pub warnings: Vec<String>,
}

/// Fits the normaliser of `embodiment` over `episodes` (see the module docs for the sampling).
///
/// Errors name the file and episode: an episode recorded for another embodiment, a joint of
/// the embodiment missing from the joint states, an action dimension other than the
/// embodiment's, a mapping failure, or no samples at all.
pub fn fit_normalizer<'a, I>(
    episodes: I,
    embodiment: &dyn Embodiment,
    horizon: usize,
    config: FitConfig,
) -> Result<Normalizer, DataError>
where
    I: IntoIterator<Item = &'a Episode>,
{
    let mut fitter = NormalizerFitter::new(embodiment.name(), config)?;
    let mut counts = (0u64, 0u64);
    let mut any = false;
    for ep in episodes {
        observe_episode(&mut fitter, ep, embodiment, horizon, &mut counts)?;
        any = true;
    }
    if !any {
        return Err(DataError::invalid(Path::new("<dataset>"), "no episodes to fit the normaliser on"));
    }
    Ok(fitter.finish()?)
}

/// Loads every file and fits the normaliser of `embodiment` (the library side of
/// `zima stats`); save the result with [`Normalizer::save`].
pub fn fit_normalizer_files(
    paths: &[PathBuf],
    topics: &TopicMap,
    embodiment: &dyn Embodiment,
    horizon: usize,
    config: FitConfig,
) -> Result<FitReport, DataError> {
    let mut fitter = NormalizerFitter::new(embodiment.name(), config)?;
    let mut counts = (0u64, 0u64);
    let mut episodes = 0;
    let mut warnings = Vec::new();
    for p in &super::expand_sources(paths, topics)? {
        let set = load_episodes(p, topics)?;
        warnings.extend(set.losses());
        for ep in &set.episodes {
            observe_episode(&mut fitter, ep, embodiment, horizon, &mut counts)?;
            episodes += 1;
        }
    }
    if episodes == 0 {
        let first = paths.first().cloned().unwrap_or_else(|| PathBuf::from("<dataset>"));
        return Err(DataError::invalid(&first, "no complete episodes to fit the normaliser on"));
    }
    Ok(FitReport { normalizer: fitter.finish()?, episodes, states: counts.0, chunks: counts.1, warnings })
}

fn observe_episode(
    fitter: &mut NormalizerFitter,
    ep: &Episode,
    emb: &dyn Embodiment,
    horizon: usize,
    counts: &mut (u64, u64),
) -> Result<(), DataError> {
    let path = ep.path().to_path_buf();
    let fail = |message: String| DataError::Episode { path: path.clone(), episode: ep.id.clone(), message };
    if horizon == 0 {
        return Err(fail("the action horizon must be at least 1".into()));
    }
    if let Some(name) = &ep.embodiment {
        if name != emb.name() {
            return Err(fail(format!("recorded for embodiment '{name}', not '{}'", emb.name())));
        }
    }
    let names = emb.state_names();
    let order: Vec<usize> = names
        .iter()
        .map(|n| {
            ep.joints.names.iter().position(|m| m == n).ok_or_else(|| {
                fail(format!(
                    "joint '{n}' of embodiment '{}' is not among the joint states {:?}",
                    emb.name(),
                    ep.joints.names
                ))
            })
        })
        .collect::<Result<_, _>>()?;
    let native_state = |i: usize| -> Vec<f64> {
        let row = ep.joints.position(i);
        order.iter().map(|&k| row[k]).collect()
    };
    let map_err = |source| DataError::Embodiment { path: path.clone(), episode: ep.id.clone(), source };
    for i in 0..ep.joints.len() {
        let s = emb.encode_state(&native_state(i)).map_err(map_err)?;
        fitter.observe_state(&s);
        counts.0 += 1;
    }
    let a_dim = emb.action_spec().len();
    if ep.actions.dim != a_dim && !ep.actions.is_empty() {
        return Err(fail(format!(
            "actions have {} values, embodiment '{}' expects {a_dim}",
            ep.actions.dim,
            emb.name()
        )));
    }
    let n = ep.actions.len();
    if n < horizon || ep.joints.is_empty() {
        return Ok(());
    }
    for a in 0..=n - horizon {
        let si = ep.joints.index_at(ep.actions.stamps[a]).unwrap_or(0);
        let chunk = NativeChunk { dim: a_dim, values: ep.actions.values[a * a_dim..(a + horizon) * a_dim].to_vec() };
        let c = emb.encode_actions_relative(&chunk, &native_state(si)).map_err(map_err)?;
        fitter.observe_chunk(&c);
        counts.1 += 1;
    }
    Ok(())
}
