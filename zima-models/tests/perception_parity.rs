//! The Fast head's perception encoders (conv stem, keypoint encoder) against their PyTorch
//! twin: features, losses and every parameter gradient.
//!
//! Regenerate the fixture (needs PyTorch and safetensors) with
//! `python zima-models/parity/perception_twin.py fixture zima-models/tests/fixtures/perception_v2.safetensors`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use zima_models::config::{ConvStemConfig, KeypointConfig};
use zima_models::engine::io::{load_safetensors, TensorFile};
use zima_models::engine::{Cpu, Graph, ParamStore, Rng, Tensor};
use zima_models::models::conv_stem::ConvStem;
use zima_models::models::keypoints::KeypointEncoder;
use zima_models::models::tokens::PatchGeometry;

const FIXTURE_VERSION: &str = "2";
const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/perception_v2.safetensors");
const OUT_RTOL: f32 = 1e-5;
const GRAD_RTOL: f32 = 1e-4;

fn fixture() -> TensorFile {
    let f = load_safetensors(FIXTURE).expect("fixture missing");
    let v = f.metadata.get("version").cloned().unwrap_or_default();
    assert_eq!(
        v, FIXTURE_VERSION,
        "fixture version {v} != {FIXTURE_VERSION}: regenerate with `python zima-models/parity/perception_twin.py fixture {FIXTURE}`"
    );
    f
}

fn get<'a>(f: &'a TensorFile, name: &str) -> &'a Tensor {
    f.get(name).unwrap_or_else(|e| panic!("{e}"))
}

fn max_abs(t: &Tensor) -> f32 {
    t.to_vec().iter().fold(0.0f32, |m, v| m.max(v.abs()))
}

fn close(name: &str, got: &Tensor, want: &Tensor, rtol: f32) {
    assert_eq!(got.shape(), want.shape(), "{name}");
    let err = got.max_abs_diff(want).unwrap();
    let scale = max_abs(want).max(1.0);
    assert!(err <= rtol * scale, "{name}: max |Δ| = {err:e} > {rtol:e}·{scale}");
}

#[test]
fn conv_stem_and_keypoints_match_torch() {
    let f = fixture();
    let case: serde_json::Value = serde_json::from_str(&f.metadata["case"]).unwrap();
    let n = |k: &str| case[k].as_u64().unwrap() as usize;
    let (batch, views, rows, cols, channels, dim) =
        (n("batch"), n("views"), n("rows"), n("cols"), n("channels"), n("dim"));
    let patch = [case["patch"][0].as_u64().unwrap() as usize, case["patch"][1].as_u64().unwrap() as usize];
    let geo = PatchGeometry { channels, height: views * rows, width: cols, patch };
    let conv: ConvStemConfig = serde_json::from_value(case["conv"].clone()).unwrap();
    let kp: KeypointConfig = serde_json::from_value(case["keypoints"].clone()).unwrap();
    let mut store = ParamStore::new();
    let mut rng = Rng::new(0);
    let stem = ConvStem::init(&mut store, conv, &geo, views, dim, &mut rng).unwrap();
    let enc = KeypointEncoder::init(&mut store, kp, &geo, views, dim, &mut rng).unwrap();
    // strict: every parameter present with its shape, no extra keys
    let weights = TensorFile {
        tensors: f
            .tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("w.").map(|n| (n.to_string(), v.clone())))
            .collect::<BTreeMap<_, _>>(),
        metadata: Default::default(),
        source: format!("{FIXTURE}[w.*]"),
    };
    store.load_from(&weights, false).unwrap();

    let tokens = get(&f, "in.tokens").to_vec();
    let cpu = Cpu::new(2);
    let mut g = Graph::new(&cpu);
    let conv_out = stem.forward_all(&mut g, &store, &tokens, batch).unwrap();
    let (y_conv, y_tok) = (conv_out.feature, conv_out.tokens.expect("the case has conv tokens"));
    let y_kp = enc.forward(&mut g, &store, &tokens, batch).unwrap();
    close("conv stem feature", g.value(y_conv).unwrap(), get(&f, "out.conv"), OUT_RTOL);
    close("conv stem tokens", g.value(y_tok).unwrap(), get(&f, "out.tok"), OUT_RTOL);
    close("keypoint feature", g.value(y_kp).unwrap(), get(&f, "out.kp"), OUT_RTOL);
    let ones = Tensor::ones(&[batch, 1, dim]);
    let t_conv = g.constant("target_conv", get(&f, "in.target_conv").clone()).unwrap();
    let t_kp = g.constant("target_kp", get(&f, "in.target_kp").clone()).unwrap();
    let l_conv = g.masked_mse(y_conv, t_conv, &ones).unwrap();
    let l_kp = g.masked_mse(y_kp, t_kp, &ones).unwrap();
    let t_tok = get(&f, "in.target_tok").clone();
    let ones_tok = Tensor::ones(t_tok.shape());
    let t_tok = g.constant("target_tok", t_tok).unwrap();
    let l_tok = g.masked_mse(y_tok, t_tok, &ones_tok).unwrap();
    for (name, l, key) in
        [("conv", l_conv, "out.loss_conv"), ("keypoints", l_kp, "out.loss_kp"), ("conv tokens", l_tok, "out.loss_tok")]
    {
        let (got, want) = (g.value(l).unwrap().item().unwrap(), get(&f, key).to_vec()[0]);
        assert!((got - want).abs() <= OUT_RTOL * want.abs().max(1.0), "{name} loss: rust {got} vs torch {want}");
    }
    let loss = g.add(l_conv, l_kp).unwrap();
    let loss = g.add(loss, l_tok).unwrap();
    store.zero_grad();
    g.backward(loss, &mut store).unwrap();
    let mut checked = 0;
    for id in store.ids().collect::<Vec<_>>() {
        let name = store.name(id).unwrap().to_string();
        let got = Tensor::from_vec(store.grad(id).unwrap().to_vec(), store.value(id).unwrap().shape()).unwrap();
        close(&format!("grad {name}"), &got, get(&f, &format!("grad.{name}")), GRAD_RTOL);
        checked += 1;
    }
    let in_file = f.tensors.keys().filter(|k| k.starts_with("grad.")).count();
    assert_eq!(checked, in_file, "every fixture gradient is a parameter");
}
