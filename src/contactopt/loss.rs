//! The ContactOpt loss at one configuration, its gradient, and the nearest-point structures that
//! make thousands of evaluations per grasp cheap.
//!
//! Every evaluation needs, for each hand point, its nearest object sample, and for each object
//! sample, its nearest hand point. Both are exact and bounded by a reach (beyond it the capsule
//! contact value is under 1/30 and treated as zero):
//!
//! * hand → object: the object is rigid, so a [`NearestField`] over its samples in its own frame
//!   answers each query by scanning one voxel's short candidate list; the hand is carried into
//!   the object's frame (`object_T_world` times the link poses), where the whole loss is computed.
//!   Only the links that some cluster of samples (below) comes within reach of are placed and
//!   asked, eight points at a time;
//! * object → hand: the hand moves, but each link is rigid, so every link gets a [`NearestField`]
//!   over its own points in its own frame. Object samples are taken a cluster of nearby samples
//!   at a time: the links whose point boxes (in their own frames) can come within reach of the
//!   cluster's bounding sphere (every link against eight spheres at a time), nearest first,
//!   stopping at the first link farther than every member's best distance so far. Per link,
//!   eight members at a time are carried into the link frame and measured against its box (one
//!   AVX2 register per coordinate, chosen at run time); only members whose box distance is within
//!   their best so far ask the link's field.
//!
//! How these searches were made fast, and what was tried and did not pay, is in `docs/perf.md`.
//!
//! The searches only pick pairs. Their terms (capsule contact, asymmetric L1, penetration) are
//! computed together afterwards, down single-precision columns of the pairs' offsets formed in
//! double precision (`terms.rs`), as differences from the loss without any contact: a point
//! without a pair is never visited.
//!
//! The fields belong to a [`HandGeometry`] and an [`ObjectGeometry`], built once and shared by
//! every grasp of a batch that uses that hand or object. The gradient reaches the configuration
//! without a point Jacobian: point gradients are summed per link into a force and a moment
//! ([`RobotModel::gradient_from_link_forces`]).

use std::collections::BTreeMap;

use glam::{Affine3A, DAffine3, DMat4, DVec3, Vec3, Vec3A};

use super::terms::{PairTerms, TermWeights, no_contact_total};
use super::{ContactOptOptions, ContactProblem, GraspMeasures};
use crate::error::{Error, Result};
use crate::geom::grid::{NearestField, SurfaceIndex};
use crate::robot::RobotModel;
use crate::robot::surface::PointOnLink;

/// Hand points farther than this from every object sample have no contact and no penetration
/// (metres; the capsule contact there is under 1/30).
pub(super) const REACH_HAND: f32 = 0.03;
/// Object samples farther than this from the hand are out of contact (metres).
pub(super) const REACH_OBJECT: f32 = 0.03;
/// Side of the cells object samples are clustered in for the link-box tests, metres. Timed against
/// 2 cm: 2.8 cm took about 2 % less on the bench problem's hot loop and 1.5 % less over the eval's
/// scenes; 1.4 cm and 3.5 cm took more on the bench problem (smaller clusters: more box tests per
/// link; larger: more members scanned per link that only a few of them are near).
const CLUSTER_CELL: f64 = 0.028;

/// The hand points of one link, in its frame, with their field and bounding box.
#[derive(Clone, Debug)]
struct LinkPoints {
    link: usize,
    /// The link's points: their numbers among the hand's points and their positions (link frame).
    members: Vec<u32>,
    local: Vec<Vec3>,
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
            .map(|(link, mut members)| {
                spatial_order(&mut members, |k| Vec3::from(points[k as usize].position));
                let local: Vec<Vec3> = members.iter().map(|&k| Vec3::from(points[k as usize].position)).collect();
                // Grown by a micrometre: the single-precision tests must never rule out a point
                // that rounding puts on the boundary.
                let (box_lo, box_hi) =
                    local.iter().fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
                let (box_lo, box_hi) = (Vec3A::from(box_lo - 1e-6), Vec3A::from(box_hi + 1e-6));
                // Numbered as the hand's points: a query answers with the hand point itself.
                let field = NearestField::new(&local, 0.008, REACH_OBJECT)?.renumbered(&members)?;
                Ok(LinkPoints { link, members, local, field, box_lo, box_hi })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(HandGeometry { model, points, links })
    }
}

/// Members per group in the object → hand scan: one AVX2 register of `f32` (two SSE ones
/// elsewhere).
const LANES: usize = 8;

/// One value per lane of a group.
type Lanes = [f32; LANES];

/// `a` if `a > b`, else `b`: the SSE `maxps` rule (as glam's `max`), which the lane loops use so
/// that they compile to one instruction and give the bits the vector types did.
#[inline(always)]
fn max_ps(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

/// Point `p` (object frame) carried into a link frame by `link_T_object`, and its squared distance
/// to the link's box `lo..hi` there: each lane's arithmetic as glam's `transform_point3a`, `max`
/// and `length_squared` do it, in their order.
#[inline(always)]
fn to_link_box(link_T_object: &Affine3A, lo: Vec3A, hi: Vec3A, p: [f32; 3]) -> ([f32; 3], f32) {
    let (m, t) = (link_T_object.matrix3, link_T_object.translation);
    let [px, py, pz] = p;
    let x = px * m.x_axis.x + py * m.y_axis.x + pz * m.z_axis.x + t.x;
    let y = px * m.x_axis.y + py * m.y_axis.y + pz * m.z_axis.y + t.y;
    let z = px * m.x_axis.z + py * m.y_axis.z + pz * m.z_axis.z + t.z;
    let ex = max_ps(max_ps(lo.x - x, x - hi.x), 0.0);
    let ey = max_ps(max_ps(lo.y - y, y - hi.y), 0.0);
    let ez = max_ps(max_ps(lo.z - z, z - hi.z), 0.0);
    ([x, y, z], ex * ex + ey * ey + ez * ez)
}

/// Object samples near each other.
#[derive(Clone, Debug)]
struct Cluster {
    members: Vec<u32>,
    /// Where its members start in the clusters' members one after the other.
    first: usize,
    /// The members' positions, [`LANES`] per group in member order (structure of arrays; the last
    /// group padded with [`FAR`] points), for the scan's group-at-a-time box tests.
    lanes: Vec<[Lanes; 3]>,
    /// Per group, where the scan's best squared distances start: the squared reach in the
    /// members' lanes, 0 in the padding (never improved on, so that the largest best distance is
    /// a real member's). Copied in whole at each scan.
    start_d2: Vec<Lanes>,
}

/// The clusters' bounding spheres, [`LANES`] per group (structure of arrays; the padding at
/// [`FAR`] with radius 0), each grown by a rounding margin (single precision: the tests against
/// link boxes must never rule out a member that rounding puts on the boundary).
#[derive(Clone, Debug)]
struct ClusterSpheres {
    centre: [Lanes; 3],
    radius: Lanes,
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
    spheres: Vec<ClusterSpheres>,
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
        let mut first = 0;
        let clusters: Vec<Cluster> = cells
            .into_values()
            .map(|mut members| {
                spatial_order(&mut members, |i| samples[i as usize]);
                let lanes = members
                    .chunks(LANES)
                    .map(|group| {
                        let mut lanes = [[FAR; LANES]; 3];
                        for (lane, &i) in group.iter().enumerate() {
                            for (axis, column) in lanes.iter_mut().enumerate() {
                                column[lane] = samples[i as usize][axis];
                            }
                        }
                        lanes
                    })
                    .collect();
                let reach2 = REACH_OBJECT * REACH_OBJECT;
                let start_d2 = members
                    .chunks(LANES)
                    .map(|group| std::array::from_fn(|lane| if lane < group.len() { reach2 } else { 0.0 }))
                    .collect();
                let start = first;
                first += members.len();
                Cluster { first: start, members, lanes, start_d2 }
            })
            .collect();
        let spheres = clusters
            .chunks(LANES)
            .map(|group| {
                let mut spheres = ClusterSpheres { centre: [[FAR; LANES]; 3], radius: [0.0; LANES] };
                for (lane, cluster) in group.iter().enumerate() {
                    let (centre, radius) =
                        bounding_sphere(cluster.members.iter().map(|&i| samples[i as usize].as_dvec3()));
                    for (axis, column) in spheres.centre.iter_mut().enumerate() {
                        column[lane] = centre.as_vec3()[axis];
                    }
                    spheres.radius[lane] = radius as f32 * (1.0 + 1e-5) + 1e-6;
                }
                spheres
            })
            .collect();
        Ok(ObjectGeometry { surface, field, clusters, spheres })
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

/// Sorts `members` along a Z-order curve of their positions (`position` of each), in cells of
/// [`ORDER_CELL`]: consecutive queries from them then land in nearby voxels of the fields they
/// ask, which stay in cache. In sample order they hit voxels all over a table of megabytes, and
/// those loads were a fifth of an evaluation's time.
fn spatial_order(members: &mut [u32], position: impl Fn(u32) -> Vec3) {
    let lo = members.iter().fold(Vec3::INFINITY, |lo, &m| lo.min(position(m)));
    members.sort_by_key(|&m| {
        let cell = ((position(m) - lo) / ORDER_CELL).to_array().map(|c| (c as u64).min(0x1f_ffff));
        // Interleave the bits of the three cell coordinates (21 each).
        (0..21).fold(0u64, |key, bit| key | (0..3).fold(0, |k, axis| k | ((cell[axis] >> bit) & 1) << (3 * bit + axis)))
    });
}

/// Cell side of [`spatial_order`], metres (about the hand points' spacing).
const ORDER_CELL: f32 = 0.004;

/// Centre (the mean) and radius of a sphere holding `points`.
fn bounding_sphere(points: impl Iterator<Item = DVec3> + Clone) -> (DVec3, f64) {
    let (sum, count) = points.clone().fold((DVec3::ZERO, 0usize), |(s, n), p| (s + p, n + 1));
    let centre = sum / count.max(1) as f64;
    (centre, points.map(|p| p.distance(centre)).fold(0.0, f64::max))
}

/// Scratch buffers reused across the evaluations of one refinement (`'a`: the problem's targets
/// and object, of which it keeps what does not change between evaluations).
#[derive(Default)]
pub(super) struct Workspace<'a> {
    poses: Vec<DAffine3>,
    positions: Vec<DVec3>,
    grad_points: Vec<DVec3>,
    /// Per prepared link: the object-to-link transform.
    link_T_object: Vec<Affine3A>,
    /// Per prepared link, per cluster (a row of whole groups): the gap between the link's box and
    /// the cluster's sphere.
    gaps: Vec<f32>,
    /// Per prepared link: whether some cluster's sphere is within reach of its box (else none of
    /// its points has a pair, in either direction).
    link_near: Vec<bool>,
    /// A cluster's links within reach: gap and link.
    active: Vec<(f32, usize)>,
    /// Per group of a cluster's members: the best squared distance so far, and its hand point
    /// (`u32::MAX`: none yet).
    best_d2: Vec<Lanes>,
    best_point: Vec<[u32; LANES]>,
    terms: PairTerms,
    /// What is kept of the problem last evaluated, with what it depends on. A workspace serves
    /// one problem at a time (one refinement), so these are taken once, not per evaluation.
    kept: Option<Kept<'a>>,
}

/// A problem's sums and orderings that do not change between evaluations, and what they were
/// taken over: the target slices and the object themselves (borrowed, so that they cannot change
/// while kept: the same slice is the same targets) and the weights' bits.
struct Kept<'a> {
    hand_targets: &'a [f32],
    object_targets: &'a [f32],
    object: &'a ObjectGeometry,
    weights: [u64; 3],
    /// [`no_contact_total`].
    no_contact: f64,
    /// The object targets in cluster order (every cluster's members one after the other, from
    /// [`Cluster::first`]): the object → hand scan writes its pairs cluster by cluster and reads
    /// them in order, where reading them by sample number was a random load per member.
    member_targets: Vec<f32>,
}

impl<'a> Workspace<'a> {
    /// Keeps what does not change between evaluations of `problem` (computed when the workspace
    /// first sees it); returns its [`no_contact_total`].
    fn keep(&mut self, problem: &ContactProblem<'a>, options: &ContactOptOptions, weights: &TermWeights) -> f64 {
        let weight_bits = [options.asymmetry.to_bits(), weights.hand.to_bits(), weights.object.to_bits()];
        match &self.kept {
            Some(kept)
                if std::ptr::eq(kept.hand_targets, problem.hand_targets)
                    && std::ptr::eq(kept.object_targets, problem.object_targets)
                    && std::ptr::eq(kept.object, problem.object)
                    && kept.weights == weight_bits =>
            {
                kept.no_contact
            }
            _ => {
                let no_contact = no_contact_total(problem, options, weights);
                let member_targets = (problem.object.clusters.iter())
                    .flat_map(|cluster| cluster.members.iter().map(|&i| problem.object_targets[i as usize]))
                    .collect();
                self.kept = Some(Kept {
                    hand_targets: problem.hand_targets,
                    object_targets: problem.object_targets,
                    object: problem.object,
                    weights: weight_bits,
                    no_contact,
                    member_targets,
                });
                no_contact
            }
        }
    }
}

/// The gradient with respect to the configuration of a loss whose gradient with respect to each
/// hand point is `grad_points` (`positions` and link `poses` in one frame; the result does not
/// depend on which): point gradients summed per link into a force and a moment, carried through
/// the kinematic tree. Links whose flag in `placed` (one per prepared link, if given) is false
/// are skipped: their points were not placed and have no gradient.
pub(super) fn configuration_gradient(
    hand: &HandGeometry,
    poses: &[DAffine3],
    positions: &[DVec3],
    grad_points: &[DVec3],
    placed: Option<&[bool]>,
    gradient: &mut [f64],
) {
    let links = hand.model.links.len();
    let (mut force, mut moment) = (vec![DVec3::ZERO; links], vec![DVec3::ZERO; links]);
    for (l, link) in hand.links.iter().enumerate() {
        if placed.is_some_and(|placed| !placed[l]) {
            continue;
        }
        // Every member summed in registers (a point without a pair adds exact zeros): a branch on
        // whether a point has a gradient mispredicted, the points with pairs being scattered.
        let (mut f, mut m) = (DVec3::ZERO, DVec3::ZERO);
        for &k in &link.members {
            let (p, g) = (positions[k as usize], grad_points[k as usize]);
            f += g;
            m += p.cross(g);
        }
        (force[link.link], moment[link.link]) = (f, m);
    }
    gradient.copy_from_slice(&hand.model.gradient_from_link_forces(poses, &force, &moment));
}

/// Every link's box against every cluster's sphere, a group of spheres at a time, into `ws.gaps`
/// (`ws.link_T_object` set), and which links some cluster comes within reach of, into
/// `ws.link_near`.
#[inline(always)]
fn link_gaps(problem: &ContactProblem, ws: &mut Workspace<'_>) {
    let reach = REACH_HAND.max(REACH_OBJECT);
    ws.gaps.clear();
    ws.link_near.clear();
    for (link, &link_T_object) in problem.hand.links.iter().zip(&ws.link_T_object) {
        let (lo, hi) = (link.box_lo, link.box_hi);
        let mut nearest = [f32::INFINITY; LANES];
        for spheres in &problem.object.spheres {
            let [x, y, z] = &spheres.centre;
            let mut gaps = [0.0; LANES];
            for (lane, gap) in gaps.iter_mut().enumerate() {
                let (_, d2) = to_link_box(&link_T_object, lo, hi, [x[lane], y[lane], z[lane]]);
                *gap = d2.sqrt() - spheres.radius[lane];
                nearest[lane] = if *gap < nearest[lane] { *gap } else { nearest[lane] };
            }
            ws.gaps.extend_from_slice(&gaps);
        }
        ws.link_near.push(nearest.iter().any(|gap| *gap <= reach));
    }
}

/// The object → hand search of [`ContactProblem::evaluate`]: every object sample's nearest hand
/// point within reach pushed as a pair into `ws.terms` (`ws.gaps` set by [`link_gaps`]). Samples without
/// one are never visited: clusters out of every link's reach are skipped whole.
///
/// The lane loops below run over fixed-size arrays so that they compile to packed instructions
/// (each lane through [`to_link_box`]).
#[inline(always)]
fn object_pairs(problem: &ContactProblem, ws: &mut Workspace<'_>) {
    let (hand, object) = (problem.hand, problem.object);
    let row = LANES * object.spheres.len();
    let reach2 = REACH_OBJECT * REACH_OBJECT;
    let member_targets = &ws.kept.as_ref().expect("the problem is kept before its pairs are found").member_targets;
    for (c, cluster) in object.clusters.iter().enumerate() {
        // Links whose box can come within reach of the cluster's sphere, nearest first: the
        // best distances found early rule the farther links out.
        ws.active.clear();
        for l in 0..hand.links.len() {
            let gap = ws.gaps[l * row + c];
            if gap <= REACH_OBJECT {
                ws.active.push((gap, l));
            }
        }
        if ws.active.is_empty() {
            continue;
        }
        ws.active.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        ws.best_d2.clear();
        ws.best_d2.extend_from_slice(&cluster.start_d2);
        ws.best_point.clear();
        ws.best_point.resize(cluster.start_d2.len(), [u32::MAX; LANES]);
        let mut worst_d2 = reach2;
        for &(gap, l) in &ws.active {
            // Every member is at least `gap` from this link's box and from all the farther
            // links': once that exceeds every member's best distance, the cluster is done.
            if gap > 0.0 && gap * gap > worst_d2 {
                break;
            }
            let (link, link_T_object) = (&hand.links[l], ws.link_T_object[l]);
            let (lo, hi) = (link.box_lo, link.box_hi);
            let mut worst = [0.0; LANES];
            for ((best_d2, best_point), [x, y, z]) in ws.best_d2.iter_mut().zip(&mut ws.best_point).zip(&cluster.lanes)
            {
                // The group's members into the link frame, then their squared distances to the
                // link's box: the link's points are at least that far, so only members whose
                // box distance is within their best distance so far ask the link's field.
                let (mut lx, mut ly, mut lz) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
                let mut lanes = 0u32;
                for lane in 0..LANES {
                    let ([px, py, pz], d2) = to_link_box(&link_T_object, lo, hi, [x[lane], y[lane], z[lane]]);
                    (lx[lane], ly[lane], lz[lane]) = (px, py, pz);
                    lanes |= u32::from(d2 <= best_d2[lane]) << lane;
                }
                // Only groups with a member to ask find their voxels; lanes outside the field's
                // table have no point within reach.
                if lanes != 0 {
                    let (voxels, inside) = link.field.voxels(&lx, &ly, &lz);
                    lanes &= inside;
                    while lanes != 0 {
                        let lane = lanes.trailing_zeros() as usize;
                        lanes &= lanes - 1;
                        // SAFETY: the voxels are this field's, from its `voxels`.
                        let nearest = unsafe {
                            link.field.nearest_in_voxel(voxels[lane], Vec3::new(lx[lane], ly[lane], lz[lane]))
                        };
                        if let Some((k, d2)) = nearest
                            && d2 < best_d2[lane]
                        {
                            best_d2[lane] = d2;
                            best_point[lane] = k as u32;
                        }
                    }
                }
                for lane in 0..LANES {
                    worst[lane] = max_ps(worst[lane], best_d2[lane]);
                }
            }
            worst_d2 = worst.into_iter().fold(0.0, max_ps);
        }
        let targets = &member_targets[cluster.first..cluster.first + cluster.members.len()];
        ws.terms.push_objects(&cluster.members, ws.best_point.as_flattened(), targets);
    }
}

impl<'a> ContactProblem<'a> {
    /// Loss, its gradient with respect to `q` (if asked) and, if `measure`, the penetration and
    /// gap measures at `q` (else those fields are 0).
    pub(super) fn evaluate(
        &self,
        q: &[f64],
        options: &ContactOptOptions,
        gradient: Option<&mut [f64]>,
        measure: bool,
        ws: &mut Workspace<'a>,
    ) -> GraspMeasures {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the processor supports AVX2, checked just above.
            return unsafe { self.evaluate_avx2(q, options, gradient, measure, ws) };
        }
        self.evaluate_body(q, options, gradient, measure, ws)
    }

    /// [`Self::evaluate_body`] compiled for AVX2: the object → hand scan's eight-lane groups in
    /// one register, the f64 placement and sums in wider ones (no FMA: the same bits as without).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn evaluate_avx2(
        &self,
        q: &[f64],
        options: &ContactOptOptions,
        gradient: Option<&mut [f64]>,
        measure: bool,
        ws: &mut Workspace<'a>,
    ) -> GraspMeasures {
        self.evaluate_body(q, options, gradient, measure, ws)
    }

    /// [`Self::evaluate`], portable; inlined into its AVX2 twin.
    #[inline(always)]
    fn evaluate_body(
        &self,
        q: &[f64],
        options: &ContactOptOptions,
        gradient: Option<&mut [f64]>,
        measure: bool,
        ws: &mut Workspace<'a>,
    ) -> GraspMeasures {
        let (hand, object) = (self.hand, self.object);
        let object_T_world = self.world_T_object.inverse();
        ws.poses.clear();
        ws.poses.extend(hand.model.forward(q).into_iter().map(|p| object_T_world * p));
        let n_hand = hand.points.len();
        ws.link_T_object.clear();
        ws.link_T_object
            .extend(hand.links.iter().map(|l| Affine3A::from_mat4(DMat4::from(ws.poses[l.link].inverse()).as_mat4())));
        link_gaps(self, ws);
        ws.grad_points.clear();
        ws.grad_points.resize(n_hand, DVec3::ZERO);
        ws.terms.clear();
        let weights = TermWeights::new(self, options);
        // Counted from the loss without any contact: points with nothing in reach add nothing;
        // the others become pairs, their terms (differences from that) computed together at the
        // end.
        let mut loss = ws.keep(self, options, &weights);
        // The hand points placed link by link (the pose loaded once), each asking the object's
        // field for its nearest sample. The points of links that no cluster comes near have no
        // pair and are left at NaN: nothing reads them (a pair's points, and only theirs, are
        // read), and a slip would show as a non-finite loss rather than a wrong one.
        ws.positions.clear();
        ws.positions.resize(n_hand, DVec3::NAN);
        for (link, _) in hand.links.iter().zip(&ws.link_near).filter(|(_, near)| **near) {
            let pose = ws.poses[link.link];
            // Eight points at a time: placed, their voxels found in packed lanes and their loads
            // started together, then their queries.
            for (members, locals) in link.members.chunks(LANES).zip(link.local.chunks(LANES)) {
                let (mut x, mut y, mut z) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
                for (lane, (&k, local)) in members.iter().zip(locals).enumerate() {
                    let h = pose.transform_point3(local.as_dvec3());
                    ws.positions[k as usize] = h;
                    (x[lane], y[lane], z[lane]) = (h.x as f32, h.y as f32, h.z as f32);
                }
                let (voxels, inside) = object.field.voxels(&x, &y, &z);
                // Every point's, inside the table or not (a border voxel then: a wasted hint, no
                // branch).
                for &voxel in &voxels[..members.len()] {
                    object.field.prefetch(voxel);
                }
                for (lane, &k) in members.iter().enumerate() {
                    if inside >> lane & 1 == 0 {
                        continue;
                    }
                    // SAFETY: the voxels are the object field's, from its `voxels`.
                    let nearest =
                        unsafe { object.field.nearest_in_voxel(voxels[lane], Vec3::new(x[lane], y[lane], z[lane])) };
                    if let Some((i, _)) = nearest {
                        ws.terms.push_hand(k as usize, i, self.hand_targets[k as usize]);
                    }
                }
            }
        }
        // Object → hand, cluster by cluster, link by link in link frames (single precision: the
        // nearest-point search only picks the hand point).
        object_pairs(self, ws);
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
            configuration_gradient(hand, &ws.poses, &ws.positions, &ws.grad_points, Some(&ws.link_near), gradient);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// An evaluation gives the same loss, gradient and measures, to the bit, compiled for AVX2
    /// as portably, at the bench grasp and with the wrist moved around it.
    #[test]
    fn evaluations_are_the_same_bits_with_and_without_avx2() {
        crate::bench::with_contactopt_problem(|problem, q0, _| {
            let options = ContactOptOptions::default();
            let tx = problem.hand.model.actuated_names().iter().position(|n| *n == "wrist_tx").unwrap();
            let mut ws = Workspace::default();
            for shift in [-0.02, -0.005, 0.0, 0.004, 0.015] {
                let mut q = q0.to_vec();
                q[tx] += shift;
                let mut gradient = vec![0.0; q.len()];
                let portable = problem.evaluate_body(&q, &options, Some(&mut gradient), true, &mut ws);
                assert!(portable.loss > 0.0 && gradient.iter().any(|g| *g != 0.0), "shift {shift}: {portable:?}");
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx2") {
                    let mut avx2_gradient = vec![0.0; q.len()];
                    // SAFETY: the processor supports AVX2, checked just above.
                    let avx2 = unsafe { problem.evaluate_avx2(&q, &options, Some(&mut avx2_gradient), true, &mut ws) };
                    assert_eq!(portable, avx2, "shift {shift}");
                    let bits = |g: &[f64]| g.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&gradient), bits(&avx2_gradient), "shift {shift}");
                }
            }
            Ok(())
        })
        .unwrap();
    }
}
