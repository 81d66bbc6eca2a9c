//! Checkpoints: round trip, strict loading (missing / unused / mis-shaped keys named), format
//! and configuration checks, Wan-layout loading by name and shape.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;

use zima_models::config::Config;
use zima_models::engine::dtype::DType;
use zima_models::engine::io::save_safetensors;
use zima_models::engine::Tensor;
use zima_models::models::checkpoint::{NON_WAN_PREFIXES, SLOW_FORMAT};
use zima_models::models::{FastDit, SlowDit};

struct Dir(std::path::PathBuf);

impl Dir {
    fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn dir() -> Dir {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let p =
        std::env::temp_dir().join(format!("zima-ckpt-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)));
    std::fs::create_dir_all(&p).unwrap();
    Dir(p)
}

fn named(d: &SlowDit) -> Vec<(String, Tensor)> {
    let s = d.store();
    s.ids().map(|id| (s.name(id).unwrap().to_string(), s.value(id).unwrap().clone())).collect()
}

fn meta(cfg: &Config) -> HashMap<String, String> {
    HashMap::from([
        ("format".to_string(), SLOW_FORMAT.to_string()),
        ("config".to_string(), serde_json::to_string(cfg).unwrap()),
    ])
}

#[test]
fn slow_and_fast_round_trip_exactly() {
    let t = dir();
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 4).unwrap();
    let p = t.path().join("slow.safetensors");
    slow.save(&p).unwrap();
    let back = SlowDit::load(&p).unwrap();
    assert_eq!(back.config(), slow.config());
    for ((n1, t1), (n2, t2)) in named(&slow).iter().zip(named(&back).iter()) {
        assert_eq!(n1, n2);
        assert_eq!(t1.to_vec(), t2.to_vec(), "{n1}");
    }
    let fast = FastDit::from_slow(&slow).unwrap();
    let fp = t.path().join("fast.safetensors");
    fast.save(&fp).unwrap();
    let fb = FastDit::load(&fp).unwrap();
    let s1 = fast.store();
    let s2 = fb.store();
    for id in s1.ids() {
        let n = s1.name(id).unwrap();
        assert_eq!(s1.value(id).unwrap().to_vec(), s2.value(s2.id(n).unwrap()).unwrap().to_vec());
    }
    // a Fast checkpoint is not a Slow one
    let e = SlowDit::load(&fp).unwrap_err().to_string();
    assert!(e.contains("zima.fast_dit.v1") && e.contains("fast.safetensors"), "{e}");
}

#[test]
fn strict_loading_names_the_offending_tensor() {
    let t = dir();
    let cfg = Config::tiny();
    let slow = SlowDit::new(&cfg, 4).unwrap();
    let all = named(&slow);
    // missing
    let p = t.path().join("missing.safetensors");
    let some: Vec<_> = all.iter().filter(|(n, _)| n != "blocks.1.ffn.2.bias").cloned().collect();
    save_safetensors(&p, &some, DType::F32, Some(meta(&cfg))).unwrap();
    let e = SlowDit::load(&p).unwrap_err().to_string();
    assert!(e.contains("blocks.1.ffn.2.bias"), "{e}");
    // unused
    let p = t.path().join("extra.safetensors");
    let mut more = all.clone();
    more.push(("blocks.7.ffn.0.weight".into(), Tensor::zeros(&[2, 2])));
    save_safetensors(&p, &more, DType::F32, Some(meta(&cfg))).unwrap();
    let e = SlowDit::load(&p).unwrap_err().to_string();
    assert!(e.contains("blocks.7.ffn.0.weight"), "{e}");
    // mis-shaped
    let p = t.path().join("shape.safetensors");
    let bad: Vec<_> = all
        .iter()
        .map(
            |(n, v)| if n == "head.head.weight" { (n.clone(), Tensor::zeros(&[3, 3])) } else { (n.clone(), v.clone()) },
        )
        .collect();
    save_safetensors(&p, &bad, DType::F32, Some(meta(&cfg))).unwrap();
    let e = SlowDit::load(&p).unwrap_err().to_string();
    assert!(e.contains("head.head.weight"), "{e}");
    // no format / broken config
    let p = t.path().join("nofmt.safetensors");
    save_safetensors(&p, &all, DType::F32, None).unwrap();
    assert!(SlowDit::load(&p).unwrap_err().to_string().contains("format"));
    let p = t.path().join("badcfg.safetensors");
    let mut m = meta(&cfg);
    m.insert("config".into(), "{\"name\": 3}".into());
    save_safetensors(&p, &all, DType::F32, Some(m)).unwrap();
    assert!(SlowDit::load(&p).unwrap_err().to_string().contains("config"));
    // bf16 storage loads (widened) and is close
    let p = t.path().join("bf16.safetensors");
    save_safetensors(&p, &all, DType::BF16, Some(meta(&cfg))).unwrap();
    let b = SlowDit::load(&p).unwrap();
    let id = b.store().id("blocks.0.self_attn.q.weight").unwrap();
    let x = b.store().value(id).unwrap().to_vec();
    let y = slow.store().value(slow.store().id("blocks.0.self_attn.q.weight").unwrap()).unwrap().to_vec();
    assert!(x.iter().zip(&y).all(|(a, b)| (a - b).abs() <= 1e-2 * b.abs().max(1e-3)));
}

#[test]
fn wan_layout_loads_by_name_and_shape() {
    let t = dir();
    let cfg = Config::tiny();
    let donor = SlowDit::new(&cfg, 9).unwrap();
    let wan: Vec<_> =
        named(&donor).into_iter().filter(|(n, _)| !NON_WAN_PREFIXES.iter().any(|p| n.starts_with(p))).collect();
    // two shards
    let (a, b) = wan.split_at(wan.len() / 2);
    let pa = t.path().join("wan-00001.safetensors");
    let pb = t.path().join("wan-00002.safetensors");
    save_safetensors(&pa, a, DType::BF16, None).unwrap();
    save_safetensors(&pb, b, DType::BF16, None).unwrap();
    let mut ours = SlowDit::new(&cfg, 1).unwrap();
    let before = ours.store().value(ours.store().id("action_head.head.weight").unwrap()).unwrap().to_vec();
    ours.load_wan(&[&pa, &pb]).unwrap();
    let id = ours.store().id("blocks.1.cross_attn.k.weight").unwrap();
    let did = donor.store().id("blocks.1.cross_attn.k.weight").unwrap();
    let (x, y) = (ours.store().value(id).unwrap().to_vec(), donor.store().value(did).unwrap().to_vec());
    assert!(x.iter().zip(&y).all(|(a, b)| (a - b).abs() <= 1e-2 * b.abs().max(1e-3)));
    let after = ours.store().value(ours.store().id("action_head.head.weight").unwrap()).unwrap().to_vec();
    assert_eq!(before, after, "our own modules must stay as initialised");
    // a shard missing → the missing Wan tensor is named
    let e = ours.load_wan(&[&pa]).unwrap_err().to_string();
    assert!(e.contains(&b[0].0), "{e}");
    // a tensor we do not have is named
    let pc = t.path().join("wan-extra.safetensors");
    save_safetensors(&pc, &[("blocks.0.mystery.weight".to_string(), Tensor::zeros(&[1]))], DType::F32, None).unwrap();
    let e = ours.load_wan(&[&pa, &pb, &pc]).unwrap_err().to_string();
    assert!(e.contains("blocks.0.mystery.weight"), "{e}");
}
