//! Malformed URDFs give a typed error naming the element, never a panic.

use zima_embodiments::{EmbodimentsError, RobotDescriptor};

const GOOD: &str = r#"<robot name="r">
  <link name="base"/><link name="l1"/><link name="l2"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="0.1" effort="1" velocity="1"/>
    <mimic joint="j1"/></joint>
</robot>"#;

fn parse(s: &str) -> Result<RobotDescriptor, EmbodimentsError> {
    RobotDescriptor::from_urdf_str(s)
}

#[test]
fn good_parses() {
    assert_eq!(parse(GOOD).expect("good").dof(), 2);
}

#[test]
fn missing_parent_link() {
    let e = parse(&GOOD.replace(r#"<parent link="l1"/>"#, r#"<parent link="nowhere"/>"#)).expect_err("bad");
    assert!(
        matches!(&e, EmbodimentsError::MissingLink { joint, role: "parent", link } if joint == "j2" && link == "nowhere"),
        "{e}"
    );
    assert!(e.to_string().contains("j2") && e.to_string().contains("nowhere"));
    let e = parse(&GOOD.replace(r#"<parent link="l1"/>"#, "")).expect_err("bad");
    assert!(matches!(&e, EmbodimentsError::MissingJointElement { joint, element: "parent" } if joint == "j2"), "{e}");
}

#[test]
fn cycles() {
    // j3 closes a loop: l2 -> base makes base a child (no root left).
    let cyc = GOOD.replace(
        "</robot>",
        r#"<joint name="j3" type="fixed"><parent link="l2"/><child link="base"/></joint></robot>"#,
    );
    let e = parse(&cyc).expect_err("cycle");
    assert!(matches!(&e, EmbodimentsError::Cycle { .. }), "{e}");
    // A detached loop beside a valid tree: l3 <-> l4.
    let cyc = GOOD.replace(
        "</robot>",
        r#"<link name="l3"/><link name="l4"/>
        <joint name="a" type="fixed"><parent link="l3"/><child link="l4"/></joint>
        <joint name="b" type="fixed"><parent link="l4"/><child link="l3"/></joint></robot>"#,
    );
    let e = parse(&cyc).expect_err("cycle");
    assert!(matches!(&e, EmbodimentsError::Cycle { joint, .. } if joint == "a" || joint == "b"), "{e}");
    // Two parents.
    let two = GOOD.replace(
        "</robot>",
        r#"<joint name="j4" type="fixed"><parent link="base"/><child link="l2"/></joint></robot>"#,
    );
    let e = parse(&two).expect_err("two parents");
    assert!(matches!(&e, EmbodimentsError::MultipleParents { link, .. } if link == "l2"), "{e}");
}

#[test]
fn bad_numbers() {
    for (from, to, attr) in [
        (r#"xyz="0 0 0.1""#, r#"xyz="0 zero 0.1""#, "xyz"),
        (r#"xyz="0 0 0.1""#, r#"xyz="0 0""#, "xyz"),
        (r#"rpy="0 0 0""#, r#"rpy="0 nan 0""#, "rpy"),
        (r#"lower="-1""#, r#"lower="-1x""#, "lower"),
        (r#"<axis xyz="0 0 1"/>"#, r#"<axis xyz="0 0 inf"/>"#, "xyz"),
    ] {
        let e = parse(&GOOD.replacen(from, to, 1)).expect_err(to);
        assert!(
            matches!(&e, EmbodimentsError::BadNumber { element, attribute, .. } if element.contains("j1") && attribute == attr),
            "{to}: {e}"
        );
    }
    let e = parse(&GOOD.replace(r#"<axis xyz="0 0 1"/>"#, r#"<axis xyz="0 0 0"/>"#)).expect_err("zero axis");
    assert!(matches!(&e, EmbodimentsError::ZeroAxis { joint } if joint == "j1"), "{e}");
    let e = parse(&GOOD.replace(r#"lower="-1" upper="1""#, r#"lower="1" upper="-1""#)).expect_err("limit");
    assert!(matches!(&e, EmbodimentsError::BadLimit { joint, .. } if joint == "j1"), "{e}");
}

#[test]
fn unknown_joint_type() {
    let e = parse(&GOOD.replace(r#"type="prismatic""#, r#"type="telescopic""#)).expect_err("type");
    assert!(
        matches!(&e, EmbodimentsError::UnknownJointType { joint, kind } if joint == "j2" && kind == "telescopic"),
        "{e}"
    );
    let e = parse(&GOOD.replace(r#"type="prismatic""#, r#"type="floating""#)).expect_err("type");
    assert!(matches!(&e, EmbodimentsError::UnsupportedJointType { joint, .. } if joint == "j2"), "{e}");
}

#[test]
fn mimic_of_missing_joint() {
    // urdfdom, pybullet and Pinocchio load it: the joint is independent, with a warning
    let d = parse(&GOOD.replace(r#"<mimic joint="j1"/>"#, r#"<mimic joint="j9"/>"#)).expect("loads");
    assert_eq!(d.dof(), 2);
    let j2 = d.joint("j2").expect("j2");
    assert!(d.joints[j2].mimic.is_none());
    assert!(d.warnings.iter().any(|w| w.contains("'j2'") && w.contains("'j9'")), "{:?}", d.warnings);
    let e = parse(&GOOD.replace(r#"<mimic joint="j1"/>"#, r#"<mimic joint="j2"/>"#)).expect_err("self");
    assert!(matches!(&e, EmbodimentsError::BadMimic { .. }), "{e}");
}

#[test]
fn empty_and_garbage() {
    assert!(matches!(parse(""), Err(EmbodimentsError::EmptyUrdf)));
    assert!(matches!(parse("   \n\t"), Err(EmbodimentsError::EmptyUrdf)));
    assert!(matches!(parse("<robot name=\"x\"/>"), Err(EmbodimentsError::Roots { .. })));
    assert!(matches!(parse("not xml at all <<<"), Err(EmbodimentsError::Urdf { .. })), "{:?}", parse("not xml"));
    assert!(parse(&GOOD[..GOOD.len() / 2]).is_err());
    let e = parse(&GOOD.replace(r#"<link name="l2"/>"#, r#"<link name="l2"/><link name="l2"/>"#)).expect_err("dup");
    assert!(matches!(&e, EmbodimentsError::Duplicate { kind: "link", name } if name == "l2"), "{e}");
}

#[test]
fn report_errors_are_one_line() {
    let dir = std::env::temp_dir().join(format!("zima-malformed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let bad = dir.join("bad.urdf");
    std::fs::write(&bad, GOOD.replace(r#"<mimic joint="j1"/>"#, r#"<mimic joint="j2"/>"#)).expect("write");
    let e = zima_embodiments::fk_report(&bad, "{}").expect_err("bad urdf");
    assert!(!e.to_string().contains('\n'));
    let good = dir.join("good.urdf");
    std::fs::write(&good, GOOD).expect("write");
    for joints in ["[1]", "{\"j7\": 1}", "{\"j1\": \"x\"}", "{"] {
        let e = zima_embodiments::fk_report(&good, joints).expect_err(joints);
        assert!(matches!(e, EmbodimentsError::JointsJson { .. }), "{joints}: {e}");
    }
    let v = zima_embodiments::fk_report(&good, "{\"j1\": 0.5}").expect("fk");
    assert_eq!(v["links"]["l2"]["position"][2], 0.1);
    // j2 mimics j1 when not listed: 0.5 m along the rotated x.
    assert!((v["links"]["l2"]["position"][0].as_f64().expect("x") - 0.5 * 0.5f64.cos()).abs() < 1e-12);
    let m = dir.join("m.toml");
    std::fs::write(&m, "arms = 3\n").expect("write");
    let e = zima_embodiments::inspect_report(&good, Some(&m)).expect_err("bad mapping");
    assert!(matches!(e, EmbodimentsError::Mapping { .. }) && !e.to_string().contains('\n'), "{e}");
    std::fs::write(&m, "[[arms]]\nside = \"left\"\nbase_link = \"base\"\ntip_link = \"l2\"\n").expect("write");
    let v = zima_embodiments::inspect_report(&good, Some(&m)).expect("inspect");
    assert_eq!(v["mask"], serde_json::json!([0, 1, 2, 3, 4, 5, 6, 7, 8, 20]));
    let _ = std::fs::remove_dir_all(&dir);
}
