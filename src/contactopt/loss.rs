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
//!   at a time: the links whose point boxes (in their own frames) can come within reach of the
//!   cluster's bounding sphere, nearest first, stopping at the first link farther than every
//!   member's best distance so far. Per link, four members at a time are carried into the link
//!   frame and measured against its box (SIMD lanes); only members whose box distance is within
//!   their best so far ask the link's field.
//!
//! The searches only pick pairs. Their terms (capsule contact, asymmetric L1, penetration) are
//! computed together afterwards, down f64 columns (`terms.rs`).
//!
//! The fields belong to a [`HandGeometry`] and an [`ObjectGeometry`], built once and shared by
//! every grasp of a batch that uses that hand or object. The gradient reaches the configuration
//! without a point Jacobian: point gradients are summed per link into a force and a moment
//! ([`RobotModel::gradient_from_link_forces`]).

use std::collections::BTreeMap;

use glam::{Affine3A, DAffine3, DMat4, DVec3, Vec3, Vec3A, Vec4};

use super::terms::{PairTerms, TermWeights, no_contact_cost};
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
/// Side of the cells object samples are clustered in for the link-box tests, metres (1.2 and
/// 1.5 cm cost more instructions per evaluation on the bench problem).
const CLUSTER_CELL: f64 = 0.02;

/// The hand points of one link, in its frame, with their field and bounding box.
#[derive(Clone, Debug)]
struct LinkPoints {
    link: usize,
    /// The link's points, answering with their indices among the hand's points.
    field: NearestField,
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
                // Grown by a micrometre: the single-precision tests must never rule out a point
                // that rounding puts on the boundary.
                let (box_lo, box_hi) =
                    local.iter().fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
                let (box_lo, box_hi) = (Vec3A::from(box_lo - 1e-6), Vec3A::from(box_hi + 1e-6));
                // Numbered as the hand's points: a query answers with the hand point itself.
                let field = NearestField::new(&local, 0.008, REACH_OBJECT)?.renumbered(&members)?;
                Ok(LinkPoints { link, field, box_lo, box_hi })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(HandGeometry { model, points, links })
    }
}

/// Object samples near each other, with their bounding sphere.
#[derive(Clone, Debug)]
struct Cluster {
    members: Vec<u32>,
    /// The members' positions, four per group in member order (structure of arrays; the last
    /// group padded with [`FAR`] points), for the scan's four-at-a-time box tests.
    lanes: Vec<[Vec4; 3]>,
    /// The members' bounding sphere, grown by a rounding margin (single precision: the tests
    /// against link boxes must never rule out a member that rounding puts on the boundary).
    centre: Vec3A,
    radius: f32,
}

/// Where a cluster's padding lanes sit (metres): far enough that no link box is ever near, finite
/// so that transforming them gives no NaN.
const FAR: f32 = 1e6;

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
                let lanes = members
                    .chunks(4)
                    .map(|group| {
                        let mut lanes = [Vec4::splat(FAR); 3];
                        for (lane, &i) in group.iter().enumerate() {
                            for (axis, column) in lanes.iter_mut().enumerate() {
                                column[lane] = samples[i as usize][axis];
                            }
                        }
                        lanes
                    })
                    .collect();
                let radius = radius as f32 * (1.0 + 1e-5) + 1e-6;
                Cluster { members, lanes, centre: Vec3A::from(centre.as_vec3()), radius }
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

/// Scratch buffers reused across the evaluations of one refinement.
#[derive(Default)]
pub(super) struct Workspace {
    poses: Vec<DAffine3>,
    positions: Vec<DVec3>,
    grad_points: Vec<DVec3>,
    /// Per prepared link: the object-to-link transform.
    link_T_object: Vec<Affine3A>,
    active: Vec<(f32, usize)>,
    /// Per group of a cluster's members: the best squared distance so far and its hand point
    /// (`u32::MAX`: none yet).
    best: Vec<([f32; 4], [u32; 4])>,
    terms: PairTerms,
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

impl ContactProblem<'_> {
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
        ws.terms.clear();
        let weights = TermWeights::new(self, options);
        // Points with nothing in reach cost a constant; the others become pairs, their terms
        // computed together at the end.
        let mut loss = 0.0;
        for (k, h) in ws.positions.iter().enumerate() {
            match object.field.nearest(h.as_vec3()) {
                Some((i, _)) => ws.terms.push_hand(k, i, self.hand_targets[k]),
                None => loss += weights.hand * no_contact_cost(options, self.hand_targets[k]),
            }
        }
        // Object → hand, cluster by cluster, link by link in link frames (single precision: the
        // nearest-point search only picks the hand point; its term is computed in f64).
        ws.link_T_object.clear();
        ws.link_T_object
            .extend(hand.links.iter().map(|l| Affine3A::from_mat4(DMat4::from(ws.poses[l.link].inverse()).as_mat4())));
        for cluster in &object.clusters {
            // Links whose box can come within reach of the cluster's sphere, nearest first: the
            // best distances found early rule the farther links out.
            ws.active.clear();
            for (l, (link, link_T_object)) in hand.links.iter().zip(&ws.link_T_object).enumerate() {
                let centre = link_T_object.transform_point3a(cluster.centre);
                let gap = (link.box_lo - centre).max(centre - link.box_hi).max(Vec3A::ZERO).length() - cluster.radius;
                if gap <= REACH_OBJECT {
                    ws.active.push((gap, l));
                }
            }
            if ws.active.is_empty() {
                for &i in &cluster.members {
                    loss += weights.object * no_contact_cost(options, self.object_targets[i as usize]);
                }
                continue;
            }
            ws.active.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            // The padding lanes start at 0, never improved on, so that the largest best distance
            // is a real member's.
            ws.best.clear();
            ws.best.extend(cluster.members.chunks(4).map(|group| {
                let reach2 = REACH_OBJECT * REACH_OBJECT;
                ([0, 1, 2, 3].map(|lane| if lane < group.len() { reach2 } else { 0.0 }), [u32::MAX; 4])
            }));
            let mut worst_d2 = REACH_OBJECT * REACH_OBJECT;
            for &(gap, l) in &ws.active {
                // Every member is at least `gap` from this link's box and from all the farther
                // links': once that exceeds every member's best distance, the cluster is done.
                if gap > 0.0 && gap * gap > worst_d2 {
                    break;
                }
                let (link, link_T_object) = (&hand.links[l], &ws.link_T_object[l]);
                let (x_axis, y_axis, z_axis, t) = (
                    link_T_object.matrix3.x_axis,
                    link_T_object.matrix3.y_axis,
                    link_T_object.matrix3.z_axis,
                    link_T_object.translation,
                );
                let (box_lo, box_hi) = (link.box_lo, link.box_hi);
                let mut worst = Vec4::ZERO;
                for (best, [x, y, z]) in ws.best.iter_mut().zip(&cluster.lanes) {
                    // Four members into the link frame (the sums in `transform_point3a`'s order),
                    // then their squared distances to the link's box: the link's points are at
                    // least that far, so only members whose box distance is within their best
                    // distance so far ask the link's field.
                    let lx = *x * x_axis.x + *y * y_axis.x + *z * z_axis.x + t.x;
                    let ly = *x * x_axis.y + *y * y_axis.y + *z * z_axis.y + t.y;
                    let lz = *x * x_axis.z + *y * y_axis.z + *z * z_axis.z + t.z;
                    let ex = (box_lo.x - lx).max(lx - box_hi.x).max(Vec4::ZERO);
                    let ey = (box_lo.y - ly).max(ly - box_hi.y).max(Vec4::ZERO);
                    let ez = (box_lo.z - lz).max(lz - box_hi.z).max(Vec4::ZERO);
                    let box_d2 = ex * ex + ey * ey + ez * ez;
                    let mut lanes = box_d2.cmple(Vec4::from_array(best.0)).bitmask();
                    // Lanes picked at run time are read from arrays: indexing a `Vec4` by a
                    // variable compiles to a jump table, an indirect branch that rarely predicts.
                    let (lx, ly, lz) = (lx.to_array(), ly.to_array(), lz.to_array());
                    while lanes != 0 {
                        let lane = lanes.trailing_zeros() as usize;
                        lanes &= lanes - 1;
                        let point = Vec3::new(lx[lane], ly[lane], lz[lane]);
                        if let Some((j, d2)) = link.field.nearest(point)
                            && d2 < best.0[lane]
                        {
                            best.0[lane] = d2;
                            best.1[lane] = j as u32;
                        }
                    }
                    worst = worst.max(Vec4::from_array(best.0));
                }
                worst_d2 = worst.max_element();
            }
            for (group, best) in cluster.members.chunks(4).zip(&ws.best) {
                for (&i, &k) in group.iter().zip(&best.1) {
                    match k {
                        u32::MAX => loss += weights.object * no_contact_cost(options, self.object_targets[i as usize]),
                        k => ws.terms.push_object(i as usize, k as usize, self.object_targets[i as usize]),
                    }
                }
            }
        }
        loss += ws.terms.evaluate(self, options, &weights, &ws.positions, &mut ws.grad_points);
        let (mut penetrations, mut gaps) = (Vec::new(), Vec::new());
        if measure {
            for (k, depth) in ws.terms.hand_depths() {
                if depth < 0.0 {
                    penetrations.push(-depth);
                }
                if self.hand_targets[k] >= 0.5 {
                    // The gap along the normal: the distance to the nearest sample would also
                    // count the spacing between samples.
                    gaps.push(depth.max(0.0));
                }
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
