//! Timed stable-toolchain fuzzing of the URDF path: `cargo run --release -p zima-embodiments
//! --example fuzz_urdf -- <seconds> [seed]`. Mutates the built-in URDFs (byte flips,
//! truncations, deleted attributes, duplicated/deleted elements, junk numbers, retargeted
//! names) and runs `fuzz_urdf_bytes` on each; a panic aborts with the input saved to
//! `fuzz-crash.urdf`.
use std::time::{Duration, Instant};
use zima_embodiments::fuzzing::{fuzz_urdf_bytes, mutate};
use zima_embodiments::kinematics::SplitMix;

const SEEDS: [&str; 6] = [
    include_str!("../robots/panda.urdf"),
    include_str!("../robots/fetch.urdf"),
    include_str!("../robots/so100.urdf"),
    include_str!("../robots/allegro_right.urdf"),
    include_str!("../robots/franka_dual.urdf"),
    include_str!("../robots/mobile_bimanual.urdf"),
];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let secs: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let seed: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let mut rng = SplitMix(seed);
    let start = Instant::now();
    let (mut n, mut accepted) = (0u64, 0u64);
    let mut corpus: Vec<String> = SEEDS.iter().map(|s| s.to_string()).collect();
    while start.elapsed() < Duration::from_secs_f64(secs) {
        let base = &corpus[(rng.next_u64() % corpus.len() as u64) as usize];
        let text = mutate(base, &mut rng);
        let ok = std::panic::catch_unwind(|| fuzz_urdf_bytes(text.as_bytes()));
        match ok {
            Ok(true) => {
                accepted += 1;
                if corpus.len() < 256 {
                    corpus.push(text);
                }
            }
            Ok(false) => {}
            Err(_) => {
                let _ = std::fs::write("fuzz-crash.urdf", &text);
                eprintln!("PANIC after {n} cases; input saved to fuzz-crash.urdf");
                std::process::exit(1);
            }
        }
        n += 1;
    }
    println!("fuzz_urdf: {n} cases in {:.1} s ({accepted} accepted), no panic", start.elapsed().as_secs_f64());
}
