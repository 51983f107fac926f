//! `vm-engine eval contactopt`: ContactOpt on true grasps with injected reconstruction error.
//!
//! Each bundled scene's synthesized grasp (the human hand at t2, touching the object) is damaged
//! the ways a reconstruction damages grasps, then refined with the true grasp's contact maps as
//! targets (what a perfect DeepContact would predict) and, separately, with the built-in
//! estimate:
//!
//! * `offset`: the wrist moved 1–2 cm in a random direction (and turned up to 5°);
//! * `penetration`: the wrist pushed towards the object until the deepest hand point is 5–10 mm
//!   inside.
//!
//! Measures, before and after: the median depth of penetrating hand points, the deepest one, and
//! the median gap of the hand points the true grasp has in contact.

use glam::{DAffine3, DQuat, DVec3, Vec3};
use serde::Serialize;

use super::{ContactOptOptions, ContactProblem, HandGeometry, ObjectGeometry, estimate_targets, optimize};
use crate::error::{Error, Result};
use crate::geom::grid::SurfaceIndex;
use crate::geom::sampling::sample_surface;
use crate::human::{HandShape, HumanHand};
use crate::kernels::contact::{ContactModel, ContactSet, contact_maps};
use crate::linalg::median;
use crate::rng::Rng;
use crate::synth::Scene;

/// A scene's true grasp at t2: the hand, its configuration, the object (prepared, samples in its
/// rest frame) and its world pose, and the grasp's own contact maps (ContactOpt's capsule model).
pub struct TrueGrasp {
    /// The scene's human hand model.
    pub hand: HumanHand,
    /// The hand's configuration at t2.
    pub q: Vec<f64>,
    /// The object, 2048 samples.
    pub object: ObjectGeometry,
    /// The object's pose at t2.
    pub world_T_object: DAffine3,
    /// Contact per object sample.
    pub object_contact: Vec<f32>,
    /// Contact per hand point (the hand's 800 surface points).
    pub hand_contact: Vec<f32>,
}

impl TrueGrasp {
    /// The refinement problem of this grasp on `hand` (points of this grasp's hand model) with
    /// the grasp's own contact maps as targets.
    pub fn problem<'a>(&'a self, hand: &'a HandGeometry<'a>) -> ContactProblem<'a> {
        ContactProblem {
            hand,
            object: &self.object,
            world_T_object: self.world_T_object,
            object_targets: &self.object_contact,
            hand_targets: &self.hand_contact,
        }
    }
}

/// The grasp `scene`'s script closes at t2 (solved as `synth` solves it).
pub fn true_grasp(scene: &Scene) -> Result<TrueGrasp> {
    let object = crate::geom::objects::bundled_object(&scene.object.name)?;
    let (lo, hi) = object.mesh.bounds();
    let world_T_rest = scene.object.world_T_rest();
    let dense = SurfaceIndex::new(
        sample_surface(&object.mesh, 20_000, &mut Rng::new(1))
            .into_iter()
            .map(|s| s.transformed(&world_T_rest))
            .collect(),
        object.mesh.total_area(),
    )?;
    let hand = HumanHand::new(&HandShape::default().scaled(scene.hand.scale), scene.hand.side)?;
    let motion = crate::synth::motion::script(scene, &hand, &dense, &world_T_rest, f64::from(hi.z - lo.z))?;
    let q = motion.hand_q[motion.t2].clone();
    let geometry = ObjectGeometry::from_mesh(&object.mesh, super::OBJECT_POINTS, 2, &scene.object.name)?;
    let surface = hand.surface(super::HAND_POINTS)?;
    let poses = hand.model.forward(&q);
    let hand_points: Vec<Vec3> = surface
        .iter()
        .map(|p| poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3()).as_vec3())
        .collect();
    let placed: Vec<_> = geometry.surface.points.iter().map(|s| s.transformed(&world_T_rest)).collect();
    let positions: Vec<Vec3> = placed.iter().map(|s| s.position).collect();
    let normals: Vec<Vec3> = placed.iter().map(|s| s.normal).collect();
    let mut set = ContactSet::new();
    set.push(&hand_points, &positions, &normals)?;
    let maps = contact_maps(&crate::gpu::Backend::Cpu, &set, &ContactModel::CONTACTOPT)?;
    Ok(TrueGrasp {
        hand,
        q,
        object: geometry,
        world_T_object: world_T_rest,
        object_contact: maps.object.iter().map(|c| c.contact).collect(),
        hand_contact: maps.hand.iter().map(|c| c.contact).collect(),
    })
}

/// One damaged and refined grasp.
#[derive(Clone, Debug, Serialize)]
pub struct GraspCase {
    /// Scene name.
    pub scene: String,
    /// `offset` or `penetration`.
    pub damage: String,
    /// `true` (the true grasp's contact maps) or `estimate` (built-in, from the damaged grasp).
    pub targets: String,
    /// Wrist displacement applied, mm.
    pub shift_mm: f64,
    /// Median depth of penetrating hand points before, mm.
    pub penetration_before_mm: f64,
    /// … after, mm.
    pub penetration_after_mm: f64,
    /// Deepest hand point before, mm.
    pub max_penetration_before_mm: f64,
    /// … after, mm.
    pub max_penetration_after_mm: f64,
    /// Median gap of the true grasp's contact points (hand contact ≥ 0.5) before, mm.
    pub gap_before_mm: f64,
    /// … after, mm.
    pub gap_after_mm: f64,
}

/// Moves the wrist translation of `q` by `shift` (world frame).
fn shifted(q: &[f64], wrist: [usize; 6], shift: DVec3, turn: DQuat) -> Vec<f64> {
    let pose = crate::robot::wrist_pose(wrist.map(|i| q[i]));
    let (_, r, t) = pose.to_scale_rotation_translation();
    let mut out = q.to_vec();
    for (i, v) in
        wrist.into_iter().zip(crate::robot::wrist_values(&DAffine3::from_rotation_translation(turn * r, t + shift)))
    {
        out[i] = v;
    }
    out
}

/// `cases_per_kind` offset and penetration cases per scene, each refined with true and with
/// estimated targets under `options`; grasps run in parallel.
pub fn eval_grasps(
    scenes: &[Scene],
    options: &ContactOptOptions,
    cases_per_kind: usize,
    seed: u64,
) -> Result<Vec<GraspCase>> {
    use rayon::prelude::*;
    let per_scene: Vec<Vec<GraspCase>> = scenes
        .par_iter()
        .enumerate()
        .map(|(s, scene)| -> Result<Vec<GraspCase>> {
            let grasp = true_grasp(scene)?;
            let hand = HandGeometry::new(&grasp.hand.model, grasp.hand.surface(super::HAND_POINTS)?.as_ref().clone())?;
            let wrist = grasp.hand.model.wrist_indices().ok_or_else(|| Error::InvalidValue {
                what: "human hand model".into(),
                problem: "has no floating wrist".into(),
            })?;
            let true_problem = grasp.problem(&hand);
            let mut rng = Rng::new(seed.wrapping_add(1000 * s as u64));
            // Towards the object: from the wrist to the object's centre.
            let palm = crate::robot::wrist_pose(wrist.map(|i| grasp.q[i])).translation;
            let points = &grasp.object.surface.points;
            let centroid = points.iter().map(|p| p.position.as_dvec3()).sum::<DVec3>() / points.len() as f64;
            let centre = grasp.world_T_object.transform_point3(centroid);
            let inwards = (centre - palm).normalize_or_zero();
            let mut damaged = Vec::new();
            for _ in 0..cases_per_kind {
                let direction = DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize_or(DVec3::X);
                let axis = DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize_or(DVec3::Z);
                let size = 0.01 + 0.01 * f64::from(rng.next_f32());
                let turn = DQuat::from_axis_angle(axis, 5f64.to_radians() * f64::from(rng.next_f32()));
                damaged.push(("offset", size, shifted(&grasp.q, wrist, direction * size, turn)));
            }
            for _ in 0..cases_per_kind {
                // Bisect the push for a deepest point 5–10 mm inside.
                let depth = 0.005 + 0.005 * f64::from(rng.next_f32());
                let (mut lo, mut hi) = (0.0, 0.04);
                for _ in 0..30 {
                    let mid = 0.5 * (lo + hi);
                    let q = shifted(&grasp.q, wrist, inwards * mid, DQuat::IDENTITY);
                    let m = true_problem.measure(&q, options)?;
                    if m.max_penetration < depth {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                damaged.push(("penetration", hi, shifted(&grasp.q, wrist, inwards * hi, DQuat::IDENTITY)));
            }
            let truth_gap = |q: &[f64]| true_problem.measure(q, options).map(|m| m.median_contact_gap);
            let mut cases = Vec::new();
            for (k, (damage, size, q0)) in damaged.into_iter().enumerate() {
                let estimated = estimate_targets(&hand, &grasp.object, &grasp.world_T_object, &q0, 0.01)?;
                for (label, object_targets, hand_targets) in
                    [("true", &grasp.object_contact, &grasp.hand_contact), ("estimate", &estimated.0, &estimated.1)]
                {
                    if object_targets.iter().chain(hand_targets.iter()).all(|t| *t == 0.0) {
                        // The estimate sees no contact when the hand moved away: nothing to refine.
                        continue;
                    }
                    let problem = ContactProblem { object_targets, hand_targets, ..true_problem };
                    let result = optimize(&problem, &q0, options, seed + k as u64)?;
                    cases.push(GraspCase {
                        scene: scene.name.clone(),
                        damage: damage.into(),
                        targets: label.into(),
                        shift_mm: 1e3 * size,
                        penetration_before_mm: 1e3 * result.before.median_penetration,
                        penetration_after_mm: 1e3 * result.after.median_penetration,
                        max_penetration_before_mm: 1e3 * result.before.max_penetration,
                        max_penetration_after_mm: 1e3 * result.after.max_penetration,
                        // Gaps of the true contact points, whatever the targets were.
                        gap_before_mm: 1e3 * truth_gap(&q0)?,
                        gap_after_mm: 1e3 * truth_gap(&result.q)?,
                    });
                }
            }
            Ok(cases)
        })
        .collect::<Result<_>>()?;
    Ok(per_scene.into_iter().flatten().collect())
}

/// The Markdown table of `cases`: medians per damage and target source, then all.
pub fn table(cases: &[GraspCase]) -> String {
    let mut table = crate::table::Table::new([
        "damage",
        "targets",
        "grasps",
        "median pen. mm before",
        "after",
        "max pen. mm before",
        "after",
        "contact gap mm before",
        "after",
    ]);
    let mut groups: Vec<(String, String)> = cases.iter().map(|c| (c.damage.clone(), c.targets.clone())).collect();
    groups.sort();
    groups.dedup();
    for (damage, targets) in groups {
        let group: Vec<&GraspCase> = cases.iter().filter(|c| c.damage == damage && c.targets == targets).collect();
        let m = |f: fn(&GraspCase) -> f64| median(group.iter().map(|c| f(c)).collect());
        table.row([
            damage,
            targets,
            group.len().to_string(),
            format!("{:.2}", m(|c| c.penetration_before_mm)),
            format!("{:.2}", m(|c| c.penetration_after_mm)),
            format!("{:.1}", m(|c| c.max_penetration_before_mm)),
            format!("{:.1}", m(|c| c.max_penetration_after_mm)),
            format!("{:.2}", m(|c| c.gap_before_mm)),
            format!("{:.2}", m(|c| c.gap_after_mm)),
        ]);
    }
    table.legend("medians over the grasps of each group; pen.: penetration depth; after: once ContactOpt refined it");
    table.to_string()
}
