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
//! Contact values are ContactOpt's capsule model ([`crate::kernels::contact`]). The gradient with
//! respect to every hand point is analytic (contact gradients, object-sample gradients scattered
//! to their nearest hand point, penetration along the normal) and reaches the configuration
//! through per-link forces and moments ([`crate::robot::RobotModel::gradient_from_link_forces`]),
//! so it works on any model with a floating wrist: the human hand model or a robot hand. Adam
//! (AMSGrad) steps the configuration, the wrist translation at `translation_scale` of the
//! learning rate as ContactOpt scales it, joints clamped into their limits. Restarts perturb the
//! wrist (σ translation and rotation) and keep the lowest final loss.
//!
//! Nearest points are exact within a reach of 3 cm (the capsule contact beyond is under 1/30):
//! [`ObjectGeometry`] and [`HandGeometry`] hold voxel tables of candidates
//! ([`crate::geom::grid::NearestField`]) built once per object and per hand, so an evaluation
//! costs a short list scan per point rather than a search (see `loss.rs`).
//!
//! Entry points: [`optimize`] (one grasp), [`optimize_batch`] (many: on the CPU in parallel, on a
//! GPU every restart in lockstep around one contact-kernel dispatch per iteration),
//! [`refine_trajectory`] (every frame of a trajectory's [t1, t2], human or robot hand, built-in or
//! file targets) and [`eval::eval_grasps`] (damaged true grasps, before/after).

use glam::{DAffine3, DQuat, DVec3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geom::grid::PointGrid;

pub mod eval;
mod lockstep;
mod loss;
mod terms;
mod trajectory;
use crate::kernels::contact::ContactModel;
use crate::rng::Rng;
pub use lockstep::{evaluate_batch, optimize_batch};
pub use loss::{HandGeometry, ObjectGeometry};
pub use trajectory::{
    CONTACTOPT_FILE, CONTACTOPT_FORMAT, FrameRefinement, HAND_POINTS, OBJECT_POINTS, RefinedHand, RefinedTrajectory,
    TargetSource, TrajectoryHand, refine_trajectory,
};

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

impl ContactOptOptions {
    /// The defaults for a rigid robot hand: ContactOpt's 2 mm allowance stands for the soft tissue
    /// of a human hand, which robot links lack, so 0.5 mm is allowed and penetration weighs 1000.
    /// On the bottle grasp retargeted onto LEAP this takes the deepest point from 11 to 3.5 mm
    /// further out than the soft defaults do, at the cost of wider gaps where the robot's fingers
    /// cannot all touch.
    pub fn rigid_hand() -> ContactOptOptions {
        ContactOptOptions { w_penetration: 1000.0, allowance: 0.0005, ..Default::default() }
    }
}

/// One grasp to refine: a prepared hand, a prepared object placed in the hand model's root
/// (world) frame, and target contact values for both.
#[derive(Clone, Copy, Debug)]
pub struct ContactProblem<'a> {
    /// The hand (model with a floating wrist, surface points, fields).
    pub hand: &'a HandGeometry<'a>,
    /// The object (samples in its own frame, fields).
    pub object: &'a ObjectGeometry,
    /// The object's pose in the hand model's root frame.
    pub world_T_object: DAffine3,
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
    /// Loss under `options` and measures (penetration, contact gap) at `q`, without optimising.
    /// Errors as [`optimize`].
    pub fn measure(&self, q: &[f64], options: &ContactOptOptions) -> Result<GraspMeasures> {
        self.validate(q)?;
        Ok(self.evaluate(q, options, None, true, &mut loss::Workspace::default()))
    }

    fn validate(&self, q: &[f64]) -> Result<()> {
        if self.hand.points.len() != self.hand_targets.len() {
            return Err(Error::ShapeMismatch {
                what: "hand contact targets".into(),
                expected: self.hand.points.len(),
                got: self.hand_targets.len(),
            });
        }
        if self.object.surface.points.len() != self.object_targets.len() {
            return Err(Error::ShapeMismatch {
                what: "object contact targets".into(),
                expected: self.object.surface.points.len(),
                got: self.object_targets.len(),
            });
        }
        if q.len() != self.hand.model.actuated_len() {
            return Err(Error::ShapeMismatch {
                what: "hand configuration".into(),
                expected: self.hand.model.actuated_len(),
                got: q.len(),
            });
        }
        if !self.world_T_object.is_finite() {
            return Err(Error::InvalidValue { what: "object pose".into(), problem: "is not finite".into() });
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
    hand: &HandGeometry,
    object: &ObjectGeometry,
    world_T_object: &DAffine3,
    q: &[f64],
    reach: f64,
) -> Result<(Vec<f32>, Vec<f32>)> {
    if q.len() != hand.model.actuated_len() || q.iter().any(|v| !v.is_finite()) {
        return Err(Error::InvalidValue {
            what: "hand configuration for the target estimate".into(),
            problem: format!("needs {} finite values, got {} ({q:?})", hand.model.actuated_len(), q.len()),
        });
    }
    let object_T_world = world_T_object.inverse();
    let poses = hand.model.forward(q);
    let positions: Vec<Vec3> = hand
        .points
        .iter()
        .map(|p| {
            (object_T_world * poses[p.link as usize]).transform_point3(Vec3::from(p.position).as_dvec3()).as_vec3()
        })
        .collect();
    let hand_targets = positions
        .iter()
        .map(|h| match object.surface.signed_distance(*h, (4.0 * reach) as f32) {
            Some(d) if f64::from(d) < reach => 1.0,
            _ => 0.0,
        })
        .collect();
    let grid = PointGrid::new(&positions, 0.01)?;
    let object_targets = object
        .surface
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
    let wrist = problem.prepare(q0)?;
    let limits = problem.hand.model.actuated_limits();
    let mut ws = loss::Workspace::default();
    let before = problem.evaluate(q0, options, None, true, &mut ws);
    let mut rng = Rng::new(seed);
    let mut finals = Vec::with_capacity(options.restarts.max(1));
    for restart in 0..options.restarts.max(1) {
        let mut q = restart_start(q0, wrist, restart, options, &mut rng);
        let mut adam = Adam::new(q.len());
        let mut gradient = vec![0.0; q.len()];
        for step in 1..=options.iterations {
            let measures = problem.evaluate(&q, options, Some(&mut gradient), false, &mut ws);
            check_finite(measures.loss, &gradient, restart, step)?;
            adam.step(&mut q, &gradient, options, wrist, &limits);
        }
        finals.push(q);
    }
    Ok(problem.best_of(finals, before, options, &mut ws))
}

impl<'a> ContactProblem<'a> {
    /// Validates the problem at `q0` and returns the hand's wrist indices.
    fn prepare(&self, q0: &[f64]) -> Result<[usize; 6]> {
        self.validate(q0)?;
        let model = self.hand.model;
        model.wrist_indices().ok_or_else(|| Error::InvalidValue {
            what: format!("robot {:?}", model.name),
            problem: "has no floating wrist (load it with floating_wrist)".into(),
        })
    }

    /// The restart with the lowest final loss (the first of equals), with measures before and
    /// after.
    fn best_of(
        &self,
        finals: Vec<Vec<f64>>,
        before: GraspMeasures,
        options: &ContactOptOptions,
        ws: &mut loss::Workspace<'a>,
    ) -> ContactOptResult {
        let mut best: Option<(f64, Vec<f64>)> = None;
        for q in finals {
            let loss = self.evaluate(&q, options, None, false, ws).loss;
            if best.as_ref().is_none_or(|(b, _)| loss < *b) {
                best = Some((loss, q));
            }
        }
        let (_, q) = best.expect("at least one restart");
        let after = self.evaluate(&q, options, None, true, ws);
        ContactOptResult { q, before, after }
    }
}

/// Where restart `restart` starts: `q0` itself for the first, else with the wrist turned about
/// its origin (σ `sigma_rotation` per axis) and shifted (σ `sigma_translation`).
fn restart_start(
    q0: &[f64],
    wrist: [usize; 6],
    restart: usize,
    options: &ContactOptOptions,
    rng: &mut Rng,
) -> Vec<f64> {
    let mut q = q0.to_vec();
    if restart > 0 {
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
    q
}

/// A non-finite loss or gradient ends the refinement with an error naming where.
fn check_finite(loss: f64, gradient: &[f64], restart: usize, step: usize) -> Result<()> {
    if !loss.is_finite() || gradient.iter().any(|g| !g.is_finite()) {
        return Err(Error::InvalidValue {
            what: "ContactOpt loss".into(),
            problem: format!("became non-finite at restart {restart}, iteration {step}"),
        });
    }
    Ok(())
}

/// Adam with AMSGrad's running maximum of the second moment, as ContactOpt steps: the wrist
/// translation at `translation_scale` of the learning rate, every entry clamped into its limits.
struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    v_max: Vec<f64>,
    steps: i32,
}

impl Adam {
    fn new(dof: usize) -> Adam {
        Adam { m: vec![0.0; dof], v: vec![0.0; dof], v_max: vec![0.0; dof], steps: 0 }
    }

    fn step(
        &mut self,
        q: &mut [f64],
        gradient: &[f64],
        options: &ContactOptOptions,
        wrist: [usize; 6],
        limits: &[(f64, f64)],
    ) {
        let (beta1, beta2, epsilon) = (0.9, 0.999, 1e-8);
        self.steps += 1;
        for i in 0..q.len() {
            self.m[i] = beta1 * self.m[i] + (1.0 - beta1) * gradient[i];
            self.v[i] = beta2 * self.v[i] + (1.0 - beta2) * gradient[i] * gradient[i];
            self.v_max[i] = self.v_max[i].max(self.v[i]);
            let m_hat = self.m[i] / (1.0 - beta1.powi(self.steps));
            let v_hat = self.v_max[i] / (1.0 - beta2.powi(self.steps));
            let scale = if wrist[..3].contains(&i) { options.translation_scale } else { 1.0 };
            let (lo, hi) = limits[i];
            q[i] = (q[i] - options.learning_rate * scale * m_hat / (v_hat.sqrt() + epsilon)).clamp(lo, hi);
        }
    }
}

/// [`optimize`] for many grasps on the CPU, one rayon task per grasp (grasp `g` seeded
/// `seed + g`); [`optimize_batch`] on [`crate::Backend::Cpu`].
fn optimize_batch_cpu(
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

/// Serializable [`GraspMeasures`] in millimetres.
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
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

#[cfg(test)]
mod tests;
