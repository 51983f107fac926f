//! From a predicted robot point cloud to joint values: DRO's last two steps.
//!
//! The network predicts where every point of the robot's canonical cloud ([`RobotCloud`]) lies
//! at the grasp (by multilateration from its distance matrix, [`crate::kernels::multilateration`]).
//! Each link is rigid, so its points' predicted positions give its pose by a least-squares rigid
//! fit of its canonical points (link frame) onto them ([`link_poses`]: Kabsch, by Horn's
//! quaternion method). The joints then come from the link poses ([`fit_joints`]): an iterative
//! linearised inverse kinematics whose every step is a small box-limited quadratic program.
//!
//! # The joint fit
//!
//! DRO's targets are the link frames' origins (plus "extra" frames beyond the fingertips, so
//! that the last joints are constrained). Here every fitted link gives two targets: its origin
//! and the centroid of its points, both carried by the fitted pose; the centroid does what DRO's
//! tip frames do without the URDF needing them. Each step minimises
//! `Σ_t ‖p_t(q) + J_t Δq − target_t‖` (the sum of unsquared distances, as DRO's convex program)
//! by one reweighted least-squares solve, weights `1 / max(‖r_t‖, ROBUST_FLOOR)`, subject to
//! `max(−max_step, lower − q) ≤ Δq ≤ min(max_step, upper − q)` ([`crate::linalg::box_qp`]).
//! DRO stops when `‖Δq‖ < 0.3`, which leaves millimetres on the table; here the fit runs until
//! the largest change is under [`JointFitOptions::tolerance`] or `max_iterations`.
//!
//! DRO starts from the random initial configuration its robot cloud was posed in. Here the
//! floating wrist starts where the fitted pose of the hand's root link puts it (when the root
//! link has points), and the fingers at the given start: the wrist then starts at the answer's
//! neighbourhood however the initial configuration was turned, and the fit only refines it.

use glam::{DAffine3, DVec3, Vec3};

use crate::error::{Error, Result};
use crate::robot::surface::{PointOnLink, SurfaceOptions};
use crate::robot::{RobotModel, WRIST_JOINTS, wrist_values};

/// Residuals under this (metres) weigh as if they were this long in the reweighted steps: the
/// sum of distances is not differentiable at zero.
const ROBUST_FLOOR: f64 = 1e-4;

/// A robot's canonical point cloud, split by link: the points DRO's distance matrix rows stand
/// for (the hand's surface points, [`RobotModel::surface_points`]; 512 for DRO).
#[derive(Clone, Debug)]
pub struct RobotCloud {
    /// The points, link frame, in row order of the distance matrix.
    pub points: Vec<PointOnLink>,
    /// Per link with points: the link and the indices of its points in `points`.
    pub links: Vec<(usize, Vec<usize>)>,
}

impl RobotCloud {
    /// `count` surface points of `model` (farthest-point sampled over the whole hand at its zero
    /// configuration, as [`RobotModel::surface_points`]). Errors as `surface_points`.
    pub fn new(model: &RobotModel, count: usize) -> Result<RobotCloud> {
        let points = model.surface_points(&SurfaceOptions { count, ..Default::default() })?;
        Ok(Self::from_points(points.to_vec()))
    }

    /// The cloud of given points (their link indices must be the model's).
    pub fn from_points(points: Vec<PointOnLink>) -> RobotCloud {
        let mut by_link: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for (i, p) in points.iter().enumerate() {
            by_link.entry(p.link as usize).or_default().push(i);
        }
        RobotCloud { points, links: by_link.into_iter().collect() }
    }

    /// Number of points (rows of the distance matrix).
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The points placed at configuration `q` (root frame of `model`, metres).
    pub fn posed(&self, model: &RobotModel, q: &[f64]) -> Vec<Vec3> {
        let poses = model.forward(q);
        self.points
            .iter()
            .map(|p| poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3()).as_vec3())
            .collect()
    }
}

/// Every link's pose from the predicted positions of its points: `(link, root_T_link)` for each
/// link of `cloud` with at least 3 points (a rigid fit needs 3; links with fewer are left out).
///
/// Errors: `predicted` not one position per cloud point, or not finite.
pub fn link_poses(cloud: &RobotCloud, predicted: &[Vec3]) -> Result<Vec<(usize, DAffine3)>> {
    if predicted.len() != cloud.len() {
        return Err(Error::ShapeMismatch {
            what: "predicted robot points (one per cloud point)".into(),
            expected: cloud.len(),
            got: predicted.len(),
        });
    }
    if let Some(i) = predicted.iter().position(|p| !p.is_finite()) {
        return Err(Error::InvalidValue { what: format!("predicted robot point {i}"), problem: "not finite".into() });
    }
    Ok(cloud
        .links
        .iter()
        .filter(|(_, members)| members.len() >= 3)
        .map(|(link, members)| {
            let local: Vec<DVec3> = members.iter().map(|&i| Vec3::from(cloud.points[i].position).as_dvec3()).collect();
            let placed: Vec<DVec3> = members.iter().map(|&i| predicted[i].as_dvec3()).collect();
            (*link, crate::geom::rigid_fit(&local, &placed))
        })
        .collect())
}

/// Settings of [`fit_joints`].
#[derive(Clone, Debug)]
pub struct JointFitOptions {
    /// Steps at most (DRO: 64).
    pub max_iterations: usize,
    /// Largest change of one joint per step, radians or metres (DRO: 0.5).
    pub max_step: f64,
    /// Stop when no joint changes by more than this in a step (radians or metres).
    pub tolerance: f64,
}

impl Default for JointFitOptions {
    fn default() -> Self {
        JointFitOptions { max_iterations: 64, max_step: 0.5, tolerance: 1e-6 }
    }
}

/// One target of the joint fit: a point fixed on a link (link frame) and where it should be
/// (root frame), metres.
#[derive(Clone, Copy, Debug)]
pub struct LinkTarget {
    /// The link.
    pub link: usize,
    /// The point on it, link frame.
    pub local: DVec3,
    /// Where it should be, root frame.
    pub target: DVec3,
}

/// What [`fit_joints`] found.
#[derive(Clone, Debug)]
pub struct JointFit {
    /// The configuration (actuated joints, [`RobotModel::actuated_names`] order), within limits.
    pub q: Vec<f64>,
    /// Steps taken.
    pub iterations: usize,
    /// Mean distance of the targets' points from their targets at `q`, metres.
    pub mean_error: f64,
}

/// The targets [`fit_joints`] takes from fitted link poses: each link's origin and its points'
/// centroid, carried by its pose.
pub fn link_targets(cloud: &RobotCloud, poses: &[(usize, DAffine3)]) -> Vec<LinkTarget> {
    let mut targets = Vec::with_capacity(2 * poses.len());
    for (link, pose) in poses {
        let members = &cloud.links.iter().find(|(l, _)| l == link).expect("a fitted link is a cloud link").1;
        let centroid = members.iter().map(|&i| Vec3::from(cloud.points[i].position).as_dvec3()).sum::<DVec3>()
            / members.len() as f64;
        targets.push(LinkTarget { link: *link, local: DVec3::ZERO, target: pose.translation });
        targets.push(LinkTarget { link: *link, local: centroid, target: pose.transform_point3(centroid) });
    }
    targets
}

/// The configuration whose link points best meet `targets`, from `start` (see the module docs).
/// `start` is clamped into the limits first.
///
/// Errors: `start` not one value per actuated joint, or not finite; no targets.
pub fn fit_joints(
    model: &RobotModel,
    targets: &[LinkTarget],
    start: &[f64],
    options: &JointFitOptions,
) -> Result<JointFit> {
    let n = model.actuated_len();
    if start.len() != n {
        return Err(Error::ShapeMismatch {
            what: "joint fit start configuration".into(),
            expected: n,
            got: start.len(),
        });
    }
    if start.iter().any(|v| !v.is_finite()) {
        return Err(Error::InvalidValue { what: "joint fit start configuration".into(), problem: "not finite".into() });
    }
    if targets.is_empty() {
        return Err(Error::Empty { what: "joint fit targets".into() });
    }
    let limits = model.actuated_limits();
    let mut q = start.to_vec();
    model.clamp(&mut q);
    let points: Vec<(usize, DVec3)> = targets.iter().map(|t| (t.link, t.local)).collect();
    let mut iterations = 0;
    for _ in 0..options.max_iterations {
        let (positions, jacobian) = model.points_jacobian(&q, &points);
        let (mut h, mut g) = (vec![0.0; n * n], vec![0.0; n]);
        for (t, (p, target)) in positions.iter().zip(targets).enumerate() {
            let residual = *p - target.target;
            let weight = 1.0 / residual.length().max(ROBUST_FLOOR);
            let rows = &jacobian[3 * t * n..3 * (t + 1) * n];
            for axis in 0..3 {
                let row = &rows[axis * n..(axis + 1) * n];
                for i in 0..n {
                    if row[i] == 0.0 {
                        continue;
                    }
                    g[i] += weight * row[i] * residual[axis];
                    for j in 0..n {
                        h[i * n + j] += weight * row[i] * row[j];
                    }
                }
            }
        }
        let lo: Vec<f64> = (0..n).map(|i| (limits[i].0 - q[i]).max(-options.max_step).min(0.0)).collect();
        let hi: Vec<f64> = (0..n).map(|i| (limits[i].1 - q[i]).min(options.max_step).max(0.0)).collect();
        let step = crate::linalg::box_qp(&h, &g, &lo, &hi, 1e-9);
        iterations += 1;
        let largest = step.iter().fold(0.0f64, |m, s| m.max(s.abs()));
        for (v, s) in q.iter_mut().zip(&step) {
            *v += s;
        }
        model.clamp(&mut q);
        if largest < options.tolerance {
            break;
        }
    }
    let poses = model.forward(&q);
    let mean_error = targets.iter().map(|t| poses[t.link].transform_point3(t.local).distance(t.target)).sum::<f64>()
        / targets.len() as f64;
    Ok(JointFit { q, iterations, mean_error })
}

/// A configuration read off fitted link poses: the wrist from the root link's pose (for a model
/// with a floating wrist), every other actuated joint whose child link was fitted from the
/// rotation (or, prismatic, the offset) between its parent's pose and its child's, clamped into
/// its limits. Joints whose child was not fitted keep their value in `start`; a parent that was
/// not fitted is placed by forward kinematics from its own parent.
pub fn configuration_from_link_poses(model: &RobotModel, poses: &[(usize, DAffine3)], start: &[f64]) -> Vec<f64> {
    let mut q = start.to_vec();
    let mut fitted: Vec<Option<DAffine3>> = vec![None; model.links.len()];
    for (link, pose) in poses {
        fitted[*link] = Some(*pose);
    }
    let wrist = model.wrist_indices();
    if let (Some(wrist), Some(root_joint)) = (wrist, model.joint_index(WRIST_JOINTS[5]))
        && let Some(pose) = fitted[model.joints[root_joint].child]
    {
        for (index, value) in wrist.iter().zip(wrist_values(&pose)) {
            q[*index] = value;
        }
    }
    let limits = model.actuated_limits();
    // Joints are in topological order: a parent's estimate is ready before its children's.
    let mut estimate = vec![DAffine3::IDENTITY; model.links.len()];
    estimate[model.root] = fitted[model.root].unwrap_or(DAffine3::IDENTITY);
    for joint in &model.joints {
        let parent_T_joint = estimate[joint.parent] * joint.origin;
        if let (crate::robot::JointSource::Actuated(i), Some(child)) = (joint.source, fitted[joint.child])
            && !wrist.is_some_and(|w| w.contains(&i))
        {
            let relative = parent_T_joint.inverse() * child;
            let value = match joint.kind {
                crate::robot::JointKind::Revolute | crate::robot::JointKind::Continuous => {
                    // The turn about the axis of a vector square to it.
                    let across = joint.axis.any_orthonormal_vector();
                    let turned = relative.matrix3 * across;
                    joint.axis.dot(across.cross(turned)).atan2(across.dot(turned))
                }
                crate::robot::JointKind::Prismatic => joint.axis.dot(relative.translation),
                crate::robot::JointKind::Fixed => 0.0,
            };
            q[i] = value.clamp(limits[i].0, limits[i].1);
        }
        estimate[joint.child] =
            fitted[joint.child].unwrap_or_else(|| joint.child_pose(estimate[joint.parent], joint.value(&q)));
    }
    q
}

/// DRO's whole step from predicted points to joints: [`link_poses`], [`link_targets`], then
/// [`fit_joints`] twice, from the configuration the link poses give
/// ([`configuration_from_link_poses`]) and from `start` with only the wrist taken from the root
/// link; the better fit (smaller mean error) is returned. The first start is what avoids the
/// local minima a mostly open start leads a bent finger into; the second guards against a link
/// whose predicted rotation is poor.
///
/// Errors as [`link_poses`] and [`fit_joints`]; a cloud of which no link has 3 points.
pub fn fit_grasp(
    model: &RobotModel,
    cloud: &RobotCloud,
    predicted: &[Vec3],
    start: &[f64],
    options: &JointFitOptions,
) -> Result<JointFit> {
    if start.len() != model.actuated_len() {
        let n = model.actuated_len();
        return Err(Error::ShapeMismatch {
            what: "joint fit start configuration".into(),
            expected: n,
            got: start.len(),
        });
    }
    let poses = link_poses(cloud, predicted)?;
    if poses.is_empty() {
        return Err(Error::Empty { what: "robot cloud links with 3 or more points".into() });
    }
    let targets = link_targets(cloud, &poses);
    let from_links = configuration_from_link_poses(model, &poses, start);
    let mut wrist_only = start.to_vec();
    if let Some(wrist) = model.wrist_indices() {
        for &i in &wrist {
            wrist_only[i] = from_links[i];
        }
    }
    let first = fit_joints(model, &targets, &from_links, options)?;
    let second = fit_joints(model, &targets, &wrist_only, options)?;
    Ok(if second.mean_error < first.mean_error { second } else { first })
}
