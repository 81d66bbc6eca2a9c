//! A stable-toolchain fuzz loop over the inputs zima reads from users and peers: embodiment
//! mapping TOML (built into an embodiment on its URDF), pipeline TOML (built by the registry),
//! the CDR messages of ROS 2 topics and recordings, and the msgpack observation frames of the
//! policy server. (URDF and MCAP have their own loops in `zima-embodiments/tests/fuzz_urdf.rs`
//! and `zima-train/tests/robustness.rs`.)
//!
//! Each target mutates its committed seeds for `ZIMA_FUZZ_SECONDS` (default 8) seconds; every
//! input must be accepted or refused with an error, never panic. Inputs that once failed live in
//! `tests/fuzz/regressions/<target>/` and run first. A failing input is written to
//! `target/fuzz-failures/` (named in the failure) to be added there once fixed.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use zima_embodiments::kinematics::SplitMix;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn budget() -> Duration {
    let s: f64 = std::env::var("ZIMA_FUZZ_SECONDS").ok().and_then(|v| v.parse().ok()).unwrap_or(8.0);
    Duration::from_secs_f64(s.max(0.0))
}

/// Values a mutation may put in place of a TOML value.
const JUNK: [&str; 16] = [
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "1e999",
    "18446744073709551616",
    "\"\"",
    "[]",
    "{}",
    "[1, \"a\"]",
    "true",
    "\"../../etc\"",
    "[[]]",
    "-0.0",
    "\"\\u0000\"",
];

/// One random mutation of a TOML text: a byte flip, a cut, a line deleted or duplicated, a value
/// replaced, a key renamed, or two lines swapped.
fn mutate_toml(text: &str, rng: &mut SplitMix) -> Vec<u8> {
    let mut pick = |n: usize| (rng.next_u64() % n.max(1) as u64) as usize;
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    if lines.is_empty() {
        return text.as_bytes().to_vec();
    }
    let n = lines.len();
    match pick(7) {
        0 => {
            let mut b = text.as_bytes().to_vec();
            for _ in 0..1 + pick(6) {
                let i = pick(b.len());
                b[i] ^= 1 << pick(8);
            }
            return b;
        }
        1 => return text.as_bytes()[..pick(text.len() + 1)].to_vec(),
        2 => {
            lines.remove(pick(n));
        }
        3 => {
            let l = lines[pick(n)].clone();
            lines.insert(pick(n + 1), l);
        }
        4 => {
            let i = pick(n);
            if let Some(eq) = lines[i].find('=') {
                let junk = JUNK[pick(JUNK.len())];
                lines[i] = format!("{}= {junk}", &lines[i][..eq]);
            }
        }
        5 => {
            // a key renamed (or a table header broken)
            let i = pick(n);
            lines[i] = format!("x{}", lines[i]);
        }
        _ => lines.swap(pick(n), pick(n)),
    }
    lines.join("\n").into_bytes()
}

/// One random mutation of binary data: flips, a cut, an inserted or deleted run, or a 32-bit
/// field overwritten with a length-like value.
fn mutate_bytes(data: &[u8], rng: &mut SplitMix) -> Vec<u8> {
    let mut pick = |n: usize| (rng.next_u64() % n.max(1) as u64) as usize;
    let mut b = data.to_vec();
    if b.is_empty() {
        return b;
    }
    match pick(5) {
        0 => {
            for _ in 0..1 + pick(6) {
                let i = pick(b.len());
                b[i] ^= 1 << pick(8);
            }
        }
        1 => b.truncate(pick(b.len())),
        2 => {
            let at = pick(b.len());
            let run: Vec<u8> = (0..1 + pick(16)).map(|_| pick(256) as u8).collect();
            b.splice(at..at, run);
        }
        3 => {
            let at = pick(b.len());
            let end = (at + 1 + pick(16)).min(b.len());
            b.drain(at..end);
        }
        _ => {
            let at = pick(b.len().saturating_sub(3)) & !3;
            let v = [u32::MAX, 0x7fff_ffff, 0x0100_0000, b.len() as u32 + 1, 0][pick(5)];
            if at + 4 <= b.len() {
                b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
    }
    b
}

/// Runs `check` on every regression input of `target`, then on mutations of `seeds` until the
/// time budget is spent; panics (naming the saved input) if `check` panics on any of them.
fn fuzz(
    target: &str,
    seeds: &[Vec<u8>],
    mutate: impl Fn(&[u8], &mut SplitMix) -> Vec<u8>,
    check: impl Fn(&[u8]) -> bool,
) {
    let run = |input: &[u8]| catch_unwind(AssertUnwindSafe(|| check(input)));
    let fail = |input: &[u8]| -> ! {
        let dir = root().join("target/fuzz-failures");
        let _ = std::fs::create_dir_all(&dir);
        let hash = input.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ *b as u64).wrapping_mul(0x100_0000_01b3));
        let path = dir.join(format!("{target}-{hash:016x}"));
        let _ = std::fs::write(&path, input);
        panic!("{target}: a panic on the input saved at {}", path.display());
    };
    let regressions = root().join("tests/fuzz/regressions").join(target);
    if let Ok(entries) = std::fs::read_dir(&regressions) {
        for e in entries.flatten() {
            let input = std::fs::read(e.path()).expect("regression input");
            if run(&input).is_err() {
                fail(&input);
            }
        }
    }
    for s in seeds {
        assert!(matches!(run(s), Ok(true)), "{target}: a seed is refused");
    }
    let (t0, mut rng) = (Instant::now(), SplitMix(0x5eed ^ target.len() as u64));
    let (mut cases, mut accepted) = (0usize, 0usize);
    while t0.elapsed() < budget() || cases < 50 {
        let mut input = mutate(&seeds[cases % seeds.len()], &mut rng);
        if rng.next_u64() % 3 == 0 {
            input = mutate(&input, &mut rng);
        }
        match run(&input) {
            Ok(ok) => accepted += usize::from(ok),
            Err(_) => fail(&input),
        }
        cases += 1;
    }
    println!(
        "{target}: {cases} mutations in {:.1} s, {accepted} accepted, the rest refused",
        t0.elapsed().as_secs_f64()
    );
    assert!(accepted < cases, "{target}: the mutator never broke an input");
}

#[test]
fn mutated_mapping_files_never_panic() {
    let robots = root().join("zima-embodiments/robots");
    let pairs =
        [("franka_droid.toml", "panda.urdf"), ("franka_dual.toml", "franka_dual.urdf"), ("fetch.toml", "fetch.urdf")];
    let urdfs: Vec<String> =
        pairs.iter().map(|(_, u)| std::fs::read_to_string(robots.join(u)).expect("urdf")).collect();
    let seeds: Vec<Vec<u8>> = pairs.iter().map(|(m, _)| std::fs::read(robots.join(m)).expect("mapping")).collect();
    let texts: Vec<String> = seeds.iter().map(|s| String::from_utf8_lossy(s).into_owned()).collect();
    let seed_of = |input: &[u8]| {
        // mutations of a seed are built on its own URDF: the seed with the longest common prefix
        let common = |s: &String| s.bytes().zip(input).take_while(|(a, b)| a == *b).count();
        (0..texts.len()).max_by_key(|&i| common(&texts[i])).unwrap_or(0)
    };
    fuzz(
        "mapping",
        &seeds,
        |b, rng| mutate_toml(&String::from_utf8_lossy(b), rng),
        |input| {
            let Ok(text) = std::str::from_utf8(input) else { return false };
            let Ok(mapping) = zima_embodiments::Mapping::from_toml(text, "fuzz.toml") else { return false };
            zima_embodiments::UrdfEmbodiment::from_urdf_str(&urdfs[seed_of(input)], Some(&mapping)).is_ok()
        },
    );
}

#[test]
fn mutated_pipeline_configs_never_panic() {
    let reg = zima_runtime::core_registry().expect("registry");
    let seeds: Vec<Vec<u8>> = ["configs/tiny_models.toml", "configs/demo.toml"]
        .iter()
        .map(|p| std::fs::read(root().join(p)).expect("config"))
        .collect();
    fuzz(
        "pipeline",
        &seeds[..1],
        |b, rng| mutate_toml(&String::from_utf8_lossy(b), rng),
        |input| {
            let Ok(text) = std::str::from_utf8(input) else { return false };
            let Ok(cfg) = zima_core::config::PipelineConfig::from_str_named(text, "fuzz.toml") else { return false };
            reg.build_pipeline(&cfg).is_ok()
        },
    );
    // the demo's config (every role, relative checkpoints) parses and fails cleanly without its run
    for s in &seeds[1..] {
        let text = String::from_utf8_lossy(s);
        let mut rng = SplitMix(7);
        for _ in 0..200 {
            let m = mutate_toml(&text, &mut rng);
            let Ok(t) = std::str::from_utf8(&m) else { continue };
            if let Ok(cfg) = zima_core::config::PipelineConfig::from_str_named(t, "fuzz.toml") {
                let _ = reg.build_pipeline(&cfg);
            }
        }
    }
}

#[test]
fn mutated_cdr_messages_never_panic() {
    use zima_train::data::ros2::{Header, JointState, JointTrajectory, JointTrajectoryPoint, RosImage, RosMessage};
    let state = JointState {
        header: Header::default(),
        name: vec!["panda_joint1".into(), "panda_joint2".into()],
        position: vec![0.1, -0.4],
        velocity: vec![0.0, 0.2],
        effort: vec![],
    };
    let traj = JointTrajectory {
        joint_names: vec!["j1".into(), "finger".into()],
        points: vec![JointTrajectoryPoint { positions: vec![0.3, 0.04], ..Default::default() }],
        ..Default::default()
    };
    let image = RosImage {
        height: 2,
        width: 2,
        encoding: "rgb8".into(),
        step: 6,
        data: (0..12).collect(),
        ..Default::default()
    };
    let seeds = vec![state.encode(), traj.encode(), image.encode()];
    assert_eq!(JointState::decode(&seeds[0]).expect("decode"), state);
    fuzz("cdr", &seeds, mutate_bytes, |input| {
        // every type on every input: a message of one type read as another must also be safe
        let a = JointState::decode(input).is_ok();
        let b = JointTrajectory::decode(input).is_ok();
        let c = RosImage::decode(input).map(|i| i.data.len() <= input.len()).unwrap_or(false);
        a || b || c
    });
}

#[test]
fn mutated_msgpack_frames_never_panic() {
    use rmpv::Value;
    use std::collections::BTreeMap;
    use zima_runtime::server::{decode_observation, ndarray_f32, ArraySpec, SpecDtype};
    let spec = BTreeMap::from([
        ("observation/state".to_string(), ArraySpec { shape: vec![8], dtype: SpecDtype::Float32 }),
        ("observation/image".to_string(), ArraySpec { shape: vec![4, 4, 3], dtype: SpecDtype::Uint8 }),
        ("prompt".to_string(), ArraySpec { shape: vec![], dtype: SpecDtype::Str }),
    ]);
    // an openpi client's frame: msgpack-numpy arrays (binary keys), a string prompt
    let image = Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary((0..48).collect())),
        (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
        (Value::Binary(b"shape".to_vec()), Value::Array(vec![Value::from(4), Value::from(4), Value::from(3)])),
    ]);
    let frame = |extra: bool| {
        let mut entries = vec![
            (Value::from("observation/state"), ndarray_f32(&[0.1, -0.2, 0.3, 0.0, 1.0, -1.0, 0.5, 0.04], &[8])),
            (Value::from("observation/image"), image.clone()),
            (Value::from("prompt"), Value::from("reach the red disc")),
        ];
        if extra {
            entries.push((Value::from("extra"), Value::Array(vec![Value::from(1), Value::F64(2.5)])));
        }
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, &Value::Map(entries)).expect("encode");
        out
    };
    fuzz("msgpack", &[frame(false), frame(true)], mutate_bytes, |input| decode_observation(input, &spec).is_ok());
}
