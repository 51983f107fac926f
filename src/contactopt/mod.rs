//! ContactOpt: refine a grasp so that it touches where it should and does not penetrate.
//!
//! The optimised variables are a hand model's configuration (the human hand model, or a robot
//! hand: floating wrist plus fingers). Per iteration, for the hand's surface points placed by
//! forward kinematics and the object's surface samples (components.md §3):
//!
//! * object term: for each object sample, Δ = target − contact, cost `|Δ + asym · ReLU(Δ)|` (missing
//!   contact costs `1 + asym` times more than extra contact), mean over samples;
//! * hand term: the same on the hand points, weight `w_hand`;
//! * penetration: for each hand point, its signed distance `d` along the nearest object sample's
//!   normal, cost `ReLU(−d − allowance)` mean over hand points, weight `w_penetration`.
//!
//! Contact values are ContactOpt's capsule model ([`crate::kernels::contact`]); the gradient with
//! respect to every hand point is analytic (contact gradients, object-sample gradients scattered to
//! their nearest hand point, penetration along the normal) and reaches the configuration through
//! the surface points' Jacobians ([`RobotModel::points_jacobian`]). Adam (AMSGrad) steps the
//! configuration, the wrist translation at `translation_scale` of the learning rate as ContactOpt
//! scales it, joints clamped into their limits. Restarts perturb the wrist (σ translation and
//! rotation) and keep the lowest final loss. Nearest points come from uniform grids (objects once,
//! the hand every iteration), exact, so the CPU cost per iteration grows with the points near each
//! other rather than with their product.

use glam::{DAffine3, DQuat, DVec3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geom::grid::{PointGrid, SurfaceIndex};

mod loss;
use crate::kernels::contact::ContactModel;
use crate::kernels::kinematics::PointOnLink;
use crate::rng::Rng;
use crate::robot::RobotModel;

/// ContactOpt's schedule and weights (its "image split" defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct ContactOptOptions {
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Iterations per restart.
    pub iterations: usize,
    /// Restarts (the first unperturbed).
    pub restarts: usize,
    /// Wrist translation perturbation σ, metres.
    pub sigma_translation: f64,
    /// Wrist rotation perturbation σ, radians.
    pub sigma_rotation: f64,
    /// Learning-rate factor of the wrist translation (ContactOpt's `w_opt_trans`).
    pub translation_scale: f64,
    /// Missing contact costs `1 + asym` times extra contact.
    pub asymmetry: f64,
    /// Object term weight.
    pub w_object: f64,
    /// Hand term weight.
    pub w_hand: f64,
    /// Penetration weight.
    pub w_penetration: f64,
    /// Penetration allowed without cost, metres.
    pub allowance: f64,
    /// The contact model.
    pub model: ContactModel,
}

impl Default for ContactOptOptions {
    fn default() -> Self {
        ContactOptOptions {
            learning_rate: 0.01,
            iterations: 250,
            restarts: 8,
            sigma_translation: 0.02,
            sigma_rotation: 5f64.to_radians(),
            translation_scale: 0.3,
            asymmetry: 2.0,
            w_object: 1.0,
            w_hand: 2.5,
            w_penetration: 320.0,
            allowance: 0.002,
            model: ContactModel::CONTACTOPT,
        }
    }
}

/// One grasp to refine: the hand model and its surface points, the object's surface samples in
/// the hand model's root (world) frame, and target contact values for both.
#[derive(Clone, Debug)]
pub struct ContactProblem<'a> {
    /// The hand model (with a floating wrist).
    pub model: &'a RobotModel,
    /// Hand surface points on their links.
    pub hand: &'a [PointOnLink],
    /// Object surface samples (world frame) with outward normals.
    pub object: &'a SurfaceIndex,
    /// Target contact per object sample, 0…1.
    pub object_targets: &'a [f32],
    /// Target contact per hand point, 0…1.
    pub hand_targets: &'a [f32],
}

/// Loss parts and grasp measures at one configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GraspMeasures {
    /// Total loss.
    pub loss: f64,
    /// Deepest penetration of a hand point, metres (0 if none).
    pub max_penetration: f64,
    /// Median penetration depth over penetrating hand points, metres (0 if none).
    pub median_penetration: f64,
    /// Median gap (along the nearest object normal, 0 if inside) of the hand points whose target
    /// contact is ≥ 0.5, metres.
    pub median_contact_gap: f64,
}

/// The result of [`optimize`].
#[derive(Clone, Debug, PartialEq)]
pub struct ContactOptResult {
    /// The refined configuration.
    pub q: Vec<f64>,
    /// Measures before.
    pub before: GraspMeasures,
    /// Measures after.
    pub after: GraspMeasures,
}

impl ContactProblem<'_> {
    fn validate(&self, q: &[f64]) -> Result<()> {
        if self.hand.len() != self.hand_targets.len() {
            return Err(Error::ShapeMismatch {
                what: "hand contact targets".into(),
                expected: self.hand.len(),
                got: self.hand_targets.len(),
            });
        }
        if self.object.points.len() != self.object_targets.len() {
            return Err(Error::ShapeMismatch {
                what: "object contact targets".into(),
                expected: self.object.points.len(),
                got: self.object_targets.len(),
            });
        }
        if q.len() != self.model.actuated_len() {
            return Err(Error::ShapeMismatch {
                what: "hand configuration".into(),
                expected: self.model.actuated_len(),
                got: q.len(),
            });
        }
        if let Some(i) = q.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidValue {
                what: format!("hand configuration entry {i}"),
                problem: "is not finite".into(),
            });
        }
        for (what, targets) in [("object", self.object_targets), ("hand", self.hand_targets)] {
            if let Some(i) = targets.iter().position(|t| !(0.0..=1.0).contains(t)) {
                return Err(Error::InvalidValue {
                    what: format!("{what} contact target {i}"),
                    problem: format!("{} is not in 0..1", targets[i]),
                });
            }
        }
        if self.object_targets.iter().all(|t| *t == 0.0) && self.hand_targets.iter().all(|t| *t == 0.0) {
            return Err(Error::InvalidValue {
                what: "contact targets".into(),
                problem: "are zero everywhere: nothing to attract the hand (only penetration would be optimised); give targets or use the built-in estimate".into(),
            });
        }
        Ok(())
    }
}

/// ContactOpt's targets without DeepContact (documented estimate): the reconstructed grasp's own
/// proximity at `q`, extended so that small gaps close. A hand point's target is 1 where its
/// signed distance to the object (along the nearest sample's normal) is under `reach` (penetrating
/// points included: they must end up touching, not inside), else 0; an object sample's target is 1
/// where its nearest hand point is within `reach`, else 0. `reach` of about 1 cm closes the gaps a
/// reconstruction leaves without inventing contact elsewhere.
pub fn estimate_targets(
    model: &RobotModel,
    hand: &[PointOnLink],
    object: &SurfaceIndex,
    q: &[f64],
    reach: f64,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let poses = model.forward(q);
    let positions: Vec<Vec3> = hand
        .iter()
        .map(|p| poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3()).as_vec3())
        .collect();
    let hand_targets = positions
        .iter()
        .map(|h| match object.signed_distance(*h, (4.0 * reach) as f32) {
            Some(d) if f64::from(d) < reach => 1.0,
            _ => 0.0,
        })
        .collect();
    let grid = PointGrid::new(&positions, 0.01)?;
    let object_targets = object
        .points
        .iter()
        .map(|s| if grid.nearest(s.position, reach as f32).is_some() { 1.0 } else { 0.0 })
        .collect();
    Ok((object_targets, hand_targets))
}

/// Refines `q0` for `problem`: `options.restarts` runs of Adam from `q0` (the first as given, the
/// others with the wrist perturbed, seeded by `seed`), the lowest final loss kept.
///
/// Errors: shapes that disagree, a non-finite `q0`, targets outside 0…1 or zero everywhere, a
/// model without a floating wrist; a loss that turns non-finite is an error, never a NaN result.
pub fn optimize(
    problem: &ContactProblem,
    q0: &[f64],
    options: &ContactOptOptions,
    seed: u64,
) -> Result<ContactOptResult> {
    problem.validate(q0)?;
    let wrist = problem.model.wrist_indices().ok_or_else(|| Error::InvalidValue {
        what: format!("robot {:?}", problem.model.name),
        problem: "has no floating wrist (load it with floating_wrist)".into(),
    })?;
    let limits = problem.model.actuated_limits();
    let mut ws = loss::Workspace::new(problem)?;
    let before = problem.evaluate(q0, options, None, true, &mut ws);
    let mut rng = Rng::new(seed);
    let mut best: Option<(f64, Vec<f64>)> = None;
    let dof = q0.len();
    for restart in 0..options.restarts.max(1) {
        let mut q = q0.to_vec();
        if restart > 0 {
            // Perturb the wrist pose: rotation about the wrist origin, then translation.
            let current = crate::robot::wrist_pose(wrist.map(|i| q[i]));
            let (_, r, t) = current.to_scale_rotation_translation();
            let turn = DQuat::from_euler(
                glam::EulerRot::ZYX,
                options.sigma_rotation * rng.normal(),
                options.sigma_rotation * rng.normal(),
                options.sigma_rotation * rng.normal(),
            );
            let shift = DVec3::new(rng.normal(), rng.normal(), rng.normal()) * options.sigma_translation;
            let pose = DAffine3::from_rotation_translation(turn * r, t + shift);
            for (i, v) in wrist.into_iter().zip(crate::robot::wrist_values(&pose)) {
                q[i] = v;
            }
        }
        let (mut m, mut v, mut v_max) = (vec![0.0; dof], vec![0.0; dof], vec![0.0f64; dof]);
        let (beta1, beta2, epsilon) = (0.9, 0.999, 1e-8);
        let mut gradient = vec![0.0; dof];
        for step in 1..=options.iterations {
            let measures = problem.evaluate(&q, options, Some(&mut gradient), false, &mut ws);
            if !measures.loss.is_finite() || gradient.iter().any(|g| !g.is_finite()) {
                return Err(Error::InvalidValue {
                    what: "ContactOpt loss".into(),
                    problem: format!("became non-finite at restart {restart}, iteration {step}"),
                });
            }
            for i in 0..dof {
                m[i] = beta1 * m[i] + (1.0 - beta1) * gradient[i];
                v[i] = beta2 * v[i] + (1.0 - beta2) * gradient[i] * gradient[i];
                v_max[i] = v_max[i].max(v[i]);
                let m_hat = m[i] / (1.0 - beta1.powi(step as i32));
                let v_hat = v_max[i] / (1.0 - beta2.powi(step as i32));
                let scale = if wrist[..3].contains(&i) { options.translation_scale } else { 1.0 };
                let (lo, hi) = limits[i];
                q[i] = (q[i] - options.learning_rate * scale * m_hat / (v_hat.sqrt() + epsilon)).clamp(lo, hi);
            }
        }
        let loss = problem.evaluate(&q, options, None, false, &mut ws).loss;
        if best.as_ref().is_none_or(|(b, _)| loss < *b) {
            best = Some((loss, q));
        }
    }
    let (_, q) = best.expect("at least one restart");
    let after = problem.evaluate(&q, options, None, true, &mut ws);
    Ok(ContactOptResult { q, before, after })
}

/// [`optimize`] for many grasps at once, one rayon task per grasp (grasp `g` seeded `seed + g`):
/// what a batched run over a grasp dataset calls. Results are in input order, each its own
/// `Result` so that one bad grasp does not discard the others.
pub fn optimize_batch(
    problems: &[ContactProblem],
    q0: &[Vec<f64>],
    options: &ContactOptOptions,
    seed: u64,
) -> Result<Vec<Result<ContactOptResult>>> {
    if problems.len() != q0.len() {
        return Err(Error::ShapeMismatch {
            what: "grasp configurations".into(),
            expected: problems.len(),
            got: q0.len(),
        });
    }
    Ok(problems.par_iter().zip(q0).enumerate().map(|(g, (p, q))| optimize(p, q, options, seed + g as u64)).collect())
}

/// One refined frame of a trajectory.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FrameRefinement {
    /// Frame index.
    pub frame: usize,
    /// Penetration and gap before.
    pub before: Measures,
    /// … and after.
    pub after: Measures,
}

/// Serializable [`GraspMeasures`] in millimetres.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct Measures {
    /// Loss.
    pub loss: f64,
    /// Deepest penetration, mm.
    pub max_penetration_mm: f64,
    /// Median penetration of penetrating points, mm.
    pub median_penetration_mm: f64,
    /// Median gap of contact points, mm.
    pub median_contact_gap_mm: f64,
}

impl From<GraspMeasures> for Measures {
    fn from(m: GraspMeasures) -> Self {
        Measures {
            loss: m.loss,
            max_penetration_mm: 1e3 * m.max_penetration,
            median_penetration_mm: 1e3 * m.median_penetration,
            median_contact_gap_mm: 1e3 * m.median_contact_gap,
        }
    }
}

/// Refines every frame of [t1, t2] of the trajectory folder `dir` (from `vm-engine reconstruct`) on
/// its fitted human hand model with the built-in target estimate, and writes `out/`:
/// `contactopt.json` (per frame before/after) and `hand_q_opt.npy` (`(t2 − t1 + 1) × 26`).
pub fn refine_trajectory(
    dir: &std::path::Path,
    out: &std::path::Path,
    options: &ContactOptOptions,
) -> Result<Vec<FrameRefinement>> {
    use crate::geom::sampling::sample_surface;
    let summary_path = dir.join("trajectory.json");
    let text = std::fs::read_to_string(&summary_path).map_err(|e| Error::io(&summary_path, e))?;
    let summary: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::Format { path: summary_path.clone(), message: e.to_string() })?;
    let field = |key: &str| {
        summary
            .get(key)
            .cloned()
            .ok_or_else(|| Error::Format { path: summary_path.clone(), message: format!("no {key}") })
    };
    let (t1, t2) = (field("t1")?.as_u64().unwrap_or(0) as usize, field("t2")?.as_u64().unwrap_or(0) as usize);
    let scale = field("hand_scale")?.as_f64().unwrap_or(1.0);
    let side =
        if field("hand_side")?.as_str() == Some("left") { crate::human::Side::Left } else { crate::human::Side::Right };
    let hand = crate::human::HumanHand::new(&crate::human::HandShape::default().scaled(scale), side)?;
    let dof = hand.model.actuated_len();
    let (shape, q_all) = crate::io::read_npy_f32(&dir.join("hand_q.npy"))?;
    if shape.len() != 2 || shape[1] != dof || t2 >= shape[0] || t1 > t2 {
        return Err(Error::Format {
            path: dir.join("hand_q.npy"),
            message: format!("shape {shape:?} does not fit {dof} joints and frames {t1}..={t2}"),
        });
    }
    let (shape, poses) = crate::io::read_npy_f32(&dir.join("object_poses.npy"))?;
    if shape != [q_all.len() / dof, 4, 4] {
        return Err(Error::Format { path: dir.join("object_poses.npy"), message: format!("shape {shape:?}") });
    }
    let mesh = crate::geom::TriMesh::load(&dir.join("object.obj"))?;
    if !crate::geom::shapes::is_watertight(&mesh) {
        tracing::warn!(
            "{}: the object mesh is not watertight; penetration is measured against its samples' normals, which may be wrong near holes",
            dir.display()
        );
    }
    let samples = sample_surface(&mesh, 2048, &mut Rng::new(3));
    let surface = hand.surface(800)?;
    // Frames are independent problems: one rayon task each.
    let results: Vec<(Vec<f32>, Option<FrameRefinement>)> = (t1..=t2)
        .into_par_iter()
        .map(|frame| -> Result<(Vec<f32>, Option<FrameRefinement>)> {
            let q0: Vec<f64> = q_all[frame * dof..(frame + 1) * dof].iter().map(|v| f64::from(*v)).collect();
            if q0.iter().any(|v| !v.is_finite()) {
                return Ok((vec![f32::NAN; dof], None));
            }
            let rows: [[f64; 4]; 4] =
                std::array::from_fn(|r| std::array::from_fn(|c| f64::from(poses[frame * 16 + r * 4 + c])));
            let world_T_mesh = crate::geom::pose_from_rows(&rows);
            let placed = samples.iter().map(|s| s.transformed(&world_T_mesh)).collect();
            let object = SurfaceIndex::new(placed, mesh.total_area())?;
            let (object_targets, hand_targets) = estimate_targets(&hand.model, &surface, &object, &q0, 0.01)?;
            if object_targets.iter().chain(&hand_targets).all(|t| *t == 0.0) {
                // The hand is nowhere near the object in this frame: nothing to refine.
                return Ok((q0.iter().map(|v| *v as f32).collect(), None));
            }
            let problem = ContactProblem {
                model: &hand.model,
                hand: &surface,
                object: &object,
                object_targets: &object_targets,
                hand_targets: &hand_targets,
            };
            let result = optimize(&problem, &q0, options, frame as u64)?;
            Ok((
                result.q.iter().map(|v| *v as f32).collect(),
                Some(FrameRefinement { frame, before: result.before.into(), after: result.after.into() }),
            ))
        })
        .collect::<Result<_>>()?;
    let q_out: Vec<f32> = results.iter().flat_map(|(q, _)| q.iter().copied()).collect();
    let refined: Vec<FrameRefinement> = results.into_iter().filter_map(|(_, r)| r).collect();
    crate::io::write_dir_atomically(out, "contactopt.json", |staging| {
        let json = serde_json::to_string_pretty(&serde_json::json!({
            "format": "vm-engine contactopt 1",
            "t1": t1,
            "t2": t2,
            "joint_names": hand.model.actuated_names(),
            "frames": refined,
        }))
        .map_err(|e| Error::Format { path: staging.join("contactopt.json"), message: e.to_string() })?;
        crate::io::write_atomically(&staging.join("contactopt.json"), json.as_bytes())?;
        crate::io::write_npy_f32(&staging.join("hand_q_opt.npy"), &[t2 - t1 + 1, dof], &q_out)
    })?;
    Ok(refined)
}

#[cfg(test)]
mod tests;
