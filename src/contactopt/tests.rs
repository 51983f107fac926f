use super::eval::TrueGrasp;
use super::*;
use crate::human::HumanHand;
use crate::rng::Rng;
use crate::synth::Scene;

/// The true grasp of a bundled scene, its contact maps as targets.
fn true_grasp(scene: &str) -> TrueGrasp {
    eval::true_grasp(&Scene::find(scene).unwrap()).unwrap()
}

fn leap() -> crate::robot::Hand {
    crate::robot::Hand::bundled("leap", &crate::robot::LoadOptions { floating_wrist: true, ..Default::default() })
        .unwrap()
}

/// Position retargeting onto LEAP at its suggested scaling.
fn leap_retargeter(leap: &crate::robot::Hand) -> crate::retarget::Retargeter<'_> {
    let scaling = crate::retarget::Retargeter::suggested_scaling(leap).unwrap();
    let options = crate::retarget::RetargetOptions { scaling_factor: scaling, ..Default::default() };
    crate::retarget::Retargeter::for_hand(leap, options).unwrap()
}

fn human_geometry(hand: &HumanHand) -> HandGeometry<'_> {
    HandGeometry::new(&hand.model, hand.surface(800).unwrap().as_ref().clone()).unwrap()
}

#[test]
fn injected_offsets_are_pushed_out_and_gaps_closed() {
    let grasp = true_grasp("bottle_lift");
    let (hand, truth) = (&grasp.hand, &grasp.q);
    let geometry = human_geometry(hand);
    let problem = grasp.problem(&geometry);
    let options = ContactOptOptions { iterations: 150, restarts: 2, ..Default::default() };
    let names = hand.model.actuated_names();
    let tx = names.iter().position(|n| *n == "wrist_tx").unwrap();
    // The bottle scene approaches along +x: +x pushes the hand into the bottle, −x pulls it away.
    for (shift, label) in [(0.012, "penetrating"), (-0.015, "floating")] {
        let mut q0 = truth.clone();
        q0[tx] += shift;
        let result = optimize(&problem, &q0, &options, 5).unwrap();
        eprintln!("{label}: before {:?}\n after {:?}", result.before, result.after);
        assert!(result.after.loss < result.before.loss);
        assert!(result.after.median_penetration <= 0.002, "{label}: {:?}", result.after);
        assert!(result.after.median_contact_gap <= 0.002, "{label}: {:?}", result.after);
    }
}

#[test]
fn the_built_in_target_estimate_closes_a_floating_grasp() {
    let grasp = true_grasp("can_grasp");
    let (hand, truth) = (&grasp.hand, &grasp.q);
    let geometry = human_geometry(hand);
    let tx = hand.model.actuated_names().iter().position(|n| *n == "wrist_tx").unwrap();
    let mut q0 = truth.clone();
    // can_grasp approaches at −10° yaw: −x pulls the hand 8 mm off the can.
    q0[tx] -= 0.008;
    let (object_targets, hand_targets) =
        estimate_targets(&geometry, &grasp.object, &grasp.world_T_object, &q0, 0.012).unwrap();
    assert!(hand_targets.iter().filter(|t| **t > 0.0).count() > 20);
    let problem =
        ContactProblem { object_targets: &object_targets, hand_targets: &hand_targets, ..grasp.problem(&geometry) };
    let result =
        optimize(&problem, &q0, &ContactOptOptions { iterations: 120, restarts: 1, ..Default::default() }, 2).unwrap();
    assert!(result.after.median_contact_gap < 0.5 * result.before.median_contact_gap, "{result:?}");
    // ContactOpt allows 2 mm of soft-tissue penetration; a few points of the coarse estimate go deeper.
    assert!(result.after.median_penetration <= 0.002 && result.after.max_penetration < 0.01, "{result:?}");
}

#[test]
fn degenerate_input_gives_clear_errors() {
    let grasp = true_grasp("can_grasp");
    let q = &grasp.q;
    let geometry = human_geometry(&grasp.hand);
    let zeros_o = vec![0.0; grasp.object_contact.len()];
    let zeros_h = vec![0.0; grasp.hand_contact.len()];
    let mut problem = ContactProblem { object_targets: &zeros_o, hand_targets: &zeros_h, ..grasp.problem(&geometry) };
    let err = optimize(&problem, q, &ContactOptOptions::default(), 1).unwrap_err().to_string();
    assert!(err.contains("zero everywhere"), "{err}");
    problem.object_targets = &grasp.object_contact;
    problem.hand_targets = &grasp.hand_contact;
    let mut bad = q.clone();
    bad[7] = f64::NAN;
    assert!(optimize(&problem, &bad, &ContactOptOptions::default(), 1).unwrap_err().to_string().contains("not finite"));
    assert!(optimize(&problem, &q[..5], &ContactOptOptions::default(), 1).is_err());
}

/// The bottle grasp retargeted onto LEAP: the penetration retargeting adds, then ContactOpt on
/// the robot's own joints.
#[test]
fn refines_a_retargeted_robot_grasp_on_its_own_joints() {
    let grasp = true_grasp("bottle_lift");
    let leap = leap();
    let solver = leap_retargeter(&leap);
    let rest = leap.model.configuration(&Default::default()).unwrap();
    let q0 = solver.solve_first(&grasp.hand.keypoints(&grasp.q), &rest).unwrap().q;
    let points = leap.model.surface_points(&crate::robot::SurfaceOptions { count: 800, ..Default::default() }).unwrap();
    let geometry = HandGeometry::new(&leap.model, points.as_ref().clone()).unwrap();
    let (object_targets, hand_targets) =
        estimate_targets(&geometry, &grasp.object, &grasp.world_T_object, &q0, 0.01).unwrap();
    let problem =
        ContactProblem { object_targets: &object_targets, hand_targets: &hand_targets, ..grasp.problem(&geometry) };
    // The shipping schedule (250 iterations × 8 restarts): a shortened one ends near the 2 mm
    // bound on the median, on one side or the other depending on rounding.
    let options = ContactOptOptions::rigid_hand();
    let result = optimize(&problem, &q0, &options, 3).unwrap();
    eprintln!("LEAP on the bottle: before {:?}\n after {:?}", result.before, result.after);
    // Retargeting a human grasp onto the larger LEAP hand sinks its fingers centimetres deep.
    assert!(result.before.max_penetration > 0.015 && result.before.median_penetration > 0.005, "{result:?}");
    assert!(result.after.loss < result.before.loss);
    assert!(result.after.max_penetration < 0.3 * result.before.max_penetration, "{result:?}");
    assert!(result.after.median_penetration <= 0.002, "{result:?}");
    let limits = leap.model.actuated_limits();
    assert!(result.q.iter().zip(&limits).all(|(v, (lo, hi))| (*lo..=*hi).contains(v)));
}

/// Loss gradient against central differences of the loss, on a perturbed true grasp (the nearest
/// points are piecewise constant, so a step of 1e-6 rarely crosses a switch; the terms are summed
/// from single-precision values, so a much smaller step would measure their rounding).
#[test]
fn loss_gradient_matches_finite_differences() {
    let grasp = true_grasp("bottle_lift");
    let geometry = human_geometry(&grasp.hand);
    let problem = grasp.problem(&geometry);
    let options = ContactOptOptions::default();
    let mut rng = Rng::new(9);
    let mut ws = loss::Workspace::default();
    let (mut checked, mut agree) = (0, 0);
    for _ in 0..4 {
        let q: Vec<f64> = grasp.q.iter().map(|v| v + 0.01 * rng.normal()).collect();
        let mut gradient = vec![0.0; q.len()];
        let _ = problem.evaluate(&q, &options, Some(&mut gradient), false, &mut ws);
        let scale = gradient.iter().map(|g| g.abs()).fold(0.0, f64::max);
        for i in 0..q.len() {
            let h = 1e-6;
            let (mut plus, mut minus) = (q.clone(), q.clone());
            plus[i] += h;
            minus[i] -= h;
            let fd = (problem.evaluate(&plus, &options, None, false, &mut ws).loss
                - problem.evaluate(&minus, &options, None, false, &mut ws).loss)
                / (2.0 * h);
            checked += 1;
            if (fd - gradient[i]).abs() <= 1e-3 * scale + 1e-6 {
                agree += 1;
            } else {
                eprintln!("joint {i}: analytic {} vs finite difference {fd}", gradient[i]);
            }
        }
    }
    assert!(agree as f64 >= 0.95 * checked as f64, "{agree} of {checked} entries agree");
}

/// The loss of `problem` at `q` from every hand–object pair (no fields, spheres or boxes), the
/// nearest points cut at the same reaches: what the fast path must reproduce.
fn brute_force_loss(problem: &ContactProblem, q: &[f64], options: &ContactOptOptions) -> f64 {
    use crate::kernels::contact::contact_value;
    let object_T_world = problem.world_T_object.inverse();
    let poses = problem.hand.model.forward(q);
    let hand: Vec<glam::DVec3> = problem
        .hand
        .points
        .iter()
        .map(|p| (object_T_world * poses[p.link as usize]).transform_point3(Vec3::from(p.position).as_dvec3()))
        .collect();
    let samples = &problem.object.surface.points;
    let asymmetric = |target: f64, value: f64| {
        let delta = target - value;
        (delta + options.asymmetry * delta.max(0.0)).abs()
    };
    let nearest = |from: Vec3, to: &mut dyn Iterator<Item = Vec3>, reach: f32| {
        to.enumerate()
            .map(|(i, p)| (i, p.distance_squared(from)))
            .filter(|(_, d2)| *d2 <= reach * reach)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| i)
    };
    let (n_hand, n_object) = (hand.len() as f64, samples.len() as f64);
    let mut loss = 0.0;
    for (k, h) in hand.iter().enumerate() {
        let target = f64::from(problem.hand_targets[k]);
        let Some(i) = nearest(h.as_vec3(), &mut samples.iter().map(|s| s.position), loss::REACH_HAND) else {
            loss += options.w_hand / n_hand * asymmetric(target, 0.0);
            continue;
        };
        let (o, n) = (samples[i].position.as_dvec3(), samples[i].normal.as_dvec3());
        loss += options.w_hand / n_hand * asymmetric(target, contact_value(&options.model, *h, o, n).0);
        loss += options.w_penetration / n_hand * (-(*h - o).dot(n) - options.allowance).max(0.0);
    }
    for (i, s) in samples.iter().enumerate() {
        let target = f64::from(problem.object_targets[i]);
        let value = nearest(s.position, &mut hand.iter().map(|h| h.as_vec3()), loss::REACH_OBJECT)
            .map_or(0.0, |k| contact_value(&options.model, hand[k], s.position.as_dvec3(), s.normal.as_dvec3()).0);
        loss += options.w_object / n_object * asymmetric(target, value);
    }
    loss
}

/// The nearest-point structures (fields with pruned lists, link boxes, clusters)
/// change the cost of an evaluation, not its value: the loss equals the all-pairs one at the true
/// grasp, near it and a few centimetres off, where most points are out of reach.
#[test]
fn loss_matches_the_all_pairs_evaluation() {
    let grasp = true_grasp("bottle_lift");
    let geometry = human_geometry(&grasp.hand);
    let problem = grasp.problem(&geometry);
    let options = ContactOptOptions::default();
    let names = grasp.hand.model.actuated_names();
    let tx = names.iter().position(|n| *n == "wrist_tx").unwrap();
    let mut rng = Rng::new(21);
    let mut ws = loss::Workspace::default();
    for (trial, spread) in [0.0, 0.02, 0.05, 0.05].into_iter().enumerate() {
        let mut q: Vec<f64> = grasp.q.iter().map(|v| v + spread * rng.normal()).collect();
        if trial == 3 {
            q[tx] -= 0.03;
        }
        let fast = problem.evaluate(&q, &options, None, false, &mut ws).loss;
        let brute = brute_force_loss(&problem, &q, &options);
        // The terms run in single precision on offsets formed in double (`terms.rs`); the
        // all-pairs loss in double throughout.
        assert!((fast - brute).abs() <= 1e-7 * brute.abs().max(1.0), "trial {trial}: {fast} vs all pairs {brute}");
    }
}

/// The CLI's path: a synthesized capture, reconstructed, refined on the human hand, retargeted
/// to LEAP and refined on the robot's joints, then with targets from a file; bad target files
/// are refused with the file named.
#[test]
fn refines_reconstructed_trajectories_on_human_and_robot_hands() {
    let root = std::env::temp_dir().join(format!("vm-engine-contactopt-{}", std::process::id()));
    let (capture, traj, robot) = (root.join("capture"), root.join("traj"), root.join("robot"));
    let backend = crate::gpu::Backend::Cpu;
    crate::synth::synthesize(&backend, &Scene::find("bottle_lift").unwrap(), &capture, None).unwrap();
    crate::recon::reconstruct(&backend, &capture, &Default::default()).unwrap().write(&traj).unwrap();
    let video = crate::recon::Trajectory::read(&traj).unwrap();
    let options = ContactOptOptions { iterations: 40, restarts: 1, ..Default::default() };
    let estimate = TargetSource::Estimate { reach: 0.01 };
    let refine = |hand: TrajectoryHand, options: &ContactOptOptions, targets: &TargetSource| {
        refine_trajectory(&backend, &video, hand, options, targets)
    };
    let human = refine(TrajectoryHand::Human, &options, &estimate).unwrap();
    assert!(!human.frames.is_empty());
    let median = |v: Vec<f64>| {
        let mut v = v;
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let before = median(human.frames.iter().map(|f| f.before.loss).collect());
    let after = median(human.frames.iter().map(|f| f.after.loss).collect());
    assert!(after < before, "{before} -> {after}");
    assert_eq!(human.medians().1.loss, after);
    // The folder reads back as written: the joints of every frame of [t1, t2].
    human.write(&root.join("human_opt")).unwrap();
    let read = RefinedTrajectory::read(&root.join("human_opt")).unwrap();
    assert_eq!(
        (read.kind, read.t1, read.t2, read.q.len()),
        (Some(RefinedHand::Human), video.t1, video.t2, video.t2 - video.t1 + 1)
    );
    assert_eq!(read.q, human.q);
    assert_eq!(read.frames.len(), human.frames.len());

    let leap = leap();
    let solver = leap_retargeter(&leap);
    let joints = crate::retarget::retarget_trajectory(&solver, &video).unwrap();
    joints.write(&robot).unwrap();
    let joints = crate::retarget::RobotTrajectory::read(&robot).unwrap();
    let on_robot = TrajectoryHand::Robot { model: &leap.model, joints: &joints };
    let rigid = ContactOptOptions { iterations: 40, restarts: 1, ..ContactOptOptions::rigid_hand() };
    let refined = refine(on_robot, &rigid, &estimate).unwrap();
    let deepest = |r: &[FrameRefinement], after: bool| {
        median(r.iter().map(|f| if after { f.after.max_penetration_mm } else { f.before.max_penetration_mm }).collect())
    };
    assert!(deepest(&refined.frames, true) < deepest(&refined.frames, false), "{refined:?}");
    refined.write(&root.join("robot_opt")).unwrap();
    assert!(root.join("robot_opt/robot_q_opt.npy").exists());
    assert_eq!(RefinedTrajectory::read(&root.join("robot_opt")).unwrap().kind, Some(RefinedHand::Robot));

    // Targets from a file: contact 1 on the object samples nearest the hand's in the estimate, 0
    // elsewhere, given once for every frame.
    let object = ObjectGeometry::from_mesh(&video.object_mesh, 500, 7, "test").unwrap();
    let targets = root.join("targets");
    std::fs::create_dir_all(&targets).unwrap();
    let flat: Vec<f32> = object.surface.points.iter().flat_map(|s| s.position.to_array()).collect();
    crate::io::write_npy_f32(&targets.join("object_points.npy"), &[500, 3], &flat).unwrap();
    let contact: Vec<f32> = object.surface.points.iter().map(|s| if s.position.z > 0.0 { 1.0 } else { 0.0 }).collect();
    crate::io::write_npy_f32(&targets.join("object_contact.npy"), &[500], &contact).unwrap();
    let from_file = TargetSource::File(targets.clone());
    let given = refine(TrajectoryHand::Human, &options, &from_file).unwrap();
    assert_eq!(given.frames.len(), human.frames.len());
    // Wrong shapes, values and frames name the file.
    crate::io::write_npy_f32(&targets.join("object_contact.npy"), &[499], &contact[..499]).unwrap();
    let err = refine(TrajectoryHand::Human, &options, &from_file).unwrap_err();
    assert!(err.to_string().contains("object_contact.npy"), "{err}");
    let shifted: Vec<f32> = flat.iter().map(|v| v + 0.05).collect();
    crate::io::write_npy_f32(&targets.join("object_points.npy"), &[500, 3], &shifted).unwrap();
    crate::io::write_npy_f32(&targets.join("object_contact.npy"), &[500], &contact).unwrap();
    let err = refine(TrajectoryHand::Human, &options, &from_file).unwrap_err();
    assert!(err.to_string().contains("object_points.npy") && err.to_string().contains("frame"), "{err}");
    // Joints of another trajectory (fewer frames) are refused, naming the robot.
    let mut short = joints.clone();
    short.q.truncate(7);
    short.frames.truncate(7);
    let err = refine(TrajectoryHand::Robot { model: &leap.model, joints: &short }, &rigid, &estimate).unwrap_err();
    assert!(err.to_string().contains("7 frames") && err.to_string().contains(&joints.robot), "{err}");
    // A ContactOpt folder without its joint file is a clear error.
    std::fs::remove_file(root.join("robot_opt/robot_q_opt.npy")).unwrap();
    let err = RefinedTrajectory::read(&root.join("robot_opt")).unwrap_err().to_string();
    assert!(err.contains("contactopt.json") && err.contains("robot_q_opt.npy"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

/// The eval's damage on two scenes, shortened schedule: with the true grasp's contact maps as
/// targets, penetration and contact gaps come back under 2 mm.
#[test]
fn damaged_true_grasps_are_repaired() {
    let scenes = [Scene::find("bottle_lift").unwrap(), Scene::find("box_push").unwrap()];
    let options = ContactOptOptions { iterations: 120, restarts: 2, ..Default::default() };
    let cases = eval::eval_grasps(&scenes, &options, 1, 5).unwrap();
    eprintln!("{}", eval::table(&cases));
    let repaired: Vec<_> = cases.iter().filter(|c| c.targets == "true").collect();
    assert_eq!(repaired.len(), 4);
    for case in repaired {
        assert!(case.max_penetration_before_mm > 2.0 || case.gap_before_mm > 5.0, "{case:?}");
        assert!(case.penetration_after_mm <= 2.0 && case.gap_after_mm <= 2.0, "{case:?}");
    }
}
