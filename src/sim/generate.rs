//! Grasps for test sets and benchmarks: the palm brought towards the object along a direction
//! until it is about to touch, then the fingers closed until they touch.
//!
//! The hand's own frame tells where its palm is and which way it closes: points that do not move
//! between the open configuration (0, clamped into the limits) and the closing targets are the
//! palm, and the mean displacement of the others is the closing direction. The generator turns
//! that direction onto the approach direction, rolls the hand about it, and aims the palm at the
//! object's centre of mass plus an optional lateral offset (off-centre grasps are the marginal
//! ones). Closing advances every squeezed joint together from open to closed in small steps;
//! a joint stops, with every joint between it and the palm, when a point below it touches.

use glam::{DAffine3, DQuat, DVec3};

use super::{SimHand, SimObject, Trial};
use crate::error::{Error, Result};

/// How far (m) [`SimHand::clearance`] looks: beyond the standoff, the closing gap and
/// [`ENCLOSURE_TOUCH`].
const CLEARANCE_REACH: f64 = 0.01;

/// How to place one grasp.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// Unit approach direction (from the hand towards the object), world frame.
    pub direction: DVec3,
    /// Roll of the hand about the approach direction, radians.
    pub roll: f64,
    /// Aim point minus the object's centre of mass (world, m; perpendicular to the direction).
    pub offset: DVec3,
    /// Gap the palm stops at, m.
    pub standoff: f64,
    /// Close the fingers (false leaves the hand open: a grasp that holds nothing).
    pub close: bool,
}

impl SimHand<'_> {
    /// The smallest signed distance of any hand point to the object, and which links have points
    /// within `touch` (m) of it, at `q`. Links whose bounding sphere stays more than
    /// [`CLEARANCE_REACH`] from the object's are not sampled: distances beyond it may come back
    /// as infinity (callers compare with millimetres).
    pub(crate) fn clearance(
        &self,
        object: &SimObject,
        world_T_object: &DAffine3,
        q: &[f64],
        touch: f32,
    ) -> (f32, Vec<usize>) {
        let poses = self.model.forward(q);
        let object_T_world = world_T_object.inverse();
        let mut nearest = f32::INFINITY;
        let mut touching = Vec::new();
        let centre = world_T_object.transform_point3(object.centre);
        for link in &self.links {
            let link_centre = poses[link.link].transform_point3(link.centre);
            if link_centre.distance(centre) > link.radius + object.radius + CLEARANCE_REACH {
                continue;
            }
            let mut touched = false;
            for point in &self.points[link.range.0..link.range.1] {
                let p = object_T_world.transform_point3(poses[link.link].transform_point3(point.local));
                if let Some((d, _)) = object.sdf.sample(p.as_vec3()) {
                    nearest = nearest.min(d);
                    touched |= d < touch;
                }
            }
            if touched {
                touching.push(link.link);
            }
        }
        (nearest, touching)
    }

    /// The hand points within `touch` (m) of the object at `q`: (world position, outward object
    /// normal there), every such point.
    pub(crate) fn touching_points(
        &self,
        object: &SimObject,
        world_T_object: &DAffine3,
        q: &[f64],
        touch: f32,
    ) -> Vec<(DVec3, DVec3)> {
        let poses = self.model.forward(q);
        let object_T_world = world_T_object.inverse();
        let mut out = Vec::new();
        for point in &self.points {
            let world = poses[point.link].transform_point3(point.local);
            if let Some((d, gradient)) = object.sdf.sample(object_T_world.transform_point3(world).as_vec3()) {
                if d < touch {
                    out.push((world, world_T_object.transform_vector3(gradient.as_dvec3()).normalize_or_zero()));
                }
            }
        }
        out
    }

    /// The palm centre and the closing direction, in the wrist frame.
    pub(crate) fn palm_frame(&self, closed: &[f64], open: &[f64]) -> Result<(DVec3, DVec3)> {
        let (open_poses, closed_poses) = (self.model.forward(open), self.model.forward(closed));
        let (mut palm, mut palm_count, mut closing) = (DVec3::ZERO, 0usize, DVec3::ZERO);
        for point in &self.points {
            let a = open_poses[point.link].transform_point3(point.local);
            let b = closed_poses[point.link].transform_point3(point.local);
            if a.distance(b) < 0.01 {
                palm += a;
                palm_count += 1;
            } else {
                closing += b - a;
            }
        }
        let closing = closing.normalize_or_zero();
        if palm_count == 0 || closing == DVec3::ZERO {
            return Err(Error::InvalidValue {
                what: format!("hand {:?}", self.model.name),
                problem: "its closing targets move no point (or every point): no palm or closing direction".into(),
            });
        }
        Ok((palm / palm_count as f64, closing))
    }
}

/// Force closure of contacts `(point, outward object normal)` (world) about the object's centre
/// of mass `centre`, torques scaled by 1/`radius`: the ε of the grasp wrench space, estimated
/// as the worst, over 26 force directions, 26 torque directions and 128 mixed ones (unit 6-D),
/// of the best primitive wrench against it, each contact pushing inward within its friction
/// cone of `mu` (8 edges). Positive: every wrench direction meets a contact that resists it;
/// ≤ 0: some push or twist is free.
pub fn enclosure(contacts: &[(DVec3, DVec3)], centre: DVec3, radius: f64, mu: f64) -> f64 {
    let mut wrenches: Vec<[f64; 6]> = Vec::with_capacity(contacts.len() * 8);
    for (point, normal) in contacts {
        let inward = -*normal;
        let (t1, t2) = inward.any_orthonormal_pair();
        let lever = (*point - centre) / radius.max(1e-6);
        for k in 0..8 {
            let a = std::f64::consts::TAU * k as f64 / 8.0;
            let f = (inward + mu * (a.cos() * t1 + a.sin() * t2)).normalize();
            let t = lever.cross(f);
            wrenches.push([f.x, f.y, f.z, t.x, t.y, t.z]);
        }
    }
    if wrenches.is_empty() {
        return -1.0;
    }
    let dot = |a: &[f64; 6], b: &[f64; 6]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    for w in &mut wrenches {
        let norm = dot(w, w).sqrt().max(1e-12);
        *w = w.map(|v| v / norm);
    }
    wrench_directions()
        .iter()
        .map(|d| wrenches.iter().map(|w| -dot(w, d)).fold(f64::NEG_INFINITY, f64::max))
        .fold(f64::INFINITY, f64::min)
}

/// The unit 6-D directions [`enclosure`] tests: 26 pure forces, 26 pure torques and 128 fixed
/// random mixes; built once.
fn wrench_directions() -> &'static [[f64; 6]] {
    static DIRECTIONS: std::sync::OnceLock<Vec<[f64; 6]>> = std::sync::OnceLock::new();
    DIRECTIONS.get_or_init(|| {
        let mut directions: Vec<[f64; 6]> = Vec::new();
        for x in -1i32..=1 {
            for y in -1i32..=1 {
                for z in -1i32..=1 {
                    if (x, y, z) == (0, 0, 0) {
                        continue;
                    }
                    let d = DVec3::new(x as f64, y as f64, z as f64).normalize();
                    directions.push([d.x, d.y, d.z, 0.0, 0.0, 0.0]);
                    directions.push([0.0, 0.0, 0.0, d.x, d.y, d.z]);
                }
            }
        }
        let mut rng = crate::rng::Rng::new(0x5eed);
        for _ in 0..128 {
            let mut d = [0.0f64; 6];
            for v in &mut d {
                *v = rng.normal();
            }
            let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
            directions.push(d.map(|v| v / norm));
        }
        directions
    })
}

/// The gap (m) each finger stops at when closing: the object's distance grid and the sampled
/// hand points each err by up to a millimetre near edges, so a grasp closed to touching starts
/// overlapping in an engine with exact shapes (and is kicked apart there); the squeeze closes
/// the rest.
pub const CLOSING_GAP: f32 = 0.0015;

/// A grasp of `object` (at `world_T_object`) by `hand` placed as `placement` says, with the
/// closing targets `closed` (actuated configuration, wrist ignored). Errors: a hand whose closing
/// targets move nothing.
pub fn place_grasp(
    hand: &SimHand,
    object: &SimObject,
    world_T_object: &DAffine3,
    closed: &[f64],
    placement: &Placement,
) -> Result<Trial> {
    let model = hand.model;
    let mut open = model.configuration(&Default::default())?;
    for &i in &hand.wrist {
        open[i] = 0.0;
    }
    let mut closed_q = closed.to_vec();
    for &i in &hand.wrist {
        closed_q[i] = 0.0;
    }
    let (palm, closing) = hand.palm_frame(&closed_q, &open)?;
    let direction = placement.direction.normalize_or(DVec3::X);
    let rotation = DQuat::from_axis_angle(direction, placement.roll) * DQuat::from_rotation_arc(closing, direction);
    let aim = world_T_object.transform_point3(object.centre) + placement.offset;
    let with_wrist = |q: &[f64], s: f64| -> Vec<f64> {
        let pose = DAffine3::from_rotation_translation(rotation, aim - rotation * (palm + closing * s));
        let mut q = q.to_vec();
        for (i, v) in hand.wrist.into_iter().zip(crate::robot::wrist_values(&pose)) {
            q[i] = v;
        }
        q
    };
    // Approach: from well outside until the open hand is within the standoff.
    let mut s = object.radius + 0.1;
    while s > -object.radius {
        let (nearest, _) = hand.clearance(object, world_T_object, &with_wrist(&open, s - 0.002), 0.0);
        if f64::from(nearest) < placement.standoff {
            break;
        }
        s -= 0.002;
    }
    let mut q = with_wrist(&open, s);
    if !placement.close {
        return Ok(Trial { q, world_T_object: *world_T_object });
    }
    // Close every squeezed joint together; freeze the chains that touch.
    let squeezed: Vec<usize> = (0..q.len()).filter(|&i| hand.closing[i].is_some()).collect();
    let mut frozen = vec![false; q.len()];
    let steps = 200;
    for step in 1..=steps {
        let t = step as f64 / steps as f64;
        let mut next = q.clone();
        for &i in squeezed.iter().filter(|&&i| !frozen[i]) {
            next[i] = open[i] + t * (closed_q[i] - open[i]);
        }
        let (_, touching) = hand.clearance(object, world_T_object, &next, CLOSING_GAP);
        if touching.is_empty() {
            q = next;
            continue;
        }
        for link in touching {
            let mut current = link;
            while let Some(j) = model.links[current].parent_joint {
                if let Some((i, _)) = model.joints[j].column() {
                    frozen[i] = true;
                }
                current = model.joints[j].parent;
            }
        }
        for &i in squeezed.iter().filter(|&&i| !frozen[i]) {
            q[i] = next[i];
        }
        if squeezed.iter().all(|&i| frozen[i]) {
            break;
        }
    }
    Ok(Trial { q, world_T_object: *world_T_object })
}

/// Hand points within this distance (m) count towards a grasp's [`enclosure`]: fingers stop
/// [`CLOSING_GAP`] short of touching, up to one closing step more.
pub const ENCLOSURE_TOUCH: f32 = 0.003;
/// The friction coefficient [`enclosure`] assumes for labelling: well under every protocol's, so
/// a `good` grasp is held by its geometry rather than by friction alone.
pub const ENCLOSURE_FRICTION: f64 = 0.5;
/// The [`enclosure`] a grasp needs to be labelled `good`.
pub const GOOD_ENCLOSURE: f64 = 0.1;
/// Hand points the placement checks use: the simulator's 1024 on LEAP lie about 1 cm apart,
/// close enough for contact forces but leaving 1–2 mm between them where a curved object can
/// sink unseen; 8192 bring that under 0.2 mm, so grasps start clear in any engine.
const PLACEMENT_POINTS: usize = 8192;
/// Random placements tried for each `good` grasp.
const GOOD_CANDIDATES: usize = 64;

/// A labelled test set of `per_object` grasps on each of `objects` (`(name, object)`, each at
/// the origin):
/// * half `good`: palm at the centre of mass from a random direction (within ±0.6 rad of
///   horizontal) and roll, fingers closed to contact, the first of up to 64 such placements
///   whose contacts enclose the object ([`enclosure`] ≥ [`GOOD_ENCLOSURE`]) and that the
///   `videomanip` squeeze settles ([`super::squeeze_check`]: the object moves at most
///   [`super::video::SETTLE_DISPLACEMENT`] and [`super::video::SETTLE_CONTACTS`] of `hand`'s
///   points touch it after): enclosure alone does not tell a grasp the squeeze throws the
///   object out of; labelled `marginal` instead when none does;
/// * a quarter `marginal`: one such placement aimed off-centre by half the object's radius;
/// * a quarter `bad`: an open hand at the object, or a closed one pulled 3 cm back.
///
/// Seeded by `seed`; `hand_name` is recorded in the set.
pub fn grasp_set(
    hand: &SimHand,
    hand_name: &str,
    closed: &[f64],
    objects: &[(String, &SimObject)],
    per_object: usize,
    seed: u64,
) -> Result<super::grasps::GraspSet> {
    use rayon::prelude::*;
    crate::limits::check_allocation(
        "grasps to generate (--count × objects)",
        objects.len().saturating_mul(per_object),
        super::grasps::GRASP_BYTES,
    )?;
    let sim_hand = hand;
    let protocol = super::Protocol::videomanip();
    let hand = &hand.resampled(PLACEMENT_POINTS.max(hand.point_count()))?;
    let jobs: Vec<(usize, usize)> = (0..objects.len()).flat_map(|o| (0..per_object).map(move |k| (o, k))).collect();
    let progress = crate::progress::Progress::new("grasps generate", jobs.len() as u64, "grasps");
    let grasps = jobs
        .par_iter()
        .map(|&(o, k)| -> Result<super::grasps::GraspRecord> {
            let (name, object) = &objects[o];
            let mut rng = crate::rng::Rng::new(seed ^ ((o as u64) << 32) ^ k as u64);
            let mut random_placement = |offset_fraction: f64| {
                let yaw = std::f64::consts::TAU * f64::from(rng.next_f32());
                let pitch = 1.2 * (f64::from(rng.next_f32()) - 0.5);
                let direction = DVec3::new(yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), pitch.sin());
                let roll = std::f64::consts::TAU * f64::from(rng.next_f32());
                let side = direction.cross(DVec3::Z).normalize_or(DVec3::Y);
                let sign = if rng.next_f32() < 0.5 { 1.0 } else { -1.0 };
                let offset = side * (offset_fraction * object.radius * sign);
                Placement { direction, roll, offset, standoff: 0.003, close: true }
            };
            let score = |trial: &Trial| {
                let contacts = hand.touching_points(object, &trial.world_T_object, &trial.q, ENCLOSURE_TOUCH);
                let centre = trial.world_T_object.transform_point3(object.centre);
                enclosure(&contacts, centre, object.radius, ENCLOSURE_FRICTION)
            };
            let (kind, trial) = match k % 4 {
                0 | 1 => {
                    let mut best: Option<(f64, Trial)> = None;
                    for _ in 0..GOOD_CANDIDATES {
                        let trial = place_grasp(hand, object, &DAffine3::IDENTITY, closed, &random_placement(0.0))?;
                        let value = score(&trial);
                        let settles = value >= GOOD_ENCLOSURE
                            && super::squeeze_check(sim_hand, object, &trial, &protocol)?
                                .settled(super::video::SETTLE_DISPLACEMENT, super::video::SETTLE_CONTACTS);
                        // A settled grasp wins; among the others the best enclosed.
                        let value = if settles { f64::INFINITY } else { value.min(GOOD_ENCLOSURE - 1e-9) };
                        if best.as_ref().is_none_or(|b| value > b.0) {
                            best = Some((value, trial));
                        }
                        if settles {
                            break;
                        }
                    }
                    let (value, trial) = best.expect("at least one candidate");
                    (if value == f64::INFINITY { "good" } else { "marginal" }, trial)
                }
                2 => ("marginal", place_grasp(hand, object, &DAffine3::IDENTITY, closed, &random_placement(0.5))?),
                _ => {
                    let open_hand = k % 8 < 4;
                    let placement = Placement { close: !open_hand, ..random_placement(0.0) };
                    let mut trial = place_grasp(hand, object, &DAffine3::IDENTITY, closed, &placement)?;
                    if !open_hand {
                        // Pull the closed hand back: its fingers hold air.
                        let pose = crate::robot::wrist_pose(hand.wrist.map(|i| trial.q[i]));
                        let back = DAffine3::from_translation(-0.03 * placement.direction) * pose;
                        for (i, v) in hand.wrist.into_iter().zip(crate::robot::wrist_values(&back)) {
                            trial.q[i] = v;
                        }
                    }
                    ("bad", trial)
                }
            };
            Ok(super::grasps::GraspRecord {
                object: name.clone(),
                mesh: None,
                mass: None,
                object_pose: None,
                joints: hand.model.named(&trial.q),
                label: Some(kind.into()),
            })
        })
        .inspect(|_| progress.inc(1))
        .collect::<Result<Vec<_>>>()?;
    Ok(super::grasps::GraspSet { format: super::grasps::FORMAT.into(), hand: hand_name.into(), grasps })
}
