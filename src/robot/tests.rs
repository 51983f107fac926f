//! Robot model tests: hand-derived kinematics, Jacobians against finite differences, the real
//! LEAP and Inspire URDFs against an independent forward kinematics, malformed URDFs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::{DMat4, DVec3};

use super::*;
use crate::rng::Rng;

fn from_str(urdf: &str) -> crate::Result<RobotModel> {
    from_str_with(urdf, &LoadOptions::default())
}

fn from_str_with(urdf: &str, options: &LoadOptions) -> crate::Result<RobotModel> {
    RobotModel::from_urdf_str(urdf, Path::new("test.urdf"), Path::new("."), options)
}

/// Two revolute joints about z, links 1 m long, a tip 1 m past the second joint; a prismatic
/// joint and a two-deep mimic chain hang off the base.
const ARM: &str = r#"<robot name="arm">
  <link name="base"/> <link name="upper"/> <link name="fore"/> <link name="tip"/>
  <link name="slider"/> <link name="m1"/> <link name="m2"/>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/>
    <origin xyz="1 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="fore"/><child link="tip"/><origin xyz="1 0 0"/></joint>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="slider"/>
    <origin xyz="0 0 0.5" rpy="0 1.5707963267948966 0"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="follow1" type="revolute"><parent link="slider"/><child link="m1"/><origin xyz="0.2 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/><mimic joint="elbow" multiplier="2" offset="0.1"/></joint>
  <joint name="follow2" type="revolute"><parent link="m1"/><child link="m2"/><origin xyz="0.3 0 0"/>
    <axis xyz="1 0 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/><mimic joint="follow1" multiplier="-0.5" offset="0.2"/></joint>
</robot>"#;

#[test]
fn arm_forward_kinematics_matches_the_hand_derivation() {
    let arm = from_str(ARM).unwrap();
    assert_eq!((arm.dof(), arm.actuated_len(), arm.mimic_len()), (5, 3, 2));
    let tip = arm.link_index("tip").unwrap();
    for (t1, t2) in [(0.0, 0.0), (0.3, -1.1), (2.0, 1.0)] {
        let q = arm.configuration(&BTreeMap::from([("shoulder".into(), t1), ("elbow".into(), t2)])).unwrap();
        let p = arm.forward(&q)[tip].translation;
        let want = DVec3::new(t1.cos() + (t1 + t2).cos(), t1.sin() + (t1 + t2).sin(), 0.0);
        assert!((p - want).length() < 1e-12, "{p} vs {want}");
    }
    // Slider: origin rotated +90° about y, so its x axis points along world −z.
    let q = arm.configuration(&BTreeMap::from([("slide".into(), 0.25)])).unwrap();
    let slider = arm.forward(&q)[arm.link_index("slider").unwrap()].translation;
    assert!((slider - DVec3::new(0.0, 0.0, 0.25)).length() < 1e-12, "{slider}");
    // Mimic chain: follow2 = -0.5 (2 elbow + 0.1) + 0.2.
    let q = arm.configuration(&BTreeMap::from([("elbow".into(), 0.7)])).unwrap();
    let values = arm.joint_values(&q);
    let follow2 = arm.joint_index("follow2").unwrap();
    assert!((values[follow2] - (-0.5 * (2.0 * 0.7 + 0.1) + 0.2)).abs() < 1e-15);
}

fn assert_jacobian_matches_finite_differences(model: &RobotModel, rng: &mut Rng, trials: usize) {
    let limits = model.actuated_limits();
    for _ in 0..trials {
        let q: Vec<f64> = limits
            .iter()
            .map(|&(lo, hi)| {
                let (lo, hi) = (lo.max(-2.0), hi.min(2.0));
                lo + (hi - lo) * f64::from(rng.next_f32())
            })
            .collect();
        for link in 0..model.links.len() {
            let point = DVec3::new(
                f64::from(rng.uniform(-0.05, 0.05)),
                f64::from(rng.uniform(-0.05, 0.05)),
                f64::from(rng.uniform(-0.05, 0.05)),
            );
            let (p, columns) = model.point_jacobian(&q, link, point);
            let scale = columns.iter().map(|c| c.length()).fold(1e-3, f64::max);
            for (i, column) in columns.iter().enumerate() {
                let h = 1e-6;
                let (mut plus, mut minus) = (q.clone(), q.clone());
                plus[i] += h;
                minus[i] -= h;
                let fd = (model.forward(&plus)[link].transform_point3(point)
                    - model.forward(&minus)[link].transform_point3(point))
                    / (2.0 * h);
                let error = (fd - *column).length() / scale;
                assert!(
                    error <= 1e-4,
                    "{}: link {} joint {}: {column} vs {fd} (relative {error:e})",
                    model.name,
                    model.links[link].name,
                    model.actuated_names()[i]
                );
            }
            assert!(p.is_finite());
        }
    }
}

#[test]
fn jacobians_match_finite_differences_for_every_joint_kind_and_mimic() {
    let mut rng = Rng::new(3);
    let arm = from_str_with(ARM, &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
    assert_eq!(arm.actuated_len(), 9);
    assert_jacobian_matches_finite_differences(&arm, &mut rng, 10);
    for hand in real_hands() {
        assert_jacobian_matches_finite_differences(&hand, &mut rng, 3);
    }
}

#[test]
fn link_force_gradients_equal_the_jacobian_transpose() {
    let mut rng = Rng::new(8);
    let arm = from_str_with(ARM, &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
    for model in std::iter::once(arm).chain(real_hands()) {
        let limits = model.actuated_limits();
        let q: Vec<f64> = limits
            .iter()
            .map(|&(lo, hi)| lo.max(-2.0) + (hi.min(2.0) - lo.max(-2.0)) * f64::from(rng.next_f32()))
            .collect();
        let random = |rng: &mut Rng| DVec3::new(rng.normal(), rng.normal(), rng.normal());
        let points: Vec<(usize, DVec3)> = (0..60).map(|k| (k % model.links.len(), 0.03 * random(&mut rng))).collect();
        let gradients: Vec<DVec3> = points.iter().map(|_| random(&mut rng)).collect();
        let (positions, jacobian) = model.points_jacobian(&q, &points);
        let n = model.actuated_len();
        let expected: Vec<f64> = (0..n)
            .map(|i| {
                (0..points.len())
                    .map(|k| (0..3).map(|r| gradients[k][r] * jacobian[(3 * k + r) * n + i]).sum::<f64>())
                    .sum()
            })
            .collect();
        let (mut force, mut moment) = (vec![DVec3::ZERO; model.links.len()], vec![DVec3::ZERO; model.links.len()]);
        for ((&(link, _), p), g) in points.iter().zip(&positions).zip(&gradients) {
            force[link] += *g;
            moment[link] += p.cross(*g);
        }
        let got = model.gradient_from_link_forces(&model.forward(&q), &force, &moment);
        for (i, (a, b)) in got.iter().zip(&expected).enumerate() {
            assert!(
                (a - b).abs() <= 1e-9 * (1.0 + b.abs()),
                "{} {}: {a} vs {b}",
                model.name,
                model.actuated_names()[i]
            );
        }
    }
}

#[test]
fn configurations_are_keyed_by_name_and_checked() {
    let arm = from_str(ARM).unwrap();
    let err = arm.configuration(&BTreeMap::from([("wrist".into(), 0.0)])).unwrap_err();
    assert!(err.to_string().contains("no such joint"), "{err}");
    let err = arm.configuration(&BTreeMap::from([("follow1".into(), 0.0)])).unwrap_err();
    assert!(err.to_string().contains("is a mimic of \"elbow\""), "{err}");
    let err = arm.configuration(&BTreeMap::from([("elbow".into(), f64::NAN)])).unwrap_err();
    assert!(err.to_string().contains("not finite"), "{err}");
    let mut q = arm.configuration(&BTreeMap::from([("elbow".into(), 9.0)])).unwrap();
    arm.clamp(&mut q);
    assert_eq!(arm.named(&q)["elbow"], 3.0);
}

// ---- the real hands ---------------------------------------------------------------------------

fn shared_hands() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/hands");
    if dir.is_dir() {
        Some(dir)
    } else {
        use std::io::Write;
        let _ = writeln!(std::io::stderr(), "skipped: {} is absent", dir.display());
        None
    }
}

fn real_hands() -> Vec<RobotModel> {
    let Some(dir) = shared_hands() else { return Vec::new() };
    let mut options = LoadOptions::default();
    let _ = options.packages.insert("handright01091".into(), dir.join("inspire_hand"));
    vec![
        RobotModel::load(&dir.join("leap_hand/leap_hand_right.urdf"), &options).unwrap(),
        RobotModel::load(&dir.join("inspire_hand/inspire_hand_right.urdf"), &options).unwrap(),
    ]
}

#[test]
fn real_hands_load_with_their_meshes_and_degrees_of_freedom() {
    let hands = real_hands();
    if hands.is_empty() {
        return;
    }
    let (leap, inspire) = (&hands[0], &hands[1]);
    println!(
        "LEAP: dof {}, actuated {}; Inspire: dof {}, actuated {}, mimic {}",
        leap.dof(),
        leap.actuated_len(),
        inspire.dof(),
        inspire.actuated_len(),
        inspire.mimic_len()
    );
    assert_eq!((leap.dof(), leap.actuated_len(), leap.mimic_len()), (16, 16, 0));
    assert_eq!((inspire.dof(), inspire.actuated_len(), inspire.mimic_len()), (12, 6, 6));
    let meshes = |m: &RobotModel| {
        m.links
            .iter()
            .flat_map(|l| l.visuals.iter().chain(&l.collisions))
            .filter(|g| matches!(g.shape, Shape::Mesh { .. }))
            .count()
    };
    assert_eq!(meshes(leap), 17 + 4); // a visual mesh on each of 17 links, 4 fingertip collision meshes
    assert!(meshes(inspire) >= 13);
}

/// An independent forward kinematics straight from urdf-rs's data with 4×4 matrices, sharing no
/// code with the model: walks from the link up to the root by parent names.
fn independent_fk(urdf: &urdf_rs::Robot, values: &BTreeMap<String, f64>, link: &str) -> DVec3 {
    let value_of = |name: &str| -> f64 {
        let joint = urdf.joints.iter().find(|j| j.name == name).unwrap();
        match &joint.mimic {
            Some(m) => {
                let source = urdf.joints.iter().find(|j| j.name == m.joint).unwrap();
                let source_value = match &source.mimic {
                    Some(m2) => {
                        m2.multiplier.unwrap_or(1.0) * values.get(&m2.joint).copied().unwrap_or(0.0)
                            + m2.offset.unwrap_or(0.0)
                    }
                    None => values.get(&source.name).copied().unwrap_or(0.0),
                };
                m.multiplier.unwrap_or(1.0) * source_value + m.offset.unwrap_or(0.0)
            }
            None => values.get(name).copied().unwrap_or(0.0),
        }
    };
    let mut transform = DMat4::IDENTITY;
    let mut current = link.to_string();
    while let Some(joint) = urdf.joints.iter().find(|j| j.child.link == current) {
        let [x, y, z] = joint.origin.xyz.0;
        let [r, p, yw] = joint.origin.rpy.0;
        let rot = DMat4::from_rotation_z(yw) * DMat4::from_rotation_y(p) * DMat4::from_rotation_x(r);
        let origin = DMat4::from_translation(DVec3::new(x, y, z)) * rot;
        let axis = DVec3::from_array(joint.axis.xyz.0).normalize();
        let q = value_of(&joint.name);
        let motion = match joint.joint_type {
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => DMat4::from_axis_angle(axis, q),
            urdf_rs::JointType::Prismatic => DMat4::from_translation(axis * q),
            _ => DMat4::IDENTITY,
        };
        transform = origin * motion * transform;
        current = joint.parent.link.clone();
    }
    transform.transform_point3(DVec3::ZERO)
}

#[test]
fn real_hands_fingertips_match_an_independent_forward_kinematics() {
    let Some(dir) = shared_hands() else { return };
    let mut rng = Rng::new(11);
    for (hand, file, tips) in [
        (
            0,
            "leap_hand/leap_hand_right.urdf",
            &["index_tip_head", "middle_tip_head", "ring_tip_head", "thumb_tip_head"][..],
        ),
        (1, "inspire_hand/inspire_hand_right.urdf", &["R_FF_Tip", "R_MF_Tip", "R_TH_L4", "R_RF_L2", "R_LF_L2"][..]),
    ] {
        let model = &real_hands()[hand];
        let text = std::fs::read_to_string(dir.join(file)).unwrap();
        let urdf = read_urdf_str(&text, Path::new(file)).unwrap();
        for trial in 0..6 {
            let limits = model.actuated_limits();
            let q = trial_configuration(&limits, trial, &mut rng);
            let poses = model.forward(&q);
            let named = model.named(&q);
            for tip in tips {
                let ours = poses[model.link_index(tip).unwrap()].translation;
                let theirs = independent_fk(&urdf, &named, tip);
                assert!((ours - theirs).length() < 1e-9, "{} {tip} trial {trial}: {ours} vs {theirs}", model.name);
            }
        }
    }
}

/// The test arm (revolute, prismatic, fixed and a mimic chain), then LEAP and Inspire where
/// `../shared/assets` has them.
fn kinematics_models() -> Vec<RobotModel> {
    let mut models = vec![from_str(ARM).unwrap()];
    models.extend(real_hands());
    models
}

#[test]
fn forward_skips_only_products_by_exact_zeros_and_ones() {
    // `forward_into` computes only the parts of `parent · origin · motion` the motion changes;
    // the full products must give the same values exactly (`==` counts −0 and +0 as equal).
    let mut rng = Rng::new(5);
    for model in &kinematics_models() {
        assert!(model.joints.iter().any(|j| j.kind != JointKind::Fixed), "{}", model.name);
        let mut poses = vec![glam::DAffine3::ZERO; 2];
        for trial in 0..4 {
            let q = trial_configuration(&model.actuated_limits(), trial, &mut rng);
            model.forward_into(&q, &mut poses);
            let mut full = vec![glam::DAffine3::IDENTITY; model.links.len()];
            for joint in &model.joints {
                full[joint.child] = full[joint.parent]
                    * joint.origin
                    * super::kinematics::joint_motion(joint.kind, joint.axis, joint.value(&q));
            }
            assert_eq!(poses.len(), full.len());
            for (link, (ours, reference)) in poses.iter().zip(&full).enumerate() {
                assert!(ours == reference, "{} link {link} trial {trial}: {ours:?} vs {reference:?}", model.name);
            }
        }
    }
}

#[test]
fn forward_cache_recomputes_exactly_the_links_that_moved() {
    let mut rng = Rng::new(8);
    for model in &kinematics_models() {
        let limits = model.actuated_limits();
        let mut q = trial_configuration(&limits, 2, &mut rng);
        let mut cache = super::kinematics::ForwardCache::default();
        cache.update(model, &q);
        assert!((0..model.links.len()).all(|l| cache.changed(l)), "{}: the first update sets every link", model.name);
        for step in 0..12 {
            // One joint moves per step (a mimic source moves its followers too); step 5 moves
            // none.
            let moved = step % q.len();
            if step != 5 {
                q[moved] = limits[moved].0 + (limits[moved].1 - limits[moved].0) * f64::from(rng.next_f32());
            }
            cache.update(model, &q);
            let reference = model.forward(&q);
            assert!(cache.poses() == reference.as_slice(), "{} step {step}", model.name);
            // A link is marked exactly when some joint on its path from the root changed value.
            for (j, joint) in model.joints.iter().enumerate() {
                let mut moves = false;
                let mut link = joint.child;
                while let Some(k) = model.links[link].parent_joint {
                    let depends = match model.joints[k].source {
                        JointSource::Actuated(i) | JointSource::Mimic { actuated: i, .. } => i == moved && step != 5,
                        JointSource::Fixed => false,
                    };
                    moves |= depends;
                    link = model.joints[k].parent;
                }
                assert_eq!(cache.changed(joint.child), moves, "{} step {step} joint {j}", model.name);
            }
        }
    }
}

/// Trial 0: every joint at its lower limit; 1: upper; 2: mid-range; later: uniform in the limits.
fn trial_configuration(limits: &[(f64, f64)], trial: usize, rng: &mut Rng) -> Vec<f64> {
    limits
        .iter()
        .map(|&(lo, hi)| match trial {
            0 => lo,
            1 => hi,
            2 => 0.5 * (lo + hi),
            _ => lo + (hi - lo) * f64::from(rng.next_f32()),
        })
        .collect()
}

// ---- malformed URDFs --------------------------------------------------------------------------

fn error_of(urdf: &str) -> String {
    from_str(urdf).unwrap_err().to_string()
}

#[test]
fn malformed_urdfs_give_errors_naming_the_element() {
    let joint = |name: &str, parent: &str, child: &str, extra: &str| {
        format!(
            r#"<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/>{extra}</joint>"#
        )
    };
    let robot =
        |body: String| format!(r#"<robot name="bad"><link name="a"/><link name="b"/><link name="c"/>{body}</robot>"#);

    let e = error_of(&robot(joint("j1", "nope", "b", "") + &joint("j2", "b", "c", "")));
    assert!(e.contains("joint \"j1\": parent link \"nope\" is not defined"), "{e}");
    let e = error_of(&robot(joint("j1", "a", "ghost", "") + &joint("j2", "a", "c", "")));
    assert!(e.contains("joint \"j1\": child link \"ghost\" is not defined"), "{e}");
    let e = error_of(&robot(joint("j1", "a", "b", "")));
    assert!(e.contains("more than one root link") && e.contains("a, c"), "{e}");
    let e = error_of(&robot(joint("j1", "a", "b", "") + &joint("j2", "b", "c", "") + &joint("j3", "c", "b", "")));
    assert!(e.contains("link \"b\" is the child of two joints"), "{e}");
    let e = error_of(&format!(
        r#"<robot name="loop"><link name="a"/><link name="b"/>{}{}</robot>"#,
        joint("j1", "a", "b", ""),
        joint("j2", "b", "a", "")
    ));
    assert!(e.contains("no root link") || e.contains("cycle"), "{e}");
    let e = error_of(&robot(joint("j1", "a", "b", r#"<mimic joint="phantom"/>"#) + &joint("j2", "b", "c", "")));
    assert!(e.contains("joint \"j1\": mimics joint \"phantom\", which is not defined"), "{e}");
    let e = error_of(&robot(joint("j1", "a", "b", r#"<origin xyz="0 nan 0"/>"#) + &joint("j2", "b", "c", "")));
    assert!(e.contains("joint \"j1\": <origin> has a non-finite value"), "{e}");
    let e = error_of(
        r#"<robot name="m"><link name="a"><visual><geometry><mesh filename="missing/part.obj"/></geometry></visual></link></robot>"#,
    );
    assert!(e.contains("link \"a\" visual 0: mesh file") && e.contains("does not exist"), "{e}");
    let e = error_of(
        r#"<robot name="p"><link name="a"><collision><geometry><mesh filename="package://pkg/part.stl"/></geometry></collision></link></robot>"#,
    );
    assert!(
        e.contains("link \"a\" collision 0: mesh \"package://pkg/part.stl\" not found (give --package pkg=DIR"),
        "{e}"
    );
    let e = error_of("<robot name=\"x\"><link name=\"a\"></robot>");
    assert!(e.starts_with("test.urdf: not a valid URDF"), "{e}");

    // A mesh without triangles.
    let dir = std::env::temp_dir().join(format!("vm-engine-urdf-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("empty.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\n").unwrap();
    let urdf = r#"<robot name="e"><link name="a"><visual><geometry><mesh filename="empty.obj"/></geometry></visual></link></robot>"#;
    let e =
        RobotModel::from_urdf_str(urdf, Path::new("e.urdf"), &dir, &LoadOptions::default()).unwrap_err().to_string();
    assert!(
        e.contains("link \"a\" visual 0") && e.contains("empty.obj") && e.contains("no triangle of positive area"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

// ---- bundled hands ----------------------------------------------------------------------------

#[test]
fn bundled_hands_load_with_their_keypoint_maps() {
    let leap = Hand::bundled("leap", &LoadOptions::default()).unwrap();
    assert_eq!((leap.model.dof(), leap.model.actuated_len()), (16, 16));
    let inspire = Hand::bundled("inspire", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
    assert_eq!((inspire.model.dof(), inspire.model.actuated_len(), inspire.model.mimic_len()), (18, 12, 6));
    // Every finger's tip is mapped; LEAP has no little finger.
    for (hand, tips) in [(&leap, &[4usize, 8, 12, 16][..]), (&inspire, &[4, 8, 12, 16, 20][..])] {
        for &tip in tips {
            assert!(hand.keypoints.iter().any(|k| k.index == tip), "{}: tip {tip} unmapped", hand.model.name);
        }
        assert!(hand.keypoints.iter().any(|k| k.index == 0), "wrist unmapped");
        assert!(!hand.closing.is_empty());
        let q = vec![0.0; hand.model.actuated_len()];
        assert!(hand.keypoint_positions(&q)[8].is_some());
    }
    assert!(leap.keypoint_positions(&[0.0; 16])[20].is_none());
    let err = Hand::bundled("shadow", &LoadOptions::default()).unwrap_err();
    assert!(err.to_string().contains("one of leap, inspire"), "{err}");
}

#[test]
fn bundled_hand_descriptions_reject_bad_maps() {
    let model = Hand::bundled("leap", &LoadOptions::default()).unwrap().model;
    let check = |text: &str| Hand::from_description_for_tests(model.clone(), text).unwrap_err().to_string();
    assert!(
        check("urdf = \"x\"\nkeypoints = [{ index = 3, name = \"a\", link = \"nope\" }]")
            .contains("has no link \"nope\"")
    );
    assert!(check("urdf = \"x\"\nkeypoints = [{ index = 30, name = \"a\", link = \"base\" }]").contains("index 30"));
    assert!(check("urdf = \"x\"\nkeypoints = []\n[closing]\nnope = 1.0").contains("no joint \"nope\""));
    assert!(check("urdf = \"x\"\nkeypoints = []\nextra = 1").contains("unknown field"));
}

/// The geometric fingertip of a real hand's distal link: the vertex of its visual meshes, and of
/// its geometry-carrying fixed children, farthest from the distal joint, in the distal link frame.
fn real_fingertip(model: &RobotModel, distal: &str) -> DVec3 {
    let link = model.link_index(distal).unwrap();
    let mut candidates = Vec::new();
    let mut add = |l: usize, link_T_l: glam::DAffine3| {
        for g in &model.links[l].visuals {
            for v in g.shape.to_mesh().vertices {
                candidates.push(link_T_l.transform_point3(g.origin.transform_point3(v.as_dvec3())));
            }
        }
    };
    add(link, glam::DAffine3::IDENTITY);
    for joint in model.joints.iter().filter(|j| j.parent == link && j.kind == JointKind::Fixed) {
        add(joint.child, joint.origin);
    }
    candidates.into_iter().max_by(|a, b| a.length_squared().total_cmp(&b.length_squared())).unwrap()
}

#[test]
fn bundled_fingertip_workspace_matches_the_real_hands_within_a_centimetre() {
    let hands = real_hands();
    if hands.is_empty() {
        return;
    }
    let mut rng = Rng::new(5);
    for (real, bundled, fingers) in [
        (
            &hands[0],
            "leap",
            &[
                ("fingertip", "index_tip"),
                ("fingertip_2", "middle_tip"),
                ("fingertip_3", "ring_tip"),
                ("thumb_fingertip", "thumb_tip"),
            ][..],
        ),
        (
            &hands[1],
            "inspire",
            &[
                ("R_FF_L2", "index_tip"),
                ("R_MF_L2", "middle_tip"),
                ("R_RF_L2", "ring_tip"),
                ("R_LF_L2", "little_tip"),
                ("R_TH_L4", "thumb_tip"),
            ][..],
        ),
    ] {
        let ours = Hand::bundled(bundled, &LoadOptions::default()).unwrap().model;
        assert_eq!(ours.actuated_names(), real.actuated_names());
        let limits = real.actuated_limits();
        let mut worst = 0.0f64;
        for trial in 0..8 {
            let q = trial_configuration(&limits, trial, &mut rng);
            let (real_poses, our_poses) = (real.forward(&q), ours.forward(&q));
            for (distal, tip) in fingers {
                let want = real_poses[real.link_index(distal).unwrap()].transform_point3(real_fingertip(real, distal));
                let got = our_poses[ours.link_index(tip).unwrap()].translation;
                worst = worst.max((want - got).length());
            }
        }
        println!("{bundled}: worst fingertip distance to the real hand {:.2} mm", worst * 1e3);
        assert!(worst < 0.01, "{bundled}: fingertips {worst} m from the real hand's");
    }
}

/// `M · pose · M` with `M = diag(1, −1, 1)`, written out independently of the model's own.
fn reflected(pose: &glam::DAffine3) -> glam::DAffine3 {
    let m = glam::DMat4::from_diagonal(glam::DVec4::new(1.0, -1.0, 1.0, 1.0));
    glam::DAffine3::from_mat4(m * DMat4::from(*pose) * m)
}

#[test]
fn mirrored_hands_are_the_mirror_image_link_by_link() {
    let mut rng = Rng::new(31);
    for name in Hand::bundled_names() {
        let right = Hand::bundled(name, &LoadOptions::default()).unwrap();
        let left = Hand::bundled(&format!("{name}_left"), &LoadOptions::default()).unwrap();
        assert_eq!(left.model.name, right.model.name.replace("right", "left"));
        assert_eq!((right.is_left(), left.is_left()), (Some(false), Some(true)));
        assert_eq!(left.model.actuated_names(), right.model.actuated_names());
        assert_eq!(left.closing, right.closing);
        assert!(!right.for_side(false).1 && right.for_side(true).1 && !left.for_side(true).1);
        let limits = right.model.actuated_limits();
        for trial in 0..25 {
            let q = trial_configuration(&limits, trial, &mut rng);
            for (link, (r, l)) in right.model.forward(&q).iter().zip(left.model.forward(&q)).enumerate() {
                let expected = reflected(r);
                let error =
                    (DMat4::from(expected) - DMat4::from(l)).to_cols_array().iter().fold(0.0f64, |m, v| m.max(v.abs()));
                assert!(error < 1e-12, "{name} link {link} trial {trial}: {error}");
                assert!((l.matrix3.determinant() - 1.0).abs() < 1e-12, "a mirrored link frame must stay a rotation");
            }
            for (r, l) in right.keypoint_positions(&q).iter().zip(left.keypoint_positions(&q)) {
                if let (Some(r), Some(l)) = (r, l) {
                    assert!((DVec3::new(r.x, -r.y, r.z) - l).length() < 1e-12);
                }
            }
        }
        // The mirror image of the mirror image is the hand itself.
        let back = left.mirrored();
        assert_eq!(back.model.name, right.model.name);
        let q = trial_configuration(&limits, 3, &mut rng);
        for (r, b) in right.model.forward(&q).iter().zip(back.model.forward(&q)) {
            assert!((DMat4::from(*r) - DMat4::from(b)).to_cols_array().iter().all(|v| v.abs() < 1e-12));
        }
        assert_jacobian_matches_finite_differences(&left.model, &mut rng, 10);
        // Surface points lie on the reflected geometry, normals reflected with it.
        let surface = SurfaceOptions::default();
        let (points_r, points_l) =
            (right.model.surface_points(&surface).unwrap(), left.model.surface_points(&surface).unwrap());
        assert_eq!(points_r.len(), points_l.len());
        for link in 0..right.model.links.len() as u32 {
            // (Farthest-point selection spreads the points differently over small links, so
            // per-link counts differ; the geometry they lie on must not.)
            // Every mirrored point, reflected back, lies within the extent of the link's own
            // geometry (visual, else collision, as the sampler takes it).
            let geometry = &right.model.links[link as usize];
            let chosen = if geometry.visuals.is_empty() { &geometry.collisions } else { &geometry.visuals };
            if chosen.is_empty() {
                continue;
            }
            let mut mesh = crate::geom::TriMesh::default();
            for g in chosen {
                mesh.append(&g.shape.to_mesh().transformed(glam::Vec3::ONE, &g.origin));
            }
            let (lo, hi) = mesh.bounds();
            let (lo, hi) = (lo.as_dvec3() - 1e-4, hi.as_dvec3() + 1e-4);
            for p in points_l.iter().filter(|p| p.link == link) {
                let back = glam::Vec3::from_array(p.position).as_dvec3() * DVec3::new(1.0, -1.0, 1.0);
                assert!(back.cmpge(lo).all() && back.cmple(hi).all(), "{name} link {link}: {back} outside");
            }
        }
    }
}

#[test]
fn mirrored_meshes_keep_their_faces_outward_and_their_inertia_reflected() {
    let mut arm = from_str(ARM).unwrap();
    let offset = glam::DAffine3::from_translation(DVec3::new(0.3, 0.2, -0.1));
    let cuboid = crate::geom::TriMesh::cuboid(glam::Vec3::new(0.1, 0.2, 0.3)).transformed(glam::Vec3::ONE, &offset);
    arm.links[1].visuals.push(Geometry {
        origin: glam::DAffine3::from_rotation_z(0.4),
        shape: Shape::Mesh {
            path: "cuboid.obj".into(),
            scale: DVec3::new(1.0, 2.0, 1.0),
            mesh: std::sync::Arc::new(cuboid),
        },
    });
    arm.links[1].inertia = [1.0, 0.1, 0.2, 2.0, 0.3, 3.0];
    let mirrored = arm.mirrored();
    assert_eq!(mirrored.name, "arm_mirrored");
    let signed_volume = |mesh: &crate::geom::TriMesh| {
        (0..mesh.triangles.len())
            .map(|t| {
                let [a, b, c] = mesh.corners(t);
                a.dot(b.cross(c)) as f64 / 6.0
            })
            .sum::<f64>()
    };
    let (before, after) = (arm.links[1].visuals[0].shape.to_mesh(), mirrored.links[1].visuals[0].shape.to_mesh());
    assert!((signed_volume(&before) - 0.012).abs() < 1e-6, "{}", signed_volume(&before));
    assert!((signed_volume(&after) - signed_volume(&before)).abs() < 1e-9, "faces turned inward");
    for (v, w) in before.vertices.iter().zip(&after.vertices) {
        assert_eq!((v.x, -v.y, v.z), (w.x, w.y, w.z));
    }
    assert_eq!(mirrored.links[1].inertia, [1.0, -0.1, 0.2, 2.0, -0.3, 3.0]);
}
