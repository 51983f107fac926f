//! Hand descriptions: a robot model plus which robot frame matches each of the 21 human hand
//! keypoints and which joint targets close the hand.
//!
//! A hand description is a TOML file (`datasets/hands/*/hand.toml` documents the format): the URDF
//! beside it, `keypoints` (human keypoint index 0–20 in MediaPipe / HaMeR order → robot link and
//! offset in that link's frame), and `closing` (joint name → closed target, radians). The bundled
//! LEAP-like and Inspire-like hands are compiled into the binary ([`Hand::bundled`]); their URDFs
//! use primitives only, so they need no mesh files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::Deserialize;

use super::load::LoadOptions;
use super::model::{JointSource, RobotModel};
use crate::error::{Error, Result};

/// Number of human hand keypoints (MediaPipe / HaMeR / OpenPose order).
pub const HUMAN_KEYPOINTS: usize = 21;

/// The bundled hands: name, URDF text, hand description text.
const BUNDLED: &[(&str, &str, &str)] = &[
    (
        "leap",
        include_str!("../../datasets/hands/leap/leap_right.urdf"),
        include_str!("../../datasets/hands/leap/hand.toml"),
    ),
    (
        "inspire",
        include_str!("../../datasets/hands/inspire/inspire_right.urdf"),
        include_str!("../../datasets/hands/inspire/hand.toml"),
    ),
];

/// One human keypoint's robot frame.
#[derive(Clone, Debug, PartialEq)]
pub struct KeypointFrame {
    /// Human keypoint index, 0–20.
    pub index: usize,
    /// Its name, e.g. `index_tip`.
    pub name: String,
    /// Robot link index.
    pub link: usize,
    /// Offset in the link's frame, metres.
    pub offset: DVec3,
}

/// A robot hand: its model, keypoint map and closing targets.
#[derive(Clone, Debug)]
pub struct Hand {
    /// The kinematic model.
    pub model: RobotModel,
    /// Keypoint frames, by human keypoint index (at most one per index).
    pub keypoints: Vec<KeypointFrame>,
    /// Closed-grasp targets by actuated joint name, radians.
    pub closing: BTreeMap<String, f64>,
}

/// Parses a hand description; errors name `path`.
fn parse_description(text: &str, path: &Path) -> Result<HandFile> {
    toml::from_str(text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HandFile {
    urdf: String,
    keypoints: Vec<KeypointEntry>,
    #[serde(default)]
    closing: BTreeMap<String, f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct KeypointEntry {
    index: usize,
    name: String,
    link: String,
    #[serde(default)]
    offset: [f64; 3],
}

/// A bundled hand's name without its side suffix, and whether it asks for the left hand.
fn split_side(name: &str) -> (&str, bool) {
    match (name.strip_suffix("_left"), name.strip_suffix("_right")) {
        (Some(base), _) => (base, true),
        (None, Some(base)) => (base, false),
        (None, None) => (name, false),
    }
}

impl Hand {
    /// Names of the bundled hands.
    pub fn bundled_names() -> Vec<&'static str> {
        BUNDLED.iter().map(|b| b.0).collect()
    }

    /// The bundled hand `name` refers to, either side (`leap`, `leap_left` and `leap_right` are
    /// all `leap`); `None` for any other name.
    pub fn bundled_base(name: &str) -> Option<&'static str> {
        let (base, _) = split_side(name);
        BUNDLED.iter().map(|b| b.0).find(|b| *b == base)
    }

    /// The hand `spec` names, with the floating wrist: a `hand.toml` file if `spec` is a path
    /// that exists, else a bundled hand's name (`leap`, `inspire`, `NAME_left`, …). Errors: an
    /// unknown name, a file that does not load.
    pub fn find(spec: &str) -> Result<Hand> {
        let options = LoadOptions { floating_wrist: true, ..Default::default() };
        if std::path::Path::new(spec).exists() {
            Hand::load(std::path::Path::new(spec), &options)
        } else {
            Hand::bundled(spec, &options)
        }
    }

    /// A bundled hand (`"leap"` or `"inspire"`: right hands), compiled into the binary;
    /// `NAME_right` is the same hand and `NAME_left` its [`Hand::mirrored`] left hand.
    pub fn bundled(name: &str, options: &LoadOptions) -> Result<Hand> {
        let (base, left) = split_side(name);
        let Some(&(_, urdf, description)) = BUNDLED.iter().find(|b| b.0 == base) else {
            return Err(Error::InvalidSetting {
                name: "hand".into(),
                value: name.into(),
                expected: format!(
                    "one of {} (right hands; NAME_left for the mirrored left hand)",
                    Hand::bundled_names().join(", ")
                ),
            });
        };
        if left {
            return Ok(Hand::bundled(base, options)?.mirrored());
        }
        let origin = PathBuf::from(format!("datasets/hands/{name}/hand.toml"));
        let file = parse_description(description, &origin)?;
        let model = RobotModel::from_urdf_str(urdf, &origin.with_file_name(&file.urdf), Path::new("."), options)?;
        Hand::from_parsed(model, file, &origin)
    }

    /// The mirror-image hand ([`RobotModel::mirrored`]): a left hand from a right one and back,
    /// with the keypoint offsets reflected and the same closing targets (joint values carry over
    /// by name).
    pub fn mirrored(&self) -> Hand {
        Hand {
            model: self.model.mirrored(),
            keypoints: self
                .keypoints
                .iter()
                .map(|k| KeypointFrame { offset: RobotModel::mirror_point(k.offset), ..k.clone() })
                .collect(),
            closing: self.closing.clone(),
        }
    }

    /// Whether this is a left hand, as the robot's name says (`left` / `right` in it); `None`
    /// where it says neither.
    pub fn is_left(&self) -> Option<bool> {
        super::model::name_is_left(&self.model.name)
    }

    /// This hand or its mirror image, whichever is a `left` (else right) hand, and whether it was
    /// mirrored. A hand whose name says neither side is returned as it is (`false`); callers say
    /// so to the user, since a human hand of the other side then fits it badly.
    pub fn for_side(&self, left: bool) -> (Hand, bool) {
        match self.is_left() {
            Some(is_left) if is_left != left => (self.mirrored(), true),
            _ => (self.clone(), false),
        }
    }

    /// This hand as the side `name` says (`leap_left` asks for a left hand: the mirror image of
    /// the bundled right LEAP), and whether it was mirrored; a name that says neither side keeps
    /// this hand. What a grasp set or trajectory recorded for one hand is run on.
    pub fn for_hand_named(&self, name: &str) -> (Hand, bool) {
        match super::model::name_is_left(name) {
            Some(left) => self.for_side(left),
            None => (self.clone(), false),
        }
    }

    /// Loads a hand description file and the URDF it names (relative to the file).
    pub fn load(path: &Path, options: &LoadOptions) -> Result<Hand> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let file = parse_description(&text, path)?;
        let urdf = path.parent().unwrap_or(Path::new(".")).join(&file.urdf);
        let model = RobotModel::load(&urdf, options)?;
        Hand::from_parsed(model, file, path)
    }

    /// Checks a parsed description against `model`; errors name `path`.
    fn from_parsed(model: RobotModel, file: HandFile, path: &Path) -> Result<Hand> {
        let fail = |message: String| Error::Format { path: path.to_path_buf(), message };
        let mut keypoints: Vec<KeypointFrame> = Vec::new();
        for entry in file.keypoints {
            if entry.index >= HUMAN_KEYPOINTS {
                return Err(fail(format!(
                    "keypoint {:?}: index {} is not 0..{HUMAN_KEYPOINTS}",
                    entry.name, entry.index
                )));
            }
            if keypoints.iter().any(|k| k.index == entry.index) {
                return Err(fail(format!("keypoint index {} is mapped twice", entry.index)));
            }
            let link = model.link_index(&entry.link).ok_or_else(|| {
                fail(format!("keypoint {:?}: robot {:?} has no link {:?}", entry.name, model.name, entry.link))
            })?;
            let offset = DVec3::from_array(entry.offset);
            if !offset.is_finite() {
                return Err(fail(format!("keypoint {:?}: offset is not finite", entry.name)));
            }
            keypoints.push(KeypointFrame { index: entry.index, name: entry.name, link, offset });
        }
        keypoints.sort_by_key(|k| k.index);
        for (joint, &target) in &file.closing {
            let index = model
                .joint_index(joint)
                .ok_or_else(|| fail(format!("closing: robot {:?} has no joint {joint:?}", model.name)))?;
            if !matches!(model.joints[index].source, JointSource::Actuated(_)) {
                return Err(fail(format!("closing: joint {joint:?} is not actuated")));
            }
            if !target.is_finite() {
                return Err(fail(format!("closing: joint {joint:?} target {target} is not finite")));
            }
        }
        Ok(Hand { model, keypoints, closing: file.closing })
    }

    /// [`Hand::from_parsed`] on `text`, for tests of malformed descriptions.
    #[cfg(test)]
    pub(crate) fn from_description_for_tests(model: RobotModel, text: &str) -> Result<Hand> {
        let path = Path::new("test-hand.toml");
        Hand::from_parsed(model, parse_description(text, path)?, path)
    }

    /// Root-frame positions of the mapped keypoints at configuration `q`, by human keypoint index
    /// (`None` where the hand has no frame for it).
    pub fn keypoint_positions(&self, q: &[f64]) -> [Option<DVec3>; HUMAN_KEYPOINTS] {
        let poses = self.model.forward(q);
        let mut out = [None; HUMAN_KEYPOINTS];
        for k in &self.keypoints {
            out[k.index] = Some(poses[k.link].transform_point3(k.offset));
        }
        out
    }
}
