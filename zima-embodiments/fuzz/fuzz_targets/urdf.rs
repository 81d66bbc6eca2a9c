//! cargo-fuzz target over the URDF path: `cargo +nightly fuzz run urdf` (or, on stable,
//! `RUSTC_BOOTSTRAP=1 cargo fuzz run urdf`). The same body runs on stable in
//! `tests/fuzz_urdf.rs` and `examples/fuzz_urdf.rs`.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = zima_embodiments::fuzzing::fuzz_urdf_bytes(data);
});
