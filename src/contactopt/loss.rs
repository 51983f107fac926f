//! The ContactOpt loss at one configuration, its gradient, and the nearest-point structures that
//! make thousands of evaluations per grasp cheap.
//!
//! Every evaluation needs, for each hand point, its nearest object sample, and for each object
//! sample, its nearest hand point. Both are exact and bounded by a reach (beyond it the capsule
//! contact value is under 1/30 and treated as zero):
//!
//! * hand → object: the object is rigid, so a [`NearestField`] over its samples in its own frame
//!   answers each query by scanning one voxel's short candidate list; the hand is carried into
//!   the object's frame (`object_T_world` times the link poses), where the whole loss is computed;
//! * object → hand: the hand moves, but each link is rigid, so every link gets a [`NearestField`]
//!   over its own points in its own frame. Object samples are taken a cluster of nearby samples
//!   at a time: the links whose bounding spheres can reach the cluster, nearest first, and for each
//!   sample the link's sphere, then its box in the link frame, against the best distance so far,
//!   before the sample is carried into the link frame and the field is asked.
//!
//! The fields belong to a [`HandGeometry`] and an [`ObjectGeometry`], built once and shared by
//! every grasp of a batch that uses that hand or object. The gradient reaches the configuration
//! without a point Jacobian: point gradients are summed per link into a force and a moment
//! ([`RobotModel::gradient_from_link_forces`]).

use std::collections::BTreeMap;

use glam::{Affine3A, DAffine3, DMat4, DVec3, Vec3, Vec3A};

use super::{ContactOptOptions, ContactProblem, GraspMeasures};
use crate::error::{Error, Result};
use crate::geom::grid::{NearestField, SurfaceIndex};
use crate::kernels::kinematics::PointOnLink;
use crate::robot::RobotModel;

/// Hand points farther than this from every object sample have no contact and no penetration
/// (metres; the capsule contact there is under 1/30).
pub(super) const REACH_HAND: f32 = 0.03;
/// Object samples farther than this from the hand are out of contact (metres).
pub(super) const REACH_OBJECT: f32 = 0.03;
/// Side of the cells object samples are clustered in for the link-sphere tests, metres.
const CLUSTER_CELL: f64 = 0.02;

/// The hand points of one link, in its frame, with their field and bounding sphere.
#[derive(Clone, Debug)]
struct LinkPoints {
    link: usize,
    /// Indices into the hand's points.
    members: Vec<u32>,
    field: NearestField,
    centre: DVec3,
    radius: f64,
    /// The points' bounding box, link frame.
    box_lo: Vec3A,
    box_hi: Vec3A,
}

/// A hand prepared for ContactOpt: its model, its surface points on their links, and one
/// nearest-point field per link. Build once per hand and point set and share it across grasps.
#[derive(Clone, Debug)]
pub struct HandGeometry<'a> {
    /// The hand model (with a floating wrist, for [`super::optimize`]).
    pub model: &'a RobotModel,
    /// Surface points on their links (link frames).
    pub points: Vec<PointOnLink>,
    links: Vec<LinkPoints>,
}

impl<'a> HandGeometry<'a> {
    /// Prepares `points` of `model`. Errors: no points, a point on a link the model lacks, a
    /// non-finite point.
    pub fn new(model: &'a RobotModel, points: Vec<PointOnLink>) -> Result<HandGeometry<'a>> {
        if points.is_empty() {
            return Err(Error::Empty { what: format!("surface points of hand {:?}", model.name) });
        }
        let mut by_link: BTreeMap<usize, Vec<u32>> = BTreeMap::new();
        for (k, p) in points.iter().enumerate() {
            if p.link as usize >= model.links.len() {
                return Err(Error::InvalidValue {
                    what: format!("hand point {k}"),
                    problem: format!("is on link {} but {:?} has {} links", p.link, model.name, model.links.len()),
                });
            }
            by_link.entry(p.link as usize).or_default().push(k as u32);
        }
        let links = by_link
            .into_iter()
            .map(|(link, members)| {
                let local: Vec<Vec3> = members.iter().map(|&k| Vec3::from(points[k as usize].position)).collect();
                let (centre, radius) = bounding_sphere(local.iter().map(|p| p.as_dvec3()));
                // Grown by a micrometre: the single-precision tests must never rule out a point
                // that rounding puts on the boundary.
                let (box_lo, box_hi) =
                    local.iter().fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
                let (box_lo, box_hi) = (Vec3A::from(box_lo - 1e-6), Vec3A::from(box_hi + 1e-6));
                let field = NearestField::new(&local, 0.008, REACH_OBJECT)?;
                Ok(LinkPoints { link, field, members, centre, radius, box_lo, box_hi })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(HandGeometry { model, points, links })
    }
}

/// Object samples near each other, with their bounding sphere.
#[derive(Clone, Debug)]
struct Cluster {
    members: Vec<u32>,
    /// The members' positions, in member order (contiguous for the scan).
    positions: Vec<Vec3A>,
    centre: DVec3,
    radius: f64,
}

/// An object prepared for ContactOpt: surface samples with outward normals in the object's own
/// frame, their nearest-point field and spatial clusters. Build once per object and share it
/// across grasps; each grasp places it with its own `world_T_object`.
#[derive(Clone, Debug)]
pub struct ObjectGeometry {
    /// The samples (object frame).
    pub surface: SurfaceIndex,
    field: NearestField,
    clusters: Vec<Cluster>,
}

impl ObjectGeometry {
    /// Prepares `surface`. Errors: as [`NearestField::new`].
    pub fn new(surface: SurfaceIndex) -> Result<ObjectGeometry> {
        let samples: Vec<Vec3> = surface.points.iter().map(|s| s.position).collect();
        // Cells about 1.5 sample spacings: candidate lists of a few samples at the surface.
        let field = NearestField::new(&samples, (1.5 * surface.spacing()).clamp(0.002, 0.008), REACH_HAND)?;
        let mut cells: BTreeMap<[i64; 3], Vec<u32>> = BTreeMap::new();
        for (i, p) in samples.iter().enumerate() {
            let key = p.as_dvec3().to_array().map(|c| (c / CLUSTER_CELL).floor() as i64);
            cells.entry(key).or_default().push(i as u32);
        }
        let clusters = cells
            .into_values()
            .map(|members| {
                let (centre, radius) = bounding_sphere(members.iter().map(|&i| samples[i as usize].as_dvec3()));
                let positions = members.iter().map(|&i| Vec3A::from(samples[i as usize])).collect();
                Cluster { members, positions, centre, radius }
            })
            .collect();
        Ok(ObjectGeometry { surface, field, clusters })
    }

    /// `n` area-uniform samples of `mesh` (object frame), prepared. Penetration is measured along
    /// the samples' normals, so a mesh that is not watertight is accepted with a warning naming
    /// `what`: its normals near holes may point the wrong way. Errors: a mesh without triangles.
    pub fn from_mesh(mesh: &crate::geom::TriMesh, n: usize, seed: u64, what: &str) -> Result<ObjectGeometry> {
        if mesh.triangles.is_empty() || !(mesh.total_area() > 0.0) {
            return Err(Error::Empty { what: format!("{what}: object mesh surface") });
        }
        if !crate::geom::shapes::is_watertight(mesh) {
            tracing::warn!(
                "{what}: the object mesh is not watertight; penetration is measured along its samples' normals, which may be wrong near holes"
            );
        }
        let samples = crate::geom::sampling::sample_surface(mesh, n, &mut crate::rng::Rng::new(seed));
        ObjectGeometry::new(SurfaceIndex::new(samples, mesh.total_area())?)
    }
}

/// Centre (the mean) and radius of a sphere holding `points`.
fn bounding_sphere(points: impl Iterator<Item = DVec3> + Clone) -> (DVec3, f64) {
    let (sum, count) = points.clone().fold((DVec3::ZERO, 0usize), |(s, n), p| (s + p, n + 1));
    let centre = sum / count.max(1) as f64;
    (centre, points.map(|p| p.distance(centre)).fold(0.0, f64::max))
}

/// A link's pose for one evaluation: the object-to-link transform and its bounding sphere in the
/// object frame.
struct LinkFrame {
    link_T_object: Affine3A,
    centre: Vec3A,
    radius: f32,
}

/// Scratch buffers reused across the evaluations of one refinement.
#[derive(Default)]
pub(super) struct Workspace {
    poses: Vec<DAffine3>,
    positions: Vec<DVec3>,
    grad_points: Vec<DVec3>,
    link_frames: Vec<LinkFrame>,
    active: Vec<(f64, usize)>,
    best: Vec<(f32, f32, u32)>,
}

/// The gradient with respect to the configuration of a loss whose gradient with respect to each
/// hand point is `grad_points` (`positions` and link `poses` in one frame; the result does not
/// depend on which): point gradients summed per link into a force and a moment, carried through
/// the kinematic tree.
pub(super) fn configuration_gradient(
    hand: &HandGeometry,
    poses: &[DAffine3],
    positions: &[DVec3],
    grad_points: &[DVec3],
    gradient: &mut [f64],
) {
    let links = hand.model.links.len();
    let (mut force, mut moment) = (vec![DVec3::ZERO; links], vec![DVec3::ZERO; links]);
    for ((p, g), point) in positions.iter().zip(grad_points).zip(&hand.points) {
        force[point.link as usize] += *g;
        moment[point.link as usize] += p.cross(*g);
    }
    gradient.copy_from_slice(&hand.model.gradient_from_link_forces(poses, &force, &moment));
}

/// The loss weights per hand point and per object sample (the terms are means).
pub(super) struct TermWeights {
    hand: f64,
    object: f64,
    penetration: f64,
}

impl TermWeights {
    pub(super) fn new(problem: &ContactProblem, options: &ContactOptOptions) -> TermWeights {
        let (n_hand, n_object) = (problem.hand.points.len() as f64, problem.object.surface.points.len() as f64);
        TermWeights {
            hand: options.w_hand / n_hand,
            object: options.w_object / n_object,
            penetration: options.w_penetration / n_hand,
        }
    }
}

/// `|Δ + asym · ReLU(Δ)|` with `Δ = target − value`, and its derivative with respect to `value`.
#[inline]
pub(super) fn asymmetric_l1(asymmetry: f64, target: f64, value: f64) -> (f64, f64) {
    let delta = target - value;
    let weighted = delta + asymmetry * delta.max(0.0);
    let slope = 1.0 + if delta > 0.0 { asymmetry } else { 0.0 };
    (weighted.abs(), -weighted.signum() * slope)
}

impl ContactProblem<'_> {
    /// Hand point `k` at `h` (object frame) against its nearest object sample (`None`: none within
    /// reach): its contact and penetration loss, added gradient with respect to `h` in `grad`,
    /// and its signed depth along the sample's normal (`None` out of reach).
    #[inline(always)]
    pub(super) fn hand_term(
        &self,
        options: &ContactOptOptions,
        weights: &TermWeights,
        k: usize,
        h: DVec3,
        nearest: Option<usize>,
        grad: &mut DVec3,
    ) -> (f64, Option<f64>) {
        let (w_hand, w_penetration) = (weights.hand, weights.penetration);
        let target = f64::from(self.hand_targets[k]);
        let Some(i) = nearest else {
            // Out of reach: no contact, no gradient.
            return (w_hand * asymmetric_l1(options.asymmetry, target, 0.0).0, None);
        };
        let sample = &self.object.surface.points[i];
        let (o, n) = (sample.position.as_dvec3(), sample.normal.as_dvec3());
        let (value, dc_dh) = crate::kernels::contact::contact_value(&options.model, h, o, n);
        let (cost, dcost_dc) = asymmetric_l1(options.asymmetry, target, value);
        let mut loss = w_hand * cost;
        *grad += w_hand * dcost_dc * dc_dh;
        let depth = (h - o).dot(n);
        let excess = -depth - options.allowance;
        if excess > 0.0 {
            loss += w_penetration * excess;
            *grad -= w_penetration * n;
        }
        (loss, Some(depth))
    }

    /// Object sample `i` against its nearest hand point (`None`: none within reach; `positions`
    /// in the object frame): its contact loss, the gradient scattered onto that hand point.
    #[inline(always)]
    pub(super) fn object_term(
        &self,
        options: &ContactOptOptions,
        weights: &TermWeights,
        i: usize,
        nearest: Option<usize>,
        positions: &[DVec3],
        grad_points: &mut [DVec3],
    ) -> f64 {
        let w_object = weights.object;
        let target = f64::from(self.object_targets[i]);
        let Some(k) = nearest else {
            return w_object * asymmetric_l1(options.asymmetry, target, 0.0).0;
        };
        let sample = &self.object.surface.points[i];
        let (o, n) = (sample.position.as_dvec3(), sample.normal.as_dvec3());
        let (value, dc_dh) = crate::kernels::contact::contact_value(&options.model, positions[k], o, n);
        let (cost, dcost_dc) = asymmetric_l1(options.asymmetry, target, value);
        grad_points[k] += w_object * dcost_dc * dc_dh;
        w_object * cost
    }

    /// Loss, its gradient with respect to `q` (if asked) and, if `measure`, the penetration and
    /// gap measures at `q` (else those fields are 0).
    pub(super) fn evaluate(
        &self,
        q: &[f64],
        options: &ContactOptOptions,
        gradient: Option<&mut [f64]>,
        measure: bool,
        ws: &mut Workspace,
    ) -> GraspMeasures {
        let (hand, object) = (self.hand, self.object);
        let object_T_world = self.world_T_object.inverse();
        ws.poses.clear();
        ws.poses.extend(hand.model.forward(q).into_iter().map(|p| object_T_world * p));
        let n_hand = hand.points.len();
        let poses = &ws.poses;
        ws.positions.clear();
        ws.positions.extend(
            hand.points.iter().map(|p| poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3())),
        );
        ws.grad_points.clear();
        ws.grad_points.resize(n_hand, DVec3::ZERO);
        let weights = TermWeights::new(self, options);
        let (mut loss, mut penetrations, mut gaps) = (0.0, Vec::new(), Vec::new());
        for k in 0..n_hand {
            let h = ws.positions[k];
            let target = f64::from(self.hand_targets[k]);
            let nearest = object.field.nearest(h.as_vec3()).map(|(i, _)| i);
            let (cost, depth) = self.hand_term(options, &weights, k, h, nearest, &mut ws.grad_points[k]);
            loss += cost;
            let Some(depth) = depth else { continue };
            if measure {
                if depth < 0.0 {
                    penetrations.push(-depth);
                }
                if target >= 0.5 {
                    // The gap along the normal: the distance to the nearest sample would also
                    // count the spacing between samples.
                    gaps.push(depth.max(0.0));
                }
            }
        }
        // Object → hand, cluster by cluster, link by link in link frames (single precision: the
        // nearest-point search only picks the hand point; its contact is computed in f64 below).
        ws.link_frames.clear();
        ws.link_frames.extend(hand.links.iter().map(|l| {
            let pose = ws.poses[l.link];
            LinkFrame {
                link_T_object: Affine3A::from_mat4(DMat4::from(pose.inverse()).as_mat4()),
                centre: Vec3A::from(pose.transform_point3(l.centre).as_vec3()),
                radius: l.radius as f32 * (1.0 + 1e-5) + 1e-6,
            }
        }));
        let reach = f64::from(REACH_OBJECT);
        for cluster in &object.clusters {
            // Links that can reach the cluster, nearest first, so that the best distance found
            // early rules the farther links out.
            ws.active.clear();
            for (l, frame) in ws.link_frames.iter().enumerate() {
                let gap = frame.centre.as_dvec3().distance(cluster.centre) - f64::from(frame.radius) - cluster.radius;
                if gap <= reach {
                    ws.active.push((gap, l));
                }
            }
            ws.active.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            // Per member: the best squared distance so far, its square root, the hand point.
            ws.best.clear();
            ws.best.resize(cluster.members.len(), (REACH_OBJECT * REACH_OBJECT, REACH_OBJECT, u32::MAX));
            for &(_, l) in &ws.active {
                let (link, frame) = (&hand.links[l], &ws.link_frames[l]);
                for (best, &o) in ws.best.iter_mut().zip(&cluster.positions) {
                    // The link's points are at least |o − centre| − radius away: skip the link
                    // when that exceeds the best distance so far (squared, no root).
                    let limit = frame.radius + best.1;
                    if o.distance_squared(frame.centre) > limit * limit {
                        continue;
                    }
                    // Then the link's box in its own frame, tighter for long phalanges.
                    let local = frame.link_T_object.transform_point3a(o);
                    if (link.box_lo - local).max(local - link.box_hi).max(Vec3A::ZERO).length_squared() > best.0 {
                        continue;
                    }
                    if let Some((j, d2)) = link.field.nearest(local.into())
                        && d2 < best.0
                    {
                        *best = (d2, d2.sqrt(), link.members[j]);
                    }
                }
            }
            for (best, &i) in ws.best.iter().zip(&cluster.members) {
                let nearest = (best.2 != u32::MAX).then_some(best.2 as usize);
                loss += self.object_term(options, &weights, i as usize, nearest, &ws.positions, &mut ws.grad_points);
            }
        }
        if let Some(gradient) = gradient {
            configuration_gradient(hand, &ws.poses, &ws.positions, &ws.grad_points, gradient);
        }
        // No penetrating (or no contact) points: 0, not NaN.
        let median = |v: Vec<f64>| if v.is_empty() { 0.0 } else { crate::linalg::median(v) };
        GraspMeasures {
            loss,
            max_penetration: penetrations.iter().copied().fold(0.0, f64::max),
            median_penetration: median(penetrations),
            median_contact_gap: median(gaps),
        }
    }
}
