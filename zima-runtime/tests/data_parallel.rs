//! Data-parallel `zima train` under Open MPI's `mpirun` (feature `mpi`): one process, two and
//! four ranks on this machine give the same loss curve, a job stopped mid-stage resumes with
//! another number of ranks, ranks with different configs are refused, and a rank that dies ends
//! the job with the last checkpoint intact.
#![cfg(feature = "mpi")]
#![allow(clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{losses, sim_data, stage_config, zima, SLOW};

const HEAD: &str = "[action_head]\ncomponent = \"fast-dit\"\npreset = \"tiny\"\ninit = \"random\"\nthreads = 1\n";

fn workdir(tag: &str) -> (PathBuf, Vec<PathBuf>) {
    let dir = std::env::temp_dir().join(format!("zima-dp-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let files = sim_data(&dir);
    (dir, files)
}

/// `mpirun` with what a root container needs, `n` ranks of `zima train --quiet` per config.
fn mpirun(parts: &[(usize, &Path)]) -> Command {
    let mut c = Command::new("mpirun");
    c.env("OMPI_ALLOW_RUN_AS_ROOT", "1").env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1");
    c.args(["--oversubscribe", "--bind-to", "none"]);
    for (i, (n, config)) in parts.iter().enumerate() {
        if i > 0 {
            c.arg(":");
        }
        c.args(["-n", &n.to_string(), env!("CARGO_BIN_EXE_zima"), "train", "--quiet", "--config"]);
        c.arg(config);
    }
    c
}

fn run_mpi(parts: &[(usize, &Path)]) -> (bool, String, String) {
    let out = mpirun(parts).output().expect("mpirun (apt-get install openmpi-bin)");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The two loss curves agree step by step within `rel` (relative).
fn assert_curves(a: &[(u64, f64)], b: &[(u64, f64)], rel: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: {a:?} against {b:?}");
    for ((sa, la), (sb, lb)) in a.iter().zip(b) {
        assert_eq!(sa, sb, "{what}");
        assert!((la - lb).abs() <= rel * la.abs().max(1e-6), "{what}: step {sa}: {la} against {lb}\n{a:?}\n{b:?}");
    }
}

/// A stage config with a global batch of `batch` clips.
fn config_with_batch(dir: &Path, name: &str, models: &str, train: &str, files: &[PathBuf], batch: usize) -> PathBuf {
    let p = stage_config(dir, name, models, train, files);
    let text = std::fs::read_to_string(&p).expect("read").replace("\nbatch = 2\n", &format!("\nbatch = {batch}\n"));
    std::fs::write(&p, text).expect("write");
    p
}

/// `mpirun` on `config` in the background, stopped (SIGTERM, which mpirun forwards to its
/// ranks) as soon as the run folder `run` holds a checkpoint.
fn stop_mpi_at_first_checkpoint(n: usize, config: &Path, run: &Path) {
    let mut job = mpirun(&[(n, config)]).stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("mpirun");
    let ckdir = run.join("checkpoints");
    let t0 = Instant::now();
    loop {
        let any = std::fs::read_dir(&ckdir)
            .map(|d| d.flatten().any(|e| e.file_name().to_string_lossy().ends_with(".safetensors")))
            .unwrap_or(false);
        if any || t0.elapsed() > Duration::from_secs(120) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = Command::new("kill").args(["-TERM", &job.id().to_string()]).status();
    let _ = job.wait();
}

#[test]
fn ranks_reproduce_each_others_loss_curves_and_resume_with_another_number() {
    let (dir, files) = workdir("curve");
    // each sample draws from its own stream and weighs the same in the loss, whichever rank
    // trains it: the curves differ by the order of the float sums alone
    let rel = 1e-3;
    for (stage, models) in [("video_action", SLOW), ("fast", HEAD)] {
        let train = format!("stage = \"{stage}\"\nsteps = 12\ncheckpoint_every = 4\n");
        // two and four ranks sharing a global batch of 4 draw the same noise for each sample
        let two = config_with_batch(&dir, &format!("{stage}_2"), models, &train, &files, 4);
        let four = config_with_batch(&dir, &format!("{stage}_4"), models, &train, &files, 4);
        let (ok, out, err) = run_mpi(&[(2, &two)]);
        assert!(ok, "{out}\n{err}");
        // one summary line (rank 0's), with the all-reduce figures
        assert_eq!(out.matches("\"stage\"").count(), 1, "{out}");
        assert!(out.contains("\"ranks\":2") && out.contains("\"overlap\""), "{out}");
        let (ok, out, err) = run_mpi(&[(4, &four)]);
        assert!(ok, "{out}\n{err}");
        let (a, b) = (losses(&dir.join(format!("{stage}_2"))), losses(&dir.join(format!("{stage}_4"))));
        assert_eq!(a.len(), 12);
        assert_curves(&a, &b, rel, stage);

        // stopped in the middle as two ranks, resumed as four: the uninterrupted curve
        let killed = config_with_batch(&dir, &format!("{stage}_k"), models, &train, &files, 4);
        stop_mpi_at_first_checkpoint(2, &killed, &dir.join(format!("{stage}_k")));
        let (ok, out, err) = run_mpi(&[(4, &killed)]);
        assert!(ok, "{out}\n{err}");
        assert!(!out.contains("\"resumed_from\":0"), "it did not resume: {out}");
        assert_curves(&a, &losses(&dir.join(format!("{stage}_k"))), rel, &format!("{stage}, resumed with 4 ranks"));

        // one process on the same global batch: the same curve
        let one = config_with_batch(&dir, &format!("{stage}_1"), models, &train, &files, 4);
        let (ok, out, err) = zima(&["train", "--quiet", "--config", one.to_str().expect("utf8")]);
        assert!(ok, "{err}");
        assert!(out.contains("\"ranks\":1"), "{out}");
        assert_curves(&a, &losses(&dir.join(format!("{stage}_1"))), rel, &format!("{stage}, one process"));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn ranks_with_different_configs_or_an_unshareable_batch_are_refused() {
    let (dir, files) = workdir("refuse");
    let a = stage_config(&dir, "a", HEAD, "stage = \"fast\"\nsteps = 4\n", &files);
    let b = stage_config(&dir, "a2", HEAD, "stage = \"fast\"\nsteps = 4\nseed = 7\n", &files);
    let (ok, out, err) = run_mpi(&[(1, &a), (1, &b)]);
    assert!(!ok, "{out}");
    assert!(err.contains("the ranks disagree on the config") && err.contains("ranks [1]"), "{err}");
    // batch 2 over 3 ranks
    let (ok, out, err) = run_mpi(&[(3, &a)]);
    assert!(!ok, "{out}");
    assert!(err.contains("not a multiple of the job's 3 ranks"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The pid of rank `rank` of the job training `config` (read from the processes' environment
/// and command line: other tests' jobs run beside this one).
fn rank_pid(rank: usize, config: &Path) -> Option<u32> {
    let want = format!("OMPI_COMM_WORLD_RANK={rank}");
    let me = std::process::id();
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        if pid == me {
            continue;
        }
        let Ok(env) = std::fs::read(e.path().join("environ")) else { continue };
        let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let is_zima = String::from_utf8_lossy(&cmd).contains(&*config.to_string_lossy());
        if is_zima && env.split(|b| *b == 0).any(|kv| kv == want.as_bytes()) {
            return Some(pid);
        }
    }
    None
}

#[test]
fn a_rank_that_dies_ends_the_job_and_leaves_the_last_checkpoint_intact() {
    let (dir, files) = workdir("dead");
    let cfg = stage_config(&dir, "d", HEAD, "stage = \"fast\"\nsteps = 100000\ncheckpoint_every = 5\n", &files);
    let job = mpirun(&[(2, &cfg)]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("mpirun");
    let ckdir = dir.join("d/checkpoints");
    let t0 = Instant::now();
    let has_ck = || {
        std::fs::read_dir(&ckdir)
            .map(|d| d.flatten().any(|e| e.file_name().to_string_lossy().ends_with(".safetensors")))
            .unwrap_or(false)
    };
    while !has_ck() && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(has_ck(), "no checkpoint in two minutes");
    let pid = rank_pid(1, &cfg).expect("rank 1's process");
    let status = Command::new("kill").args(["-KILL", &pid.to_string()]).status().expect("kill");
    assert!(status.success());
    let out = job.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the job went on without rank 1");
    // mpirun names the rank that died; rank 0 named each checkpoint's step as it wrote it, and
    // the step it was in when mpirun stopped it
    assert!(err.contains("rank 1"), "{err}");
    assert!(err.contains("zima: rank 0 of 2: checkpoint at step"), "{err}");
    assert!(err.contains("zima: rank 0 of 2: stopped by a signal in stage 'fast' during step "), "{err}");
    assert!(err.contains("(last checkpoint: step "), "{err}");
    // the last checkpoint loads: a single process resumes from it
    let (ok, out, err) = zima(&["train", "--quiet", "--config", cfg.to_str().expect("utf8"), "--max-minutes", "0.02"]);
    assert!(ok, "{err}");
    assert!(!out.contains("\"resumed_from\":0"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_stage_trains_under_two_ranks() {
    let (dir, files) = workdir("stages");
    let two = |name: &str, models: &str, train: &str| {
        let cfg = stage_config(&dir, name, models, train, &files);
        let (ok, out, err) = run_mpi(&[(2, &cfg)]);
        assert!(ok, "{name}: {out}\n{err}");
        let s: serde_json::Value = serde_json::from_str(out.trim().lines().last().expect("line")).expect("json");
        assert_eq!(s["ranks"], 2, "{name}: {out}");
        assert!(s["last_loss"].as_f64().expect("loss").is_finite(), "{name}: {out}");
        assert_eq!(losses(&dir.join(name)).len() as u64, s["steps"].as_u64().expect("steps"), "{name}");
    };
    // the distillations draw per sample too: one process gives the two ranks' curve
    let same_as_one = |name: &str, models: &str, train: &str| {
        let cfg = stage_config(&dir, &format!("{name}_1"), models, train, &files);
        let (ok, out, err) = zima(&["train", "--quiet", "--config", cfg.to_str().expect("utf8")]);
        assert!(ok, "{name}: {out}\n{err}");
        assert_curves(&losses(&dir.join(name)), &losses(&dir.join(format!("{name}_1"))), 1e-3, name);
    };
    two("tok", "", "stage = \"tokenizer\"\nsteps = 3\n");
    two("video", SLOW, "stage = \"video\"\nsteps = 4\n");
    two("post", SLOW, "stage = \"post\"\nsteps = 3\n");
    let slow = dir.join("video/slow.safetensors");
    let slow_ck =
        format!("[world_model]\ncomponent = \"slow-dit\"\ncheckpoint = \"{}\"\nthreads = 1\n", slow.display());
    two("dmd_slow", &slow_ck, "stage = \"distill_slow\"\nsteps = 3\n");
    same_as_one("dmd_slow", &slow_ck, "stage = \"distill_slow\"\nsteps = 3\n");
    let guided = format!(
        "{slow_ck}\n[action_head]\ncomponent = \"fast-dit\"\nslow_checkpoint = \"{}\"\nthreads = 1\n",
        slow.display()
    );
    two("fast", &guided, "stage = \"fast\"\nsteps = 4\n");
    let dmd = format!(
        "{slow_ck}\n[action_head]\ncomponent = \"fast-dit\"\ncheckpoint = \"{}\"\nthreads = 1\n",
        dir.join("fast/fast.safetensors").display()
    );
    two("dmd_fast", &dmd, "stage = \"distill_fast\"\nsteps = 3\n");
    same_as_one("dmd_fast", &dmd, "stage = \"distill_fast\"\nsteps = 3\n");
    let _ = std::fs::remove_dir_all(&dir);
}
