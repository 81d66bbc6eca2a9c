//! The fuzz body shared by the cargo-fuzz target (`fuzz/fuzz_targets/urdf.rs`), the stable
//! mutation test (`tests/fuzz_urdf.rs`) and the timed runner (`examples/fuzz_urdf.rs`).
//!
//! [`fuzz_urdf_bytes`] feeds arbitrary bytes through everything that reads a URDF: the
//! descriptor, the automatic mapping, the embodiment, FK of every link and the JSON reports.
//! It must return (Ok or a typed error) and never panic. [`mutate`] produces structured
//! mutations of real URDFs: byte flips, truncations, deleted attributes, duplicated and deleted
//! elements, numbers replaced by junk, swapped names.

use crate::descriptor::RobotDescriptor;
use crate::kinematics::SplitMix;
use crate::mapping::SlotMapping;
use crate::urdf_embodiment::UrdfEmbodiment;
use zima_core::embodiment::Embodiment;

/// Runs every URDF consumer on `data`; returns whether the URDF was accepted.
pub fn fuzz_urdf_bytes(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else { return false };
    let _ = crate::report::inspect_report_str(text, None);
    let _ = crate::report::fk_report_str(text, "{}");
    let Ok(desc) = RobotDescriptor::from_urdf_str(text) else { return false };
    let q = vec![0.1; desc.dof()];
    let _ = desc.link_poses(&q);
    if let Ok(map) = SlotMapping::resolve(&desc, None) {
        if let Ok(e) = UrdfEmbodiment::new(desc, map) {
            let s = vec![0.05; e.state_names().len()];
            if let Ok(u) = e.encode_state(&s) {
                let _ = e.decode_state(&u);
            }
            let _ = e.limits();
        }
    }
    true
}

const JUNK: [&str; 10] = ["nan", "inf", "-", "1e999", "", "0 0", "a b c", "1 2 3 4", "\"", "<"];
const TYPES: [&str; 6] = ["revolut", "floating", "planar", "spherical", "", "fixed"];

/// One random structured mutation of `text`.
pub fn mutate(text: &str, rng: &mut SplitMix) -> String {
    let b = text.as_bytes();
    if b.is_empty() {
        return String::new();
    }
    let pick = |rng: &mut SplitMix, n: usize| (rng.next_u64() % n.max(1) as u64) as usize;
    let find_all = |pat: &str| -> Vec<usize> { text.match_indices(pat).map(|(i, _)| i).collect() };
    match pick(rng, 9) {
        0 => {
            // byte flips
            let mut v = b.to_vec();
            for _ in 0..1 + pick(rng, 8) {
                let i = pick(rng, v.len());
                v[i] ^= 1 << pick(rng, 8);
            }
            String::from_utf8_lossy(&v).into_owned()
        }
        1 => text[..text.char_indices().nth(pick(rng, text.chars().count())).map(|c| c.0).unwrap_or(0)].to_string(),
        2 => {
            // delete an attribute
            let at = find_all("=\"");
            if at.is_empty() {
                return text.to_string();
            }
            let i = at[pick(rng, at.len())];
            let start = text[..i].rfind(' ').unwrap_or(i);
            let end = text[i + 2..].find('"').map(|e| i + 3 + e).unwrap_or(i + 2);
            format!("{}{}", &text[..start], &text[end..])
        }
        3 | 4 => {
            // duplicate or delete an element
            let tag = ["<joint", "<link", "<mimic", "<limit", "<parent", "<child", "<origin", "<axis"][pick(rng, 8)];
            let at = find_all(tag);
            if at.is_empty() {
                return text.to_string();
            }
            let i = at[pick(rng, at.len())];
            let close = if tag == "<joint" {
                "</joint>"
            } else if tag == "<link" {
                "</link>"
            } else {
                "/>"
            };
            let end = text[i..].find(close).map(|e| i + e + close.len()).unwrap_or(text.len());
            let end = text[i..end]
                .find("/>")
                .filter(|_| tag == "<link")
                .map(|e| i + e + 2)
                .filter(|&e| e < end)
                .unwrap_or(end);
            if pick(rng, 2) == 0 {
                format!("{}{}{}", &text[..end], &text[i..end], &text[end..])
            } else {
                format!("{}{}", &text[..i], &text[end..])
            }
        }
        5 => {
            // a number → junk
            let at = find_all("=\"");
            if at.is_empty() {
                return text.to_string();
            }
            let i = at[pick(rng, at.len())] + 2;
            let end = text[i..].find('"').map(|e| i + e).unwrap_or(i);
            format!("{}{}{}", &text[..i], JUNK[pick(rng, JUNK.len())], &text[end..])
        }
        6 => {
            // joint type
            let at = find_all("type=\"");
            if at.is_empty() {
                return text.to_string();
            }
            let i = at[pick(rng, at.len())] + 6;
            let end = text[i..].find('"').map(|e| i + e).unwrap_or(i);
            format!("{}{}{}", &text[..i], TYPES[pick(rng, TYPES.len())], &text[end..])
        }
        7 => {
            // point a parent/child/mimic at another name (cycles, missing links)
            let at: Vec<usize> = find_all("link=\"").into_iter().chain(find_all("joint=\"")).collect();
            if at.len() < 2 {
                return text.to_string();
            }
            let (i, j) = (at[pick(rng, at.len())], at[pick(rng, at.len())]);
            let vi = text[i..].find('"').map(|e| i + e + 1).unwrap_or(i);
            let ve = text[vi..].find('"').map(|e| vi + e).unwrap_or(vi);
            let wj = text[j..].find('"').map(|e| j + e + 1).unwrap_or(j);
            let we = text[wj..].find('"').map(|e| wj + e).unwrap_or(wj);
            let other = if pick(rng, 4) == 0 { "no_such_thing".to_string() } else { text[wj..we].to_string() };
            format!("{}{}{}", &text[..vi], other, &text[ve..])
        }
        _ => {
            // splice two halves
            let i = text.char_indices().nth(pick(rng, text.chars().count())).map(|c| c.0).unwrap_or(0);
            let j = text.char_indices().nth(pick(rng, text.chars().count())).map(|c| c.0).unwrap_or(0);
            format!("{}{}", &text[..i.min(j)], &text[i.max(j)..])
        }
    }
}
