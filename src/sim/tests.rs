//! Analytic checks of the simulator: free flight, a resting pinch, the friction threshold; and
//! bad input.

use std::collections::BTreeMap;
use std::path::Path;

use glam::{DAffine3, DVec3, Vec3};

use super::step::{due_points, due_points_body};
use super::*;
use crate::robot::LoadOptions;

/// Two box pads 6 × 6 cm on prismatic joints along x, closing towards the origin; their inner
/// faces are 3 cm out at zero. `effort` (N) bounds the pinch force.
fn pads(effort: f64) -> RobotModel {
    let pad = |name: &str, x: f64, axis: f64| {
        format!(
            r#"<link name="{name}_pad"><collision><geometry><box size="0.02 0.06 0.06"/></geometry></collision></link>
            <joint name="{name}" type="prismatic"><parent link="palm"/><child link="{name}_pad"/><origin xyz="{x} 0 0"/>
            <axis xyz="{axis} 0 0"/><limit lower="-0.02" upper="0.03" effort="{effort}" velocity="1"/></joint>"#
        )
    };
    let urdf = format!(
        r#"<robot name="pads"><link name="palm"/>{}{}</robot>"#,
        pad("left", -0.04, 1.0),
        pad("right", 0.04, -1.0)
    );
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    RobotModel::from_urdf_str(&urdf, Path::new("pads.urdf"), Path::new("."), &options).unwrap()
}

fn closing() -> BTreeMap<String, f64> {
    BTreeMap::from([("left".to_string(), 0.03), ("right".to_string(), 0.03)])
}

/// A 4 cm cube of 100 g between the pads, both touching.
fn pinch(model: &RobotModel) -> (SimObject, Trial) {
    let cube = SimObject::from_mesh(&TriMesh::cuboid(Vec3::splat(0.04)), Some(0.1), "cube").unwrap();
    let q = model.configuration(&BTreeMap::from([("left".to_string(), 0.01), ("right".to_string(), 0.01)])).unwrap();
    (cube, Trial { q, world_T_object: DAffine3::IDENTITY })
}

/// A protocol with one push along `direction` of `force_per_mass` after a short squeeze.
fn one_push(direction: [f64; 3], force_per_mass: f64, friction: f64, steps: usize) -> Protocol {
    Protocol {
        name: "test".into(),
        friction,
        stiffness: 1e5,
        damping: 200.0,
        squeeze: Squeeze { steps: 30, start_open_fraction: 0.0, target_close_fraction: 0.15, target_close_offset: 0.0 },
        pushes: vec![Push { direction, steps }],
        force_per_mass,
        criterion: Criterion::Final,
        ..Protocol::videomanip()
    }
}

/// One second (60 steps) of `force_per_mass` along +x with no squeeze first: a free object's
/// flight.
fn free_push(force_per_mass: f64) -> Protocol {
    let push = one_push([1.0, 0.0, 0.0], force_per_mass, 1.0, 60);
    Protocol { squeeze: Squeeze { steps: 0, ..push.squeeze.clone() }, ..push }
}

#[test]
fn a_free_object_under_constant_force_moves_f_over_m_t_squared_over_two() {
    let model = pads(5.0);
    let hand = SimHand::new(&model, &closing(), 400).unwrap();
    let (cube, mut trial) = pinch(&model);
    // The cube a metre away from the pads: nothing touches it.
    trial.world_T_object = DAffine3::from_translation(DVec3::new(0.0, 0.0, 1.0));
    let protocol = free_push(2.0);
    let result = simulate(&hand, &cube, &trial, &protocol, true).unwrap();
    // One second at a = 2 m/s²: 1 m.
    let expected = 0.5 * 2.0 * 1.0f64.powi(2);
    assert!((result.displacement - expected).abs() / expected < 0.02, "{} vs {expected}", result.displacement);
    assert_eq!(result.contacts_after_squeeze, 0);
    assert_eq!(result.curve.as_ref().map(Vec::len), Some(60));
}

#[test]
fn a_pinched_object_rests_and_holds_below_the_friction_threshold_only() {
    let effort = 5.0;
    let model = pads(effort);
    let hand = SimHand::new(&model, &closing(), 600).unwrap();
    let (cube, trial) = pinch(&model);
    let mu = 0.5;
    // At rest, no push: no drift.
    let rest = simulate(&hand, &cube, &trial, &one_push([0.0, 1.0, 0.0], 0.0, mu, 120), false).unwrap();
    assert!(rest.displacement < 1e-3, "{rest:?}");
    assert!(rest.contacts_after_squeeze > 10 && rest.max_penetration < 5e-4, "{rest:?}");
    // Held against gravity (μ·2N = 5 N against m·g = 0.98 N): still no drift.
    let hanging = Protocol { gravity: [0.0, 0.0, -9.81], ..one_push([0.0, 1.0, 0.0], 0.0, mu, 300) };
    let rest = simulate(&hand, &cube, &trial, &hanging, false).unwrap();
    assert!(rest.displacement < 1e-3, "{rest:?}");
    // Both pads press with the drive's effort: friction holds up to 2 μ N.
    let threshold = 2.0 * mu * effort / 0.1;
    for (factor, holds) in [(0.9, true), (0.97, true), (1.03, false), (1.1, false)] {
        for direction in [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0]] {
            let result =
                simulate(&hand, &cube, &trial, &one_push(direction, factor * threshold, mu, 60), false).unwrap();
            eprintln!("push {factor} x threshold along {direction:?}: moved {:.4} m", result.displacement);
            assert_eq!(result.displacement < 0.005, holds, "{factor} x threshold along {direction:?}: {result:?}");
        }
    }
}

#[test]
fn due_points_match_a_sequential_scan() {
    // The dispatched scan (AVX2 lanes where the processor has them) against the portable body and
    // a plain loop, on every length around the lane width, with ties at the motion.
    let mut rng = crate::rng::Rng::new(3);
    for len in 0..23 {
        for motion in [0.0, 0.004, 1.0] {
            let free: Vec<f64> = (0..len)
                .map(|k| match k % 5 {
                    0 => motion,
                    1 => 0.0,
                    _ => 0.008 * f64::from(rng.next_f32()),
                })
                .collect();
            let expected_due: Vec<u32> = (0..len as u32).filter(|&k| free[k as usize] <= motion).collect();
            let expected_slack = free.iter().copied().filter(|&f| f > motion).fold(f64::INFINITY, f64::min);
            let (mut due, mut due_portable) = (vec![u32::MAX; len], vec![u32::MAX; len]);
            let (count, slack) = due_points(&free, motion, &mut due);
            let (count_portable, slack_portable) = due_points_body(&free, motion, &mut due_portable);
            assert_eq!(&due[..count], expected_due.as_slice(), "length {len}, motion {motion}");
            assert_eq!(&due_portable[..count_portable], expected_due.as_slice(), "length {len}, motion {motion}");
            assert_eq!((slack, slack_portable), (expected_slack, expected_slack), "length {len}, motion {motion}");
        }
    }
}

#[test]
fn reach_per_rate_bounds_every_link_centre_motion() {
    // The free-flight skip rests on this bound: between any two configurations no link centre
    // moves farther than the joints' changes weighted by their reach. LEAP (revolute fingers, a
    // floating wrist of prismatic and revolute joints) and the prismatic pads.
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let leap = crate::robot::Hand::bundled("leap", &options).unwrap();
    let pads_model = pads(10.0);
    let hands =
        [SimHand::new(&leap.model, &leap.closing, 512).unwrap(), SimHand::new(&pads_model, &closing(), 64).unwrap()];
    let mut rng = crate::rng::Rng::new(21);
    for hand in &hands {
        let model = hand.model;
        assert!(hand.reach_per_rate.iter().all(|r| r.is_finite() && *r >= 0.0), "{}", model.name);
        let limits: Vec<(f64, f64)> =
            model.actuated_limits().iter().map(|&(lo, hi)| (lo.max(-1.0), hi.min(1.0))).collect();
        let sample = |rng: &mut crate::rng::Rng| -> Vec<f64> {
            limits.iter().map(|&(lo, hi)| lo + (hi - lo) * f64::from(rng.next_f32())).collect()
        };
        let mut tightest = 0.0f64;
        for _ in 0..200 {
            let (a, mut b) = (sample(&mut rng), sample(&mut rng));
            // Half the pairs differ in one joint only, where the bound is tightest.
            if rng.next_f32() < 0.5 {
                let keep = (rng.next_f32() * a.len() as f32) as usize % a.len();
                b = a.iter().enumerate().map(|(i, &v)| if i == keep { b[i] } else { v }).collect();
            }
            let bound: f64 = a.iter().zip(&b).zip(&hand.reach_per_rate).map(|((a, b), r)| (a - b).abs() * r).sum();
            let (poses_a, poses_b) = (model.forward(&a), model.forward(&b));
            for link in &hand.links {
                let moved = poses_a[link.link]
                    .transform_point3(link.centre)
                    .distance(poses_b[link.link].transform_point3(link.centre));
                assert!(
                    moved <= bound * (1.0 + 1e-9) + 1e-12,
                    "{} link {}: moved {moved} > bound {bound}",
                    model.name,
                    link.link
                );
                if bound > 0.0 {
                    tightest = tightest.max(moved / bound);
                }
            }
        }
        // Not vacuous: some pair comes within a factor of four of the bound.
        assert!(tightest > 0.25, "{}: the bound is never approached ({tightest})", model.name);
    }
}

#[test]
fn bad_trials_and_objects_give_clear_errors() {
    let model = pads(5.0);
    let hand = SimHand::new(&model, &closing(), 200).unwrap();
    let (cube, trial) = pinch(&model);
    let mut bad = trial.clone();
    bad.q[7] = f64::NAN;
    let err = simulate(&hand, &cube, &bad, &Protocol::videomanip(), false).unwrap_err().to_string();
    assert!(err.contains("not finite") && err.contains("right"), "{err}");
    let short = Trial { q: trial.q[..3].to_vec(), ..trial.clone() };
    assert!(simulate(&hand, &cube, &short, &Protocol::videomanip(), false).is_err());
    let mut open = TriMesh::cuboid(Vec3::splat(0.04));
    open.triangles.pop();
    let err = SimObject::from_mesh(&open, Some(0.1), "open box").unwrap_err().to_string();
    assert!(err.contains("open box") && err.contains("watertight"), "{err}");
    let err =
        SimObject::from_mesh(&TriMesh::cuboid(Vec3::splat(0.04)), Some(0.0), "weightless").unwrap_err().to_string();
    assert!(err.contains("weightless"), "{err}");
    let err = SimHand::new(&model, &BTreeMap::from([("thumb".to_string(), 1.0)]), 100).unwrap_err().to_string();
    assert!(err.contains("thumb"), "{err}");
    let mut protocol = Protocol::dro();
    protocol.pushes.clear();
    assert!(simulate(&hand, &cube, &trial, &protocol, false).unwrap_err().to_string().contains("no pushes"));
    assert!(Protocol::find("isaac").unwrap_err().to_string().contains("videomanip"));
}

fn shared_ycb(name: &str) -> Option<String> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/objects/ycb").join(name);
    if dir.is_dir() {
        Some(dir.display().to_string())
    } else {
        eprintln!("skipped: {} is absent", dir.display());
        None
    }
}

/// A generated LEAP test set on a YCB object (its convex parts) and a bundled one, through the
/// grasp file and the evaluation: good grasps hold far more often than bad ones, results repeat
/// exactly, and the errors name the file and the problem. Under GenDexGrasp's protocol: its
/// object damping stops what the squeeze's first touches give the object, where under
/// videomanip's (no gravity, no damping) most objects, good grasps or not, drift out of the hand
/// in rapier as in ours.
#[test]
fn generated_leap_grasps_on_ycb_and_bundled_objects() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let leap = crate::robot::Hand::bundled("leap", &options).unwrap();
    let hand = SimHand::new(&leap.model, &leap.closing, CONTACT_POINTS).unwrap();
    let mut specs = vec!["soup_can".to_string(), "mug".to_string()];
    specs.extend(shared_ycb("YcbMustardBottle"));
    let objects: BTreeMap<String, SimObject> =
        specs.iter().map(|s| (eval::object_key(s), objects::load_object(s).unwrap())).collect();
    if let Some(ycb) = objects.get("YcbMustardBottle") {
        // model.urdf's mass, not the protocol's density.
        assert!((ycb.mass_under(&Protocol::videomanip()) - 0.603).abs() < 1e-9);
    }
    let named: Vec<(String, &SimObject)> = objects.iter().map(|(k, o)| (k.clone(), o)).collect();
    let closed = leap.model.configuration(&leap.closing).unwrap();
    let set = generate::grasp_set(&hand, "leap", &closed, &named, 8, 3).unwrap();
    let dir = std::env::temp_dir().join(format!("vm-engine-sim-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("grasps.json");
    set.write(&path).unwrap();
    let loaded = grasps::GraspSet::read(&path).unwrap();
    assert_eq!(loaded, set);
    // `good` means good under videomanip: it holds there (the generator's squeeze check), and
    // `bad` does not.
    let protocol = Protocol::videomanip();
    let (outcomes, rates) =
        eval::evaluate(&crate::Backend::Cpu, &hand, &objects, &loaded, &path, &protocol, false).unwrap();
    eprintln!("{}", eval::table(&rates));
    let rate = |label: &str| {
        let picked: Vec<_> = outcomes.iter().filter(|o| o.label.as_deref() == Some(label)).collect();
        assert!(!picked.is_empty(), "no {label} grasp");
        picked.iter().filter(|o| o.result.success).count() as f64 / picked.len() as f64
    };
    assert!(rate("good") >= 0.8 && rate("bad") < 0.2, "good {} bad {}", rate("good"), rate("bad"));
    let (again, _) = eval::evaluate(&crate::Backend::Cpu, &hand, &objects, &loaded, &path, &protocol, false).unwrap();
    assert!(outcomes.iter().zip(&again).all(|(a, b)| a.result == b.result), "not deterministic");

    // A joint the hand lacks, an object not given, a NaN: errors naming the file.
    let evaluate_saved = |bad: &grasps::GraspSet| {
        bad.write(&path).unwrap();
        let loaded = grasps::GraspSet::read(&path).unwrap();
        eval::evaluate(&crate::Backend::Cpu, &hand, &objects, &loaded, &path, &protocol, false).unwrap_err().to_string()
    };
    let mut bad = set.clone();
    let _ = bad.grasps[0].joints.insert("thumb_roll".into(), 0.1);
    let err = evaluate_saved(&bad);
    assert!(err.contains("grasps.json") && err.contains("thumb_roll"), "{err}");
    let mut bad = set.clone();
    bad.grasps[1].object = "teapot".into();
    let err = evaluate_saved(&bad);
    assert!(err.contains("teapot") && err.contains("grasp 1"), "{err}");
    let text = std::fs::read_to_string(&path).unwrap().replacen("\"wrist_tx\": ", "\"wrist_tx\": NaN, \"x\": ", 1);
    std::fs::write(&path, text).unwrap();
    assert!(grasps::GraspSet::read(&path).unwrap_err().to_string().contains("grasps.json"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Ours against rapier on generated LEAP grasps: verdict agreement per label and success rates
/// per object. `VM_RAPIER_GRASPS` grasps per object (default 12).
fn cross_check(per_object: usize, specs: &[String]) -> Vec<(String, String, bool, bool, f64, f64, f64, f64)> {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let leap = crate::robot::Hand::bundled("leap", &options).unwrap();
    let hand = SimHand::new(&leap.model, &leap.closing, rapier_check::sim_points_from_env()).unwrap();
    // `VM_RAPIER_PROTOCOL` picks another protocol with a fixed wrist (gendexgrasp).
    let protocol =
        Protocol::find(&std::env::var("VM_RAPIER_PROTOCOL").unwrap_or_else(|_| "videomanip".into())).unwrap();
    let closed = leap.model.configuration(&leap.closing).unwrap();
    let mut rows = Vec::new();
    for spec in specs {
        let object = objects::load_object(spec).unwrap();
        let mesh = objects::load_mesh(spec).unwrap();
        let key = eval::object_key(spec);
        let set = generate::grasp_set(&hand, "leap", &closed, &[(key.clone(), &object)], per_object, 11).unwrap();
        let trials = set.trials(&leap.model, Path::new("set")).unwrap();
        let ours = simulate_batch(&crate::Backend::Cpu, &hand, &object, &trials, &protocol, true).unwrap();
        use rayon::prelude::*;
        let mass = object.mass_under(&protocol);
        let theirs: Vec<(bool, f64, f64)> =
            trials.par_iter().map(|t| rapier_check::simulate_rapier(&hand, &mesh, mass, t, &protocol)).collect();
        for (((record, ours), theirs), trial) in set.grasps.iter().zip(ours).zip(theirs).zip(&trials) {
            let ours = ours.unwrap();
            let curve = ours.curve.as_ref().unwrap();
            let placed = trial.world_T_object.transform_point3(object.centre);
            let squeezed = Vec3::from_array(curve[protocol.squeeze.steps - 1]).as_dvec3();
            rows.push((
                key.clone(),
                record.label.clone().unwrap_or_default(),
                ours.success,
                theirs.0,
                ours.displacement,
                theirs.1,
                squeezed.distance(placed),
                theirs.2,
            ));
        }
    }
    rows
}

#[test]
#[ignore]
fn rapier_cross_check_report() {
    let per_object: usize = std::env::var("VM_RAPIER_GRASPS").ok().and_then(|v| v.parse().ok()).unwrap_or(12);
    let mut specs = vec!["soup_can".to_string(), "tennis_ball".to_string()];
    for name in ["YcbMustardBottle", "YcbTomatoSoupCan", "YcbMasterChefCan", "YcbBanana"] {
        specs.extend(shared_ycb(name));
    }
    // `VM_RAPIER_ONLY` keeps the objects whose name contains it.
    if let Ok(only) = std::env::var("VM_RAPIER_ONLY") {
        specs.retain(|s| s.contains(&only));
    }
    let rows = cross_check(per_object, &specs);
    for r in &rows {
        eprintln!(
            "{} {} ours {} rapier {} ({:.4} / {:.4}; squeeze moved {:.4} / {:.4})",
            r.0, r.1, r.2, r.3, r.4, r.5, r.6, r.7
        );
    }
    for label in ["good", "marginal", "bad"] {
        let picked: Vec<_> = rows.iter().filter(|r| r.1 == label).collect();
        let agree = picked.iter().filter(|r| r.2 == r.3).count();
        eprintln!("{label}: agree {agree}/{}", picked.len());
    }
    // Where the disagreements start: the squeeze (the object already 3 cm off) or the pushes.
    let split = |ours: bool| {
        let picked: Vec<_> = rows.iter().filter(|r| r.2 == ours && r.3 != ours).collect();
        let in_squeeze = picked.iter().filter(|r| if ours { r.7 > 0.03 } else { r.6 > 0.03 }).count();
        (picked.len(), in_squeeze)
    };
    let (n, squeeze) = split(true);
    eprintln!("ours holds, rapier drops: {n} ({squeeze} lost by rapier in the squeeze)");
    let (n, squeeze) = split(false);
    eprintln!("rapier holds, ours drops: {n} ({squeeze} lost by ours in the squeeze)");
    for spec in &specs {
        let key = eval::object_key(spec);
        let picked: Vec<_> = rows.iter().filter(|r| r.0 == key).collect();
        let ours = picked.iter().filter(|r| r.2).count() as f64 / picked.len() as f64;
        let theirs = picked.iter().filter(|r| r.3).count() as f64 / picked.len() as f64;
        eprintln!("{key}: ours {:.1} % rapier {:.1} %", 100.0 * ours, 100.0 * theirs);
    }
}

/// Rapier on the analytic cases: the free object and the pinch threshold agree with ours and
/// with the formulas (rapier's contacts stiffened as PhysX's are rigid).
#[test]
fn rapier_agrees_on_free_flight_and_the_pinch_threshold() {
    let effort = 5.0;
    let model = pads(effort);
    let hand = SimHand::new(&model, &closing(), 600).unwrap();
    let (_, trial) = pinch(&model);
    let mesh = TriMesh::cuboid(Vec3::splat(0.04));
    let mu = 0.5;
    let threshold = 2.0 * mu * effort / 0.1;
    // As convex parts (here the box itself) and as its triangle mesh.
    for collision in [rapier_check::ObjectCollision::ConvexParts, rapier_check::ObjectCollision::Mesh] {
        for (factor, holds) in [(0.9, true), (1.1, false)] {
            let (_, moved, _) = rapier_check::simulate_rapier_as(
                &hand,
                &mesh,
                collision,
                0.1,
                &trial,
                &one_push([0.0, 1.0, 0.0], factor * threshold, mu, 60),
            );
            assert_eq!(moved < 0.005, holds, "rapier ({collision:?}) at {factor} x threshold moved {moved}");
        }
    }
    let far = Trial { world_T_object: DAffine3::from_translation(DVec3::new(0.0, 0.0, 1.0)), ..trial };
    let protocol = free_push(2.0);
    let (_, moved, _) = rapier_check::simulate_rapier(&hand, &mesh, 0.1, &far, &protocol);
    assert!((moved - 1.0).abs() < 0.02, "{moved}");
}

/// Two 2 × 6 × 2 cm box pads hanging `lever` m below hinges about ±y, their inner faces on a
/// 4 cm cube's faces at zero (x = ±2 cm) and swinging inwards as the joints close. A drive of `effort` N·m
/// presses its pad with `effort / lever` N.
fn hinged_pads(effort: f64, lever: f64) -> RobotModel {
    // Each hinge sits straight above its pad's inner face, so friction along z on the face has
    // no lever about the hinge and only the normal force loads the drive.
    let pad = |name: &str, x: f64, axis: f64| {
        format!(
            r#"<link name="{name}_pad"><collision><origin xyz="{} 0 {}"/><geometry><box size="0.02 0.06 0.02"/></geometry></collision></link>
            <joint name="{name}" type="revolute"><parent link="palm"/><child link="{name}_pad"/><origin xyz="{x} 0 {lever}"/>
            <axis xyz="0 {axis} 0"/><limit lower="-0.3" upper="0.3" effort="{effort}" velocity="1"/></joint>"#,
            0.5 * x,
            -lever
        )
    };
    let urdf = format!(
        r#"<robot name="hinged"><link name="palm"/>{}{}</robot>"#,
        pad("left", -0.02, -1.0),
        pad("right", 0.02, 1.0)
    );
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    RobotModel::from_urdf_str(&urdf, Path::new("hinged.urdf"), Path::new("."), &options).unwrap()
}

/// Revolute drives press through their lever: pads on hinges 5 cm above the contact, with
/// 0.25 N·m drives, press 5 N each, so friction holds the pinched cube up to 2 μ · 5 N in both
/// engines (rapier with the cube as its convex part and as its mesh). A drive that gave more than
/// its effort at a lever (as a contact near a joint's axis can draw) would hold past it.
#[test]
fn hinged_drives_press_with_effort_over_lever_in_both_engines() {
    let (effort, lever, mu, mass) = (0.25, 0.05, 0.5, 0.1);
    let model = hinged_pads(effort, lever);
    let closing = BTreeMap::from([("left".to_string(), 0.3), ("right".to_string(), 0.3)]);
    let hand = SimHand::new(&model, &closing, 600).unwrap();
    let mesh = TriMesh::cuboid(Vec3::splat(0.04));
    let cube = SimObject::from_mesh(&mesh, Some(mass), "cube").unwrap();
    let q = model.configuration(&BTreeMap::new()).unwrap();
    let trial = Trial { q, world_T_object: DAffine3::IDENTITY };
    let threshold = 2.0 * mu * (effort / lever) / mass;
    for (factor, holds) in [(0.9, true), (1.1, false)] {
        for direction in [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0]] {
            let protocol = one_push(direction, factor * threshold, mu, 60);
            let ours = simulate(&hand, &cube, &trial, &protocol, false).unwrap();
            eprintln!("ours at {factor} x threshold along {direction:?}: moved {:.4} m", ours.displacement);
            assert_eq!(ours.displacement < 0.005, holds, "ours at {factor} x threshold along {direction:?}: {ours:?}");
            for collision in [rapier_check::ObjectCollision::ConvexParts, rapier_check::ObjectCollision::Mesh] {
                let (_, moved, _) = rapier_check::simulate_rapier_as(&hand, &mesh, collision, mass, &trial, &protocol);
                eprintln!("rapier ({collision:?}) at {factor} x threshold along {direction:?}: moved {moved:.4} m");
                assert_eq!(
                    moved < 0.005,
                    holds,
                    "rapier ({collision:?}) at {factor} x threshold along {direction:?}: {moved}"
                );
            }
        }
    }
}

/// Object damping (GenDexGrasp's 10 /s) acts alike in both engines: a free object under a
/// constant push approaches the terminal speed a/d. Over one second (60 steps of 1/60 s) it
/// travels (a/d)·(t − (1 − e^{−d·t})/d) in continuous time. Ours (damped velocity, then the
/// move) lands within 1 % of that; rapier's integration order (where in a substep it damps)
/// lands it 4 % further, within 5 %.
#[test]
fn both_engines_damp_a_free_object_alike() {
    let model = pads(5.0);
    let hand = SimHand::new(&model, &closing(), 200).unwrap();
    let (cube, mut trial) = pinch(&model);
    trial.world_T_object = DAffine3::from_translation(DVec3::new(0.0, 0.0, 1.0));
    let (a, d) = (2.0, 10.0);
    let protocol = Protocol { object_linear_damping: d, object_angular_damping: 100.0, ..free_push(a) };
    let ours = simulate(&hand, &cube, &trial, &protocol, false).unwrap().displacement;
    let mesh = TriMesh::cuboid(Vec3::splat(0.04));
    let (_, theirs, _) = rapier_check::simulate_rapier(&hand, &mesh, 0.1, &trial, &protocol);
    let t = 1.0;
    let expected = a / d * (t - (1.0 - (-d * t).exp()) / d);
    assert!((ours - expected).abs() < 0.01 * expected, "ours {ours} vs {expected}");
    assert!((theirs - expected).abs() < 0.05 * expected, "rapier {theirs} vs {expected}");
    // Undamped, the same push goes more than twice as far: the damping is really applied.
    let free = Protocol { object_linear_damping: 0.0, ..protocol.clone() };
    let (_, undamped, _) = rapier_check::simulate_rapier(&hand, &mesh, 0.1, &trial, &free);
    assert!(undamped > 2.0 * theirs, "{undamped} vs {theirs}");
}

/// The rapier hand starts where it is placed (a new multibody sits at zero coordinates unless
/// told otherwise, which once snapped LEAP's fingers 20 cm through the object on the first
/// substep) and its motors bring every link to the closing targets.
#[test]
fn rapier_hand_starts_where_placed_and_tracks_its_targets() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    // Both sides: the left hand is the right one mirrored (its joint frames reflected).
    for side in ["leap", "leap_left"] {
        let leap = crate::robot::Hand::bundled(side, &options).unwrap();
        let hand = SimHand::new(&leap.model, &leap.closing, 256).unwrap();
        let closed = leap.model.configuration(&leap.closing).unwrap();
        let half: Vec<f64> = closed.iter().map(|v| 0.5 * v).collect();
        let protocol = Protocol { gravity: [0.0; 3], ..Protocol::videomanip() };
        let worst = |scene: &rapier_check::Scene, q: &[f64]| {
            let fk = leap.model.forward(q);
            (0..leap.model.links.len())
                .filter_map(|l| scene.link_pose(l).map(|p| p.translation.distance(fk[l].translation)))
                .fold(0.0, f64::max)
        };
        let mut scene = rapier_check::Scene::new(&hand, &half, &half, None, &protocol);
        for _ in 0..10 {
            scene.step();
        }
        assert!(worst(&scene, &half) < 1e-3, "{side}: held still, moved {} m", worst(&scene, &half));
        let mut scene = rapier_check::Scene::new(&hand, &half, &closed, None, &protocol);
        for _ in 0..600 {
            scene.step();
        }
        assert!(worst(&scene, &closed) < 0.003, "{side}: {} m off the targets", worst(&scene, &closed));
    }
}

/// One pad presses a free cube (no gravity, nothing opposite) while sliding along it. The
/// contacts are passive: the cube's kinetic energy never exceeds the work the two drives can do
/// over their travel (effort × distance). An explicit friction force once threw light objects at
/// metres per second from a 0.6 mm contact.
#[test]
fn contacts_are_passive() {
    let urdf = r#"<robot name="rub"><link name="palm"/><link name="slider"/>
        <link name="pad"><collision><geometry><box size="0.02 0.06 0.06"/></geometry></collision></link>
        <joint name="press" type="prismatic"><parent link="palm"/><child link="slider"/><origin xyz="-0.04 0 0"/>
        <axis xyz="1 0 0"/><limit lower="-0.02" upper="0.03" effort="5" velocity="1"/></joint>
        <joint name="rub" type="prismatic"><parent link="slider"/><child link="pad"/>
        <axis xyz="0 1 0"/><limit lower="-0.05" upper="0.05" effort="5" velocity="1"/></joint></robot>"#;
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let model = RobotModel::from_urdf_str(urdf, Path::new("rub.urdf"), Path::new("."), &options).unwrap();
    let closing = BTreeMap::from([("press".to_string(), 0.03), ("rub".to_string(), 0.05)]);
    let hand = SimHand::new(&model, &closing, 400).unwrap();
    let cube = SimObject::from_mesh(&TriMesh::cuboid(Vec3::splat(0.04)), Some(0.1), "cube").unwrap();
    let q = model.configuration(&BTreeMap::from([("press".to_string(), 0.0199)])).unwrap();
    let protocol = Protocol {
        gravity: [0.0; 3],
        stiffness: 1000.0,
        squeeze: Squeeze { steps: 60, start_open_fraction: 0.0, target_close_fraction: 0.5, target_close_offset: 0.0 },
        ..one_push([0.0, 1.0, 0.0], 0.0, 3.0, 60)
    };
    let result =
        simulate(&hand, &cube, &Trial { q: q.clone(), world_T_object: DAffine3::IDENTITY }, &protocol, true).unwrap();
    let curve = result.curve.unwrap();
    let (_, target) = hand.squeeze(&q, &protocol);
    let work: f64 = (0..q.len()).map(|i| hand.effort(i, &protocol).min(1e3) * (target[i] - q[i]).abs()).sum();
    let fastest = curve.windows(2).map(|w| (w[1][1] - w[0][1]).abs() as f64 / protocol.dt).fold(0.0, f64::max);
    let fastest = curve
        .windows(2)
        .map(|w| Vec3::from_array(w[1]).distance(Vec3::from_array(w[0])) as f64 / protocol.dt)
        .fold(fastest, f64::max);
    let energy = 0.5 * 0.1 * fastest * fastest;
    assert!(energy <= work, "cube energy {energy} J from at most {work} J of drive work");
}

/// A PD-held wrist gives under a steady push like a spring of the drives' stiffness: the pinched
/// cube, hand and all, heads for F/k (k = 1000 N/m on the wrist's translation joints) with the
/// drives' time constant d/k = 0.2 s, as PhysX's overdamped links do, so after 1 s it has given
/// F/k within a few per cent; a fixed wrist does not give. (Before the hand and object were
/// solved together, the drives took the contacts as standing still and needed about 10 s.)
#[test]
fn a_pd_held_wrist_gives_by_force_over_stiffness() {
    let model = pads(5.0);
    let hand = SimHand::new(&model, &closing(), 600).unwrap();
    let (cube, trial) = pinch(&model);
    let force_per_mass = 20.0;
    let push = one_push([0.0, 0.0, 1.0], force_per_mass, 0.5, 60);
    let fixed = simulate(&hand, &cube, &trial, &push, false).unwrap();
    let held = Protocol { stiffness: 1000.0, wrist_pd: true, ..push };
    let held = simulate(&hand, &cube, &trial, &held, false).unwrap();
    let expected = force_per_mass * 0.1 / 1000.0;
    assert!(fixed.displacement < 0.05 * expected, "fixed wrist moved {}", fixed.displacement);
    assert!(
        held.displacement > 0.95 * expected && held.displacement < 1.02 * expected,
        "{} vs {expected}",
        held.displacement
    );
}

/// Four pads cage a free cube (no gravity) from ±x and ±y, starting 0.2–0.8 mm clear, squeeze it
/// with their effort and hold it through the videomanip pushes: both engines must hold a grasp
/// this plain (a rapier setup that ejects objects in the squeeze would fail here).
#[test]
fn both_engines_hold_a_caged_cube_through_the_squeeze() {
    let pad = |name: &str, xyz: [f64; 3], axis: [f64; 3]| {
        format!(
            r#"<link name="{name}_pad"><collision><geometry><box size="0.02 0.02 0.06"/></geometry></collision></link>
            <joint name="{name}" type="prismatic"><parent link="palm"/><child link="{name}_pad"/>
            <origin xyz="{} {} {}"/><axis xyz="{} {} {}"/>
            <limit lower="-0.02" upper="0.03" effort="5" velocity="1"/></joint>"#,
            xyz[0], xyz[1], xyz[2], axis[0], axis[1], axis[2]
        )
    };
    let urdf = format!(
        r#"<robot name="cage"><link name="palm"/>{}{}{}{}</robot>"#,
        pad("left", [-0.0315, 0.0, 0.0], [1.0, 0.0, 0.0]),
        pad("right", [0.0315, 0.0, 0.0], [-1.0, 0.0, 0.0]),
        pad("back", [0.0, -0.0315, 0.0], [0.0, 1.0, 0.0]),
        pad("front", [0.0, 0.0315, 0.0], [0.0, -1.0, 0.0])
    );
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let model = RobotModel::from_urdf_str(&urdf, Path::new("cage.urdf"), Path::new("."), &options).unwrap();
    let closing: BTreeMap<String, f64> =
        ["left", "right", "back", "front"].iter().map(|n| (n.to_string(), 0.03)).collect();
    let hand = SimHand::new(&model, &closing, 800).unwrap();
    let mesh = TriMesh::cuboid(Vec3::splat(0.04));
    let cube = SimObject::from_mesh(&mesh, Some(0.1), "cube").unwrap();
    // Off-centre and turned, so that one pad arrives first and shoves the cube into the others.
    let world_T_object =
        DAffine3::from_rotation_translation(glam::DQuat::from_rotation_z(0.05), DVec3::new(0.0003, -0.0003, 0.002));
    let trial = Trial { q: model.configuration(&Default::default()).unwrap(), world_T_object };
    let protocol = Protocol::videomanip();
    let ours = simulate(&hand, &cube, &trial, &protocol, false).unwrap();
    let (theirs, moved, squeezed) = rapier_check::simulate_rapier(&hand, &mesh, 0.1, &trial, &protocol);
    eprintln!("ours {:.4} m; rapier {moved:.4} m (squeeze moved it {squeezed:.4} m)", ours.displacement);
    assert!(ours.success, "{ours:?}");
    assert!(theirs, "rapier lost the caged cube: {moved} m, {squeezed} m in the squeeze");
}

#[test]
fn a_grasp_that_starts_deep_inside_is_reported_and_not_simulated() {
    let model = pads(5.0);
    let hand = SimHand::new(&model, &closing(), 600).unwrap();
    let (cube, mut trial) = pinch(&model);
    let protocol = one_push([0.0, 1.0, 0.0], 0.5, 1.0, 60);
    // Touching: starts with points in contact, shallow, and is simulated.
    let touching = simulate(&hand, &cube, &trial, &protocol, false).unwrap();
    assert_eq!(touching.verdict, Verdict::Held, "{touching:?}");
    assert!(touching.start.contacts > 0 && touching.start.max_penetration < protocol.start_tolerance, "{touching:?}");
    // Both pads 8 mm into the cube: reported as such, with its depth, not ejected.
    for i in model.actuated_names().iter().enumerate().filter(|(_, n)| ["left", "right"].contains(n)).map(|(i, _)| i) {
        trial.q[i] += 0.008;
    }
    let deep = simulate(&hand, &cube, &trial, &protocol, true).unwrap();
    assert_eq!(deep.verdict, Verdict::StartTooDeep, "{deep:?}");
    assert!(!deep.success && deep.displacement.is_nan() && deep.push_displacements.is_empty());
    assert!((deep.start.max_penetration - 0.008).abs() < 1e-3, "{:?}", deep.start);
    assert!(deep.start.contacts > 10, "{:?}", deep.start);
    // A protocol that tolerates it simulates it (and the stiff contacts throw the cube out).
    let lenient = Protocol { start_tolerance: 0.02, ..protocol };
    assert_ne!(simulate(&hand, &cube, &trial, &lenient, false).unwrap().verdict, Verdict::StartTooDeep);
    // In JSON the unjudged displacement is null and the verdict a word.
    let json = serde_json::to_value(&deep).unwrap();
    assert_eq!(json["verdict"], "start_too_deep");
    assert!(json["displacement"].is_null());
}

#[test]
fn the_squeeze_check_tells_a_settled_pinch_from_an_empty_hand() {
    let model = pads(5.0);
    let hand = SimHand::new(&model, &closing(), 600).unwrap();
    let (cube, mut trial) = pinch(&model);
    let protocol = one_push([0.0, 1.0, 0.0], 0.5, 1.0, 60);
    let pinched = squeeze_check(&hand, &cube, &trial, &protocol).unwrap();
    assert!(pinched.settled(0.005, 10), "{pinched:?}");
    // The pads wide open: nothing touches after the squeeze.
    for i in 0..model.actuated_len() {
        if ["left", "right"].contains(&model.actuated_names()[i]) {
            trial.q[i] = -0.02;
        }
    }
    trial.world_T_object = DAffine3::from_translation(DVec3::new(0.0, 0.2, 0.0));
    let empty = squeeze_check(&hand, &cube, &trial, &protocol).unwrap();
    assert!(!empty.settled(0.005, 1) && empty.contacts == 0, "{empty:?}");
}

#[test]
fn grasp_sets_name_meshes_and_missing_ones_are_clear_errors() {
    let dir = std::env::temp_dir().join(format!("vm-grasp-mesh-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("objects")).unwrap();
    crate::io::write_obj(&dir.join("objects/cube.obj"), &TriMesh::cuboid(Vec3::splat(0.04))).unwrap();
    let record = |mesh: &str, mass: Option<f64>| grasps::GraspRecord {
        object: "cube".into(),
        mesh: Some(mesh.into()),
        mass,
        object_pose: None,
        joints: BTreeMap::new(),
        label: None,
    };
    let set = grasps::GraspSet {
        format: grasps::FORMAT.into(),
        hand: "leap".into(),
        grasps: vec![record("objects/cube.obj", Some(0.1))],
    };
    let path = dir.join("set.json");
    set.write(&path).unwrap();
    let loaded = grasps::GraspSet::read(&path).unwrap();
    let objects = eval::resolve_objects(&loaded, &path, &[]).unwrap();
    assert_eq!(objects["cube"].mass, Some(0.1));
    // A mesh that is not there: the error names the grasp file and the mesh.
    let missing = grasps::GraspSet { grasps: vec![record("objects/gone.obj", None)], ..set.clone() };
    missing.write(&path).unwrap();
    let error = eval::resolve_objects(&grasps::GraspSet::read(&path).unwrap(), &path, &[]).unwrap_err().to_string();
    assert!(error.contains("set.json") && error.contains("gone.obj"), "{error}");
    // Two meshes for one name, and a mass without a mesh, are refused on load.
    let two = grasps::GraspSet {
        grasps: vec![record("objects/cube.obj", None), record("objects/other.obj", None)],
        ..set.clone()
    };
    two.write(&path).unwrap();
    let error = grasps::GraspSet::read(&path).unwrap_err().to_string();
    assert!(error.contains("set.json") && error.contains("other.obj"), "{error}");
    let massless =
        grasps::GraspSet { grasps: vec![grasps::GraspRecord { mesh: None, ..record("x", Some(0.1)) }], ..set };
    massless.write(&path).unwrap();
    assert!(grasps::GraspSet::read(&path).unwrap_err().to_string().contains("mass without mesh"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Ours against rapier on the grasp sets `eval grasps` wrote (`VM_RAPIER_SETS`: its work
/// folder; one `grasps.json` per video, labelled by variant), per variant and per scene:
/// unlike generated sets these have holding and failing grasps on every object. Rapier sees the
/// object as convex parts (its closed parts, or their VHACD decomposition), or with
/// `VM_RAPIER_COLLISION=mesh` as the mesh itself; objects whose mesh fills less than
/// `VM_RAPIER_FILL` (default 0.5) of its parts' hulls are left out.
///
/// On the 21 grasp scenes at one seed on LEAP (105 trials, `eval grasps --hand leap --seeds 1`,
/// `VM_RAPIER_FILL=0`) the engines agree on 64 (61 %): ours holds 55 %, rapier 35 %. A finer
/// decomposition (resolution 128, concavity 0.0005, 128 parts: hulls standing out 1 to 1.6 mm at
/// the 99th percentile instead of 5) agrees on 61; the gap is on thin-walled and hollow objects
/// (cup 0 of 5, mug 1, plate 2, bowl 3), where rapier loses the object in the squeeze or lets it
/// drift free under the pushes.
#[test]
#[ignore]
fn rapier_cross_check_video_grasps() {
    use rayon::prelude::*;
    let Some(mut dirs) = rapier_check::video_dirs_from_env() else {
        eprintln!("skipped: VM_RAPIER_SETS is not set");
        return;
    };
    let min_fill: f64 = std::env::var("VM_RAPIER_FILL").ok().and_then(|v| v.parse().ok()).unwrap_or(0.5);
    // `VM_RAPIER_SEEDS`: the first this many seeds of each scene (all by default).
    let seeds: usize = std::env::var("VM_RAPIER_SEEDS").ok().and_then(|v| v.parse().ok()).unwrap_or(usize::MAX);
    let collision = rapier_check::collision_from_env();
    let protocol = Protocol::videomanip();
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let mut per_scene: BTreeMap<String, usize> = BTreeMap::new();
    dirs.retain(|dir| {
        let scene = dir.file_name().unwrap().to_string_lossy().split('-').next().unwrap().to_string();
        let count = per_scene.entry(scene).or_default();
        *count += 1;
        *count <= seeds
    });
    let mut skipped = BTreeMap::new();
    // (scene, label, grasp file, grasp index)
    let mut jobs = Vec::new();
    for dir in &dirs {
        let path = dir.join("grasps.json");
        let set = match grasps::GraspSet::read(&path) {
            Ok(set) => set,
            Err(e) => {
                eprintln!("skipped: {e}");
                continue;
            }
        };
        let scene = dir.file_name().unwrap().to_string_lossy().split('-').next().unwrap().to_string();
        for (g, record) in set.grasps.iter().enumerate() {
            let mesh = TriMesh::load(&dir.join(record.mesh.as_ref().unwrap())).unwrap();
            let fill = crate::geom::convex::fill(&mesh, &crate::geom::convex::convex_parts(&mesh).unwrap());
            if fill < min_fill {
                let _ = skipped.insert(scene.clone(), fill);
                continue;
            }
            jobs.push((scene.clone(), record.label.clone().unwrap_or_default(), path.clone(), g));
        }
    }
    eprintln!("{} trials", jobs.len());
    let rows: Vec<(String, String, bool, bool)> = jobs
        .par_iter()
        .map(|(scene, label, path, g)| {
            let set = grasps::GraspSet::read(path).unwrap();
            let hand = crate::robot::Hand::bundled(&set.hand, &options).unwrap();
            let sim_hand = SimHand::new(&hand.model, &hand.closing, CONTACT_POINTS).unwrap();
            let objects = set.mesh_objects(path).unwrap();
            let record = &set.grasps[*g];
            let trial = &set.trials(&hand.model, path).unwrap()[*g];
            let mesh = TriMesh::load(&path.parent().unwrap().join(record.mesh.as_ref().unwrap())).unwrap();
            let object = &objects[&record.object];
            let ours =
                simulate_batch(&crate::Backend::Cpu, &sim_hand, object, std::slice::from_ref(trial), &protocol, false)
                    .unwrap()
                    .remove(0)
                    .unwrap();
            let theirs = rapier_check::simulate_rapier_as(
                &sim_hand,
                &mesh,
                collision,
                object.mass_under(&protocol),
                trial,
                &protocol,
            );
            eprintln!("row {scene} {label} ours {} rapier {}", ours.success, theirs.0);
            (scene.clone(), label.clone(), ours.success, theirs.0)
        })
        .collect();
    for (scene, fill) in &skipped {
        eprintln!("left out {scene}: the mesh fills {:.0} % of its parts' hulls", 100.0 * fill);
    }
    let summary = |picked: &[&(String, String, bool, bool)]| {
        let n = picked.len().max(1) as f64;
        let agree = picked.iter().filter(|r| r.2 == r.3).count();
        let ours = picked.iter().filter(|r| r.2).count() as f64 / n;
        let theirs = picked.iter().filter(|r| r.3).count() as f64 / n;
        format!(
            "{} trials, agree {agree} ({:.0} %), ours holds {:.0} %, rapier {:.0} %",
            picked.len(),
            100.0 * agree as f64 / n,
            100.0 * ours,
            100.0 * theirs
        )
    };
    let labels: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.1.as_str()).collect();
    for label in labels {
        let picked: Vec<_> = rows.iter().filter(|r| r.1 == label).collect();
        eprintln!("| {label} | {} |", summary(&picked));
    }
    let scenes: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.0.as_str()).collect();
    for scene in scenes {
        let picked: Vec<_> = rows.iter().filter(|r| r.0 == scene).collect();
        eprintln!("| {scene} | {} |", summary(&picked));
    }
    let all: Vec<_> = rows.iter().collect();
    eprintln!("| all | {} |", summary(&all));
}

/// The whole chain on one grasp scene: every variant reports a verdict or its error, the grasp
/// set it leaves loads as `eval-grasps` loads it (one mesh per object), and the table has a
/// column per variant.
#[test]
fn the_chain_runs_end_to_end_and_leaves_a_loadable_grasp_set() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let leap = crate::robot::Hand::bundled("leap", &options).unwrap();
    let scene = crate::synth::Scene::find("can_top_grasp").unwrap();
    let work = std::env::temp_dir().join(format!("vm-chain-{}", std::process::id()));
    let chain_options = chain::ChainOptions {
        seeds: 1,
        protocol: Protocol::videomanip(),
        contactopt: crate::contactopt::ContactOptOptions { iterations: 40, restarts: 2, ..Default::default() },
        work: work.clone(),
        recon: Default::default(),
    };
    let mut seen = 0;
    let report =
        chain::evaluate_chain(&crate::gpu::Backend::Cpu, &leap, "leap", &[scene], &chain_options, &mut |_| seen += 1)
            .unwrap();
    assert_eq!((seen, report.videos.len()), (1, 1));
    let video = &report.videos[0];
    assert_eq!(video.variants.len(), chain::VARIANTS.len(), "{:?}", video.variants.keys());
    assert!(video.variants["truth"].is_ok(), "{:?}", video.variants["truth"]);
    let dir = work.join(format!("can_top_grasp-leap-{}", video.seed));
    let path = dir.join("grasps.json");
    let set = grasps::GraspSet::read(&path).unwrap();
    assert!(set.grasps.len() >= 2);
    let objects = set.mesh_objects(&path).unwrap();
    assert!(objects.contains_key("truth") && objects.contains_key("recon"), "{:?}", objects.keys());
    assert!(dir.join("results.json").is_file());
    let table = chain::table(&report);
    for variant in chain::VARIANTS {
        assert!(table.contains(variant), "{table}");
        assert!(report.overall.contains_key(variant));
    }
    std::fs::remove_dir_all(&work).unwrap();
}

#[test]
fn recorded_frames_follow_the_trial_and_leave_its_result_as_it_is() {
    let model = pads(5.0);
    let hand = SimHand::new(&model, &closing(), 400).unwrap();
    let (cube, trial) = pinch(&model);
    // A push past the friction threshold: the cube slides out along +y.
    let protocol = one_push([0.0, 1.0, 0.0], 80.0, 0.5, 50);
    let plain = simulate(&hand, &cube, &trial, &protocol, false).unwrap();
    let (result, frames) = simulate_frames(&hand, &cube, &trial, &protocol, 7).unwrap();
    assert_eq!(format!("{result:?}"), format!("{plain:?}"), "recording changes nothing");
    // The start, every 7th step and each phase's last step (squeeze 30, push 50 steps).
    let steps: Vec<usize> = frames.iter().map(|f| f.step).collect();
    let mut expected: Vec<usize> = std::iter::once(0).chain((7..=80).step_by(7)).collect();
    expected.extend([30, 80]);
    expected.sort_unstable();
    expected.dedup();
    assert_eq!(steps, expected);
    assert!(frames.iter().all(|f| f.phase == usize::from(f.step > 30)));
    assert_eq!(frames[0].q, trial.q);
    assert_eq!(frames[0].world_T_object, trial.world_T_object);
    // The last frame's object moved as far as the result says (centre of mass at the cube's origin).
    let squeezed = frames.iter().find(|f| f.step == 30).unwrap();
    let moved = frames.last().unwrap().world_T_object.translation.distance(squeezed.world_T_object.translation);
    assert!(plain.displacement > 0.01 && (moved - plain.displacement).abs() < 1e-9, "{moved} vs {plain:?}");
}
