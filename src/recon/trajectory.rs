//! The recon → retarget / contact / grasp / demogen hand-off: [`Trajectory`] and its folder.
//!
//! The folder (format `vm-engine trajectory 1`, documented in `docs/formats.md`):
//!
//! | file | content |
//! | --- | --- |
//! | `trajectory.json` | summary, conventions, segments, options, per-frame diagnostics and flags |
//! | `hand_joints.npy` | `F × 21 × 3` hand joints, world frame, metres; NaN where no hand |
//! | `hand_joints_cam.npy` | the same joints in the camera frame |
//! | `object_poses.npy` | `F × 4 × 4` row-major `world_T_object` of `object.obj` |
//! | `object.obj` | the object mesh in metres, its own frame |
//! | `hand_q.npy` | `F × 26` fitted human hand model ([`crate::human`]), columns `hand_joint_names` |
//! | `hand_surface.npy` | `F × 800 × 6` that model's surface points and normals, world frame (derived, not read back) |
//!
//! Arrays are `f32` on disk; [`Trajectory::read`] gives exactly those values as `f64`, so every
//! reader of a folder sees the same numbers whether or not it wrote the folder itself.

use std::path::Path;

use glam::{DAffine3, DVec3, Vec3};
use serde::{Deserialize, Serialize};

use super::ReconOptions;
use crate::error::{Error, Result};
use crate::geom::{TriMesh, affine_from_rows, pose_from_rows, pose_rows};
use crate::human::{HandShape, HumanHand, Side};
use crate::io::{read_npy_f32_shaped, write_npy_f32, write_obj};

/// The format string of `trajectory.json`.
pub const TRAJECTORY_FORMAT: &str = "vm-engine trajectory 1";
/// The file that marks a trajectory folder.
pub const TRAJECTORY_FILE: &str = "trajectory.json";
/// Hand surface points written per frame in `hand_surface.npy`.
pub const HAND_SURFACE_POINTS: usize = 800;

/// One frame of the trajectory: recon's diagnostics, and the hand in the camera frame.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct FrameResult {
    /// Hand joints, camera frame, corrected and smoothed (None: no hand). Stored in
    /// `hand_joints_cam.npy`.
    #[serde(skip)]
    pub hand_cam: Option<[DVec3; 21]>,
    /// Hand joints from the perception output alone (before depth correction). A diagnostic of
    /// reconstruction: not stored, `None` after [`Trajectory::read`].
    #[serde(skip)]
    pub hand_raw_cam: Option<[DVec3; 21]>,
    /// Depth correction applied to the hand (smoothed λ).
    pub hand_lambda: Option<f64>,
    /// `cam_T_object` of the metric mesh (after [`Trajectory::read`]: `world_T_cam⁻¹ ·
    /// world_T_object`).
    #[serde(skip)]
    pub cam_T_mesh: DAffine3,
    /// How the object pose was found: `icp`, `hand` (moved with the hand), `held` (kept) or
    /// `truth` (a synthetic capture's ground truth).
    pub object_source: String,
    /// Object fit confidence 0…1 (matched fraction × coverage).
    pub object_confidence: f64,
    /// Silhouette IoU of the rendered object with the mask.
    pub iou: f64,
    /// Median depth residual on the object, metres.
    pub depth_residual: f64,
    /// Least distance of the hand's surface (joints less their skin) to the object surface, metres.
    pub hand_object_distance: Option<f64>,
    /// Mean distance of the fitted hand model's joints from the reconstructed joints, metres.
    pub hand_fit_error: Option<f64>,
    /// Problems of this frame.
    pub flags: Vec<String>,
}

/// A reconstructed hand–object trajectory: what `reconstruct` hands to retargeting, ContactOpt,
/// grasps from videos and DemoGen. `F` frames; world frame z up (gravity −z), metres.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Trajectory {
    /// Frames `F`.
    pub frames: usize,
    /// Frames per second.
    pub fps: f64,
    /// Metres per unit of the capture's mesh.
    pub scale: f64,
    /// Scales tried and their scores.
    pub scale_candidates: Vec<(f64, f64)>,
    /// `world_T_cam` (the world is z up, gravity −z).
    #[serde(skip)]
    pub world_T_cam: DAffine3,
    /// Where the world frame came from.
    pub world_source: String,
    /// Gravity in the camera frame (unit).
    pub gravity_cam: [f64; 3],
    /// Factor the depth was divided by (1 if not corrected).
    pub depth_scale_correction: f64,
    /// Grasp start.
    pub t1: usize,
    /// Last frame before the object moves (stable grasp).
    pub t2: usize,
    /// The object's mass from the capture's manifest, kg (grasp checks use it; none: their
    /// protocol's density).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_mass: Option<f64>,
    /// Per-frame results (`F`).
    pub per_frame: Vec<FrameResult>,
    /// The options used.
    pub options: ReconOptions,
    /// Size of the fitted human hand model relative to the default adult hand.
    pub hand_scale: f64,
    /// Which hand.
    pub hand_side: Side,
    /// Joint names of the fitted hand model, in `hand_q.npy` column order.
    pub hand_joint_names: Vec<String>,
    /// Hand joints per frame, world frame (`hand_joints.npy`; None: no hand in that frame).
    #[serde(skip)]
    pub hand_world: Vec<Option<[DVec3; 21]>>,
    /// Fitted hand model configuration per frame (`hand_q.npy`).
    #[serde(skip)]
    pub hand_q: Vec<Option<Vec<f64>>>,
    /// `world_T_object` of [`Trajectory::object_mesh`] per frame (`object_poses.npy`; after
    /// [`Trajectory::read`] the stored `f32` matrices exactly, rigid to `f32` precision).
    #[serde(skip)]
    pub world_T_object: Vec<DAffine3>,
    /// The object mesh in metres, its own frame (`object.obj`).
    #[serde(skip)]
    pub object_mesh: TriMesh,
    /// The static target object of a two-object task, if the capture has one (`target.obj`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<TargetFit>,
}

/// A static target object as reconstructed: scale, one pose for the whole video, and how well
/// its render agrees with its masks.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TargetFit {
    /// The capture's mesh file it was fitted from.
    pub mesh_file: String,
    /// Metres per unit of that mesh.
    pub scale: f64,
    /// Silhouette IoU with the target's masks over its key frames.
    pub iou: f64,
    /// Median depth residual there, metres.
    pub depth_residual: f64,
    /// `world_T_target` of [`TargetFit::mesh`] (row-major).
    #[serde(rename = "world_T_target")]
    pub world_t_target: [[f64; 4]; 4],
    /// The target mesh in metres, its own frame (`target.obj`).
    #[serde(skip)]
    pub mesh: TriMesh,
}

impl TargetFit {
    /// `world_T_target` (rigid).
    pub fn world_T_target(&self) -> DAffine3 {
        pose_from_rows(&self.world_t_target)
    }
}

#[derive(Serialize)]
struct SummaryOut<'a> {
    format: &'static str,
    conventions: &'static str,
    #[serde(flatten)]
    trajectory: &'a Trajectory,
    #[serde(rename = "world_T_cam")]
    world_t_cam: [[f64; 4]; 4],
    manipulation: [usize; 2],
}

#[derive(Deserialize)]
struct SummaryIn {
    format: String,
    #[serde(flatten)]
    trajectory: Trajectory,
    #[serde(rename = "world_T_cam")]
    world_t_cam: [[f64; 4]; 4],
}

/// The affine map of a row-major `4 × 4` `f32` matrix, exactly (not re-orthonormalised).
pub(crate) fn stored_pose(m: &[f32]) -> DAffine3 {
    affine_from_rows(&std::array::from_fn(|r| std::array::from_fn(|c| f64::from(m[r * 4 + c]))))
}

fn joint_values(rows: &[Option<[DVec3; 21]>]) -> Vec<f32> {
    rows.iter()
        .flat_map(|r| match r {
            Some(j) => j.iter().flat_map(|p| p.to_array()).map(|v| v as f32).collect::<Vec<_>>(),
            None => vec![f32::NAN; 63],
        })
        .collect()
}

impl Trajectory {
    /// The world frame hand joints of every frame from the camera frame ones of `per_frame`.
    pub fn hand_world_from_cam(world_T_cam: &DAffine3, per_frame: &[FrameResult]) -> Vec<Option<[DVec3; 21]>> {
        per_frame.iter().map(|r| r.hand_cam.map(|j| j.map(|p| world_T_cam.transform_point3(p)))).collect()
    }

    /// Writes the trajectory folder `out` (assembled under `out.partial`, then renamed; an
    /// existing trajectory folder is replaced, any other non-empty folder is refused).
    pub fn write(&self, out: &Path) -> Result<()> {
        self.check(out)?;
        crate::io::write_dir_atomically(out, TRAJECTORY_FILE, |staging| {
            let summary = SummaryOut {
                format: TRAJECTORY_FORMAT,
                conventions: "metres; world z up (gravity -z); poses row-major 4x4 a_T_b mapping b to a; camera frame OpenCV (x right, y down, z forward); joints in MediaPipe/HaMeR order",
                trajectory: self,
                world_t_cam: pose_rows(&self.world_T_cam),
                manipulation: [self.t2, self.frames - 1],
            };
            crate::io::write_json(&staging.join(TRAJECTORY_FILE), &summary)?;
            write_npy_f32(&staging.join("hand_joints.npy"), &[self.frames, 21, 3], &joint_values(&self.hand_world))?;
            let cam: Vec<Option<[DVec3; 21]>> = self.per_frame.iter().map(|r| r.hand_cam).collect();
            write_npy_f32(&staging.join("hand_joints_cam.npy"), &[self.frames, 21, 3], &joint_values(&cam))?;
            let poses: Vec<f32> = self
                .world_T_object
                .iter()
                .flat_map(|pose| pose_rows(pose).into_iter().flatten().map(|v| v as f32).collect::<Vec<_>>())
                .collect();
            write_npy_f32(&staging.join("object_poses.npy"), &[self.frames, 4, 4], &poses)?;
            let dof = self.hand_joint_names.len();
            let q: Vec<f32> = self
                .hand_q
                .iter()
                .flat_map(|q| match q {
                    Some(q) => q.iter().map(|v| *v as f32).collect::<Vec<_>>(),
                    None => vec![f32::NAN; dof],
                })
                .collect();
            write_npy_f32(&staging.join("hand_q.npy"), &[self.frames, dof], &q)?;
            let human = self.human()?;
            let surface = human.surface(HAND_SURFACE_POINTS)?;
            let mut values = Vec::with_capacity(self.frames * surface.len() * 6);
            for q in &self.hand_q {
                match q {
                    Some(q) => {
                        let poses = human.model.forward(q);
                        for p in surface.iter() {
                            let pose = poses[p.link as usize];
                            let x = pose.transform_point3(Vec3::from(p.position).as_dvec3());
                            let n = pose.transform_vector3(Vec3::from(p.normal).as_dvec3());
                            values.extend(x.to_array().into_iter().chain(n.to_array()).map(|v| v as f32));
                        }
                    }
                    None => values.extend(std::iter::repeat_n(f32::NAN, surface.len() * 6)),
                }
            }
            write_npy_f32(&staging.join("hand_surface.npy"), &[self.frames, surface.len(), 6], &values)?;
            if let Some(target) = &self.target {
                write_obj(&staging.join("target.obj"), &target.mesh)?;
            }
            write_obj(&staging.join("object.obj"), &self.object_mesh)
        })
    }

    /// Reads the trajectory folder `dir`. Errors name the file: a missing or malformed file,
    /// another format, arrays whose shapes disagree with the summary's frame count, a grasp
    /// segment that is not one (t1 after t2, t2 past the last frame).
    pub fn read(dir: &Path) -> Result<Trajectory> {
        let summary_path = dir.join(TRAJECTORY_FILE);
        let summary: SummaryIn =
            crate::io::read_versioned_json(&summary_path, TRAJECTORY_FORMAT, |s: &SummaryIn| &s.format)?;
        let mut trajectory = summary.trajectory;
        // Exactly as stored: JSON keeps every f64 digit, so the folder round-trips bit for bit.
        trajectory.world_T_cam = affine_from_rows(&summary.world_t_cam);
        let frames = trajectory.frames;
        let (_, world) = read_npy_f32_shaped(&dir.join("hand_joints.npy"), &[Some(frames), Some(21), Some(3)])?;
        trajectory.hand_world = crate::human::joint_rows(&world);
        let (_, cam) = read_npy_f32_shaped(&dir.join("hand_joints_cam.npy"), &[Some(frames), Some(21), Some(3)])?;
        let poses_path = dir.join("object_poses.npy");
        let (_, poses) = read_npy_f32_shaped(&poses_path, &[Some(frames), Some(4), Some(4)])?;
        // As stored, not re-orthonormalised: a folder written again from what was read holds the
        // same bits ([`Trajectory::object_pose`] gives the rigid pose).
        trajectory.world_T_object = poses.chunks(16).map(stored_pose).collect();
        let dof = trajectory.hand_joint_names.len();
        let (_, q) = read_npy_f32_shaped(&dir.join("hand_q.npy"), &[Some(frames), Some(dof)])?;
        trajectory.hand_q = if dof == 0 { vec![None; frames] } else { crate::io::finite_rows(&q, dof) };
        if trajectory.per_frame.len() != frames {
            return Err(Error::Format {
                path: summary_path,
                message: format!("{} per_frame entries for {frames} frames", trajectory.per_frame.len()),
            });
        }
        let cam_T_world = trajectory.world_T_cam.inverse();
        for ((result, cam), world_T_object) in
            trajectory.per_frame.iter_mut().zip(crate::human::joint_rows(&cam)).zip(&trajectory.world_T_object)
        {
            result.hand_cam = cam;
            result.cam_T_mesh = cam_T_world * *world_T_object;
        }
        trajectory.object_mesh = TriMesh::load(&dir.join("object.obj"))?;
        if let Some(target) = &mut trajectory.target {
            target.mesh = TriMesh::load(&dir.join("target.obj"))?;
        }
        let model_dof = trajectory.human()?.model.actuated_len();
        if model_dof != dof && dof != 0 {
            return Err(Error::Format {
                path: summary_path,
                message: format!("{dof} hand_joint_names, the human hand model has {model_dof}"),
            });
        }
        trajectory.check(dir)?;
        Ok(trajectory)
    }

    /// The grasp segment and the per-frame arrays agree with `frames`.
    fn check(&self, dir: &Path) -> Result<()> {
        let bad = |message: String| Error::Format { path: dir.join(TRAJECTORY_FILE), message };
        if self.frames == 0 {
            return Err(bad("no frames".into()));
        }
        if self.t1 > self.t2 || self.t2 >= self.frames {
            return Err(bad(format!(
                "no grasp segment: t1 {}, t2 {} in a video of {} frames",
                self.t1, self.t2, self.frames
            )));
        }
        let lengths = [
            ("per_frame", self.per_frame.len()),
            ("hand_world", self.hand_world.len()),
            ("hand_q", self.hand_q.len()),
            ("world_T_object", self.world_T_object.len()),
        ];
        if let Some((name, n)) = lengths.iter().find(|(_, n)| *n != self.frames) {
            return Err(bad(format!("{name} has {n} frames, the trajectory {}", self.frames)));
        }
        Ok(())
    }

    /// The rigid `world_T_object` of frame `f`: [`Trajectory::world_T_object`] with its rotation
    /// re-orthonormalised (what the simulator and ContactOpt take).
    pub fn object_pose(&self, f: usize) -> DAffine3 {
        pose_from_rows(&pose_rows(&self.world_T_object[f]))
    }

    /// The fitted human hand model: the default adult hand scaled by `hand_scale`, of side
    /// `hand_side` (`hand_q`'s model).
    pub fn human(&self) -> Result<HumanHand> {
        HumanHand::new(&HandShape::default().scaled(self.hand_scale), self.hand_side)
    }

    /// The object mesh file of the trajectory folder `dir` (grasp sets name it).
    pub fn object_mesh_path(dir: &Path) -> std::path::PathBuf {
        dir.join("object.obj")
    }

    /// Frames of the grasp segment, `t1..=t2`.
    pub fn grasp_segment(&self) -> std::ops::RangeInclusive<usize> {
        self.t1..=self.t2
    }
}
