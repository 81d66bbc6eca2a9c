//! The Panda with the `franka_droid` mapping, its built-in box replaced by a cube of half-width
//! `r` around the TCP at the mid-range pose (shared by the executor and safety-box tests).
#![allow(dead_code, clippy::expect_used)]

use zima_core::embodiment::Embodiment;
use zima_embodiments::{Mapping, UrdfEmbodiment};

/// `(embodiment, mid-range pose q0, its TCP p0)`.
pub fn boxed_panda(r: f64) -> (UrdfEmbodiment, Vec<f64>, [f64; 3]) {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../zima-embodiments/robots/");
    let urdf = std::fs::read_to_string(format!("{dir}panda.urdf")).expect("urdf");
    let mapping = std::fs::read_to_string(format!("{dir}franka_droid.toml")).expect("mapping");
    let plain =
        UrdfEmbodiment::from_urdf_str(&urdf, Some(&Mapping::from_toml(&mapping, "franka_droid.toml").expect("map")))
            .expect("emb");
    let q0: Vec<f64> = plain.limits().dims.iter().map(|d| 0.5 * (d.lower + d.upper)).collect();
    let kin = plain.kinematics().expect("kinematics");
    let chain = kin.chains()[0].clone();
    let p = kin.fk(&chain, &q0).expect("fk").p;
    let mapping = mapping.split("[workspace.").next().unwrap_or(&mapping).to_string();
    let boxed = format!(
        "{mapping}\n[workspace.{chain}]\nmin = [{}, {}, {}]\nmax = [{}, {}, {}]\n",
        p.x - r,
        p.y - r,
        p.z - r,
        p.x + r,
        p.y + r,
        p.z + r
    );
    let emb = UrdfEmbodiment::from_urdf_str(&urdf, Some(&Mapping::from_toml(&boxed, "boxed.toml").expect("map")))
        .expect("emb");
    (emb, q0, [p.x, p.y, p.z])
}
