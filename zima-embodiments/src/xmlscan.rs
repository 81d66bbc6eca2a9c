//! A tolerant pre-scan of URDF text that names the element at fault.
//!
//! urdf-rs reports serde/XML messages that do not always say which joint is wrong, and it
//! silently skips unparsable tokens inside `xyz="…"`. Before handing the text to urdf-rs we walk
//! the tags ourselves (no allocation-heavy DOM, never panics) and check the joints that are
//! direct children of `<robot>`: a known `type`, present `<parent>`/`<child>`, and well-formed
//! numbers in `<origin>`, `<axis>`, `<limit>` and `<mimic>`. Anything this scan cannot judge is
//! left to urdf-rs.

use crate::error::EmbodimentsError;

/// One start tag: name, attributes, whether it is self-closing.
struct Tag<'a> {
    name: &'a str,
    /// Byte offsets of the tag's `<` and just past its `>`.
    start: usize,
    end: usize,
    /// Byte offset in the text just past the tag's name (where an attribute can be inserted).
    name_end: usize,
    attrs: Vec<(&'a str, &'a str)>,
    self_closing: bool,
    closing: bool,
}

/// Iterates over the tags of `text` (skipping comments, declarations and CDATA).
fn tags(text: &str) -> impl Iterator<Item = Tag<'_>> {
    let mut rest = text;
    let total = text.len();
    std::iter::from_fn(move || loop {
        let start = rest.find('<')?;
        let tag_start = total - rest.len() + start;
        rest = &rest[start + 1..];
        if let Some(r) = rest.strip_prefix("!--") {
            let end = r.find("-->")?;
            rest = &r[end + 3..];
            continue;
        }
        if let Some(r) = rest.strip_prefix("![CDATA[") {
            let end = r.find("]]>")?;
            rest = &r[end + 3..];
            continue;
        }
        if rest.starts_with('?') || rest.starts_with('!') {
            let end = rest.find('>')?;
            rest = &rest[end + 1..];
            continue;
        }
        // Find the end of the tag, respecting quotes.
        let mut quote: Option<char> = None;
        let mut end = None;
        for (i, c) in rest.char_indices() {
            match quote {
                Some(q) if c == q => quote = None,
                Some(_) => {}
                None if c == '"' || c == '\'' => quote = Some(c),
                None if c == '>' => {
                    end = Some(i);
                    break;
                }
                None => {}
            }
        }
        let end = end?;
        let body = &rest[..end];
        let body_at = total - rest.len();
        rest = &rest[end + 1..];
        let closing = body.starts_with('/');
        let slashes = body.len() - body.trim_start_matches('/').len();
        let body = body.trim_start_matches('/');
        let self_closing = body.ends_with('/');
        let body = body.trim_end_matches('/');
        let name_end = body.find(|c: char| c.is_whitespace()).unwrap_or(body.len());
        let name = &body[..name_end];
        let mut attrs = Vec::new();
        let mut a = &body[name_end..];
        loop {
            a = a.trim_start();
            let Some(eq) = a.find('=') else { break };
            let key = a[..eq].trim();
            let after = a[eq + 1..].trim_start();
            let Some(q) = after.chars().next() else { break };
            if q != '"' && q != '\'' {
                break;
            }
            let Some(close) = after[1..].find(q) else { break };
            attrs.push((key, &after[1..1 + close]));
            a = &after[close + 2..];
        }
        return Some(Tag {
            name,
            start: tag_start,
            end: body_at + end + 1,
            name_end: body_at + slashes + name_end,
            attrs,
            self_closing,
            closing,
        });
    })
}

fn attr<'a>(t: &Tag<'a>, key: &str) -> Option<&'a str> {
    t.attrs.iter().find(|(k, _)| *k == key).map(|(_, v)| *v)
}

/// Checks that `value` is `n` whitespace-separated finite numbers.
fn check_numbers(element: &str, attribute: &str, value: &str, n: usize) -> Result<(), EmbodimentsError> {
    let bad = || EmbodimentsError::BadNumber {
        element: element.to_string(),
        attribute: attribute.to_string(),
        value: value.to_string(),
    };
    let mut count = 0;
    for tok in value.split_whitespace() {
        let v: f64 = tok.parse().map_err(|_| bad())?;
        if !v.is_finite() {
            return Err(bad());
        }
        count += 1;
    }
    if count != n {
        return Err(bad());
    }
    Ok(())
}

const JOINT_TYPES: [&str; 7] = ["revolute", "continuous", "prismatic", "fixed", "floating", "planar", "spherical"];

/// Pre-scans URDF text; returns the first problem it can name, if any.
pub fn diagnose(text: &str) -> Result<(), EmbodimentsError> {
    let mut stack: Vec<String> = Vec::new();
    // (joint name, saw parent, saw child)
    let mut joint: Option<(String, bool, bool)> = None;
    for t in tags(text) {
        if t.closing {
            if t.name == "joint" && stack.len() == 2 {
                if let Some((name, parent, child)) = joint.take() {
                    if !parent {
                        return Err(EmbodimentsError::MissingJointElement { joint: name, element: "parent" });
                    }
                    if !child {
                        return Err(EmbodimentsError::MissingJointElement { joint: name, element: "child" });
                    }
                }
            }
            stack.pop();
            continue;
        }
        let depth = stack.len();
        let under_robot_joint = depth == 2 && stack[0] == "robot" && stack[1] == "joint";
        if t.name == "joint" && depth == 1 && stack[0] == "robot" {
            let name = attr(&t, "name").unwrap_or("<unnamed>").to_string();
            match attr(&t, "type") {
                Some(k) if JOINT_TYPES.contains(&k) => {}
                Some(k) => return Err(EmbodimentsError::UnknownJointType { joint: name, kind: k.to_string() }),
                None => return Err(EmbodimentsError::UnknownJointType { joint: name, kind: String::new() }),
            }
            if t.self_closing {
                return Err(EmbodimentsError::MissingJointElement { joint: name, element: "parent" });
            }
            joint = Some((name, false, false));
        } else if under_robot_joint {
            if let Some((jn, parent, child)) = joint.as_mut() {
                let el = |e: &str| format!("joint '{jn}' <{e}>");
                match t.name {
                    "parent" => *parent = true,
                    "child" => *child = true,
                    "origin" => {
                        for a in ["xyz", "rpy"] {
                            if let Some(v) = attr(&t, a) {
                                check_numbers(&el("origin"), a, v, 3)?;
                            }
                        }
                    }
                    "axis" => {
                        if let Some(v) = attr(&t, "xyz") {
                            check_numbers(&el("axis"), "xyz", v, 3)?;
                        }
                    }
                    "limit" => {
                        for a in ["lower", "upper", "effort", "velocity"] {
                            if let Some(v) = attr(&t, a) {
                                check_numbers(&el("limit"), a, v, 1)?;
                            }
                        }
                    }
                    "mimic" => {
                        for a in ["multiplier", "offset"] {
                            if let Some(v) = attr(&t, a) {
                                check_numbers(&el("mimic"), a, v, 1)?;
                            }
                        }
                    }
                    _ => {}
                }
            }
        }
        if !t.self_closing {
            stack.push(t.name.to_string());
        }
    }
    Ok(())
}

/// URDF text without what kinematics never reads: every `<visual>`, `<collision>` and
/// `<material>` element with its content. urdf-rs is stricter about appearance than urdfdom (a
/// `<texture/>` without `filename` refuses the whole file); zima reads no mesh, colour or
/// collision shape, so they are dropped before parsing. Borrowed when there is none.
pub fn strip_appearance(text: &str) -> std::borrow::Cow<'_, str> {
    const DROPPED: [&str; 3] = ["visual", "collision", "material"];
    let mut ranges: Vec<(usize, usize)> = Vec::new();
    let mut depth = 0usize;
    // (depth of the dropped element's parent, its start)
    let mut open: Option<(usize, usize)> = None;
    for t in tags(text) {
        if t.closing {
            depth = depth.saturating_sub(1);
            if let Some((d, start)) = open {
                if depth == d {
                    ranges.push((start, t.end));
                    open = None;
                }
            }
            continue;
        }
        if open.is_none() && DROPPED.contains(&t.name) {
            if t.self_closing {
                ranges.push((t.start, t.end));
            } else {
                open = Some((depth, t.start));
            }
        }
        if !t.self_closing {
            depth += 1;
        }
    }
    if ranges.is_empty() {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len());
    let mut at = 0;
    for (a, b) in ranges {
        out.push_str(&text[at..a]);
        at = b;
    }
    out.push_str(&text[at..]);
    std::borrow::Cow::Owned(out)
}

/// URDF text with the `<limit>` attributes urdfdom treats as optional filled in where urdf-rs
/// requires them: a missing `velocity` becomes `velocity="0"` (zima's "not given": the default
/// joint speed applies, [`crate::descriptor`]). Returns the text (borrowed when nothing was
/// missing) and one warning per joint that lacked `velocity` or `effort`.
pub fn fill_limit_defaults(text: &str) -> (std::borrow::Cow<'_, str>, Vec<String>) {
    let mut inserts = Vec::new();
    let mut warnings = Vec::new();
    let mut stack: Vec<&str> = Vec::new();
    let mut joint = String::new();
    for t in tags(text) {
        if t.closing {
            stack.pop();
            continue;
        }
        if t.name == "joint" && stack.len() == 1 && stack[0] == "robot" {
            joint = attr(&t, "name").unwrap_or("<unnamed>").to_string();
        } else if t.name == "limit" && stack.len() == 2 && stack[0] == "robot" && stack[1] == "joint" {
            let mut missing = Vec::new();
            if attr(&t, "velocity").is_none() {
                inserts.push(t.name_end);
                missing.push("velocity (the default joint speed applies)");
            }
            if attr(&t, "effort").is_none() {
                missing.push("effort (0: unknown)");
            }
            if !missing.is_empty() {
                warnings.push(format!("joint '{joint}' <limit> has no {}", missing.join(" and no ")));
            }
        }
        if !t.self_closing {
            stack.push(t.name);
        }
    }
    if inserts.is_empty() {
        return (std::borrow::Cow::Borrowed(text), warnings);
    }
    let mut out = String::with_capacity(text.len() + 16 * inserts.len());
    let mut at = 0;
    for i in inserts {
        out.push_str(&text[at..i]);
        out.push_str(" velocity=\"0\"");
        at = i;
    }
    out.push_str(&text[at..]);
    (std::borrow::Cow::Owned(out), warnings)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_the_joint() {
        let u = r#"<robot name="r"><link name="a"/><!-- <joint name="x" type="bogus"> -->
            <joint name="j1" type="revolut"><parent link="a"/><child link="b"/></joint></robot>"#;
        assert!(matches!(diagnose(u), Err(EmbodimentsError::UnknownJointType { joint, .. }) if joint == "j1"));
        let u = r#"<robot><joint name="j2" type="fixed"><child link="b"/></joint></robot>"#;
        assert!(
            matches!(diagnose(u), Err(EmbodimentsError::MissingJointElement { joint, element: "parent" }) if joint == "j2")
        );
        let u = r#"<robot><joint name="j3" type="fixed"><parent link="a"/><child link="b"/><origin xyz="0 1e 0"/></joint></robot>"#;
        assert!(matches!(diagnose(u), Err(EmbodimentsError::BadNumber { element, .. }) if element.contains("j3")));
        // transmission joints are not robot joints
        let u = r#"<robot><transmission><joint name="t"/></transmission></robot>"#;
        assert!(diagnose(u).is_ok());
    }

    #[test]
    fn appearance_is_dropped_and_kinematics_kept() {
        let u = r#"<robot name="r"><material name="m"><texture/></material>
            <link name="a"><visual><geometry><mesh filename="package://x.dae"/></geometry><material name="m"><texture /></material></visual>
            <collision/><inertial><mass value="1"/></inertial></link>
            <joint name="j" type="fixed"><parent link="a"/><child link="b"/></joint><link name="b"/></robot>"#;
        let s = strip_appearance(u);
        assert!(
            !s.contains("visual") && !s.contains("texture") && !s.contains("collision") && !s.contains("material"),
            "{s}"
        );
        assert!(s.contains(r#"<inertial><mass value="1"/></inertial>"#) && s.contains(r#"<joint name="j""#), "{s}");
        let plain = r#"<robot name="r"><link name="a"/></robot>"#;
        assert!(matches!(strip_appearance(plain), std::borrow::Cow::Borrowed(_)));
    }

    #[test]
    fn fills_a_missing_limit_velocity_and_warns() {
        let u = r#"<robot name="r"><joint name="j1" type="revolute"><limit lower="-1" upper="1"/></joint>
            <joint name="j2" type="revolute"><limit effort="2" velocity="3" lower="0" upper="1"/></joint>
            <joint name="j3" type="revolute"><limit  effort='1'/></joint></robot>"#;
        let (text, warnings) = fill_limit_defaults(u);
        assert!(text.contains(r#"<limit velocity="0" lower="-1" upper="1"/>"#), "{text}");
        assert!(text.contains(r#"<limit effort="2" velocity="3" lower="0" upper="1"/>"#));
        assert!(text.contains(r#"<limit velocity="0"  effort='1'/>"#), "{text}");
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        assert!(warnings[0].contains("'j1'") && warnings[0].contains("velocity") && warnings[0].contains("effort"));
        assert!(warnings[1].contains("'j3'") && !warnings[1].contains("effort"));
        // nothing missing: the text is borrowed unchanged
        let (same, none) =
            fill_limit_defaults(r#"<robot><joint name="a"><limit effort="1" velocity="1"/></joint></robot>"#);
        assert!(matches!(same, std::borrow::Cow::Borrowed(_)) && none.is_empty());
    }
}
