//! The files a training run writes: checkpoints, metrics, the loss plot, progress output.
#![allow(clippy::unwrap_used)]

use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use serde_json::json;
use zima_models::engine::optim::{AdamW, AdamWConfig};
use zima_models::engine::{ParamStore, Rng, Tensor};
use zima_train::run::plot::PALETTE;
use zima_train::run::{
    plot_losses_sized, read_metrics, render_losses, series, Checkpoint, MetricsLog, Progress, ProgressMode,
    ProgressOptions, RunDir, RunError, CHECKPOINT_FORMAT,
};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("zima-run-files-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn store(seed: u64) -> ParamStore {
    let mut rng = Rng::new(seed);
    let mut s = ParamStore::new();
    s.add("blocks.0.attn.qkv", Tensor::randn(&[4, 12], 0.5, &mut rng)).unwrap();
    s.add("blocks.0.norm/scale", Tensor::randn(&[4], 1.0, &mut rng)).unwrap();
    s.add("head", Tensor::randn(&[3, 2, 2], 1.0, &mut rng)).unwrap();
    s
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.to_vec().iter().map(|x| x.to_bits()).collect()
}

fn checkpoint(step: u64) -> Checkpoint {
    let slow = store(1);
    let fast = store(2);
    let mut opt = AdamW::new(AdamWConfig::default());
    let mut s = slow.clone();
    opt.step(&mut s, 1e-3).unwrap();
    // Awkward values must survive bit for bit: -0, subnormal, NaN with payload, inf.
    let odd = Tensor::from_vec(
        vec![-0.0, f32::from_bits(1), f32::from_bits(0x7fc0_1234), f32::INFINITY, f32::MIN_POSITIVE, 1.0 / 3.0],
        &[2, 3],
    )
    .unwrap();
    let mut c = Checkpoint::new(step);
    c.config = json!({"model": {"width": 64}, "lr": 3e-4, "name": "tiny"});
    c.extra = json!({"data_cursor": 1234, "rng": [1, 2, 3]});
    c.normalizer = Some(r#"{"version":1,"mean":[0.5,-0.25]}"#.to_string());
    c.add_store("slow", &slow).add_store("fast", &fast);
    c.stores.push(("odd".into(), vec![("vals".into(), odd), ("empty".into(), Tensor::zeros(&[0, 3]))]));
    c.add_optimizer("slow", opt.state_to_bytes().unwrap())
        .add_optimizer("empty", vec![])
        .add_optimizer("bytes", (0..=255u8).collect());
    c
}

#[test]
fn checkpoint_round_trip_is_bit_exact() {
    let d = tmp("roundtrip");
    let run = RunDir::create_or_open(d.join("run")).unwrap();
    assert!(run.checkpoints_dir().is_dir());
    assert_eq!(run.latest_checkpoint().unwrap(), None);
    assert!(run.load_latest().unwrap().is_none());

    let c = checkpoint(1200);
    let path = run.save_checkpoint(&c, 3).unwrap();
    assert_eq!(path, run.checkpoints_dir().join("step_00001200.safetensors"));
    let latest = run.latest_checkpoint().unwrap().unwrap();
    assert_eq!((latest.step, latest.path.clone()), (1200, path.clone()));

    let back = run.load_latest().unwrap().unwrap();
    assert_eq!(back.step, 1200);
    assert_eq!(back.source.as_deref(), Some(path.as_path()));
    assert_eq!(back.config, c.config);
    assert_eq!(back.extra, c.extra);
    assert_eq!(back.normalizer, c.normalizer);
    // Groups and tensors keep their order, names, shapes and bits.
    assert_eq!(back.stores.len(), c.stores.len());
    for ((g0, t0), (g1, t1)) in c.stores.iter().zip(&back.stores) {
        assert_eq!(g0, g1);
        assert_eq!(t0.len(), t1.len());
        for ((n0, a), (n1, b)) in t0.iter().zip(t1) {
            assert_eq!(n0, n1);
            assert_eq!(a.shape(), b.shape(), "{g0}/{n0}");
            assert_eq!(bits(a), bits(b), "{g0}/{n0}");
        }
    }
    assert_eq!(back.optimizers, c.optimizers);
    assert_eq!(back.optimizer("empty"), Some(&[][..]));
    let opt = AdamW::load_state_bytes(back.optimizer("slow").unwrap(), &store(1)).unwrap();
    assert_eq!(opt.steps(), 1);

    // The container is plain safetensors with the documented names and metadata.
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().clone().unwrap();
    assert_eq!(meta["format"], CHECKPOINT_FORMAT);
    assert_eq!(meta["step"], "1200");
    assert!(st.tensor("store/slow/blocks.0.norm/scale").is_ok());
    assert_eq!(st.tensor("optim/bytes").unwrap().dtype(), safetensors::Dtype::U8);
    // In-memory bytes round trip too.
    let again = Checkpoint::from_bytes(&c.to_bytes().unwrap(), "<test>").unwrap();
    assert_eq!(again.optimizers, c.optimizers);
}

#[test]
fn load_group_into_is_strict() {
    let c = checkpoint(5);
    let mut target = store(99);
    c.load_group_into("slow", &mut target).unwrap();
    let want = store(1);
    for id in want.ids() {
        let name = want.name(id).unwrap();
        let got = target.value(target.id(name).unwrap()).unwrap();
        assert_eq!(bits(want.value(id).unwrap()), bits(got), "{name}");
    }

    // Missing + extra + mis-shaped, all reported; the store is unchanged.
    let mut other = ParamStore::new();
    other.add("head", Tensor::zeros(&[3, 4])).unwrap();
    other.add("not_in_ckpt", Tensor::zeros(&[2])).unwrap();
    let before = other.named_values();
    let err = c.load_group_into("slow", &mut other).unwrap_err();
    match &err {
        RunError::GroupMismatch(m) => {
            assert_eq!(m.group, "slow");
            assert_eq!(m.missing, ["not_in_ckpt".to_string()]);
            assert_eq!(m.extra.len(), 2, "{:?}", m.extra);
            assert_eq!(m.mis_shaped[0].0, "head");
        }
        e => panic!("unexpected error {e}"),
    }
    let msg = err.to_string();
    assert!(msg.contains("not_in_ckpt") && msg.contains("head") && msg.contains("qkv"), "{msg}");
    for ((_, a), (_, b)) in before.iter().zip(other.named_values()) {
        assert_eq!(bits(a), bits(&b));
    }
    // Non-finite values and unknown groups are refused.
    let mut odd = ParamStore::new();
    odd.add("vals", Tensor::zeros(&[2, 3])).unwrap();
    odd.add("empty", Tensor::zeros(&[0, 3])).unwrap();
    let e = c.load_group_into("odd", &mut odd).unwrap_err().to_string();
    assert!(e.contains("non-finite") && e.contains("vals"), "{e}");
    let e = c.load_group_into("nope", &mut odd).unwrap_err().to_string();
    assert!(e.contains("no such group"), "{e}");
}

#[test]
fn invalid_names_are_refused() {
    let mut c = Checkpoint::new(1);
    c.stores.push(("a/b".into(), vec![]));
    let d = tmp("names");
    let e = c.write(d.join("x.safetensors")).unwrap_err().to_string();
    assert!(e.contains("a/b") && e.contains("x.safetensors"), "{e}");
    let mut c = Checkpoint::new(1);
    c.add_optimizer("o", vec![1]).add_optimizer("o", vec![2]);
    assert!(c.to_bytes().unwrap_err().to_string().contains("duplicate"));
    let mut c = Checkpoint::new(1);
    c.normalizer = Some("{not json".into());
    assert!(c.to_bytes().is_err());
}

#[test]
fn torn_and_temp_files_are_skipped() {
    let d = tmp("atomic");
    let run = RunDir::create_or_open(&d).unwrap();
    for step in [100, 200, 300] {
        run.save_checkpoint(&checkpoint(step), 0).unwrap();
    }
    // A crash mid-write leaves a temporary file: never listed.
    let temp = run.checkpoints_dir().join(".step_00000400.safetensors.tmp-4242-0");
    std::fs::write(&temp, b"half a checkpoint").unwrap();
    // Something else truncated the newest checkpoint.
    let newest = run.checkpoint_path(300);
    let len = std::fs::metadata(&newest).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(&newest).unwrap();
    f.set_len(len / 2).unwrap();
    drop(f);

    let steps: Vec<u64> = run.checkpoints().unwrap().iter().map(|c| c.step).collect();
    assert_eq!(steps, [100, 200, 300]);
    let scan = run.scan_checkpoints().unwrap();
    assert_eq!(scan.invalid.len(), 1);
    assert_eq!(scan.invalid[0].0.step, 300);
    assert!(scan.invalid[0].1.to_string().contains("step_00000300"), "{}", scan.invalid[0].1);
    assert_eq!(run.latest_checkpoint().unwrap().unwrap().step, 200);
    assert_eq!(run.load_latest().unwrap().unwrap().step, 200);

    // A bit flip inside step 200's data passes the header check but not the CRC.
    let p200 = run.checkpoint_path(200);
    let mut bytes = std::fs::read(&p200).unwrap();
    let n = bytes.len();
    bytes[n - 300] ^= 0x40;
    std::fs::write(&p200, &bytes).unwrap();
    assert_eq!(run.latest_checkpoint().unwrap().unwrap().step, 200);
    let err = Checkpoint::read(&p200).unwrap_err().to_string();
    assert!(err.contains("CRC") && err.contains("step_00000200"), "{err}");
    assert_eq!(run.load_latest().unwrap().unwrap().step, 100);

    // A file with a garbage header, a non-checkpoint safetensors and a stray name.
    std::fs::write(run.checkpoint_path(500), b"\xff\xff\xff\xff\xff\xff\xff\x7fjunk").unwrap();
    std::fs::write(run.checkpoints_dir().join("notes.txt"), b"hi").unwrap();
    assert_eq!(run.latest_checkpoint().unwrap().unwrap().step, 200);

    // The next successful save removes the leftover temporary file.
    run.save_checkpoint(&checkpoint(600), 0).unwrap();
    assert!(!temp.exists());
    assert_eq!(run.load_latest().unwrap().unwrap().step, 600);
}

#[test]
fn keep_prunes_old_checkpoints() {
    let d = tmp("keep");
    let run = RunDir::create_or_open(&d).unwrap();
    let small = |step| {
        let mut c = Checkpoint::new(step);
        c.extra = json!({ "step": step });
        c
    };
    for step in 1..=5 {
        run.save_checkpoint(&small(step), 2).unwrap();
        let steps: Vec<u64> = run.checkpoints().unwrap().iter().map(|c| c.step).collect();
        let want: Vec<u64> = (step.saturating_sub(1).max(1)..=step).collect();
        assert_eq!(steps, want);
    }
    // keep = 0 keeps everything.
    run.save_checkpoint(&small(6), 0).unwrap();
    run.save_checkpoint(&small(7), 0).unwrap();
    let steps: Vec<u64> = run.checkpoints().unwrap().iter().map(|c| c.step).collect();
    assert_eq!(steps, [4, 5, 6, 7]);
    // Re-saving an older step never deletes newer ones ...
    run.save_checkpoint(&small(3), 1).unwrap();
    let steps: Vec<u64> = run.checkpoints().unwrap().iter().map(|c| c.step).collect();
    assert_eq!(steps, [3, 4, 5, 6, 7]);
    // ... that is an explicit decision.
    let gone = run.discard_checkpoints_after(3).unwrap();
    assert_eq!(gone.len(), 4);
    assert_eq!(run.latest_checkpoint().unwrap().unwrap().step, 3);
    // Overwriting the same step keeps one file.
    run.save_checkpoint(&small(3), 1).unwrap();
    assert_eq!(run.checkpoints().unwrap().len(), 1);
}

#[test]
fn metrics_resume_truncates_and_tolerates_a_torn_line() {
    let d = tmp("metrics");
    let run = RunDir::create_or_open(&d).unwrap();
    let path = run.metrics_path();
    {
        let mut m = run.metrics(None).unwrap();
        for step in 1..=10u64 {
            m.log(step, &json!({"loss": 1.0 / step as f64, "stage": "slow"})).unwrap();
        }
        m.log(10, &json!(null)).unwrap();
        assert!(m.log(11, &json!({"step": 3})).is_err());
        assert!(m.log(11, &json!([1, 2])).is_err());
    }
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.starts_with("{\"step\":1,"), "{text}");
    // A SIGKILL in the middle of a line.
    let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
    f.write_all(b"{\"step\":11,\"loss\":0.0").unwrap();
    drop(f);

    let rows = read_metrics(&path).unwrap();
    assert_eq!(rows.len(), 11);
    let loss = series(&rows, "loss");
    assert_eq!(loss.len(), 10);
    assert_eq!(loss[1], (2.0, 0.5));

    // Resume from the checkpoint at step 6: rows 7..=10 and the torn line go.
    let mut m = MetricsLog::open_resume(&path, 6).unwrap();
    m.log(7, &json!({"loss": 0.125})).unwrap();
    drop(m);
    let rows = read_metrics(&path).unwrap();
    let steps: Vec<u64> = rows.iter().map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [1, 2, 3, 4, 5, 6, 7]);
    assert_eq!(rows[6]["loss"], 0.125);
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.ends_with("}\n") && !text.contains("\n\n"));

    // Resuming past the end changes nothing; a missing file is created.
    MetricsLog::open_resume(&path, 100).unwrap();
    assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
    let fresh = d.join("sub/fresh.jsonl");
    MetricsLog::open_resume(&fresh, 3).unwrap();
    assert!(read_metrics(&fresh).unwrap().is_empty());

    // A malformed line in the middle is an error naming the file and line.
    std::fs::write(&fresh, "{\"step\":1}\nnot json\n{\"step\":2}\n").unwrap();
    let e = read_metrics(&fresh).unwrap_err().to_string();
    assert!(e.contains("fresh.jsonl") && e.contains("line 2"), "{e}");
    assert!(MetricsLog::open_resume(&fresh, 5).is_err());
}

fn count_colour(img: &image::RgbImage, c: [u8; 3], x0: u32, y0: u32, x1: u32, y1: u32) -> usize {
    let mut n = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            if img.get_pixel(x, y).0 == c {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn xy_plot_keeps_a_fixed_linear_range() {
    let d = tmp("xy");
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("curve.png");
    // success rates over a decade: a loss plot would go logarithmic, a fixed [0, 1] range does not
    let pts = [(1.0, 0.05), (5.0, 0.3), (10.0, 0.6)];
    zima_train::run::plot_xy(
        &p,
        &[("a", &pts)],
        "success",
        zima_train::run::XyAxes { x_label: "training minutes", y_range: Some((0.0, 1.0)) },
    )
    .unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), zima_train::run::plot::DEFAULT_SIZE);
    let (w, h) = img.dimensions();
    let blue = PALETTE[0];
    // the left half of the curve stays below 0.3 of the [0, 1] range: nothing of it in the top
    // third there (the legend sits top right)
    assert!(count_colour(&img, blue, 0, 0, w, h) > 50);
    assert_eq!(count_colour(&img, blue, 0, 0, w / 2, h / 3), 0);
    // the same points on the loss plot's automatic (log) axis draw a different picture
    let log = render_losses(&[("a", &pts)], "success", w, h).unwrap();
    assert_ne!(log.as_raw(), img.as_raw());
}

#[test]
fn loss_plot_png() {
    let d = tmp("plot");
    let run = RunDir::create_or_open(&d).unwrap();
    // A rising line: bottom-left to top-right.
    let rising: Vec<(f64, f64)> = (0..=100).map(|i| (i as f64 * 10.0, 1.0 + i as f64 / 100.0)).collect();
    let p = run.loss_plot_path();
    plot_losses_sized(&p, &[("train loss", &rising)], "Slow stage: loss", 640, 400).unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (640, 400));
    let blue = PALETTE[0];
    let (w, h) = img.dimensions();
    assert!(count_colour(&img, blue, 0, 0, w, h) > 200);
    // Curve pixels at the bottom-left and top-right, none at the top-left or bottom-right.
    assert!(count_colour(&img, blue, 0, h / 2, w / 4, h) > 10);
    assert!(count_colour(&img, blue, 3 * w / 4, 0, w, h / 2) > 10);
    assert_eq!(count_colour(&img, blue, 0, 0, w / 4, h / 3), 0);
    assert_eq!(count_colour(&img, blue, 3 * w / 4, 2 * h / 3, w, h), 0);
    // Text and axes are black.
    assert!(count_colour(&img, [0, 0, 0], 0, 0, w, 30) > 50, "title");

    // Different data → a different picture; two series → two colours.
    let falling: Vec<(f64, f64)> = rising.iter().map(|&(x, y)| (x, 3.0 - y)).collect();
    let a = render_losses(&[("a", &rising)], "t", 640, 400).unwrap();
    let b = render_losses(&[("a", &falling)], "t", 640, 400).unwrap();
    assert_ne!(a.as_raw(), b.as_raw());
    let both = render_losses(&[("a", &rising), ("b", &falling)], "t", 640, 400).unwrap();
    assert!(count_colour(&both, PALETTE[1], 0, 0, w, h) > 200);

    // Log scale (values over 3 decades), NaN points, a single point, no data, tiny sizes.
    let decay: Vec<(f64, f64)> =
        (1..500).map(|i| (i as f64, if i == 7 { f64::NAN } else { 10.0 / i as f64 })).collect();
    let lin = render_losses(&[("x", &rising)], "", 300, 200).unwrap();
    let log = render_losses(&[("x", &decay)], "", 300, 200).unwrap();
    assert_ne!(lin.as_raw(), log.as_raw());
    render_losses(&[("one", &[(5.0, 0.3)])], "single", 300, 200).unwrap();
    render_losses(&[], "empty", 300, 200).unwrap();
    render_losses(&[("x", &rising)], "tiny", 5, 3).unwrap();
    assert!(render_losses(&[], "", 0, 10).is_err());

    // From metrics.jsonl.
    let mut m = run.metrics(None).unwrap();
    for (s, l) in &decay {
        m.log(*s as u64, &json!({"loss": l, "val": l * 1.1})).unwrap();
    }
    drop(m);
    std::fs::remove_file(&p).unwrap();
    run.plot_metrics(&["loss", "val"], "from metrics").unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), zima_train::run::plot::DEFAULT_SIZE);
    // No temporary files left next to it.
    let leftovers: Vec<_> = std::fs::read_dir(&d)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty());
}

#[derive(Clone, Default)]
struct Shared(Arc<Mutex<Vec<u8>>>);

impl Write for Shared {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[test]
fn progress_hidden_modes() {
    // Plain lines every 25 %, then a final line.
    let buf = Shared::default();
    let opts = ProgressOptions { mode: ProgressMode::Plain, plain_every_percent: 25, ..Default::default() };
    let mut p = Progress::with_options("slow", 100, opts).plain_to(buf.clone());
    assert!(p.is_hidden());
    for step in 1..=100 {
        p.step(step, Some(2.0));
    }
    p.record_loss(f64::NAN);
    assert_eq!(p.loss_ema(), Some(2.0));
    p.println("note");
    p.finish();
    p.finish();
    let out = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 5, "{out}");
    assert!(lines[0].starts_with("[slow] 25/100 (25%) loss 2.0000"), "{out}");
    assert!(lines[0].contains("it/s"), "{out}");
    assert!(lines[3] == "note" && lines[4].starts_with("[slow] done 100/100"), "{out}");

    // A resumed run reports from where it is; total 0 and overshoot do not panic.
    let buf = Shared::default();
    let opts = ProgressOptions { mode: ProgressMode::Plain, start: 55, ..Default::default() };
    let mut p = Progress::with_options("fast", 100, opts).plain_to(buf.clone());
    p.inc(5);
    p.inc(500);
    drop(p);
    let out = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
    assert!(out.starts_with("[fast] 60/100 (60%)"), "{out}");
    let mut p = Progress::with_options("x", 0, ProgressOptions { mode: ProgressMode::Silent, ..Default::default() });
    p.step(3, Some(1.0));
    p.finish();

    // Auto (a bar or plain lines, depending on where stderr goes) does not panic.
    let mut p = Progress::new("auto", 10).plain_to(std::io::sink());
    if ProgressMode::Auto.resolve() == ProgressMode::Plain {
        assert!(p.is_hidden());
    }
    for _ in 0..10 {
        p.inc(1);
    }
    p.finish();
    // An explicit bar in a test harness (stderr captured or not) does not panic either.
    let mut p = Progress::with_options("bar", 10, ProgressOptions { mode: ProgressMode::Bar, ..Default::default() });
    p.step(5, Some(0.5));
    p.println("above the bar");
    p.finish();
}

#[test]
fn data_file_patterns_expand_sorted_and_name_a_pattern_that_matches_nothing() {
    use zima_train::train::runner::DataEntry;
    let d = tmp("glob");
    std::fs::create_dir_all(d.join("data")).unwrap();
    for f in ["b.mcap", "a.mcap", "c.json"] {
        std::fs::write(d.join("data").join(f), b"x").unwrap();
    }
    let entry = |files: &[&str]| DataEntry {
        files: files.iter().map(|s| s.to_string()).collect(),
        weight: 1.0,
        video_only: false,
        embodiment: None,
        stats: None,
    };
    let got = entry(&["data/*.mcap", "other/plain.mcap"]).paths(&d, &zima_train::data::TopicMap::default()).unwrap();
    assert_eq!(got, vec![d.join("data/a.mcap"), d.join("data/b.mcap"), d.join("other/plain.mcap")]);
    let err = entry(&["data/*.bag"]).paths(&d, &zima_train::data::TopicMap::default()).unwrap_err().to_string();
    assert!(err.contains("data/*.bag") && err.contains("matches no file"), "{err}");
    let err = entry(&["data/[.mcap"]).paths(&d, &zima_train::data::TopicMap::default()).unwrap_err().to_string();
    assert!(err.contains("data/[.mcap"), "{err}");
}
