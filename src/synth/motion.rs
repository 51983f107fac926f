//! The scripted motion of a scene: where the object and the hand are in every frame.
//!
//! The grasp is solved against the object's surface, not placed by hand: the palm moves along the
//! approach direction until it is a few millimetres from the object (or the table), then every
//! finger closes along its own closing path until its first contact (bisection to within a
//! fraction of a millimetre). Approach, closing, holding and manipulation follow min-jerk timing,
//! so motion is smooth and starts and ends at rest, as people's reaching does.

use std::collections::BTreeMap;

use glam::{DAffine3, DQuat, DVec3, Vec3};

use super::scene::{GraspKind, Manipulation, Scene};
use crate::error::{Error, Result};
use crate::geom::grid::SurfaceIndex;
use crate::geom::min_jerk;
use crate::human::{FINGERS, HumanHand};
use crate::robot::surface::PointOnLink;

/// Gap kept between the palm and the object when the approach ends, metres.
const PALM_GAP: f64 = 0.003;
/// A finger stops closing at this distance from the object, metres (touching).
const TOUCH: f64 = 0.001;

/// Where everything is in every frame, and the script's segment boundaries.
#[derive(Clone, Debug)]
pub struct Motion {
    /// `world_T_object` per frame (the bundled object's own frame, metres).
    pub world_T_object: Vec<DAffine3>,
    /// Human hand configuration per frame (see [`HumanHand`]; wrist values first).
    pub hand_q: Vec<Vec<f64>>,
    /// First frame of finger closing: the hand is at the object.
    pub t1: usize,
    /// Last frame before the object moves (grasp-only videos: the frame closing ends).
    pub t2: usize,
    /// Per finger (thumb … little): whether it touches the object at the grasp.
    pub finger_contact: [bool; 5],
    /// Closure reached per finger (0 open … 1 fist).
    pub finger_closure: [f64; 5],
}

/// Closing path end points per finger joint: (name suffix, value at closure 1).
const FINGER_CLOSED: [(&str, f64); 4] = [("abduction", 0.0), ("mcp", 1.35), ("pip", 1.55), ("dip", 1.0)];
const THUMB_CLOSED: [(&str, f64); 4] = [("abduction", 0.7), ("cmc", 0.6), ("mcp", 0.5), ("ip", 0.9)];

/// The configuration of `hand` with the wrist at `world_T_wrist` and each finger at `closure`.
fn hand_configuration(hand: &HumanHand, world_T_wrist: &DAffine3, closure: [f64; 5]) -> Result<Vec<f64>> {
    let mut values = BTreeMap::new();
    for (name, v) in crate::robot::WRIST_JOINTS.iter().zip(crate::robot::wrist_values(world_T_wrist)) {
        values.insert(name.to_string(), v);
    }
    for (f, finger) in FINGERS.iter().enumerate() {
        let (closed, names) = if f == 0 {
            (THUMB_CLOSED, ["abduction", "cmc", "mcp", "ip"])
        } else {
            (FINGER_CLOSED, ["abduction", "mcp", "pip", "dip"])
        };
        for ((_, end), name) in closed.iter().zip(names) {
            values.insert(format!("{finger}_{name}"), end * closure[f]);
        }
    }
    let mut q = hand.model.configuration(&values)?;
    hand.model.clamp(&mut q);
    Ok(q)
}

/// Signed clearance of world point `p` from the object (or the table top, whichever is nearer),
/// metres; `None` when farther than `reach` from both.
fn clearance(object: &SurfaceIndex, p: DVec3, reach: f64) -> Option<f64> {
    let to_object = object.signed_distance(p.as_vec3(), reach as f32).map(f64::from);
    let to_table = (p.z < reach).then_some(p.z);
    match (to_object, to_table) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// Least clearance of `points` placed by `poses`.
fn least_clearance(object: &SurfaceIndex, poses: &[DAffine3], points: &[PointOnLink], reach: f64) -> f64 {
    points
        .iter()
        .filter_map(|p| {
            clearance(object, poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3()), reach)
        })
        .fold(f64::INFINITY, f64::min)
}

/// Solves the grasp and scripts every frame of `scene`.
///
/// `object` indexes the object's surface at its resting pose `world_T_rest` (world frame),
/// `object_height` is its height. Errors if the hand cannot reach the object.
pub fn script(
    scene: &Scene,
    hand: &HumanHand,
    object: &SurfaceIndex,
    world_T_rest: &DAffine3,
    object_height: f64,
) -> Result<Motion> {
    let spec = &scene.hand;
    let surface = hand.surface(800)?;
    let up = DVec3::Z;
    let yaw = spec.approach_yaw_deg.to_radians();
    let approach = DVec3::new(yaw.cos(), yaw.sin(), 0.0);
    // Wrist orientation: columns x (towards the fingers), y (thumb side for a right hand),
    // z = x × y; the palm faces −z. A left hand is the mirror image: its thumb is on −y.
    let thumb_sign = if spec.side == crate::capture::Side::Right { 1.0 } else { -1.0 };
    let (z_axis, x_axis, motion_direction) = match spec.grasp {
        GraspKind::Side => (-approach, thumb_sign * up.cross(-approach), approach),
        GraspKind::Top => (up, approach, -up),
    };
    let y_axis = z_axis.cross(x_axis);
    let rotation = DQuat::from_mat3(&glam::DMat3::from_cols(x_axis, y_axis, z_axis)).normalize();
    let shape = &hand.shape;
    let palm_centre = DVec3::new(0.5 * shape.palm.x, 0.0, -0.5 * shape.palm.z);
    let target = match (spec.target, spec.grasp) {
        (Some(t), _) => world_T_rest.transform_point3(DVec3::from_array(t)),
        (None, GraspKind::Side) => world_T_rest.transform_point3(DVec3::new(0.0, 0.0, spec.height * object_height)),
        (None, GraspKind::Top) => world_T_rest.transform_point3(DVec3::new(0.0, 0.0, object_height)),
    };
    let wrist_at =
        |d: f64| DAffine3::from_rotation_translation(rotation, target - rotation * palm_centre - motion_direction * d);
    let preshape = [spec.preshape; 5];
    let clearance_at = |d: f64| -> Result<f64> {
        let q = hand_configuration(hand, &wrist_at(d), preshape)?;
        Ok(least_clearance(object, &hand.model.forward(&q), &surface, 0.05))
    };
    // March in until the hand comes within the gap, then bisect.
    let (mut far, mut near) = (0.3, f64::NAN);
    let mut d = far;
    while d > -0.2 {
        if clearance_at(d)? < PALM_GAP {
            near = d;
            break;
        }
        far = d;
        d -= 0.002;
    }
    if near.is_nan() {
        return Err(Error::InvalidValue {
            what: format!("scene {:?}: hand.target", scene.name),
            problem: "the palm passes the object without touching it".into(),
        });
    }
    if far == 0.3 && near == 0.3 {
        return Err(Error::InvalidValue {
            what: format!("scene {:?}: hand", scene.name),
            problem: "the hand touches the object or table 30 cm before the grasp point".into(),
        });
    }
    for _ in 0..30 {
        let mid = 0.5 * (far + near);
        if clearance_at(mid)? < PALM_GAP { near = mid } else { far = mid }
    }
    let world_T_grasp = wrist_at(far);

    // Close each finger until its first touch.
    let mut closure = preshape;
    let mut finger_contact = [false; 5];
    for (f, finger) in FINGERS.iter().enumerate() {
        let links: Vec<u32> = ["base", "bone1", "bone2"]
            .iter()
            .filter_map(|part| hand.model.link_index(&format!("{finger}_{part}")).map(|l| l as u32))
            .collect();
        let points: Vec<PointOnLink> = surface.iter().filter(|p| links.contains(&p.link)).copied().collect();
        let finger_clearance = |t: f64| -> Result<f64> {
            let mut c = closure;
            c[f] = t;
            let q = hand_configuration(hand, &world_T_grasp, c)?;
            Ok(least_clearance(object, &hand.model.forward(&q), &points, 0.05))
        };
        if finger_clearance(spec.preshape)? <= TOUCH {
            finger_contact[f] = true;
            continue;
        }
        let (mut open, mut t) = (spec.preshape, spec.preshape);
        let mut touched = false;
        while t < spec.max_closure {
            let next = (t + 0.01).min(spec.max_closure);
            if finger_clearance(next)? <= TOUCH {
                (open, t) = (t, next);
                touched = true;
                break;
            }
            (open, t) = (next, next);
        }
        if touched {
            let mut shut = t;
            for _ in 0..20 {
                let mid = 0.5 * (open + shut);
                if finger_clearance(mid)? <= TOUCH { shut = mid } else { open = mid }
            }
            closure[f] = open;
            finger_contact[f] = true;
        } else {
            closure[f] = spec.max_closure;
        }
    }

    // Approach start: back along the approach, a little higher, turned by 20° about the vertical.
    let start_offset = -motion_direction * spec.approach_distance + up * (0.3 * spec.approach_distance);
    let start_rotation = DQuat::from_axis_angle(up, 20f64.to_radians()) * rotation;
    let world_T_start = DAffine3::from_rotation_translation(start_rotation, world_T_grasp.translation + start_offset);

    let frames = scene.frames();
    let t1 = spec.approach_frames;
    let closed_at = t1 + spec.close_frames;
    let t2 = closed_at + spec.hold_frames;
    let mut world_T_object = Vec::with_capacity(frames);
    let mut hand_q = Vec::with_capacity(frames);
    let grasp_point = target;
    for frame in 0..frames {
        let (wrist, fingers, object_motion) = if frame <= t1 {
            let s = min_jerk(frame as f64 / t1 as f64);
            let rotation = start_rotation.slerp(rotation, s);
            let translation = world_T_start.translation.lerp(world_T_grasp.translation, s);
            let fingers = preshape.map(|p| p * s.max(0.3));
            (DAffine3::from_rotation_translation(rotation, translation), fingers, DAffine3::IDENTITY)
        } else if frame <= closed_at {
            let s = min_jerk((frame - t1) as f64 / spec.close_frames as f64);
            let fingers = std::array::from_fn(|f| preshape[f] + s * (closure[f] - preshape[f]));
            (world_T_grasp, fingers, DAffine3::IDENTITY)
        } else {
            match scene.manipulation.as_ref().map(|m| held_motion(m, frame.saturating_sub(t2), approach, grasp_point)) {
                Some(Held::Carried(moved)) => (moved * world_T_grasp, closure, moved),
                Some(Held::Released { placed, progress }) => {
                    // The object stays where it was put; the hand opens and withdraws, back
                    // along its (turned) approach and up.
                    let back = (placed.transform_vector3(-motion_direction) + 0.5 * up).normalize();
                    let retreat =
                        scene.manipulation.as_ref().and_then(|m| m.release.as_ref()).map_or(0.0, |r| r.retreat);
                    let s = min_jerk(progress);
                    let wrist = DAffine3::from_translation(back * retreat * s) * placed * world_T_grasp;
                    let fingers = std::array::from_fn(|f| closure[f] + s * (preshape[f] - closure[f]));
                    (wrist, fingers, placed)
                }
                None => (world_T_grasp, closure, DAffine3::IDENTITY),
            }
        };
        world_T_object.push(object_motion * *world_T_rest);
        hand_q.push(hand_configuration(hand, &wrist, fingers)?);
    }
    Ok(Motion {
        world_T_object,
        hand_q,
        t1,
        t2: if scene.manipulation.is_some() { t2 } else { closed_at },
        finger_contact,
        finger_closure: closure,
    })
}

/// Where the manipulation has taken the object `k` frames after the grasp's hold.
enum Held {
    /// Still in the hand: the object's world motion since the grasp.
    Carried(DAffine3),
    /// Let go: the object's final motion, and how far the release has gone (0…1).
    Released { placed: DAffine3, progress: f64 },
}

/// The object's world motion `k` frames (k ≥ 0) after the hold: rotations about axes through
/// `grasp_point` (tilts about `approach`, turns about the vertical), then the displacement.
fn held_motion(m: &Manipulation, k: usize, approach: DVec3, grasp_point: DVec3) -> Held {
    let about_grasp = |displacement: DVec3, rotation: DQuat| {
        DAffine3::from_translation(grasp_point + displacement)
            * DAffine3::from_quat(rotation)
            * DAffine3::from_translation(-grasp_point)
    };
    let motion_at = |k: usize| -> DAffine3 {
        if m.steps.is_empty() {
            // The one-move form: lift and move over all frames, tilt over the second half.
            let s = (k as f64 / m.frames as f64).min(1.0);
            let shift = DVec3::new(m.displacement[0], m.displacement[1], m.lift) * min_jerk(s);
            let tilt = DQuat::from_axis_angle(approach, m.tilt_deg.to_radians() * min_jerk(2.0 * s - 1.0));
            return about_grasp(shift, tilt);
        }
        let (mut displacement, mut rotation) = (DVec3::ZERO, DQuat::IDENTITY);
        let mut start = 0;
        for step in &m.steps {
            let s = min_jerk(((k - start.min(k)) as f64 / step.frames as f64).min(1.0));
            displacement += DVec3::from_array(step.displacement) * s;
            rotation = DQuat::from_rotation_z(step.turn_deg.to_radians() * s)
                * DQuat::from_axis_angle(approach, step.tilt_deg.to_radians() * s)
                * rotation;
            start += step.frames;
            if k < start {
                break;
            }
        }
        about_grasp(displacement, rotation.normalize())
    };
    let moving = m.moving_frames();
    match &m.release {
        Some(r) if k > moving => {
            Held::Released { placed: motion_at(moving), progress: ((k - moving) as f64 / r.frames as f64).min(1.0) }
        }
        _ => Held::Carried(motion_at(k)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::human::{HandShape, Side};
    use glam::EulerRot;

    #[test]
    fn wrist_values_reproduce_the_pose_through_the_chain() {
        let hand = HumanHand::new(&HandShape::default(), Side::Right).unwrap();
        let pose = DAffine3::from_rotation_translation(
            DQuat::from_euler(EulerRot::ZYX, 0.7, -0.4, 2.1),
            DVec3::new(0.1, -0.2, 0.3),
        );
        let q = hand_configuration(&hand, &pose, [0.0; 5]).unwrap();
        let wrist = hand.model.forward(&q)[hand.keypoint_links[0]];
        assert!(wrist.abs_diff_eq(pose, 1e-9), "{wrist:?} vs {pose:?}");
        assert_eq!((min_jerk(0.0), min_jerk(1.0), min_jerk(0.5)), (0.0, 1.0, 0.5));
    }
}
