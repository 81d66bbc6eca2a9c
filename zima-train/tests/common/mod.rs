//! Shared by the integration tests: the fixture's expected values (mirrors
//! `scripts/make_ros2_fixture.py`) and temp-dir helpers.
#![allow(dead_code)]

use std::path::PathBuf;
use zima_core::observation::CameraRole;
use zima_train::data::TopicMap;

pub const T0: u64 = 1_700_000_000 * 1_000_000_000;
pub const SEC: u64 = 1_000_000_000;
pub const MS: u64 = 1_000_000;

pub fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ros2_small.mcap")
}

pub fn topics() -> TopicMap {
    TopicMap::default().with_camera("front", CameraRole::Exterior1).with_camera("wrist", CameraRole::Wrist)
}

pub fn start(e: u64) -> u64 {
    T0 + e * 10 * SEC
}

pub fn position(e: usize, k: usize, j: usize) -> f64 {
    e as f64 + 0.01 * k as f64 + 0.1 * j as f64
}

pub fn velocity(k: usize, j: usize) -> f64 {
    0.5 * j as f64 - 0.01 * k as f64
}

pub fn action(e: usize, k: usize, j: usize) -> f64 {
    e as f64 + 0.01 * (k + 1) as f64 + 0.1 * j as f64
}

pub fn front_pixel(e: usize, f: usize, x: usize, y: usize) -> [u8; 3] {
    [((16 * x + f) % 256) as u8, ((16 * y + 40 * e) % 256) as u8, ((x + y + 10 * f) % 256) as u8]
}

pub fn wrist_pixel(e: usize, f: usize, x: usize, y: usize) -> [u8; 3] {
    [(255 - 16 * x) as u8, ((25 * f + e) % 256) as u8, ((8 * y) % 256) as u8]
}

pub const INSTRUCTIONS: [[(u64, &str); 2]; 2] = [
    [(0, "pick up the red block"), (1000 * MS, "place it in the bin")],
    [(0, "open the drawer"), (1200 * MS, "close the drawer")],
];

/// A fresh temp folder for one test.
pub fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("zima-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// A small deterministic RNG (xorshift64*).
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}
