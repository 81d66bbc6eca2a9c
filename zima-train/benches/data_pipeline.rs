//! Data pipeline throughput: sampling + JPEG decode + crop/jitter + canvas packing of K = 2
//! clips (17 frames) of three 64×64 cameras into a 3×64×64 canvas, through a [`Prefetcher`]
//! with 1 and 2 workers, against the consumer it feeds: one Slow training step of the `small`
//! preset (batch 4, stage II: video + actions; 2 threads), measured in the same run. Prints
//! clips/s, training samples/s and their ratio (> 1: the pipeline is not the bottleneck), the
//! rate of the Fast stages' clips (only the chunk starts decoded) against full clips, then one
//! JSON line `{"clips_per_s_1": …, "clips_per_s_2": …, "fast_clips_per_s_1": …,
//! "train_samples_per_s_small": …}`.
//!
//! `ZIMA_BENCH_CLIPS` sets the clips per measurement (default 300).

use std::error::Error;
use std::sync::Arc;
use std::time::Instant;
use zima_core::observation::{CameraRole, Image};
use zima_train::data::ros2::{Float64MultiArray, JointState, RosString};
use zima_train::data::{
    load_episodes, AugmentConfig, ClipSampler, ClipSpec, CompressedFormat, Dataset, EpisodeWriter, Prefetcher,
    TopicMap, WriterOptions,
};

const SIDE: usize = 64;
const CAMERAS: [(&str, CameraRole); 3] =
    [("ext1", CameraRole::Exterior1), ("ext2", CameraRole::Exterior2), ("wrist", CameraRole::Wrist)];
const MS: u64 = 1_000_000;

fn frame(cam: usize, f: usize) -> Image {
    let mut data = Vec::with_capacity(SIDE * SIDE * 3);
    for y in 0..SIDE {
        for x in 0..SIDE {
            let n = (x * 31 + y * 17 + f * 7 + cam * 13) % 61;
            data.extend_from_slice(&[(x * 4 + f) as u8, (y * 4 + cam * 50) as u8, (n * 4) as u8]);
        }
    }
    Image { width: SIDE, height: SIDE, data }
}

fn write(path: &std::path::Path, topics: &TopicMap) -> Result<(), Box<dyn Error>> {
    let mut w = EpisodeWriter::create(path, &topics.episode, WriterOptions::default())?;
    let t0 = 1_700_000_000 * 1_000 * MS;
    for e in 0..2u64 {
        let s = t0 + e * 100_000 * MS;
        w.begin_episode(&format!("ep{e}"), "bench_arm", s)?;
        w.write("/instruction", s, &RosString { data: format!("task {e}") })?;
        for f in 0..150usize {
            let t = s + f as u64 * 66 * MS;
            let q: Vec<f64> = (0..8).map(|j| (f as f64 * 0.01) + j as f64).collect();
            let names = (0..8).map(|j| format!("j{j}")).collect();
            w.write("/joint_states", t, &JointState { name: names, position: q.clone(), ..Default::default() })?;
            w.write("/action", t + MS, &Float64MultiArray { data: q, ..Default::default() })?;
            for (c, (name, _)) in CAMERAS.iter().enumerate() {
                let img = frame(c, f);
                w.write_compressed_image(
                    &TopicMap::compressed_topic(name),
                    t + 2 * MS,
                    name,
                    &img,
                    CompressedFormat::Jpeg(90),
                )?;
            }
        }
        w.end_episode(s + 150 * 66 * MS)?;
    }
    w.finish()?;
    Ok(())
}

fn measure(sampler: &Arc<ClipSampler>, workers: usize, clips: u64, start: u64) -> Result<f64, Box<dyn Error>> {
    let mut p = Prefetcher::new(sampler.clone(), start, workers, 2 * workers + 2)?;
    for _ in 0..4 {
        p.next()?;
    }
    let t = Instant::now();
    let mut sink = 0.0f32;
    for _ in 0..clips {
        let c = p.next()?;
        sink += c.frames[c.frames.len() / 2];
    }
    let rate = clips as f64 / t.elapsed().as_secs_f64();
    std::hint::black_box(sink);
    Ok(rate)
}

fn main() -> Result<(), Box<dyn Error>> {
    let clips: u64 = std::env::var("ZIMA_BENCH_CLIPS").ok().and_then(|v| v.parse().ok()).unwrap_or(300);
    let dir = std::env::temp_dir().join(format!("zima-bench-data-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench.mcap");
    let mut topics = TopicMap::default();
    for (name, role) in CAMERAS {
        topics = topics.with_camera(name, role);
    }
    write(&path, &topics)?;
    let set = load_episodes(&path, &topics)?;
    let spec = ClipSpec { chunks: 2, view: [SIDE, SIDE], ..ClipSpec::default() };
    let ds = Dataset::new("bench", "bench_arm", 1.0, set.episodes.clone());
    let sampler = Arc::new(ClipSampler::new(vec![ds], spec, AugmentConfig::default(), 1)?);
    // what the Fast stages decode: the chunk starts only
    let fast_frames = zima_train::train::Stage::Fast.frames_read(&spec).unwrap_or_default();
    let fast = Arc::new(
        ClipSampler::new(
            vec![Dataset::new("bench", "bench_arm", 1.0, set.episodes)],
            spec,
            AugmentConfig::default(),
            1,
        )?
        .with_frames_read(&fast_frames)?,
    );
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!(
        "data_pipeline: K=2 clips ({} frames) of {} cameras {SIDE}x{SIDE} JPEG -> canvas [3, {}, {SIDE}], {clips} clips per run, {cores} cores",
        spec.frames(),
        CAMERAS.len(),
        3 * SIDE
    );
    // Where one clip's time goes, on this thread.
    let n = 40u64;
    let (mut t_decode, mut t_pack) = (0.0, 0.0);
    for i in 0..n {
        let t = Instant::now();
        let clip = sampler.sample(2_000_000 + i)?;
        t_decode += t.elapsed().as_secs_f64();
        let t = Instant::now();
        std::hint::black_box(sampler.pack(clip)?);
        t_pack += t.elapsed().as_secs_f64();
    }
    println!(
        "  per clip on one thread: locate+decode {:.2} ms, augment+pack {:.2} ms",
        1e3 * t_decode / n as f64,
        1e3 * t_pack / n as f64
    );
    let r1 = measure(&sampler, 1, clips, 0)?;
    println!("  1 worker : {r1:8.1} clips/s ({:.2} ms/clip)", 1e3 / r1);
    let r2 = measure(&sampler, 2, clips, 1_000_000)?;
    println!("  2 workers: {r2:8.1} clips/s ({:.2} ms/clip)", 1e3 / r2);
    println!("  ratio 2/1: {:.2}", r2 / r1);
    let rf = measure(&fast, 1, clips, 3_000_000)?;
    println!(
        "  Fast-stage clips (frames {fast_frames:?} decoded), 1 worker: {rf:8.1} clips/s; ratio to full clips: {:.2}",
        rf / r1
    );
    let _ = std::fs::remove_dir_all(&dir);
    let train = small_train_samples_per_s()?;
    println!(
        "  small Slow training step (batch 4, 2 threads): {train:.2} samples/s; pipeline / training = {:.0}× (1 worker)",
        r1 / train
    );
    println!(
        "{}",
        serde_json::json!({"clips_per_s_1": r1, "clips_per_s_2": r2, "fast_clips_per_s_1": rf, "train_samples_per_s_small": train})
    );
    Ok(())
}

/// Samples/s of stage-II Slow training at the `small` preset on synthetic clips.
fn small_train_samples_per_s() -> Result<f64, Box<dyn Error>> {
    use zima_core::array::Array;
    use zima_core::observation::ViewMask;
    use zima_core::slots::{Mask, Slot};
    use zima_core::vectors::{ActionChunk, StateVec};
    use zima_models::config::Config;
    use zima_models::engine::Rng;
    use zima_models::models::slow::geometry;
    use zima_models::models::SlowDit;
    use zima_train::train::{SlowSample, SlowTrainConfig, SlowTrainer};
    let cfg = Config::small();
    let geo = geometry(&cfg);
    let frames = 1 + cfg.video.chunks * cfg.video.latent_frames_per_chunk();
    let (k, na) = (cfg.video.chunks, cfg.action.horizon / cfg.video.chunks);
    let mask = Mask::from_slot(Slot::of_index(0).ok_or("slot")?);
    let mut rng = Rng::new(3);
    let n = geo.channels * frames * geo.height * geo.width;
    let batch: Vec<SlowSample> = (0..4)
        .map(|_| -> Result<SlowSample, Box<dyn Error>> {
            Ok(SlowSample {
                latents: Array::new(
                    vec![geo.channels, frames, geo.height, geo.width],
                    (0..n).map(|_| rng.normal() as f32).collect(),
                )?,
                view_mask: ViewMask::ALL,
                states: Some(vec![StateVec::zeros(mask); k]),
                actions: Some(vec![ActionChunk::zeros(na, mask); k]),
                text: Array::new(vec![8, cfg.slow.text_dim], vec![0.1; 8 * cfg.slow.text_dim])?,
            })
        })
        .collect::<Result<_, _>>()?;
    let mut tr = SlowTrainer::new(SlowDit::new(&cfg, 0)?, SlowTrainConfig::default(), 2);
    tr.step(&batch, 0)?;
    let steps = 3;
    let t = Instant::now();
    for s in 1..=steps {
        tr.step(&batch, s)?;
    }
    Ok((steps as usize * batch.len()) as f64 / t.elapsed().as_secs_f64())
}
