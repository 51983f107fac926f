//! A DemoGen source on disk: what a policy's rollout needs to rebuild the scene its demos came
//! from.
//!
//! A policy trained on DemoGen's clouds sees every point of the source — object points, target
//! points, hand points on their links — moved with its body. To roll it out, the same points
//! must be placed the same way for poses the policy itself produces, the hand's links by forward
//! kinematics of the joints it commands. So [`super::generate`] writes the source beside the
//! zarr arrays as [`FILE`]: the hand (as [`crate::robot::Hand::find`] takes it, with the human
//! side it was mirrored for), the per-frame joints and object poses, both clouds, the hand
//! points, the segments, the planner and action form the demos were written with, the ranges
//! their placements were drawn from and the task. `vm-engine policy train` copies the file into
//! the policy folder, so a policy carries its scene.

use std::path::Path;

use glam::Vec3;
use serde::{Deserialize, Serialize};

use super::task::Task;
use super::{ActionForm, PlacementRange, Planner, Segment, Source};
use crate::error::{Error, Result};
use crate::human::Side;

/// The file name, in a DemoGen zarr folder and in a policy folder.
pub const FILE: &str = "vm_engine_source.json";

/// The format string of [`FILE`].
pub const FORMAT: &str = "vm-engine demogen source 1";

/// How demos were made from a source, beside the source itself: what [`SourceRecord`] adds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DemoSetup {
    /// The hand as given to `Hand::find` (bundled name or `hand.toml` path).
    pub hand: String,
    /// The human hand's side it was taken for (a bundled right hand is mirrored for `left`).
    pub side: Side,
    /// The grasped object's placement range.
    pub object_range: PlacementRange,
    /// The target's placement range.
    pub target_range: PlacementRange,
}

/// [`FILE`]: a source and how its demos were made. Poses are 4 × 4 rows (world frame, m).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SourceRecord {
    /// [`FORMAT`].
    pub format: String,
    /// The hand, side and placement ranges.
    pub setup: DemoSetup,
    /// The hand's actuated joints by name (checked when the hand is loaded again).
    pub joints: Vec<String>,
    /// Per frame the actuated configuration (wrist values included).
    pub q: Vec<Vec<f64>>,
    /// Per frame the grasped object's `world_T_object`.
    #[serde(rename = "world_T_object")]
    pub world_t_object: Vec<[[f64; 4]; 4]>,
    /// The target's `world_T_target`.
    #[serde(rename = "world_T_target")]
    pub world_t_target: Option<[[f64; 4]; 4]>,
    /// The grasped object's cloud in its frame, m.
    pub object_cloud: Vec<[f32; 3]>,
    /// The target's cloud in its frame, m.
    pub target_cloud: Vec<[f32; 3]>,
    /// Hand points: link index and position in the link's frame, m.
    pub hand_points: Vec<(usize, [f32; 3])>,
    /// The segments.
    pub segments: Vec<Segment>,
    /// Frames per second.
    pub fps: f64,
    /// The motion re-planning of the demos.
    pub planner: Planner,
    /// The demos' action form.
    pub actions: ActionForm,
    /// The task, if the demos were checked against one.
    pub task: Option<Task>,
}

impl SourceRecord {
    /// The record of `source`, its demos made with `planner` and `actions` as `setup` says.
    pub fn new(
        source: &Source,
        setup: DemoSetup,
        planner: Planner,
        actions: ActionForm,
        task: Option<Task>,
    ) -> SourceRecord {
        let rows = crate::geom::pose_rows;
        SourceRecord {
            format: FORMAT.into(),
            setup,
            joints: source.model.actuated_names().into_iter().map(String::from).collect(),
            q: source.q.clone(),
            world_t_object: source.world_T_object.iter().map(rows).collect(),
            world_t_target: source.world_T_target.as_ref().map(rows),
            object_cloud: source.object_cloud.iter().map(|p| p.to_array()).collect(),
            target_cloud: source.target_cloud.iter().map(|p| p.to_array()).collect(),
            hand_points: source.hand_points.iter().map(|(l, p)| (*l, p.to_array())).collect(),
            segments: source.segments.clone(),
            fps: source.fps,
            planner,
            actions,
            task,
        }
    }

    /// Writes the record as `folder/FILE` (temporary name, then renamed).
    pub fn write(&self, folder: &Path) -> Result<()> {
        let path = folder.join(FILE);
        let text =
            serde_json::to_string(self).map_err(|e| Error::Format { path: path.clone(), message: e.to_string() })?;
        crate::io::write_atomically(&path, text.as_bytes())
    }

    /// Reads `folder/FILE`. Errors name the file: missing, another format, malformed.
    pub fn read(folder: &Path) -> Result<SourceRecord> {
        crate::io::read_versioned_json(&folder.join(FILE), FORMAT, |r: &SourceRecord| &r.format)
    }

    /// The source again: the hand loaded as the setup says (mirrored for its side) and checked
    /// against the recorded joints, then [`Source::new`]'s checks. Errors: a hand that does not
    /// load or has other joints than the record's (named), what `Source::new` refuses.
    pub fn source(&self) -> Result<Source> {
        let side_hand = crate::retarget::hand_for_trajectory(&self.setup.hand, self.setup.side)?;
        let model = side_hand.hand.model;
        if model.actuated_names() != self.joints.iter().map(String::as_str).collect::<Vec<_>>() {
            return Err(Error::InvalidValue {
                what: format!("hand {:?} of the DemoGen source", self.setup.hand),
                problem: format!("has joints {:?}; the source was made with {:?}", model.actuated_names(), self.joints),
            });
        }
        let pose = crate::geom::pose_from_rows;
        Source::new(
            model,
            self.q.clone(),
            self.world_t_object.iter().map(pose).collect(),
            self.world_t_target.as_ref().map(pose),
            self.object_cloud.iter().map(|p| Vec3::from_array(*p)).collect(),
            self.target_cloud.iter().map(|p| Vec3::from_array(*p)).collect(),
            self.hand_points.iter().map(|(l, p)| (*l, Vec3::from_array(*p))).collect(),
            self.segments.clone(),
            self.fps,
        )
    }
}
