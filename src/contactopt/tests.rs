use super::*;
use crate::geom::sampling::sample_surface;
use crate::human::{HandShape, HumanHand, Side};
use crate::kernels::contact::{ContactSet, contact_maps};
use crate::synth::Scene;

/// The true grasp of a bundled scene at t2 (human hand touching the object), the object's samples
/// in the world, and the contact maps of that grasp as targets.
fn true_grasp(scene: &str) -> (HumanHand, Vec<f64>, SurfaceIndex, Vec<f32>, Vec<f32>) {
    let scene = Scene::find(scene).unwrap();
    let object = crate::geom::objects::bundled_object(&scene.object.name).unwrap();
    let (lo, hi) = object.mesh.bounds();
    let world_T_rest = scene.object.world_T_rest();
    let place = |s: crate::geom::sampling::SurfacePoint| s.transformed(&world_T_rest);
    let dense = SurfaceIndex::new(
        sample_surface(&object.mesh, 20_000, &mut Rng::new(1)).into_iter().map(place).collect(),
        object.mesh.total_area(),
    )
    .unwrap();
    let hand = HumanHand::new(&HandShape::default().scaled(scene.hand.scale), Side::Right).unwrap();
    let motion = crate::synth::motion::script(&scene, &hand, &dense, &world_T_rest, f64::from(hi.z - lo.z)).unwrap();
    let q = motion.hand_q[motion.t2].clone();
    let samples = SurfaceIndex::new(
        sample_surface(&object.mesh, 2048, &mut Rng::new(2)).into_iter().map(place).collect(),
        object.mesh.total_area(),
    )
    .unwrap();
    let surface = hand.surface(800).unwrap();
    let poses = hand.model.forward(&q);
    let hand_points: Vec<Vec3> = surface
        .iter()
        .map(|p| poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3()).as_vec3())
        .collect();
    let mut set = ContactSet::new();
    let positions: Vec<Vec3> = samples.points.iter().map(|s| s.position).collect();
    let normals: Vec<Vec3> = samples.points.iter().map(|s| s.normal).collect();
    set.push(&hand_points, &positions, &normals).unwrap();
    let maps = contact_maps(&crate::gpu::Backend::Cpu, &set, &ContactModel::CONTACTOPT).unwrap();
    let object_targets = maps.object.iter().map(|c| c.contact).collect();
    let hand_targets = maps.hand.iter().map(|c| c.contact).collect();
    (hand, q, samples, object_targets, hand_targets)
}

#[test]
fn injected_offsets_are_pushed_out_and_gaps_closed() {
    let (hand, truth, object, object_targets, hand_targets) = true_grasp("bottle_lift");
    let surface = hand.surface(800).unwrap();
    let problem = ContactProblem {
        model: &hand.model,
        hand: &surface,
        object: &object,
        object_targets: &object_targets,
        hand_targets: &hand_targets,
    };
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
    let (hand, truth, object, _, _) = true_grasp("can_grasp");
    let surface = hand.surface(800).unwrap();
    let tx = hand.model.actuated_names().iter().position(|n| *n == "wrist_tx").unwrap();
    let mut q0 = truth.clone();
    // can_grasp approaches at −10° yaw: −x pulls the hand 8 mm off the can.
    q0[tx] -= 0.008;
    let (object_targets, hand_targets) = estimate_targets(&hand.model, &surface, &object, &q0, 0.012).unwrap();
    assert!(hand_targets.iter().filter(|t| **t > 0.0).count() > 20);
    let problem = ContactProblem {
        model: &hand.model,
        hand: &surface,
        object: &object,
        object_targets: &object_targets,
        hand_targets: &hand_targets,
    };
    let result =
        optimize(&problem, &q0, &ContactOptOptions { iterations: 120, restarts: 1, ..Default::default() }, 2).unwrap();
    assert!(result.after.median_contact_gap < 0.5 * result.before.median_contact_gap, "{result:?}");
    // ContactOpt allows 2 mm of soft-tissue penetration; a few points of the coarse estimate go deeper.
    assert!(result.after.median_penetration <= 0.002 && result.after.max_penetration < 0.01, "{result:?}");
}

#[test]
fn degenerate_input_gives_clear_errors() {
    let (hand, q, object, object_targets, hand_targets) = true_grasp("can_grasp");
    let surface = hand.surface(800).unwrap();
    let zeros_o = vec![0.0; object_targets.len()];
    let zeros_h = vec![0.0; hand_targets.len()];
    let problem = ContactProblem {
        model: &hand.model,
        hand: &surface,
        object: &object,
        object_targets: &zeros_o,
        hand_targets: &zeros_h,
    };
    let err = optimize(&problem, &q, &ContactOptOptions::default(), 1).unwrap_err().to_string();
    assert!(err.contains("zero everywhere"), "{err}");
    let problem = ContactProblem {
        model: &hand.model,
        hand: &surface,
        object: &object,
        object_targets: &object_targets,
        hand_targets: &hand_targets,
    };
    let mut bad = q.clone();
    bad[7] = f64::NAN;
    assert!(optimize(&problem, &bad, &ContactOptOptions::default(), 1).unwrap_err().to_string().contains("not finite"));
    assert!(optimize(&problem, &q[..5], &ContactOptOptions::default(), 1).is_err());
}
