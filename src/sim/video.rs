//! Grasps from a reconstructed video: the robot hand at the stable grasp frame of [t1, t2],
//! placed so that the simulator can judge its hold, written as grasp-set entries.
//!
//! # Why a placement step
//!
//! Retargeting matches keypoints, not surfaces: a robot hand of another size than the person's,
//! fitted to the person's fingertips and knuckles, ends up with its palm or finger links a
//! centimetre or two inside the object, or with fingers that stop short of it. The first substep
//! of a disturbance check then pushes a deep start out with thousands of newtons, and the object
//! flies away (a rigid engine does the same). ContactOpt on the robot's joints (the rigid-hand
//! preset) pulls most points out but minimises a mean: a few points stay millimetres deep.
//!
//! [`place`] therefore makes the start safe and the contact real, in the order a person would
//! correct a hand by eye, keeping the video's wrist orientation and finger shape as far as it can:
//!
//! 1. **Back off**: while a point of the palm (links no squeezed joint moves) is inside the
//!    object, the wrist moves out along the mean outward normal at the penetrating points
//!    (against the hand's approach once that has gone half of `BACK_OFF_LIMIT` (6 cm): across a thin
//!    wall or rim the mean normal turns back and forth).
//! 2. **Open**: each finger (a squeezed chain from the palm) with a point inside the object moves
//!    its squeezed joints towards open until its points clear the object by [`CLOSING_GAP`]; a
//!    finger that cannot clear even fully open sends the wrist back a further step.
//! 3. **Close**: every finger then closes, its squeezed joints turning towards closing in small
//!    steps, and stops (with the joints between it and the palm) when one of its points comes
//!    within [`CLOSING_GAP`] of the object, or at its limits. The fingers so meet the object
//!    from the sides the video had them on, which the squeeze then presses.
//!
//! The hand is checked with dense points ([`PLACEMENT_POINTS`]) against the object's distance
//! grid, so the simulator's sparser points start clear of the object too.

use std::path::{Path, PathBuf};

use glam::{DAffine3, DVec3};
use serde::Serialize;

use super::generate::{CLOSING_GAP, ENCLOSURE_FRICTION, ENCLOSURE_TOUCH, enclosure};
use super::{SimHand, SimObject};
use crate::error::{Error, Result};

/// Hand points the placement checks (as `grasps generate`: about 0.2 mm apart on LEAP's pads).
pub const PLACEMENT_POINTS: usize = 8192;
/// Wrist step of the back-off, m.
const BACK_OFF_STEP: f64 = 0.001;
/// Farthest the wrist backs off, m: a hand deeper than this is not a grasp of this object.
const BACK_OFF_LIMIT: f64 = 0.06;
/// Joint step of closing, radians (metres on prismatic joints); a step that touches is bisected
/// down to 1/32 of it.
const JOINT_STEP: f64 = 0.04;
/// Bisections of an opening or a closing step.
const BISECTIONS: usize = 5;

/// What [`place`] did to a grasp.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PlacementReport {
    /// Deepest hand point inside the object before, m (0 if none).
    pub penetration_before: f64,
    /// … and after (0 unless a finger could not clear at its limits).
    pub penetration_after: f64,
    /// How far the wrist moved back, m.
    pub wrist_back_off: f64,
    /// Fingers that were opened to clear the object.
    pub fingers_opened: usize,
    /// Fingers that touch the object after closing (within [`ENCLOSURE_TOUCH`]).
    pub fingers_touching: usize,
    /// Fingers of the hand.
    pub fingers: usize,
    /// Force-closure estimate of the contacts after closing ([`enclosure`] at
    /// [`ENCLOSURE_FRICTION`]; > 0: no push or twist is free).
    pub enclosure: f64,
    /// With a search ([`place_settled`]): whether the protocol's squeeze settled the placed
    /// grasp (see [`SETTLE_DISPLACEMENT`], [`SETTLE_CONTACTS`]).
    pub settled: Option<bool>,
    /// With a search: how far the chosen wrist is from the video's (m) and turned from it (rad).
    pub search_offset: Option<(f64, f64)>,
    /// With a search: placements tried.
    pub candidates_tried: usize,
}

/// A squeeze settles a grasp when it moves the object at most this far, m …
pub const SETTLE_DISPLACEMENT: f64 = 0.01;
/// … and leaves at least this many of the simulator's hand points touching it.
pub const SETTLE_CONTACTS: usize = 3;
/// Placements a search tries per batch (in parallel), nearest the video's first.
const SEARCH_BATCH: usize = 8;

/// Wrist moves a search tries, nearest the video's pose first: (along the approach towards the
/// object, the two lateral offsets in the palm's plane, m; turn about the approach, rad).
fn search_moves() -> Vec<(f64, f64, f64, f64)> {
    let mut moves = Vec::new();
    for along in [0.0, 0.01, -0.01, 0.02] {
        for u in [0.0, 0.015, -0.015] {
            for v in [0.0, 0.015, -0.015] {
                for turn in [0.0, 15f64.to_radians(), -15f64.to_radians()] {
                    moves.push((along, u, v, turn));
                }
            }
        }
    }
    let cost = |m: &(f64, f64, f64, f64)| (m.0 * m.0 + m.1 * m.1 + m.2 * m.2).sqrt() + 0.05 * m.3.abs();
    moves.sort_by(|a, b| cost(a).total_cmp(&cost(b)));
    moves
}

/// [`place`], then the protocol's squeeze ([`super::squeeze_check`] with `sim_hand`, the
/// simulator's points) decides whether the placed grasp settles; if not, the wrist is moved
/// (along its approach by −1…+2 cm, sideways in the palm's plane by up to 1.5 cm, turned by
/// ±15° about the approach; 108 poses, nearest first) and the hand placed again, until one
/// settles. The first that settles is kept, else the video's own placement. `dense` is the
/// same hand with [`PLACEMENT_POINTS`] for the placement. Errors as [`place`].
pub fn place_settled(
    dense: &SimHand,
    sim_hand: &SimHand,
    object: &SimObject,
    world_T_object: &DAffine3,
    q: &[f64],
    protocol: &super::Protocol,
) -> Result<(Vec<f64>, PlacementReport)> {
    use rayon::prelude::*;
    let wrist = crate::robot::wrist_pose(dense.wrist.map(|i| q[i]));
    let approach = approach_direction(dense, q)?;
    let (side_u, side_v) = approach.any_orthonormal_pair();
    let moves = search_moves();
    let try_move = |&(along, u, v, turn): &(f64, f64, f64, f64)| -> Option<(Vec<f64>, PlacementReport, bool)> {
        let mut start = q.to_vec();
        let pivot = wrist.translation;
        let moved = DAffine3::from_translation(pivot + approach * along + side_u * u + side_v * v)
            * DAffine3::from_axis_angle(approach, turn)
            * DAffine3::from_translation(-pivot)
            * wrist;
        for (i, value) in dense.wrist.into_iter().zip(crate::robot::wrist_values(&moved)) {
            start[i] = value;
        }
        let (placed, report) = place(sim_hand, object, world_T_object, &start).ok()?;
        let trial = super::Trial { q: placed.clone(), world_T_object: *world_T_object };
        let squeeze = super::squeeze_check(sim_hand, object, &trial, protocol).ok()?;
        Some((placed, report, squeeze.settled(SETTLE_DISPLACEMENT, SETTLE_CONTACTS)))
    };
    // The search places with the simulator's points (what its squeeze saw is what the protocol
    // will see); the deepest point of the kept grasp is then measured with the dense points, so
    // that a penetration between sparse points shows in the report.
    let finish = |placed: Vec<f64>, searched: PlacementReport| -> Result<(Vec<f64>, PlacementReport)> {
        let all: Vec<usize> = (0..dense.points.len()).collect();
        let deepest =
            distances(dense, object, world_T_object, &placed, &all).iter().map(|(d, _)| -d).fold(0.0f64, f64::max);
        Ok((placed, PlacementReport { penetration_after: deepest, ..searched }))
    };
    let mut tried = 0;
    // The nearest placement that worked, for when none settles.
    let mut nearest: Option<(Vec<f64>, PlacementReport, f64, f64)> = None;
    for batch in moves.chunks(SEARCH_BATCH) {
        let results: Vec<_> = batch.par_iter().map(|m| (m, try_move(m))).collect();
        for (m, result) in results {
            tried += 1;
            let Some((placed, mut report, settled)) = result else { continue };
            if nearest.is_none() {
                nearest = Some((placed.clone(), report.clone(), (m.0 * m.0 + m.1 * m.1 + m.2 * m.2).sqrt(), m.3.abs()));
            }
            if settled {
                report.settled = Some(true);
                report.search_offset = Some(((m.0 * m.0 + m.1 * m.1 + m.2 * m.2).sqrt(), m.3.abs()));
                report.candidates_tried = tried;
                return finish(placed, report);
            }
        }
    }
    // Nothing settled: the nearest pose that could be placed (the video's own, unless its palm
    // could not be backed out), said so.
    let (placed, mut report, distance, turn) = match nearest {
        Some(n) => n,
        None => {
            let (placed, report) = place(sim_hand, object, world_T_object, q)?;
            (placed, report, 0.0, 0.0)
        }
    };
    report.settled = Some(false);
    report.search_offset = Some((distance, turn));
    report.candidates_tried = tried;
    finish(placed, report)
}

/// A finger: the squeezed joints of one chain from the palm and the hand points they move.
struct Finger {
    joints: Vec<usize>,
    points: Vec<usize>,
}

/// The hand split into palm points (moved by no squeezed joint) and fingers.
fn fingers(hand: &SimHand) -> (Vec<usize>, Vec<Finger>) {
    let model = hand.model;
    // Per link: the topmost squeezed joint above it (the finger's root), and every squeezed
    // joint above it.
    let squeezed_above = |link: usize| -> Vec<usize> {
        let (mut out, mut current) = (Vec::new(), link);
        while let Some(j) = model.links[current].parent_joint {
            if let Some((i, _)) = model.joints[j].column()
                && hand.closing[i].is_some()
            {
                out.push(i);
            }
            current = model.joints[j].parent;
        }
        out
    };
    let mut palm = Vec::new();
    let mut fingers: Vec<(usize, Finger)> = Vec::new();
    for (p, point) in hand.points.iter().enumerate() {
        let above = squeezed_above(point.link);
        let Some(&root) = above.last() else {
            palm.push(p);
            continue;
        };
        let finger = match fingers.iter_mut().find(|(r, _)| *r == root) {
            Some((_, f)) => f,
            None => {
                fingers.push((root, Finger { joints: Vec::new(), points: Vec::new() }));
                &mut fingers.last_mut().expect("just pushed").1
            }
        };
        finger.points.push(p);
        for i in above {
            if !finger.joints.contains(&i) {
                finger.joints.push(i);
            }
        }
    }
    (palm, fingers.into_iter().map(|(_, f)| f).collect())
}

/// Signed distances (m; +∞ beyond the object's grid band) and outward normals (world) of the
/// hand points `which` at `q`.
fn distances(
    hand: &SimHand,
    object: &SimObject,
    world_T_object: &DAffine3,
    q: &[f64],
    which: &[usize],
) -> Vec<(f64, DVec3)> {
    let poses = hand.model.forward(q);
    let object_T_world = world_T_object.inverse();
    which
        .iter()
        .map(|&p| {
            let point = &hand.points[p];
            let world = poses[point.link].transform_point3(point.local);
            match object.sdf.sample(object_T_world.transform_point3(world).as_vec3()) {
                Some((d, g)) => (f64::from(d), world_T_object.transform_vector3(g.as_dvec3()).normalize_or_zero()),
                None => (f64::INFINITY, DVec3::ZERO),
            }
        })
        .collect()
}

/// Moves the floating wrist of `q` by `offset` (world, m).
fn shift_wrist(hand: &SimHand, q: &mut [f64], offset: DVec3) {
    let pose = crate::robot::wrist_pose(hand.wrist.map(|i| q[i]));
    let moved = DAffine3::from_translation(offset) * pose;
    for (i, v) in hand.wrist.into_iter().zip(crate::robot::wrist_values(&moved)) {
        q[i] = v;
    }
}

/// The hand's approach direction at `q` (world, unit): the mean motion of its finger points from
/// open to their closing limits, turned by the wrist, which is the way the palm faces.
fn approach_direction(hand: &SimHand, q: &[f64]) -> Result<DVec3> {
    let model = hand.model;
    let mut open = model.configuration(&Default::default())?;
    for &i in &hand.wrist {
        open[i] = 0.0;
    }
    // Every squeezed joint at its closing limit: the palm is what that does not move.
    let limits = model.actuated_limits();
    let closed: Vec<f64> = (0..open.len())
        .map(|i| match hand.closing[i] {
            Some(sign) if sign > 0.0 => limits[i].1,
            Some(_) => limits[i].0,
            None => open[i],
        })
        .collect();
    let (_, closing_local) = hand.palm_frame(&closed, &open)?;
    let wrist = crate::robot::wrist_pose(hand.wrist.map(|i| q[i]));
    Ok(wrist.transform_vector3(closing_local).normalize_or(DVec3::X))
}

/// Places grasp `q` (actuated configuration of `hand`'s model, floating wrist included) on
/// `object` at `world_T_object` as the module doc describes: palm backed off, fingers opened
/// clear and closed onto the object. `hand` should carry dense points ([`PLACEMENT_POINTS`],
/// [`SimHand::resampled`]). Returns the placed configuration, within the joint limits.
///
/// Errors: a configuration of the wrong length or not finite; a palm still inside the object
/// after backing off 6 cm (`BACK_OFF_LIMIT`: the hand is not grasping this object).
pub fn place(
    hand: &SimHand,
    object: &SimObject,
    world_T_object: &DAffine3,
    q: &[f64],
) -> Result<(Vec<f64>, PlacementReport)> {
    let model = hand.model;
    if q.len() != model.actuated_len() {
        return Err(Error::ShapeMismatch {
            what: "grasp configuration".into(),
            expected: model.actuated_len(),
            got: q.len(),
        });
    }
    if let Some(i) = q.iter().position(|v| !v.is_finite()) {
        return Err(Error::InvalidValue {
            what: format!("grasp configuration entry {i} ({})", model.actuated_names()[i]),
            problem: "is not finite".into(),
        });
    }
    let limits = model.actuated_limits();
    let mut q = q.to_vec();
    model.clamp(&mut q);
    let (palm, fingers) = fingers(hand);
    let all: Vec<usize> = (0..hand.points.len()).collect();
    let deepest = |q: &[f64], which: &[usize]| {
        distances(hand, object, world_T_object, q, which).iter().map(|(d, _)| -d).fold(0.0f64, f64::max)
    };
    let mut report =
        PlacementReport { penetration_before: deepest(&q, &all), fingers: fingers.len(), ..Default::default() };
    let gap = f64::from(CLOSING_GAP);
    // The way out: the mean outward normal, weighted by depth, where points of `which` are
    // closer to the object than `margin` (the palm: inside it; a finger: within the gap).
    let way_out = |q: &[f64], which: &[usize], margin: f64| -> Option<DVec3> {
        let inside: DVec3 = distances(hand, object, world_T_object, q, which)
            .iter()
            .filter(|(d, _)| *d < margin)
            .map(|(d, n)| *n * (margin - d))
            .sum();
        (inside != DVec3::ZERO).then(|| inside.normalize_or_zero())
    };
    // The wrist's net move, and the length of its path: the limit bounds the path, since the
    // way out can turn back and forth across a thin part (a handle) without the net move growing.
    let (mut back_off, mut travelled) = (DVec3::ZERO, 0.0f64);
    // Where the mean normal turns back and forth (a thin wall, a rim), the second half of the
    // path backs off against the approach instead.
    let approach = approach_direction(hand, &q)?;
    let back_off_palm = |q: &mut Vec<f64>, back_off: &mut DVec3, travelled: &mut f64| -> Result<()> {
        while let Some(normal_out) = way_out(q, &palm, 0.0) {
            let out = if *travelled > 0.5 * BACK_OFF_LIMIT { -approach } else { normal_out };
            if *travelled > BACK_OFF_LIMIT {
                return Err(Error::InvalidValue {
                    what: format!("grasp of {:?}", object.name),
                    problem: format!(
                        "the palm is still {:.1} mm inside the object after moving the wrist {:.0} mm out: the hand does not grasp this object here",
                        1e3 * deepest(q, &palm),
                        1e3 * BACK_OFF_LIMIT
                    ),
                });
            }
            shift_wrist(hand, q, out * BACK_OFF_STEP);
            *back_off += out * BACK_OFF_STEP;
            *travelled += BACK_OFF_STEP;
        }
        Ok(())
    };
    back_off_palm(&mut q, &mut back_off, &mut travelled)?;
    // Open each finger inside the object until it clears; if one cannot, the wrist goes back.
    let open_value = |i: usize| 0f64.clamp(limits[i].0, limits[i].1);
    let mut opened = vec![false; fingers.len()];
    'clear: loop {
        for (f, finger) in fingers.iter().enumerate() {
            let clear =
                |q: &[f64]| distances(hand, object, world_T_object, q, &finger.points).iter().all(|(d, _)| *d >= gap);
            if clear(&q) {
                continue;
            }
            opened[f] = true;
            let start: Vec<f64> = finger.joints.iter().map(|&i| q[i]).collect();
            let at = |q: &mut Vec<f64>, t: f64| {
                for (&i, &s) in finger.joints.iter().zip(&start) {
                    q[i] = s + t * (open_value(i) - s);
                }
            };
            // The least opening (fraction of the way to open) that clears, by bisection.
            at(&mut q, 1.0);
            let cleared = clear(&q);
            if cleared {
                let (mut shut, mut open) = (0.0, 1.0);
                for _ in 0..2 * BISECTIONS {
                    let mid = 0.5 * (shut + open);
                    at(&mut q, mid);
                    if clear(&q) { open = mid } else { shut = mid }
                }
                at(&mut q, open);
            }
            if !cleared {
                // Even open, this finger is inside: the wrist goes back along the way out of
                // the whole hand, and the fingers are checked again.
                let out = way_out(&q, &finger.points, gap).unwrap_or(DVec3::ZERO);
                if out == DVec3::ZERO || travelled > BACK_OFF_LIMIT {
                    break 'clear;
                }
                shift_wrist(hand, &mut q, out * 2.0 * BACK_OFF_STEP);
                back_off += out * 2.0 * BACK_OFF_STEP;
                travelled += 2.0 * BACK_OFF_STEP;
                back_off_palm(&mut q, &mut back_off, &mut travelled)?;
                continue 'clear;
            }
        }
        break;
    }
    report.fingers_opened = opened.iter().filter(|o| **o).count();
    report.wrist_back_off = back_off.length();
    // Close every finger onto the object: its squeezed joints turn towards closing together; a
    // point that comes within the gap stops the joints between its link and the palm, and the
    // joints below it go on, so that the distal links wrap on past where the first one touched.
    for finger in &fingers {
        let mut frozen = vec![false; finger.joints.len()];
        let max_steps = finger
            .joints
            .iter()
            .map(|&i| ((limits[i].1 - limits[i].0) / JOINT_STEP).ceil() as usize)
            .max()
            .unwrap_or(0);
        let freeze_touching = |q: &[f64], frozen: &mut [bool]| {
            let d = distances(hand, object, world_T_object, q, &finger.points);
            for (&p, (distance, _)) in finger.points.iter().zip(&d) {
                if *distance < gap {
                    for (k, &i) in finger.joints.iter().enumerate() {
                        frozen[k] |= hand.moves_link(i, hand.points[p].link);
                    }
                }
            }
        };
        freeze_touching(&q, &mut frozen);
        // `q` with the finger's moving joints `fraction` of a step further closed.
        let stepped = |q: &[f64], frozen: &[bool], fraction: f64| -> Vec<f64> {
            let mut next = q.to_vec();
            for (k, &i) in finger.joints.iter().enumerate() {
                if !frozen[k] {
                    let sign = hand.closing[i].expect("a finger's joints are squeezed");
                    next[i] = (q[i] + sign * fraction * JOINT_STEP).clamp(limits[i].0, limits[i].1);
                }
            }
            next
        };
        for _ in 0..max_steps {
            let next = stepped(&q, &frozen, 1.0);
            let moving: Vec<bool> = finger.joints.iter().map(|&i| next[i] != q[i]).collect();
            for (k, m) in moving.iter().enumerate() {
                frozen[k] |= !m;
            }
            if frozen.iter().all(|f| *f) {
                break;
            }
            let mut touched = frozen.clone();
            freeze_touching(&next, &mut touched);
            if touched == frozen {
                q = next;
                continue;
            }
            // The step touches: the largest part of it that does not, by bisection, then the
            // joints that the touching points hang below stop there and the rest go on.
            let (mut clear_part, mut touching_part) = (0.0, 1.0);
            for _ in 0..BISECTIONS {
                let mid = 0.5 * (clear_part + touching_part);
                let mut probe = frozen.clone();
                freeze_touching(&stepped(&q, &frozen, mid), &mut probe);
                if probe == frozen { clear_part = mid } else { touching_part = mid }
            }
            q = stepped(&q, &frozen, clear_part);
            freeze_touching(&stepped(&q, &frozen, (touching_part - clear_part).max(1.0 / 32.0)), &mut frozen);
        }
    }
    let after = distances(hand, object, world_T_object, &q, &all);
    report.penetration_after = after.iter().map(|(d, _)| -d).fold(0.0f64, f64::max);
    let touch = f64::from(ENCLOSURE_TOUCH);
    report.fingers_touching = fingers.iter().filter(|f| f.points.iter().any(|&p| after[p].0 < touch)).count();
    let contacts = hand.touching_points(object, world_T_object, &q, ENCLOSURE_TOUCH);
    let centre = world_T_object.transform_point3(object.centre);
    report.enclosure = enclosure(&contacts, centre, object.radius, ENCLOSURE_FRICTION);
    Ok((q, report))
}

/// `target` relative to the folder `base` when both are under a common root, else `target`
/// made absolute: grasp files name their meshes relative to themselves.
pub fn relative_path(target: &Path, base: &Path) -> Result<String> {
    let absolute = |p: &Path| -> Result<PathBuf> { std::path::absolute(p).map_err(|e| Error::io(p, e)) };
    let (target, base) = (absolute(target)?, absolute(base)?);
    let normal = |p: &Path| -> Vec<std::ffi::OsString> {
        let mut parts: Vec<std::ffi::OsString> = Vec::new();
        for c in p.components() {
            match c {
                std::path::Component::ParentDir => {
                    let _ = parts.pop();
                }
                std::path::Component::CurDir => {}
                other => parts.push(other.as_os_str().to_os_string()),
            }
        }
        parts
    };
    let (t, b) = (normal(&target), normal(&base));
    let common = t.iter().zip(&b).take_while(|(x, y)| x == y).count();
    if common == 0 {
        return Ok(target.display().to_string());
    }
    let mut relative = PathBuf::new();
    for _ in common..b.len() {
        relative.push("..");
    }
    for part in &t[common..] {
        relative.push(part);
    }
    Ok(relative.to_string_lossy().replace('\\', "/"))
}

/// Where a video grasp's joints come from.
#[derive(Clone, Debug)]
pub enum JointSource {
    /// Retargeted joints (`vm-engine retarget`), every frame.
    Retargeted(crate::retarget::RobotTrajectory),
    /// Robot-hand ContactOpt's joints (`vm-engine contactopt --robot`), frames t1..=t2.
    ContactOpt(crate::contactopt::RefinedTrajectory),
}

impl JointSource {
    /// The retargeted joints of the robot trajectory folder `dir`.
    pub fn read_retargeted(dir: &Path) -> Result<JointSource> {
        crate::retarget::RobotTrajectory::read(dir).map(JointSource::Retargeted)
    }

    /// The refined joints of the ContactOpt folder `dir` (robot joints).
    pub fn read_contactopt(dir: &Path) -> Result<JointSource> {
        let refined = crate::contactopt::RefinedTrajectory::read(dir)?;
        if refined.kind != Some(crate::contactopt::RefinedHand::Robot) {
            return Err(Error::InvalidValue {
                what: format!("ContactOpt result {}", dir.display()),
                problem: "refines the human hand; grasps need robot joints (contactopt --robot)".into(),
            });
        }
        Ok(JointSource::ContactOpt(refined))
    }

    /// The joints at `frame` for a hand of `joint_names`. Errors: other joints, a frame the
    /// source does not hold, no hand in that frame.
    pub fn joints_at(&self, joint_names: &[&str], frame: usize) -> Result<Vec<f64>> {
        let (what, names, q) = match self {
            JointSource::Retargeted(t) => {
                (format!("retargeted joints of {:?}", t.robot), &t.joint_names, t.q.get(frame).map(Option::as_deref))
            }
            JointSource::ContactOpt(r) => (
                format!("ContactOpt joints of {:?} (frames {}..={})", r.hand, r.t1, r.t2),
                &r.joint_names,
                (r.t1..=r.t2).contains(&frame).then(|| r.q_at(frame)),
            ),
        };
        let fail = |problem: String| Error::InvalidValue { what: what.clone(), problem };
        if names.len() != joint_names.len() || names.iter().zip(joint_names).any(|(a, b)| a != b) {
            return Err(fail(format!("joints {names:?}, the hand has {joint_names:?}")));
        }
        match q {
            None => Err(fail(format!("no frame {frame}"))),
            Some(None) => Err(fail(format!("frame {frame} has no hand (NaN joints)"))),
            Some(Some(q)) => Ok(q.to_vec()),
        }
    }
}

/// One grasp taken from a video, with what placing it did.
#[derive(Clone, Debug, Serialize)]
pub struct VideoGraspEntry {
    /// The frame it was taken at.
    pub frame: usize,
    /// Which of the joint sources it came from (index into the sources given).
    pub source: usize,
    /// The grasp-set entry.
    pub record: super::grasps::GraspRecord,
    /// What [`place`] did (none: the joints were kept as they were).
    pub placement: Option<PlacementReport>,
}

/// How a grasp is placed before it is written (a video grasp, or every grasp of a set with
/// [`place_set`]).
#[derive(Clone, Debug)]
pub enum VideoPlacement {
    /// The joints as they are.
    AsIs,
    /// [`place`]: backed off, opened clear, closed onto the object.
    Place,
    /// [`place_settled`] under this protocol's squeeze.
    Settle(super::Protocol),
}

/// Grasp-set entries of the video in `trajectory` (a reconstructed trajectory folder), for
/// `hand` (its model with a floating wrist, the simulator's points), at `frames` (default: t2,
/// the stable grasp), with joints from `joints`, placed as `placement` says. With several joint
/// sources (say ContactOpt's and the retargeted joints) and [`VideoPlacement::Settle`], each
/// frame takes the first source, in order, whose placement the squeeze settles (else the
/// first); otherwise the first source alone is used. The entries name the object `name`,
/// its mesh `object.obj` relative to `grasp_file`'s folder, its pose at the frame and the
/// manifest's mass. Errors name the file: a trajectory without a grasp segment, joints of the
/// wrong shape or without a hand at a frame, a mesh that is not watertight; a frame past the
/// video; a palm that cannot be backed out of the object.
pub fn grasps_from_video(
    hand: &SimHand,
    trajectory: &Path,
    joints: &[JointSource],
    frames: Option<&[usize]>,
    placement: &VideoPlacement,
    name: &str,
    grasp_file: &Path,
) -> Result<Vec<VideoGraspEntry>> {
    let video = crate::recon::Trajectory::read(trajectory)?;
    let frames: Vec<usize> = frames.map_or_else(|| vec![video.t2], <[usize]>::to_vec);
    if let Some(&f) = frames.iter().find(|&&f| f >= video.frames) {
        return Err(Error::InvalidValue {
            what: format!("grasp frame {f}"),
            problem: format!("the video {} has {} frames", trajectory.display(), video.frames),
        });
    }
    let mesh_path = crate::recon::Trajectory::object_mesh_path(trajectory);
    let object = SimObject::from_mesh(&video.object_mesh, video.object_mass, name)
        .map_err(|e| Error::Format { path: mesh_path.clone(), message: e.to_string() })?;
    let dense;
    let placed = !matches!(placement, VideoPlacement::AsIs);
    let placing = if placed && hand.point_count() < PLACEMENT_POINTS {
        dense = hand.resampled(PLACEMENT_POINTS)?;
        &dense
    } else {
        hand
    };
    let base = grasp_file.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mesh_name = relative_path(&mesh_path, base)?;
    if joints.is_empty() {
        return Err(Error::InvalidValue { what: "video grasp".into(), problem: "no joint source given".into() });
    }
    let sources = match placement {
        VideoPlacement::Settle(_) => joints,
        _ => &joints[..1],
    };
    frames
        .iter()
        .map(|&frame| {
            let world_T_object = video.object_pose(frame);
            let in_frame = |e: Error| Error::InvalidValue {
                what: format!("frame {frame} of {}", trajectory.display()),
                problem: e.to_string(),
            };
            let mut chosen: Option<(usize, Vec<f64>, Option<PlacementReport>)> = None;
            for (s, source) in sources.iter().enumerate() {
                let q = source.joints_at(&hand.model.actuated_names(), frame)?;
                let (q, report) = match placement {
                    VideoPlacement::AsIs => (q, None),
                    VideoPlacement::Place => {
                        let (q, report) = place(placing, &object, &world_T_object, &q).map_err(in_frame)?;
                        (q, Some(report))
                    }
                    VideoPlacement::Settle(protocol) => {
                        match place_settled(placing, hand, &object, &world_T_object, &q, protocol) {
                            Ok((q, report)) => (q, Some(report)),
                            // A later source may still place.
                            Err(e) if s + 1 < sources.len() => {
                                if chosen.is_none() {
                                    tracing::debug!("joint source {s}: {e}");
                                }
                                continue;
                            }
                            Err(e) if chosen.is_none() => return Err(in_frame(e)),
                            Err(_) => break,
                        }
                    }
                };
                let settled = report.as_ref().and_then(|r| r.settled) == Some(true);
                if chosen.is_none() || settled {
                    chosen = Some((s, q, report));
                }
                if settled {
                    break;
                }
            }
            let (source, q, placement) = chosen.expect("the last source either placed or returned its error");
            let record = super::grasps::GraspRecord {
                object: name.to_string(),
                mesh: Some(mesh_name.clone()),
                mass: video.object_mass,
                object_pose: Some(crate::geom::pose_rows(&world_T_object)),
                joints: hand.model.named(&q),
                label: None,
            };
            Ok(VideoGraspEntry { frame, source, record, placement })
        })
        .collect()
}

/// What placing one grasp of a set did ([`place_set`]).
#[derive(Clone, Debug, Serialize)]
pub struct SetPlacement {
    /// The grasp's index in the set.
    pub grasp: usize,
    /// What [`place`] did, or why the grasp could not be placed (it is then kept as it was).
    pub outcome: std::result::Result<PlacementReport, String>,
}

/// Every grasp of `set` (read from `path`) placed on its object as `placement` says, the way
/// the chain's video grasps are before they go to the simulator: for grasps made elsewhere
/// (DRO's predictions, other tools' sets) that start inside the object or short of it.
/// `hand` is the set's hand with the simulator's points (dense placement points are made
/// here); `objects` holds every object the set names (see [`super::eval::resolve_objects`]).
/// Grasps run in parallel. A grasp that cannot be placed (a palm that cannot be backed out of
/// the object) is kept as it was, its report saying why; mesh paths are rewritten relative to
/// `output` (the file the placed set will be written to). Errors: an object missing from
/// `objects`, a joint the hand lacks (naming the grasp and `path`).
pub fn place_set(
    hand: &SimHand,
    objects: &std::collections::BTreeMap<String, SimObject>,
    set: &super::grasps::GraspSet,
    path: &Path,
    placement: &VideoPlacement,
    output: &Path,
) -> Result<(super::grasps::GraspSet, Vec<SetPlacement>)> {
    use rayon::prelude::*;
    let dense;
    let placing = if hand.point_count() < PLACEMENT_POINTS {
        dense = hand.resampled(PLACEMENT_POINTS)?;
        &dense
    } else {
        hand
    };
    let input_base = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let output_base = output.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut jobs = Vec::with_capacity(set.grasps.len());
    for (g, grasp) in set.grasps.iter().enumerate() {
        let object = objects.get(&grasp.object).ok_or_else(|| Error::Format {
            path: path.to_path_buf(),
            message: format!("grasp {g}: object {:?} is not among the objects given", grasp.object),
        })?;
        jobs.push((g, grasp, object, grasp.configuration(hand.model, g, path)?));
    }
    let placed: Vec<(super::grasps::GraspRecord, SetPlacement)> = jobs
        .into_par_iter()
        .map(|(g, grasp, object, q)| {
            let world_T_object = grasp.world_T_object();
            let result = match placement {
                VideoPlacement::AsIs => Ok((q.clone(), PlacementReport::default())),
                VideoPlacement::Place => place(placing, object, &world_T_object, &q),
                VideoPlacement::Settle(protocol) => place_settled(placing, hand, object, &world_T_object, &q, protocol),
            };
            let mut record = grasp.clone();
            if let Some(mesh) = &grasp.mesh {
                let resolved = input_base.join(mesh);
                record.mesh = Some(relative_path(&resolved, output_base)?);
            }
            let outcome = match result {
                Ok((placed_q, report)) => {
                    record.joints = hand.model.named(&placed_q);
                    Ok(report)
                }
                Err(e) => Err(e.to_string()),
            };
            Ok((record, SetPlacement { grasp: g, outcome }))
        })
        .collect::<Result<_>>()?;
    let (grasps, reports) = placed.into_iter().unzip();
    Ok((super::grasps::GraspSet { format: set.format.clone(), hand: set.hand.clone(), grasps }, reports))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{Hand, LoadOptions};

    fn leap() -> Hand {
        Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap()
    }

    /// `hand` with `points` simulator points, the soup can, and a generated side grasp of it
    /// (closed onto the can, 3 mm clear).
    fn can_grasp(hand: &Hand, points: usize) -> (SimHand<'_>, SimObject, Vec<f64>) {
        let sim_hand = SimHand::new(&hand.model, &hand.closing, points).unwrap();
        let object = super::super::objects::load_object("soup_can").unwrap();
        let closed = hand.model.configuration(&hand.closing).unwrap();
        let placement = super::super::generate::Placement {
            direction: DVec3::X,
            roll: 0.3,
            offset: DVec3::ZERO,
            standoff: 0.003,
            close: true,
        };
        let grasp =
            super::super::generate::place_grasp(&sim_hand, &object, &DAffine3::IDENTITY, &closed, &placement).unwrap();
        (sim_hand, object, grasp.q)
    }

    #[test]
    fn a_grasp_pushed_into_the_object_is_backed_off_and_closed_onto_it() {
        let hand = leap();
        let (sim_hand, object, grasp_q) = can_grasp(&hand, 2048);
        // The whole hand 15 mm further in along the approach: the palm and fingers inside.
        let mut deep = grasp_q.clone();
        shift_wrist(&sim_hand, &mut deep, DVec3::X * 0.015);
        let (placed, report) = place(&sim_hand, &object, &DAffine3::IDENTITY, &deep).unwrap();
        assert!(report.penetration_before > 0.01, "{report:?}");
        assert!(report.penetration_after < 1e-4, "{report:?}");
        assert!(report.wrist_back_off > 0.005 && report.wrist_back_off < 0.03, "{report:?}");
        assert!(report.fingers_touching >= 3, "{report:?}");
        let limits = hand.model.actuated_limits();
        assert!(placed.iter().zip(&limits).all(|(v, (lo, hi))| (lo - 1e-12..=hi + 1e-12).contains(v)));
        // The simulator's points start clear too: no trial of it starts too deep.
        let trial = super::super::Trial { q: placed, world_T_object: DAffine3::IDENTITY };
        let protocol = super::super::Protocol::videomanip();
        let squeeze = super::super::squeeze_check(&sim_hand, &object, &trial, &protocol).unwrap();
        assert!(!squeeze.start_too_deep && squeeze.start.max_penetration < 1e-3, "{squeeze:?}");
        // Bad input is an error, not a panic.
        assert!(place(&sim_hand, &object, &DAffine3::IDENTITY, &deep[1..]).is_err());
        let mut nan = deep.clone();
        nan[3] = f64::NAN;
        assert!(place(&sim_hand, &object, &DAffine3::IDENTITY, &nan).unwrap_err().to_string().contains("not finite"));
    }

    #[test]
    fn a_set_is_placed_grasp_by_grasp_and_an_unplaceable_grasp_is_kept_and_said_so() {
        let hand = leap();
        let (sim_hand, object, grasp_q) = can_grasp(&hand, 1024);
        let mut deep = grasp_q.clone();
        shift_wrist(&sim_hand, &mut deep, DVec3::X * 0.015);
        // The wrist at the can's axis, 10 cm further in: no back-off within the limit frees it.
        let mut through = grasp_q.clone();
        shift_wrist(&sim_hand, &mut through, DVec3::X * 0.1);
        let record = |q: &[f64], mesh: Option<&str>| super::super::grasps::GraspRecord {
            object: "soup_can".into(),
            mesh: mesh.map(str::to_string),
            mass: None,
            object_pose: None,
            joints: hand.model.named(q),
            label: Some("predicted".into()),
        };
        let dir = std::env::temp_dir().join(format!("vm-place-set-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("in")).unwrap();
        let set = super::super::grasps::GraspSet {
            format: super::super::grasps::FORMAT.into(),
            hand: "leap".into(),
            grasps: vec![record(&deep, Some("can.obj")), record(&through, Some("can.obj"))],
        };
        let objects: std::collections::BTreeMap<String, SimObject> = [("soup_can".to_string(), object)].into();
        let input = dir.join("in/set.json");
        let output = dir.join("out/placed.json");
        let (placed, reports) = place_set(&sim_hand, &objects, &set, &input, &VideoPlacement::Place, &output).unwrap();
        assert_eq!(placed.grasps.len(), 2);
        let first = reports[0].outcome.as_ref().unwrap();
        assert!(first.penetration_before > 0.01 && first.penetration_after < 1e-4, "{first:?}");
        assert!(first.fingers_touching >= 3, "{first:?}");
        assert_ne!(placed.grasps[0].joints, set.grasps[0].joints);
        assert_eq!(placed.grasps[0].label.as_deref(), Some("predicted"));
        // The second cannot be backed out: kept as it was, with the reason.
        assert!(reports[1].outcome.as_ref().unwrap_err().contains("inside the object"), "{:?}", reports[1]);
        assert_eq!(placed.grasps[1].joints, set.grasps[1].joints);
        // Mesh paths follow the output file's folder.
        assert_eq!(placed.grasps[0].mesh.as_deref(), Some("../in/can.obj"));
        // An object the set names but nobody gave: an error naming the file.
        let mut stranger = set.clone();
        stranger.grasps[0].object = "teapot".into();
        let e = place_set(&sim_hand, &objects, &stranger, &input, &VideoPlacement::Place, &output).unwrap_err();
        assert!(e.to_string().contains("teapot") && e.to_string().contains("set.json"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn joint_sources_give_their_frames_and_clear_errors() {
        let frame =
            |q: &[f64]| crate::retarget::RobotFrame { q: Default::default(), residuals: vec![], iterations: q.len() };
        let retargeted = JointSource::Retargeted(crate::retarget::RobotTrajectory {
            robot: "r".into(),
            joint_names: vec!["a".into(), "b".into()],
            scaling_factor: 1.0,
            frames: vec![Some(frame(&[0.0, 0.1])), Some(frame(&[1.0, 1.1])), None],
            q: vec![Some(vec![0.0, 0.1]), Some(vec![1.0, 1.1]), None],
        });
        assert_eq!(retargeted.joints_at(&["a", "b"], 1).unwrap(), vec![1.0, 1.1]);
        assert!(retargeted.joints_at(&["a", "b"], 2).unwrap_err().to_string().contains("no hand"));
        assert!(retargeted.joints_at(&["a", "b"], 3).unwrap_err().to_string().contains("no frame 3"));
        assert!(retargeted.joints_at(&["a", "c"], 1).unwrap_err().to_string().contains("the hand has"));
        let refined = JointSource::ContactOpt(crate::contactopt::RefinedTrajectory {
            hand: "r".into(),
            t1: 4,
            t2: 5,
            joint_names: vec!["a".into(), "b".into()],
            frames: vec![],
            kind: Some(crate::contactopt::RefinedHand::Robot),
            q: vec![Some(vec![4.0, 4.1]), Some(vec![5.0, 5.1])],
        });
        assert_eq!(refined.joints_at(&["a", "b"], 5).unwrap(), vec![5.0, 5.1]);
        let outside = refined.joints_at(&["a", "b"], 3).unwrap_err().to_string();
        assert!(outside.contains("frames 4..=5") && outside.contains("no frame 3"), "{outside}");
    }

    #[test]
    fn mesh_paths_are_written_relative_to_the_grasp_file() {
        assert_eq!(
            relative_path(Path::new("/a/b/traj/object.obj"), Path::new("/a/b/sets")).unwrap(),
            "../traj/object.obj"
        );
        assert_eq!(relative_path(Path::new("/a/b/object.obj"), Path::new("/a/b")).unwrap(), "object.obj");
        assert_eq!(relative_path(Path::new("/a/./b/../c.obj"), Path::new("/a")).unwrap(), "c.obj");
    }
}
