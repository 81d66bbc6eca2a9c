//! A one-thread device's [`Cpu::scope`] keeps every kernel on the calling thread: with rayon's
//! whole pool busy (as when the Slow branch trains or rolls out next to the Fast loop), a scoped
//! forward still completes, and gives the same numbers as an unscoped one.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use zima_models::engine::cpu::sequential;
use zima_models::engine::{AttnMask, Cpu, Graph, Rng, Tensor};

/// Large enough that every op below would split over rayon's pool outside a scope: a
/// `[2, 300, 256]` activation (153 600 elements > the flat-chunk size) and an attention of
/// `2·4·300·300·64` ≫ the sequential threshold.
fn forward(cpu: &Cpu) -> Vec<f32> {
    let mut rng = Rng::new(7);
    let mut g = Graph::no_grad(cpu);
    let x = g.constant("x", Tensor::randn(&[2, 300, 256], 1.0, &mut rng)).unwrap();
    let n = g.layer_norm(x, None, None, 1e-6).unwrap();
    let a = g.gelu_tanh(n).unwrap();
    let s = g.add(a, x).unwrap();
    let y = g.attention(s, s, x, 4, &AttnMask::None, None).unwrap();
    g.value(y).unwrap().to_vec()
}

#[test]
fn scope_sets_and_restores_the_flag() {
    assert!(!sequential());
    Cpu::new(1).scope(|| {
        assert!(sequential());
        Cpu::new(2).scope(|| assert!(sequential(), "a nested multi-thread scope keeps the caller's flag"));
        assert!(sequential());
    });
    assert!(!sequential());
    Cpu::new(2).scope(|| assert!(!sequential()));
    let r = std::panic::catch_unwind(|| Cpu::new(1).scope(|| panic!("inside")));
    assert!(r.is_err());
    assert!(!sequential(), "the flag is restored when the scoped work panics");
}

#[test]
fn scoped_kernels_do_not_wait_for_a_busy_pool() {
    let reference = forward(&Cpu::new(2));
    // occupy every rayon worker until released (or 20 s pass, so a failure cannot hang)
    let gate = Arc::new((Mutex::new(false), Condvar::new()));
    let started = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let workers = rayon::current_num_threads();
    for _ in 0..workers {
        let (gate, started) = (gate.clone(), started.clone());
        rayon::spawn(move || {
            started.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let (lock, cv) = &*gate;
            let open = lock.lock().unwrap();
            let _unused = cv.wait_timeout_while(open, Duration::from_secs(20), |open| !*open).unwrap();
        });
    }
    while started.load(std::sync::atomic::Ordering::SeqCst) < workers {
        std::thread::sleep(Duration::from_millis(1));
    }
    let t0 = Instant::now();
    let scoped = Cpu::new(1).scope(|| forward(&Cpu::new(1)));
    let waited = t0.elapsed();
    {
        let (lock, cv) = &*gate;
        *lock.lock().unwrap() = true;
        cv.notify_all();
    }
    assert!(waited < Duration::from_secs(10), "the scoped forward waited {waited:?} for the busy pool");
    assert_eq!(scoped.len(), reference.len());
    for (i, (a, b)) in scoped.iter().zip(&reference).enumerate() {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "element {i}: {a} vs {b}");
    }
}
