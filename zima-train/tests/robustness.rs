//! Damaged input: truncated and corrupted copies of the fixture, random mutations (a stable-Rust
//! fuzz loop). The reader must never panic, must name the file in its errors, and must keep the
//! complete episodes that precede the damage.

mod common;

use common::*;
use std::path::Path;
use std::sync::Arc;
use zima_train::data::mcap_io::IndexOptions;
use zima_train::data::{load_episodes, load_episodes_from_index, DataError, Episode, EpisodeSet, McapIndex, TopicMap};

fn same_episode(a: &Episode, b: &Episode) {
    assert_eq!(a.id, b.id);
    assert_eq!((a.start, a.end), (b.start, b.end));
    assert_eq!(a.joints, b.joints);
    assert_eq!(a.actions, b.actions);
    assert_eq!(a.instructions, b.instructions);
    assert_eq!(a.cameras.len(), b.cameras.len());
    for (c, d) in a.cameras.iter().zip(&b.cameras) {
        assert_eq!(c.stamps, d.stamps);
    }
}

fn load_bytes(name: &str, bytes: Vec<u8>, linear: bool) -> Result<EpisodeSet, DataError> {
    load_with(name, bytes, linear, &topics())
}

fn load_with(name: &str, bytes: Vec<u8>, linear: bool, topics: &TopicMap) -> Result<EpisodeSet, DataError> {
    let opts = IndexOptions { force_linear_scan: linear, ..Default::default() };
    let index = Arc::new(McapIndex::from_bytes(Path::new(name), bytes, &opts)?);
    load_episodes_from_index(index, topics)
}

/// Decodes every frame of every episode; errors are fine, panics are not.
fn touch_frames(set: &EpisodeSet) {
    for ep in &set.episodes {
        for (c, cam) in ep.cameras.iter().enumerate() {
            for i in 0..cam.stamps.len() {
                let _ = ep.frame(c, i);
            }
        }
    }
}

#[test]
fn truncated_files_keep_complete_episodes_and_name_the_file() {
    let full_bytes = std::fs::read(fixture()).expect("fixture");
    let full = load_episodes(&fixture(), &topics()).expect("full");
    let n = full_bytes.len();
    let dir = tempdir("truncate");
    for (label, cut) in [("10pct", n / 10), ("50pct", n / 2), ("90pct", n * 9 / 10), ("one_short", n - 1)] {
        let p = dir.join(format!("cut_{label}.mcap"));
        std::fs::write(&p, &full_bytes[..cut]).expect("write");
        let set = load_episodes(&p, &topics()).unwrap_or_else(|e| panic!("{label}: {e}"));
        for (a, b) in set.episodes.iter().zip(&full.episodes) {
            same_episode(a, b);
        }
        let name = p.file_name().and_then(|s| s.to_str()).unwrap_or("");
        if label == "one_short" {
            // Only the end magic is lost: all data is intact, the summary is not used and that is
            // reported.
            assert_eq!(set.episodes.len(), 2);
            assert!(set.damage.is_none());
            assert!(set.warnings.iter().any(|w| w.contains(name)), "{:?}", set.warnings);
        } else {
            let d = set.damage.as_ref().unwrap_or_else(|| panic!("{label}: no damage reported"));
            assert!(matches!(d, DataError::Damaged { .. }));
            assert!(d.to_string().contains(name), "{d}");
        }
        eprintln!(
            "{label}: {} complete, incomplete {:?}, damage {:?}",
            set.episodes.len(),
            set.incomplete,
            set.damage.as_ref().map(|d| d.to_string())
        );
        match label {
            "10pct" => assert!(set.episodes.is_empty()),
            "50pct" => {
                assert_eq!(set.episodes.len(), 1, "ep0 ends before the middle of the file");
                assert_eq!(set.incomplete, ["ep1"]);
            }
            _ => assert_eq!(set.episodes.len(), 2, "{label}: the data section ends before the cut"),
        }
        let report = zima_train::data::inspect_report_with(&p, &topics()).expect("report");
        if label != "one_short" {
            assert_eq!(report["ok"], serde_json::json!(false));
        }
        assert!(report["errors"][0].as_str().unwrap_or("").contains(name), "{label}: {report:#}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn every_truncation_point_is_handled() {
    let bytes = std::fs::read(fixture()).expect("fixture");
    let full = load_episodes(&fixture(), &topics()).expect("full");
    let mut first_with_ep0 = None;
    for cut in (0..bytes.len()).step_by(97).chain([bytes.len() - 1]) {
        for linear in [false, true] {
            match load_bytes("cut.mcap", bytes[..cut].to_vec(), linear) {
                Ok(set) => {
                    assert!(set.episodes.len() <= 2);
                    for (a, b) in set.episodes.iter().zip(&full.episodes) {
                        same_episode(a, b);
                    }
                    if !set.episodes.is_empty() && first_with_ep0.is_none() {
                        first_with_ep0 = Some(cut);
                    }
                    if let Some(f) = first_with_ep0 {
                        assert!(cut < f || !set.episodes.is_empty(), "ep0 lost again at {cut}");
                    }
                    touch_frames(&set);
                }
                Err(e) => {
                    // Only files too short to hold the MCAP header are rejected outright.
                    assert!(cut < 128, "cut {cut}: {e}");
                    assert!(e.to_string().contains("cut.mcap"), "{e}");
                }
            }
        }
    }
    let f = first_with_ep0.expect("ep0 appears");
    assert!(f < bytes.len() * 3 / 4, "ep0 complete only from byte {f}");
}

#[test]
fn flipped_bytes_never_panic() {
    let bytes = std::fs::read(fixture()).expect("fixture");
    let mut rng = Rng(0x5eed_1234_abcd_ef01);
    let mut outcomes = [0usize; 3]; // ok-clean, ok-damaged, err
    for case in 0..300 {
        let mut b = bytes.clone();
        for _ in 0..1 + rng.below(8) {
            let i = rng.below(b.len());
            b[i] ^= 1 << rng.below(8);
        }
        match load_bytes("flip.mcap", b, case % 2 == 0) {
            Ok(set) => {
                outcomes[if set.damage.is_some() { 1 } else { 0 }] += 1;
                touch_frames(&set);
            }
            Err(e) => {
                outcomes[2] += 1;
                assert!(e.to_string().contains("flip.mcap"), "{e}");
            }
        }
    }
    eprintln!("flips: {outcomes:?} (clean, damaged, error)");
}

#[test]
fn not_mcap_at_all() {
    for (name, bytes) in [("empty.mcap", vec![]), ("garbage.mcap", b"hello world, not an mcap file".to_vec())] {
        let e = McapIndex::from_bytes(Path::new(name), bytes, &IndexOptions::default()).expect_err("not mcap");
        assert!(matches!(e, DataError::NotMcap { .. }));
        assert!(e.to_string().contains(name), "{e}");
    }
    let e = load_episodes(Path::new("/nonexistent/x.mcap"), &topics()).expect_err("missing file");
    assert!(e.to_string().contains("/nonexistent/x.mcap"), "{e}");
}

/// A fuzz loop on stable Rust: thousands of random mutations (bit flips, byte overwrites,
/// truncations, deleted / duplicated / inserted ranges, corrupted length fields) through the
/// indexer, the episode loader and the frame decoders.
#[test]
fn fuzz_reader_with_mutations() {
    let bytes = std::fs::read(fixture()).expect("fixture");
    let cases: usize = std::env::var("ZIMA_FUZZ_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(3000);
    let mut rng = Rng(0x0123_4567_89ab_cdef);
    let mut errors = 0usize;
    for case in 0..cases {
        let mut b = bytes.clone();
        for _ in 0..1 + rng.below(3) {
            let len = b.len().max(1);
            match rng.below(7) {
                0 => {
                    let i = rng.below(len);
                    if let Some(x) = b.get_mut(i) {
                        *x ^= 1 << rng.below(8);
                    }
                }
                1 => {
                    let i = rng.below(len);
                    if let Some(x) = b.get_mut(i) {
                        *x = [0x00, 0xFF, 0x7F, 0x80][rng.below(4)];
                    }
                }
                2 => b.truncate(rng.below(len)),
                3 => {
                    let i = rng.below(len);
                    let j = (i + rng.below(64)).min(b.len());
                    b.drain(i..j);
                }
                4 => {
                    let i = rng.below(len);
                    let j = (i + rng.below(64)).min(b.len());
                    let dup: Vec<u8> = b[i..j].to_vec();
                    b.splice(i..i, dup);
                }
                5 => {
                    let i = rng.below(len);
                    let junk: Vec<u8> = (0..rng.below(16)).map(|_| rng.next() as u8).collect();
                    b.splice(i.min(b.len())..i.min(b.len()), junk);
                }
                _ => {
                    // Overwrite 8 bytes with a huge little-endian length.
                    let i = rng.below(len);
                    let v = [u64::MAX, 1 << 40, u32::MAX as u64, 0][rng.below(4)].to_le_bytes();
                    for (k, x) in v.iter().enumerate() {
                        if let Some(y) = b.get_mut(i + k) {
                            *y = *x;
                        }
                    }
                }
            }
        }
        match load_bytes("fuzz.mcap", b, case % 3 == 0) {
            Ok(set) => touch_frames(&set),
            Err(e) => {
                errors += 1;
                assert!(e.to_string().contains("fuzz.mcap"), "{e}");
            }
        }
    }
    eprintln!("fuzz: {cases} cases, {errors} load errors");
}

/// Three episodes of several small chunks each (the writer also closes a chunk at every episode
/// end); returns the file's bytes and each chunk record's `(offset, length, first, last log time)`.
/// A chunk record: `(offset, length, first log time, last log time)`.
type ChunkSpan = (usize, usize, u64, u64);

fn three_episode_file(dir: &Path) -> (Vec<u8>, Vec<ChunkSpan>) {
    use zima_train::data::ros2::{Float64MultiArray, JointState};
    use zima_train::data::{EpisodeWriter, WriterOptions};
    let p = dir.join("three.mcap");
    let mut w =
        EpisodeWriter::create(&p, "/episode", WriterOptions { chunk_size: 512, ..Default::default() }).expect("create");
    for e in 0..3u64 {
        let t0 = T0 + e * SEC;
        w.begin_episode(&format!("ep{e}"), "test_arm", t0).expect("begin");
        for k in 0..40u64 {
            let js = JointState { name: vec!["j1".into()], position: vec![(e * 100 + k) as f64], ..Default::default() };
            w.write("/joint_states", t0 + k * MS, &js).expect("js");
            w.write("/action", t0 + k * MS, &Float64MultiArray { data: vec![k as f64], ..Default::default() })
                .expect("action");
        }
        w.end_episode(t0 + 50 * MS).expect("end");
    }
    let p = w.finish().expect("finish");
    let bytes = std::fs::read(&p).expect("read");
    let summary = mcap::Summary::read(&bytes).expect("summary").expect("has a summary");
    let mut chunks: Vec<_> = summary
        .chunk_indexes
        .iter()
        .map(|c| (c.chunk_start_offset as usize, c.chunk_length as usize, c.message_start_time, c.message_end_time))
        .collect();
    chunks.sort_unstable();
    (bytes, chunks)
}

/// [`load_bytes`] with the default topics (no cameras).
fn load_plain(name: &str, bytes: Vec<u8>, linear: bool) -> Result<EpisodeSet, DataError> {
    load_with(name, bytes, linear, &TopicMap::default())
}

#[test]
fn a_damaged_chunk_is_read_past() {
    let dir = tempdir("skip");
    let (bytes, chunks) = three_episode_file(&dir);
    let plain = load_plain("three.mcap", bytes.clone(), false).expect("clean");
    assert_eq!(plain.episodes.len(), 3);
    // ep1's chunks: its first holds the begin marker, its last the end marker
    let ep1: Vec<usize> =
        (0..chunks.len()).filter(|&i| chunks[i].2 >= T0 + SEC && chunks[i].3 <= T0 + SEC + 50 * MS).collect();
    assert!(ep1.len() >= 3, "ep1 spans several chunks: {chunks:?}");
    let (first, middle, last) = (ep1[0], ep1[ep1.len() / 2], ep1[ep1.len() - 1]);
    // (label, damaged chunk, how): a flipped byte in the compressed records (CRC / zstd), a
    // garbage record length (the framing itself lost), the whole chunk zeroed.
    for (label, c, how) in [
        ("crc", middle, 0u8),
        ("length", middle, 1),
        ("zeroed", middle, 2),
        ("begin_marker", first, 0),
        ("end_marker", last, 0),
        ("end_marker_length", last, 1),
    ] {
        let (off, len, _, _) = chunks[c];
        let mut b = bytes.clone();
        match how {
            0 => b[off + len - 20] ^= 0x5a,
            1 => b[off + 1..off + 9].copy_from_slice(&(1u64 << 40).to_le_bytes()),
            _ => b[off..off + len].fill(0),
        }
        for linear in [false, true] {
            let name = format!("{label}.mcap");
            let set = load_plain(&name, b.clone(), linear).unwrap_or_else(|e| panic!("{label}: {e}"));
            let ids: Vec<&str> = set.episodes.iter().map(|e| e.id.as_str()).collect();
            if how == 1 && !linear {
                // the summary's chunk index frames the chunk itself: its bad length field is never read
                assert_eq!(ids, ["ep0", "ep1", "ep2"], "{label}");
                assert!(set.skipped.is_empty() && set.damage.is_none(), "{label}");
                continue;
            }
            assert_eq!(
                ids,
                ["ep0", "ep2"],
                "{label} (linear {linear}): incomplete {:?}, {:?}",
                set.incomplete,
                set.skipped
            );
            for ep in &set.episodes {
                let full = plain.episodes.iter().find(|p| p.id == ep.id).expect("same id");
                same_episode(ep, full);
            }
            assert_eq!(set.incomplete, ["ep1"], "{label}");
            assert!(set.damage.is_none(), "{label}: {:?}", set.damage);
            assert_eq!(set.skipped.len(), 1, "{label}: {:?}", set.skipped);
            let s = set.skipped[0].to_string();
            assert!(matches!(set.skipped[0], DataError::Skipped { offset, .. } if offset as usize == off), "{s}");
            assert!(s.contains(&name) && s.contains("may be lost"), "{s}");
            assert!(set.losses().iter().any(|l| l.contains("incomplete episodes skipped: ep1")), "{:?}", set.losses());
        }
    }
    // inspect names the stretch and the cut episode, and keeps the others' reports.
    let mut b = bytes.clone();
    let (off, len, _, _) = chunks[middle];
    b[off + len - 20] ^= 0x5a;
    let p = dir.join("inspect.mcap");
    std::fs::write(&p, &b).expect("write");
    let r = zima_train::data::inspect_report_with(&p, &TopicMap::default()).expect("report");
    assert_eq!(r["ok"], serde_json::json!(false));
    let errors = r["errors"].as_array().cloned().unwrap_or_default();
    assert!(errors.iter().any(|e| e.as_str().unwrap_or("").contains("skipped")), "{r:#}");
    let complete: Vec<bool> = r["episodes"]
        .as_array()
        .map(|v| v.iter().map(|e| e["complete"] == serde_json::json!(true)).collect())
        .unwrap_or_default();
    assert_eq!(complete, [true, false, true], "{r:#}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_chunk_cut_by_the_end_of_the_file_keeps_its_whole_messages() {
    use zima_train::data::ros2::RosString;
    use zima_train::data::{ChunkCompression, EpisodeWriter, WriterOptions};
    let dir = tempdir("cut-chunk");
    let mut rng = Rng(0x0c0f_fee0);
    // random letters: every compression leaves several blocks to decode
    let texts: Vec<String> = (0..4000)
        .map(|i| format!("{i}:{}", (0..64).map(|_| (b'a' + rng.below(26) as u8) as char).collect::<String>()))
        .collect();
    for compression in [ChunkCompression::None, ChunkCompression::Zstd, ChunkCompression::Lz4] {
        let path = dir.join(format!("{compression:?}.mcap"));
        // one chunk holds every message: a cut anywhere inside it lost them all before
        let options = WriterOptions { chunk_size: 1 << 30, compression };
        let mut w = EpisodeWriter::create(&path, "/episode", options).expect("writer");
        for (i, t) in texts.iter().enumerate() {
            w.write("/x", 1_000 + i as u64 * 1_000, &RosString { data: t.clone() }).expect("write");
        }
        w.finish().expect("finish");
        let bytes = std::fs::read(&path).expect("read");
        let mut last = 0;
        for frac in [0.2, 0.4, 0.6] {
            let cut = (bytes.len() as f64 * frac) as usize;
            let idx = McapIndex::from_bytes(Path::new("cut.mcap"), bytes[..cut].to_vec(), &IndexOptions::default())
                .expect("index");
            let n = idx.topic("/x").map(|t| t.len()).unwrap_or(0);
            eprintln!(
                "{compression:?}: cut at {:.0} % of the file keeps {n} of {} messages",
                frac * 100.0,
                texts.len()
            );
            // a compressed chunk gives up whole blocks only: none before its first block ends
            assert!(n >= last && n < texts.len(), "{compression:?} cut at {frac}: {n} messages kept");
            assert!(n > 0 || frac < 0.5, "{compression:?} cut at {frac}: nothing kept");
            last = n;
            for (k, want) in texts.iter().enumerate().take(n) {
                let m: RosString = idx.decode("/x", k).expect("decode");
                assert_eq!(&m.data, want, "{compression:?} message {k}");
            }
            let damage = idx.damage().expect("damage").to_string();
            assert!(damage.contains("cut.mcap"), "{damage}");
            assert!(n == 0 || damage.contains("partly written chunk"), "{damage}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
