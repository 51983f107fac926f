//! The human hand without MANO: a 21-keypoint skeleton with per-hand bone lengths, anatomical
//! joint limits, forward kinematics and Jacobians, and a capsule surface.
//!
//! MANO's licence keeps it out of the project, yet contact maps and ContactOpt need a hand surface
//! tied to a skeleton. [`HumanHand`] builds one as a kinematic tree: a [`HandShape`] (palm layout
//! and phalanx lengths, metres) becomes a [`RobotModel`] with a 6-DoF floating wrist, two joints
//! at each finger's MCP (abduction, flexion), one at each PIP and DIP, and the thumb's CMC
//! (abduction, flexion), MCP and IP. Every bone carries a capsule, the palm a box, so the robot
//! machinery gives FK, point Jacobians, batched kernels and an even surface of about 800 points
//! with normals, each tied to its bone's link.
//!
//! Keypoints follow MediaPipe / HaMeR order: 0 wrist; 1–4 thumb CMC, MCP, IP, tip; 5–8 index
//! MCP, PIP, DIP, tip; 9–12 middle; 13–16 ring; 17–20 little.
//!
//! Hand frame (at the wrist): x from the wrist towards the middle finger, y towards the thumb for
//! a right hand (away from it for a left hand), z = x × y for the right hand. Flexion (positive)
//! curls fingers towards −z, the palm side. A left hand is the right hand mirrored in y: the same
//! joint values give the mirrored pose.

use std::fmt::Write;
use std::path::Path;

use glam::DVec3;

use crate::error::Result;
use crate::robot::surface::PointOnLink;
use crate::robot::{LoadOptions, RobotModel, SurfaceOptions, SurfaceSource};

/// Which hand: the capture's own type (a left hand is the right hand mirrored in y).
/// Which hand: the person's in a capture, the fitted model's in a trajectory (`"right"` or
/// `"left"` in files).
#[derive(Clone, Copy, Debug, serde::Deserialize, serde::Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// Right hand.
    #[default]
    Right,
    /// Left hand.
    Left,
}

impl Side {
    /// `"right"` or `"left"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Side::Right => "right",
            Side::Left => "left",
        }
    }
}

/// Finger names in keypoint order.
pub const FINGERS: [&str; 5] = ["thumb", "index", "middle", "ring", "little"];

/// Per-hand dimensions, metres.
#[derive(Clone, Debug, PartialEq)]
pub struct HandShape {
    /// Position of each finger's base joint (thumb CMC, other fingers MCP) in the wrist frame of a
    /// right hand.
    pub bases: [DVec3; 5],
    /// Bone lengths from the base joint outwards: thumb metacarpal, proximal, distal; fingers
    /// proximal, middle, distal phalanx.
    pub lengths: [[f64; 3]; 5],
    /// Capsule radius of each finger's bones, proximal to distal.
    pub radii: [[f64; 3]; 5],
    /// Palm box: length (x), width (y), thickness (z).
    pub palm: DVec3,
}

impl Default for HandShape {
    /// An adult hand of about 19 cm from wrist to middle fingertip.
    fn default() -> Self {
        HandShape {
            bases: [
                DVec3::new(0.030, 0.022, -0.008),
                DVec3::new(0.094, 0.026, 0.0),
                DVec3::new(0.096, 0.004, 0.0),
                DVec3::new(0.090, -0.016, 0.0),
                DVec3::new(0.080, -0.034, 0.0),
            ],
            lengths: [
                [0.046, 0.032, 0.027],
                [0.044, 0.025, 0.021],
                [0.048, 0.029, 0.022],
                [0.045, 0.027, 0.021],
                [0.036, 0.020, 0.019],
            ],
            radii: [
                [0.011, 0.010, 0.009],
                [0.0095, 0.0085, 0.0075],
                [0.0095, 0.0085, 0.0075],
                [0.009, 0.008, 0.0072],
                [0.008, 0.0072, 0.0065],
            ],
            palm: DVec3::new(0.095, 0.080, 0.028),
        }
    }
}

impl HandShape {
    /// This shape with every length scaled by `factor` (a smaller or larger hand).
    pub fn scaled(&self, factor: f64) -> HandShape {
        HandShape {
            bases: self.bases.map(|b| b * factor),
            lengths: self.lengths.map(|l| l.map(|v| v * factor)),
            radii: self.radii.map(|r| r.map(|v| v * factor)),
            palm: self.palm * factor,
        }
    }
}

/// A human hand: its kinematic model and which link is each keypoint.
#[derive(Clone, Debug)]
pub struct HumanHand {
    /// The kinematic tree (6-DoF floating wrist, then 4 joints per finger).
    pub model: RobotModel,
    /// Link index of each of the 21 keypoints.
    pub keypoint_links: [usize; 21],
    /// Left or right.
    pub side: Side,
    /// The dimensions it was built from.
    pub shape: HandShape,
}

/// Anatomical limits (radians): (abduction), (MCP flexion), (PIP), (DIP) for the fingers; the
/// thumb's CMC abduction, CMC flexion, MCP, IP.
const FINGER_LIMITS: [(f64, f64); 4] = [(-0.35, 0.35), (-0.35, 1.6), (0.0, 1.9), (-0.1, 1.4)];
const THUMB_LIMITS: [(f64, f64); 4] = [(-0.6, 0.8), (-0.4, 1.0), (-0.3, 1.0), (-0.3, 1.4)];

impl HumanHand {
    /// The hand of `shape` and `side`.
    pub fn new(shape: &HandShape, side: Side) -> Result<HumanHand> {
        let urdf = hand_urdf(shape, side);
        let model = RobotModel::from_urdf_str(
            &urdf,
            Path::new("human-hand.urdf"),
            Path::new("."),
            &LoadOptions { floating_wrist: true, ..Default::default() },
        )?;
        let mut keypoint_links = [0usize; 21];
        let link = |name: String| model.link_index(&name).expect("generated hand link");
        keypoint_links[0] = link("wrist".into());
        for (f, finger) in FINGERS.iter().enumerate() {
            for (k, part) in ["base", "bone1", "bone2", "tip"].iter().enumerate() {
                keypoint_links[1 + 4 * f + k] = link(format!("{finger}_{part}"));
            }
        }
        Ok(HumanHand { model, keypoint_links, side, shape: shape.clone() })
    }

    /// The 21 keypoints in the world frame at configuration `q` (see [`RobotModel::configuration`]
    /// for names: `wrist_tx … wrist_rz`, `index_abduction`, `index_mcp`, `index_pip`, `index_dip`, …).
    pub fn keypoints(&self, q: &[f64]) -> [DVec3; 21] {
        let poses = self.model.forward(q);
        self.keypoint_links.map(|l| poses[l].translation)
    }

    /// About `count` surface points on the bone capsules and the palm, each tied to its link
    /// (cached per hand).
    pub fn surface(&self, count: usize) -> Result<std::sync::Arc<Vec<PointOnLink>>> {
        self.model.surface_points(&SurfaceOptions { count, source: SurfaceSource::Collision, seed: 0 })
    }
}

/// The URDF of a hand of `shape`: a `wrist` root with the palm box, and per finger
/// `{finger}_base` (after the abduction joint, at the base joint), `{finger}_bone1`, `_bone2`
/// (after the next two flexion joints) and `{finger}_tip` (fixed at the end of the last bone).
fn hand_urdf(shape: &HandShape, side: Side) -> String {
    let mirror = if side == Side::Left { -1.0 } else { 1.0 };
    let mut out = String::from("<robot name=\"human_hand\">\n");
    let palm = shape.palm;
    let _ = writeln!(
        out,
        "<link name=\"wrist\"><collision><origin xyz=\"{} {} 0\"/><geometry><box size=\"{} {} {}\"/></geometry></collision></link>",
        0.5 * palm.x,
        mirror * -0.004,
        palm.x,
        palm.y,
        palm.z
    );
    for (f, finger) in FINGERS.iter().enumerate() {
        let base = shape.bases[f];
        let (limits, rest_yaw) = if f == 0 { (THUMB_LIMITS, 0.75) } else { (FINGER_LIMITS, 0.06 * (2.0 - f as f64)) };
        // Links: abduction frame, base (flexion), bone1, bone2, tip; each bone's capsule lies along x.
        let _ = writeln!(out, "<link name=\"{finger}_abd\"/>");
        let names = [format!("{finger}_base"), format!("{finger}_bone1"), format!("{finger}_bone2")];
        for (b, name) in names.iter().enumerate() {
            let (length, radius) = (shape.lengths[f][b], shape.radii[f][b]);
            let capsule = (length - radius).max(0.0);
            let _ = writeln!(
                out,
                "<link name=\"{name}\"><collision><origin xyz=\"{} 0 0\" rpy=\"0 1.5707963267948966 0\"/><geometry><capsule radius=\"{radius}\" length=\"{capsule}\"/></geometry></collision></link>",
                0.5 * length
            );
        }
        let _ = writeln!(out, "<link name=\"{finger}_tip\"/>");
        let joint = |out: &mut String,
                     name: &str,
                     parent: &str,
                     child: &str,
                     xyz: [f64; 3],
                     rpy: [f64; 3],
                     axis: &str,
                     (lo, hi): (f64, f64)| {
            let _ = writeln!(
                out,
                "<joint name=\"{name}\" type=\"revolute\"><parent link=\"{parent}\"/><child link=\"{child}\"/><origin xyz=\"{} {} {}\" rpy=\"{} {} {}\"/><axis xyz=\"{axis}\"/><limit lower=\"{lo}\" upper=\"{hi}\" effort=\"1\" velocity=\"1\"/></joint>",
                xyz[0], xyz[1], xyz[2], rpy[0], rpy[1], rpy[2]
            );
        };
        // Abduction about z at the base joint, the finger's rest direction yawed towards its side
        // (the thumb strongly, and tilted towards the palm).
        let roll = if f == 0 { mirror * -0.6 } else { 0.0 };
        let abduction_axis = if side == Side::Left { "0 0 -1" } else { "0 0 1" };
        joint(
            &mut out,
            &format!("{finger}_abduction"),
            "wrist",
            &format!("{finger}_abd"),
            [base.x, mirror * base.y, base.z],
            [roll, 0.0, mirror * rest_yaw],
            abduction_axis,
            limits[0],
        );
        let flex_names = if f == 0 { ["cmc", "mcp", "ip"] } else { ["mcp", "pip", "dip"] };
        let parents = [format!("{finger}_abd"), names[0].clone(), names[1].clone()];
        for b in 0..3 {
            let offset = if b == 0 { 0.0 } else { shape.lengths[f][b - 1] };
            // Flexion about +y curls towards −z (the palm). Mirroring in y leaves rotations about y
            // unchanged, so both sides use the same axis (abduction about z flips instead).
            let axis = "0 1 0";
            let child = &names[b];
            joint(
                &mut out,
                &format!("{finger}_{}", flex_names[b]),
                &parents[b],
                child,
                [offset, 0.0, 0.0],
                [0.0; 3],
                axis,
                limits[b + 1],
            );
        }
        let _ = writeln!(
            out,
            "<joint name=\"{finger}_tip_joint\" type=\"fixed\"><parent link=\"{}\"/><child link=\"{finger}_tip\"/><origin xyz=\"{} 0 0\"/></joint>",
            names[2], shape.lengths[f][2]
        );
    }
    out.push_str("</robot>\n");
    out
}

impl<'a> crate::robot::ik::Retargeter<'a> {
    /// All 21 keypoints of the human hand model (fitting it to observed joints).
    pub fn for_human(hand: &'a HumanHand, options: crate::robot::ik::RetargetOptions) -> Result<Self> {
        let points = hand.keypoint_links.iter().map(|&l| (l, DVec3::ZERO)).collect();
        Self::new(&hand.model, points, (0..21).collect(), options)
    }
}

/// Per-frame joints from a `F × 21 × 3` `.npy` (a trajectory's `hand_joints.npy`, a capture's
/// `truth/hand_joints.npy`); frames with any NaN are `None`. Errors: another shape (naming the
/// file).
pub fn read_joint_frames(path: &Path) -> Result<Vec<Option<[DVec3; 21]>>> {
    let (_, values) = crate::io::read_npy_f32_shaped(path, &[None, Some(21), Some(3)])?;
    Ok(joint_rows(&values))
}

/// `F` frames of 21 joints from `values` (`F × 21 × 3`, metres); a frame with any NaN is `None`.
pub fn joint_rows(values: &[f32]) -> Vec<Option<[DVec3; 21]>> {
    values
        .chunks(63)
        .map(|f| {
            let joints: [DVec3; 21] =
                std::array::from_fn(|j| DVec3::new(f[3 * j].into(), f[3 * j + 1].into(), f[3 * j + 2].into()));
            joints.iter().all(|p| p.is_finite()).then_some(joints)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    #[test]
    fn straight_hand_keypoints_follow_the_bone_lengths() {
        let shape = HandShape::default();
        let hand = HumanHand::new(&shape, Side::Right).unwrap();
        // 6 wrist + 5 fingers × 4 joints.
        assert_eq!((hand.model.dof(), hand.model.actuated_len()), (26, 26));
        let q = hand.model.configuration(&BTreeMap::new()).unwrap();
        let k = hand.keypoints(&q);
        assert!(k[0].length() < 1e-12, "wrist at the origin");
        // Middle finger: MCP at its base, straight along its rest direction.
        let mcp = DVec3::new(shape.bases[2].x, shape.bases[2].y, shape.bases[2].z);
        assert!((k[9] - mcp).length() < 1e-12);
        let length: f64 = shape.lengths[2].iter().sum();
        assert!(((k[12] - k[9]).length() - length).abs() < 1e-12);
        // Wrist to middle fingertip about 19 cm.
        assert!((0.17..0.21).contains(&k[12].length()), "{}", k[12].length());
        // Right hand: the thumb is on +y.
        assert!(k[4].y > 0.02, "{:?}", k[4]);
    }

    #[test]
    fn flexion_curls_towards_the_palm_and_left_mirrors_right() {
        let right = HumanHand::new(&HandShape::default(), Side::Right).unwrap();
        let left = HumanHand::new(&HandShape::default(), Side::Left).unwrap();
        let values = BTreeMap::from([
            ("index_mcp".to_string(), 1.2),
            ("index_pip".to_string(), 1.0),
            ("thumb_cmc".to_string(), 0.5),
        ]);
        let (qr, ql) = (right.model.configuration(&values).unwrap(), left.model.configuration(&values).unwrap());
        let (kr, kl) = (right.keypoints(&qr), left.keypoints(&ql));
        assert!(kr[8].z < -0.03, "index tip curls to -z: {:?}", kr[8]);
        for (a, b) in kr.iter().zip(&kl) {
            assert!((a.x - b.x).abs() < 1e-12 && (a.y + b.y).abs() < 1e-12 && (a.z - b.z).abs() < 1e-12, "{a} vs {b}");
        }
        let err = right.model.configuration(&BTreeMap::from([("index_twist".to_string(), 0.1)])).unwrap_err();
        assert!(err.to_string().contains("no such joint"));
    }

    #[test]
    fn surface_has_about_800_points_on_every_bone() {
        let hand = HumanHand::new(&HandShape::default().scaled(0.9), Side::Right).unwrap();
        let points = hand.surface(800).unwrap();
        assert_eq!(points.len(), 800);
        for finger in FINGERS {
            for part in ["base", "bone1", "bone2"] {
                let link = hand.model.link_index(&format!("{finger}_{part}")).unwrap() as u32;
                assert!(points.iter().filter(|p| p.link == link).count() >= 5, "{finger}_{part}");
            }
        }
        let wrist = hand.model.link_index("wrist").unwrap() as u32;
        assert!(points.iter().filter(|p| p.link == wrist).count() > 100, "palm");
    }
}
