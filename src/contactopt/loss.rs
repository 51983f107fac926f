//! The ContactOpt loss at one configuration, its gradient, and the nearest-point structures that
//! make thousands of evaluations per grasp cheap.
//!
//! Every evaluation needs, for each hand point, its nearest object sample, and for each object
//! sample, its nearest hand point. Both are exact and bounded by a reach (beyond it the contact
//! value is under 1/30 and treated as zero):
//!
//! * hand → object: the object does not move during a refinement, so a [`NearestField`] over its
//!   samples in the world frame answers each query by scanning one voxel's short candidate list;
//! * object → hand: the hand moves, but each link is rigid, so every link gets a [`NearestField`]
//!   over its own points in its own frame, and an object sample is carried into the frames of the
//!   links that can be within reach (bounding spheres, tested per cluster of nearby samples, then
//!   per sample against the best distance so far).
//!
//! The gradient reaches the configuration without a point Jacobian: point gradients are summed
//! per link into a force and a moment ([`RobotModel::gradient_from_link_forces`]).

use std::collections::BTreeMap;

use glam::{DAffine3, DVec3, Vec3};

use super::{ContactOptOptions, ContactProblem, GraspMeasures};
use crate::error::Result;
use crate::geom::grid::NearestField;

/// Hand points farther than this from every object sample have no contact and no penetration
/// (metres).
pub(super) const REACH_HAND: f32 = 0.03;
/// Object samples farther than this from the hand are out of contact (the capsule contact there
/// is under 1/30).
pub(super) const REACH_OBJECT: f32 = 0.03;
/// Side of the cells object samples are clustered in for the link-sphere tests, metres.
const CLUSTER_CELL: f64 = 0.02;

/// The hand points of one link, in its frame, with their field and bounding sphere.
struct LinkPoints {
    link: usize,
    /// Indices into the problem's hand points.
    members: Vec<u32>,
    field: NearestField,
    centre: DVec3,
    radius: f64,
}

/// Object samples near each other, with their bounding sphere.
struct Cluster {
    members: Vec<u32>,
    centre: DVec3,
    radius: f64,
}

/// Per-refinement state: the fields (filled as the optimiser explores) and scratch buffers.
pub(super) struct Workspace {
    object_field: NearestField,
    links: Vec<LinkPoints>,
    clusters: Vec<Cluster>,
    positions: Vec<DVec3>,
    grad_points: Vec<DVec3>,
    active: Vec<(usize, DVec3)>,
}

impl Workspace {
    /// Structures for `problem` (validated shapes).
    pub(super) fn new(problem: &ContactProblem) -> Result<Workspace> {
        let samples: Vec<Vec3> = problem.object.points.iter().map(|s| s.position).collect();
        // Cells about 1.5 sample spacings: candidate lists of a few samples at the surface.
        let spacing = problem.object.spacing();
        let object_field = NearestField::new(&samples, (1.5 * spacing).clamp(0.002, 0.008), REACH_HAND)?;
        let mut by_link: BTreeMap<usize, Vec<u32>> = BTreeMap::new();
        for (k, p) in problem.hand.iter().enumerate() {
            by_link.entry(p.link as usize).or_default().push(k as u32);
        }
        let links = by_link
            .into_iter()
            .map(|(link, members)| {
                let local: Vec<Vec3> = members.iter().map(|&k| Vec3::from(problem.hand[k as usize].position)).collect();
                let (centre, radius) = bounding_sphere(local.iter().map(|p| p.as_dvec3()));
                Ok(LinkPoints { link, field: NearestField::new(&local, 0.004, REACH_OBJECT)?, members, centre, radius })
            })
            .collect::<Result<Vec<_>>>()?;
        let mut cells: BTreeMap<[i64; 3], Vec<u32>> = BTreeMap::new();
        for (i, p) in samples.iter().enumerate() {
            let key = p.as_dvec3().to_array().map(|c| (c / CLUSTER_CELL).floor() as i64);
            cells.entry(key).or_default().push(i as u32);
        }
        let clusters = cells
            .into_values()
            .map(|members| {
                let (centre, radius) = bounding_sphere(members.iter().map(|&i| samples[i as usize].as_dvec3()));
                Cluster { members, centre, radius }
            })
            .collect();
        Ok(Workspace {
            object_field,
            links,
            clusters,
            positions: Vec::new(),
            grad_points: Vec::new(),
            active: Vec::new(),
        })
    }
}

/// Centre (the mean) and radius of a sphere holding `points`.
fn bounding_sphere(points: impl Iterator<Item = DVec3> + Clone) -> (DVec3, f64) {
    let (sum, count) = points.clone().fold((DVec3::ZERO, 0usize), |(s, n), p| (s + p, n + 1));
    let centre = sum / count.max(1) as f64;
    (centre, points.map(|p| p.distance(centre)).fold(0.0, f64::max))
}

/// `|Δ + asym · ReLU(Δ)|` with `Δ = target − value`, and its derivative with respect to `value`.
#[inline]
fn asymmetric_l1(asymmetry: f64, target: f64, value: f64) -> (f64, f64) {
    let delta = target - value;
    let weighted = delta + asymmetry * delta.max(0.0);
    let slope = 1.0 + if delta > 0.0 { asymmetry } else { 0.0 };
    (weighted.abs(), -weighted.signum() * slope)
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
        let poses = self.model.forward(q);
        let n_hand = self.hand.len();
        let n_object = self.object.points.len();
        ws.positions.clear();
        ws.positions.extend(
            self.hand.iter().map(|p| poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3())),
        );
        ws.grad_points.clear();
        ws.grad_points.resize(n_hand, DVec3::ZERO);
        let contact = |h: DVec3, o: DVec3, n: DVec3| crate::kernels::contact::contact_value(&options.model, h, o, n);
        let sample = |i: usize| (self.object.points[i].position.as_dvec3(), self.object.points[i].normal.as_dvec3());
        let (w_hand, w_object) = (options.w_hand / n_hand as f64, options.w_object / n_object as f64);
        let w_penetration = options.w_penetration / n_hand as f64;
        let (mut loss, mut penetrations, mut gaps) = (0.0, Vec::new(), Vec::new());
        for k in 0..n_hand {
            let h = ws.positions[k];
            let target = f64::from(self.hand_targets[k]);
            let Some((i, _)) = ws.object_field.nearest(h.as_vec3()) else {
                // Out of reach: no contact, no gradient.
                loss += w_hand * asymmetric_l1(options.asymmetry, target, 0.0).0;
                continue;
            };
            let (o, n) = sample(i);
            let (value, dc_dh) = contact(h, o, n);
            let (cost, dcost_dc) = asymmetric_l1(options.asymmetry, target, value);
            loss += w_hand * cost;
            let mut g = w_hand * dcost_dc * dc_dh;
            let depth = (h - o).dot(n);
            let excess = -depth - options.allowance;
            if excess > 0.0 {
                loss += w_penetration * excess;
                g -= w_penetration * n;
            }
            ws.grad_points[k] += g;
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
        // Object → hand, link by link in link frames.
        let link_frames: Vec<(DAffine3, DVec3)> =
            ws.links.iter().map(|l| (poses[l.link].inverse(), poses[l.link].transform_point3(l.centre))).collect();
        let reach = f64::from(REACH_OBJECT);
        for cluster in &ws.clusters {
            ws.active.clear();
            for (l, link) in ws.links.iter().enumerate() {
                if link_frames[l].1.distance(cluster.centre) - link.radius - cluster.radius <= reach {
                    ws.active.push((l, link_frames[l].1));
                }
            }
            for &i in &cluster.members {
                let i = i as usize;
                let (o, n) = sample(i);
                let target = f64::from(self.object_targets[i]);
                let mut best: Option<(usize, f32)> = None;
                let mut best_d2 = REACH_OBJECT * REACH_OBJECT;
                for &(l, centre) in &ws.active {
                    let link = &mut ws.links[l];
                    let lower = (o.distance(centre) - link.radius).max(0.0) as f32;
                    if lower * lower > best_d2 {
                        continue;
                    }
                    let local = link_frames[l].0.transform_point3(o).as_vec3();
                    if let Some((j, d2)) = link.field.nearest(local)
                        && d2 < best_d2
                    {
                        best_d2 = d2;
                        best = Some((link.members[j] as usize, d2));
                    }
                }
                let Some((k, _)) = best else {
                    loss += w_object * asymmetric_l1(options.asymmetry, target, 0.0).0;
                    continue;
                };
                let (value, dc_dh) = contact(ws.positions[k], o, n);
                let (cost, dcost_dc) = asymmetric_l1(options.asymmetry, target, value);
                loss += w_object * cost;
                ws.grad_points[k] += w_object * dcost_dc * dc_dh;
            }
        }
        if let Some(gradient) = gradient {
            let links = self.model.links.len();
            let (mut force, mut moment) = (vec![DVec3::ZERO; links], vec![DVec3::ZERO; links]);
            for ((p, g), point) in ws.positions.iter().zip(&ws.grad_points).zip(self.hand) {
                force[point.link as usize] += *g;
                moment[point.link as usize] += p.cross(*g);
            }
            gradient.copy_from_slice(&self.model.gradient_from_link_forces(&poses, &force, &moment));
        }
        let median = |mut v: Vec<f64>| {
            if v.is_empty() {
                return 0.0;
            }
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        GraspMeasures {
            loss,
            max_penetration: penetrations.iter().copied().fold(0.0, f64::max),
            median_penetration: median(penetrations),
            median_contact_gap: median(gaps),
        }
    }
}
