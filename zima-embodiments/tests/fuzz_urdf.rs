//! The stable-toolchain stand-in for the cargo-fuzz target: thousands of structured mutations
//! of the real URDFs through [`fuzz_urdf_bytes`], which must never panic.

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

#[test]
fn mutated_urdfs_never_panic() {
    let cases: usize = std::env::var("ZIMA_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(2000);
    let mut rng = SplitMix(0xF022);
    let (mut accepted, mut rejected) = (0, 0);
    for seed in SEEDS {
        assert!(fuzz_urdf_bytes(seed.as_bytes()), "seed URDF rejected");
    }
    for i in 0..cases {
        let base = SEEDS[i % SEEDS.len()];
        let mut text = mutate(base, &mut rng);
        if rng.next_u64().is_multiple_of(3) {
            text = mutate(&text, &mut rng);
        }
        if fuzz_urdf_bytes(text.as_bytes()) {
            accepted += 1;
        } else {
            rejected += 1;
        }
    }
    println!("{cases} mutations: {accepted} accepted, {rejected} rejected with typed errors");
    assert!(rejected > cases / 10, "the mutator should break most inputs");
}
