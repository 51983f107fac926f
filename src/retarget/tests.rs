use super::*;
use crate::human::{HandShape, Side, read_joint_frames};
use crate::rng::Rng;
use crate::robot::{LoadOptions, RobotModel};
use glam::DVec3;

fn random_configuration(model: &RobotModel, rng: &mut Rng) -> Vec<f64> {
    model
        .actuated_limits()
        .iter()
        .zip(model.actuated_names())
        .map(|((lo, hi), name)| match name {
            "wrist_tx" | "wrist_ty" => rng.uniform(-0.2, 0.2) as f64,
            "wrist_tz" => rng.uniform(0.3, 0.6) as f64,
            n if n.starts_with("wrist_r") => rng.uniform(-1.5, 1.5) as f64,
            _ => lo + (hi - lo) * rng.next_f64(),
        })
        .collect()
}

fn targets_of(retargeter: &Retargeter, q: &[f64]) -> [DVec3; 21] {
    let (positions, _) = retargeter.model().points_jacobian(q, &retargeter.points);
    let mut targets = [DVec3::ZERO; 21];
    for (p, &h) in positions.iter().zip(&retargeter.human) {
        targets[h] = *p;
    }
    targets
}

#[test]
fn own_keypoints_at_random_configurations_are_reached_within_a_millimetre() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let leap = Hand::bundled("leap", &options).unwrap();
    let inspire = Hand::bundled("inspire", &options).unwrap();
    let human = HumanHand::new(&HandShape::default(), Side::Right).unwrap();
    let solvers = [
        Retargeter::for_hand(&leap, RetargetOptions::default()).unwrap(),
        Retargeter::for_hand(&inspire, RetargetOptions::default()).unwrap(),
        Retargeter::for_human(&human, RetargetOptions::default()).unwrap(),
    ];
    let mut rng = Rng::new(5);
    for solver in &solvers {
        let model = solver.model();
        let rest = model.configuration(&Default::default()).unwrap();
        let limits = model.actuated_limits();
        let mut worst: f64 = 0.0;
        for _ in 0..20 {
            let truth = random_configuration(model, &mut rng);
            let targets = targets_of(solver, &truth);
            // A cold start, as for a first frame.
            let solution = solver.solve_first(&targets, &rest).unwrap();
            worst = worst.max(solution.errors.iter().cloned().fold(0.0, f64::max));
            for (v, (lo, hi)) in solution.q.iter().zip(&limits) {
                assert!(*v >= *lo && *v <= *hi, "limit violated: {v} not in {lo}..{hi}");
            }
        }
        assert!(worst <= 1e-3, "{}: worst keypoint error {worst}", model.name);
    }
}

#[test]
fn sequences_are_warm_started_and_bad_targets_are_refused() {
    let leap = Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
    let solver = Retargeter::for_hand(&leap, RetargetOptions::default()).unwrap();
    let rest = leap.model.configuration(&Default::default()).unwrap();
    let mut rng = Rng::new(9);
    let (a, b) = (random_configuration(&leap.model, &mut rng), random_configuration(&leap.model, &mut rng));
    // A smooth motion between two fixed-wrist configurations.
    let frames: Vec<Option<[DVec3; 21]>> = (0..30)
        .map(|f| {
            let t = f as f64 / 29.0;
            let q: Vec<f64> =
                a.iter().zip(&b).enumerate().map(|(i, (x, y))| if i < 6 { a[i] } else { x + t * (y - x) }).collect();
            (f != 12).then(|| targets_of(&solver, &q))
        })
        .collect();
    let solutions = solver.solve_sequence(&frames, &rest).unwrap();
    assert!(solutions[12].is_none());
    let solved: Vec<&Solution> = solutions.iter().flatten().collect();
    assert!(
        solved.iter().skip(1).all(|s| s.iterations < 15),
        "{:?}",
        solved.iter().map(|s| s.iterations).collect::<Vec<_>>()
    );
    let mut bad = frames[0].unwrap();
    bad[8] = DVec3::new(f64::NAN, 0.0, 0.0);
    let err = solver.solve(&bad, &rest, None).unwrap_err().to_string();
    assert!(err.contains("human keypoint 8") && err.contains("not finite"), "{err}");
    assert!(solver.solve(&frames[0].unwrap(), &rest[..3], None).is_err());
}

fn leap_config(dir: &Path, name: &str, body: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, format!("retargeting:\n  urdf_path: leap_right.urdf\n{body}")).unwrap();
    path
}

use std::path::{Path, PathBuf};

fn leap_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/hands/leap")
}

#[test]
fn dex_retargeting_configs_load_and_every_mode_solves() {
    let dir = std::env::temp_dir().join(format!("vm-engine-dexcfg-{}", std::process::id()));
    let vector = leap_config(
        &dir,
        "leap_vector.yml",
        "  type: vector\n  target_joint_names: null\n  target_origin_link_names: [base, base, base, base]\n  target_task_link_names: [thumb_tip, index_tip, middle_tip, ring_tip]\n  scaling_factor: 1.0\n  target_link_human_indices: [[0, 0, 0, 0], [4, 8, 12, 16]]\n  low_pass_alpha: 1.0\n",
    );
    let loaded = config::LoadedConfig::load(&vector, Some(&leap_dir())).unwrap();
    let solver = loaded.retargeter().unwrap();
    assert!(matches!(solver.mode(), Mode::Vector { pairs } if pairs.len() == 4));
    // The robot's own wrist→tip vectors at a random configuration are matched within 1 mm.
    let model = solver.model();
    let mut rng = Rng::new(21);
    let truth: Vec<f64> = model.actuated_limits().iter().map(|(lo, hi)| lo + (hi - lo) * rng.next_f64()).collect();
    let poses = model.forward(&truth);
    let mut targets = [DVec3::ZERO; 21];
    for (h, link) in [(0, "base"), (4, "thumb_tip"), (8, "index_tip"), (12, "middle_tip"), (16, "ring_tip")] {
        targets[h] = poses[model.link_index(link).unwrap()].translation;
    }
    let rest = model.configuration(&Default::default()).unwrap();
    let solution = solver.solve_first(&targets, &rest).unwrap();
    assert!(solution.errors.iter().all(|e| *e < 1e-3), "{:?}", solution.errors);

    // Position config: loads, links map, solves.
    let position = leap_config(
        &dir,
        "leap_position.yml",
        "  type: position\n  add_dummy_free_joint: true\n  target_link_names: [thumb_tip, index_tip, middle_tip, ring_tip, thumb_dip, dip, dip_2, dip_3]\n  target_link_human_indices: [4, 8, 12, 16, 2, 6, 10, 14]\n",
    );
    let loaded = config::LoadedConfig::load(&position, Some(&leap_dir())).unwrap();
    let solver = loaded.retargeter().unwrap();
    assert_eq!(solver.human_indices(), &[4, 8, 12, 16, 2, 6, 10, 14]);
    assert_eq!(solver.options.low_pass_alpha, 0.1, "dex-retargeting's default");

    // DexPilot: a human pinch (thumb and index tips 1 cm apart) closes the robot's pinch.
    let pilot = leap_config(
        &dir,
        "leap_dexpilot.yml",
        "  type: DexPilot\n  wrist_link_name: base\n  finger_tip_link_names: [thumb_tip, index_tip, middle_tip, ring_tip]\n  scaling_factor: 1.0\n",
    );
    let loaded = config::LoadedConfig::load(&pilot, Some(&leap_dir())).unwrap();
    let solver = loaded.retargeter().unwrap();
    let model = solver.model();
    let rest = model.configuration(&Default::default()).unwrap();
    let poses = model.forward(&rest);
    let tip = |name: &str| poses[model.link_index(name).unwrap()].translation;
    let mut human = [DVec3::ZERO; 21];
    human[0] = tip("base");
    human[8] = tip("index_tip") + DVec3::new(0.0, 0.0, -0.04);
    human[4] = human[8] + DVec3::new(0.01, 0.0, 0.0);
    human[12] = tip("middle_tip");
    human[16] = tip("ring_tip");
    let frames = vec![Some(human); 3];
    let solutions = solver.solve_sequence(&frames, &rest).unwrap();
    let q = &solutions[2].as_ref().unwrap().q;
    let poses = model.forward(q);
    let gap = (poses[model.link_index("thumb_tip").unwrap()].translation
        - poses[model.link_index("index_tip").unwrap()].translation)
        .length();
    let open_gap = (tip("thumb_tip") - tip("index_tip")).length();
    assert!(gap < 0.5 * open_gap && gap < 0.02, "pinch gap {gap} (open {open_gap})");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn malformed_configs_name_the_file_and_the_problem() {
    let dir = std::env::temp_dir().join(format!("vm-engine-dexbad-{}", std::process::id()));
    let missing = leap_config(
        &dir,
        "missing_link.yml",
        "  type: position\n  target_link_names: [thumb_tip, pinky_tip]\n  target_link_human_indices: [4, 20]\n",
    );
    let err = config::LoadedConfig::load(&missing, Some(&leap_dir())).unwrap().retargeter().unwrap_err().to_string();
    assert!(err.contains("missing_link.yml") && err.contains("\"pinky_tip\""), "{err}");
    let unknown = leap_config(
        &dir,
        "unknown.yml",
        "  type: position\n  target_link_names: [thumb_tip]\n  target_link_human_indices: [4]\n  gripper_speed: 3\n",
    );
    let err = config::LoadedConfig::load(&unknown, Some(&leap_dir())).unwrap_err().to_string();
    assert!(err.contains("unknown.yml") && err.contains("gripper_speed"), "{err}");
    let shape = leap_config(
        &dir,
        "shape.yml",
        "  type: vector\n  target_origin_link_names: [base]\n  target_task_link_names: [index_tip]\n  target_link_human_indices: [0, 8]\n",
    );
    let err = config::LoadedConfig::load(&shape, Some(&leap_dir())).unwrap().retargeter().unwrap_err().to_string();
    assert!(err.contains("shape.yml") && err.contains("target_link_human_indices"), "{err}");
    let joints = leap_config(
        &dir,
        "joints.yml",
        "  type: position\n  target_joint_names: [\"0\", \"99\"]\n  target_link_names: [thumb_tip]\n  target_link_human_indices: [4]\n",
    );
    let err = config::LoadedConfig::load(&joints, Some(&leap_dir())).unwrap().retargeter().unwrap_err().to_string();
    assert!(err.contains("\"99\""), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn smooth_motion_retargets_within_limits_without_jumps() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let sequences: Vec<Vec<Option<[DVec3; 21]>>> =
        (0..2).map(|seed| eval::synthetic_motion(90, 1.0, seed).unwrap().into_iter().map(Some).collect()).collect();
    for name in ["leap", "inspire"] {
        let hand = Hand::bundled(name, &options).unwrap();
        let scale = Retargeter::suggested_scaling(&hand).unwrap();
        let report =
            eval::report(&hand, &sequences, &RetargetOptions { scaling_factor: scale, ..Default::default() }).unwrap();
        assert_eq!(report.limit_violations, 0);
        assert!(report.max_joint_jump < 0.5, "{report:?}");
        for e in report.finger_error.iter().flatten() {
            assert!(*e < 0.04, "{report:?}");
        }
    }
}

#[test]
fn joint_files_of_the_wrong_shape_are_refused() {
    let dir = std::env::temp_dir().join(format!("vm-engine-joints-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("hand_joints.npy");
    crate::io::write_npy_f32(&path, &[4, 20, 3], &vec![0.0; 240]).unwrap();
    let err = read_joint_frames(&path).unwrap_err().to_string();
    assert!(err.contains("hand_joints.npy") && err.contains("[4, 20, 3]"), "{err}");
    let mut values = vec![0.1f32; 2 * 63];
    values[70] = f32::NAN;
    crate::io::write_npy_f32(&path, &[2, 21, 3], &values).unwrap();
    let frames = read_joint_frames(&path).unwrap();
    assert!(frames[0].is_some() && frames[1].is_none(), "a NaN joint drops the frame");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A left human hand (the right hand's motion reflected) onto the mirrored robot hand fits as the
/// right hand fits the right robot hand; onto the right robot hand as it is, it fits badly (the
/// case `hand_for_side` exists for).
#[test]
fn left_human_hands_retarget_onto_the_mirrored_robot_hand_like_right_ones() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let right_motion: Vec<Option<[DVec3; 21]>> =
        super::eval::synthetic_motion(90, 1.0, 3).unwrap().into_iter().map(Some).collect();
    let left_motion: Vec<Option<[DVec3; 21]>> =
        right_motion.iter().map(|f| f.map(|k| k.map(|p| DVec3::new(p.x, -p.y, p.z)))).collect();
    let mean_residual = |hand: &Hand, frames: &[Option<[DVec3; 21]>]| {
        let scaling = Retargeter::suggested_scaling(hand).unwrap();
        let solver =
            Retargeter::for_hand(hand, RetargetOptions { scaling_factor: scaling, ..Default::default() }).unwrap();
        let rest = solver.model().configuration(&Default::default()).unwrap();
        let solutions = solver.solve_sequence(frames, &rest).unwrap();
        let errors: Vec<f64> = solutions.iter().flatten().flat_map(|s| s.errors.iter().copied()).collect();
        errors.iter().sum::<f64>() / errors.len() as f64
    };
    for name in Hand::bundled_names() {
        let right = Hand::bundled(name, &options).unwrap();
        let (left, note) = hand_for_side(&right, true);
        assert!(note.as_deref().is_some_and(|n| n.contains("mirror image")), "{note:?}");
        assert_eq!(left.is_left(), Some(true));
        assert!(hand_for_side(&right, false).1.is_none(), "a right hand for a right hand is taken as it is");
        let (on_right, on_left, on_wrong) = (
            mean_residual(&right, &right_motion),
            mean_residual(&left, &left_motion),
            mean_residual(&right, &left_motion),
        );
        println!(
            "{name}: right {:.2} mm, left on mirrored {:.2} mm, left on right {:.2} mm",
            1e3 * on_right,
            1e3 * on_left,
            1e3 * on_wrong
        );
        assert!((on_left - on_right).abs() <= 0.1 * on_right + 2e-4, "{name}: {on_left} against {on_right}");
        assert!(on_wrong > 1.5 * on_right, "{name}: the wrong side fits as well ({on_wrong} against {on_right})");
    }
}

/// The varied motion moves as a real hand does: fast (keypoints at metres per second), into a
/// fist and into pinch-like thumb oppositions, not only the slow sinusoids of
/// `synthetic_motion`.
#[test]
fn varied_motion_closes_fists_and_opposes_the_thumb_fast() {
    let motion = super::eval::varied_motion(240, 1.0, 2).unwrap();
    assert_eq!(motion.len(), 240);
    let fastest_tip =
        motion.windows(2).map(|w| (w[1][8] - w[1][0] - (w[0][8] - w[0][0])).length() * 30.0).fold(0.0f64, f64::max);
    let closest_pinch = motion.iter().map(|k| (k[4] - k[8]).length()).fold(f64::INFINITY, f64::min);
    let widest_pinch = motion.iter().map(|k| (k[4] - k[8]).length()).fold(0.0f64, f64::max);
    println!(
        "index tip up to {fastest_tip:.2} m/s about the wrist, thumb-index {closest_pinch:.3}..{widest_pinch:.3} m"
    );
    assert!(fastest_tip > 0.5, "{fastest_tip}");
    assert!(closest_pinch < 0.045 && widest_pinch > 0.09, "{closest_pinch} {widest_pinch}");
}

/// On fast, varied motion the warm-started sequence settles within a millimetre (median) of the
/// best of several cold starts per frame, in all three objectives (issue 23's bound).
#[test]
fn sequence_solutions_stay_near_the_best_cold_start_in_every_objective() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let motion = vec![super::eval::varied_motion(60, 1.0, 5).unwrap()];
    for name in Hand::bundled_names() {
        let hand = Hand::bundled(name, &options).unwrap();
        let scaling = Retargeter::suggested_scaling(&hand).unwrap();
        let rest = hand.model.configuration(&Default::default()).unwrap();
        let settings = RetargetOptions { scaling_factor: scaling, ..Default::default() };
        for (mode, solver) in super::eval::objectives(&hand, &settings).unwrap() {
            let gap = super::eval::optimality_gap(mode, &solver, &motion, &rest, 8).unwrap();
            println!("{name} {mode}: gap median {:.3} mm p95 {:.3} mm", 1e3 * gap.median, 1e3 * gap.p95);
            assert_eq!(gap.frames, 60);
            assert!(gap.median <= 1e-3 && gap.p95 <= 3e-3, "{name} {mode}: {gap:?}");
        }
    }
}

/// The optimality gap on the real LEAP URDF (`../shared/assets`), with dex-retargeting-style
/// configs of all three objectives, on fast, varied motion: the case issue 23 measured against
/// dex-retargeting (`cargo test --release -- --ignored real_leap_optimality_gap --nocapture`).
/// Position mode as the offline configs (free root, world keypoints); vector and DexPilot as
/// the teleop configs (fixed root, keypoints in the hand's own frame, turned once onto the
/// robot's as dex-retargeting's operator-to-MANO rotation does).
#[test]
#[ignore]
fn real_leap_optimality_gap_report() {
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/hands/leap_hand");
    if !shared.is_dir() {
        eprintln!("skipped: {} is absent", shared.display());
        return;
    }
    let dir = std::env::temp_dir().join(format!("vm-engine-realgap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let tips = "[thumb_tip_head, index_tip_head, middle_tip_head, ring_tip_head]";
    let configs = [
        (
            "position",
            format!(
                "  type: position\n  add_dummy_free_joint: true\n  scaling_factor: 1.6\n  target_link_names: [thumb_tip_head, index_tip_head, middle_tip_head, ring_tip_head, thumb_dip, dip, dip_2, dip_3]\n  target_link_human_indices: [4, 8, 12, 16, 2, 6, 10, 14]\n"
            ),
        ),
        (
            "vector",
            format!(
                "  type: vector\n  scaling_factor: 1.6\n  target_origin_link_names: [base, base, base, base]\n  target_task_link_names: {tips}\n  target_link_human_indices: [[0, 0, 0, 0], [4, 8, 12, 16]]\n"
            ),
        ),
        (
            "dexpilot",
            format!(
                "  type: DexPilot\n  scaling_factor: 1.6\n  wrist_link_name: base\n  finger_tip_link_names: {tips}\n"
            ),
        ),
    ];
    let world: Vec<Vec<[DVec3; 21]>> = (0..2).map(|s| super::eval::varied_motion(240, 1.0, s).unwrap()).collect();
    // The hand's own frame per frame: its palm keypoints fitted to the rest pose's.
    let human = HumanHand::new(&HandShape::default(), Side::Right).unwrap();
    let rest_keypoints = human.keypoints(&human.model.configuration(&Default::default()).unwrap());
    let palm = [0usize, 5, 9, 13, 17];
    let in_hand_frame = |frame: &[DVec3; 21]| {
        let a: Vec<DVec3> = palm.iter().map(|&i| frame[i]).collect();
        let b: Vec<DVec3> = palm.iter().map(|&i| rest_keypoints[i]).collect();
        let onto_rest = crate::geom::rigid_fit(&a, &b);
        frame.map(|p| onto_rest.transform_point3(p))
    };
    let mut reports = Vec::new();
    for (mode, body) in configs {
        let path = dir.join(format!("{mode}.yml"));
        std::fs::write(&path, format!("retargeting:\n  urdf_path: leap_hand_right.urdf\n{body}")).unwrap();
        let loaded = config::LoadedConfig::load(&path, Some(&shared)).unwrap();
        let solver = loaded.retargeter().unwrap();
        let rest = solver.model().configuration(&Default::default()).unwrap();
        let motion = if mode == "position" {
            world.clone()
        } else {
            // One fixed turn of the hand frame onto the robot's: rest wrist-to-tip vectors
            // (with their negatives: a pure rotation).
            let poses = solver.model().forward(&rest);
            let link = |name: &str| poses[solver.model().link_index(name).unwrap()].translation;
            let base = link("base");
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for (h, name) in
                [(4, "thumb_tip_head"), (8, "index_tip_head"), (12, "middle_tip_head"), (16, "ring_tip_head")]
            {
                let (person, robot) = (rest_keypoints[h] - rest_keypoints[0], link(name) - base);
                a.extend([person, -person]);
                b.extend([robot, -robot]);
            }
            let turn = crate::geom::rigid_fit(&a, &b).matrix3;
            world
                .iter()
                .map(|seq| seq.iter().map(|f| in_hand_frame(f).map(|p| turn * (p - rest_keypoints[0]))).collect())
                .collect()
        };
        reports.push(super::eval::optimality_gap(mode, &solver, &motion, &rest, 24).unwrap());
    }
    println!("{}", super::eval::format_gaps(&reports));
    for r in &reports {
        let line: Vec<String> = r.per_frame.iter().map(|g| format!("{:.0}", 1e3 * g)).collect();
        println!("{} gaps (mm) by frame: {}", r.mode, line.join(" "));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Left-hand captures retarget like right-hand ones: the true hand joints of the bundled left
/// scenes, onto the mirror image of each bundled (right) robot hand, leave residuals like a right
/// scene's on the right hand; onto the right hand as it is they fit worse (issue 23: 27.9 mm
/// mean on `leap_right` before, with no warning).
#[test]
fn left_hand_scenes_retarget_onto_the_mirrored_hand_with_right_hand_residuals() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let work = std::env::temp_dir().join(format!("vm-left-scenes-{}", std::process::id()));
    let joints_of = |name: &str| {
        let scene = crate::synth::Scene::find(name).unwrap();
        let out = work.join(name);
        let _ = crate::synth::synthesize(&crate::gpu::Backend::Cpu, &scene, &out, None).unwrap();
        (scene.hand.side == crate::capture::Side::Left, read_joint_frames(&out.join("truth/hand_joints.npy")).unwrap())
    };
    let scenes = [joints_of("bottle_lift"), joints_of("ball_grasp_left_wild"), joints_of("soap_lift_left")];
    assert_eq!(scenes.iter().map(|s| s.0).collect::<Vec<_>>(), [false, true, true]);
    let mean_residual = |hand: &Hand, frames: &[Option<[DVec3; 21]>]| {
        let scaling = Retargeter::suggested_scaling(hand).unwrap();
        let solver =
            Retargeter::for_hand(hand, RetargetOptions { scaling_factor: scaling, ..Default::default() }).unwrap();
        let rest = solver.model().configuration(&Default::default()).unwrap();
        let errors: Vec<f64> =
            solver.solve_sequence(frames, &rest).unwrap().iter().flatten().flat_map(|s| s.errors.clone()).collect();
        errors.iter().sum::<f64>() / errors.len() as f64
    };
    for name in Hand::bundled_names() {
        let right = Hand::bundled(name, &options).unwrap();
        let right_scene = mean_residual(&right, &scenes[0].1);
        for (left, frames) in &scenes[1..] {
            let (chosen, note) = hand_for_side(&right, *left);
            assert!(note.is_some() && chosen.is_left() == Some(true));
            let (mirrored, unmirrored) = (mean_residual(&chosen, frames), mean_residual(&right, frames));
            println!(
                "{name}: right scene {:.1} mm; left scene on the mirrored hand {:.1} mm, on the right hand {:.1} mm",
                1e3 * right_scene,
                1e3 * mirrored,
                1e3 * unmirrored
            );
            assert!(mirrored < 1.3 * right_scene, "{name}: {mirrored} against a right scene's {right_scene}");
            assert!(
                unmirrored > 1.15 * mirrored,
                "{name}: the unmirrored hand fits as well ({unmirrored} against {mirrored})"
            );
        }
    }
    std::fs::remove_dir_all(&work).unwrap();
}
