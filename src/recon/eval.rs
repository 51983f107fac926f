//! `vm-engine eval recon`: reconstruction errors against the ground truth of synthetic captures.
//!
//! Errors are measured in the camera frame, which both share whatever world frame each chose:
//! object scale (relative), translation of the mesh frame's origin, rotation up to the object's
//! symmetry (bodies of revolution: the angle between their axes), the hand's root (wrist) depth
//! before and after the depth correction, gravity direction (in-the-wild captures), and the
//! segment frames t1 and t2.

use std::path::Path;

use glam::{DQuat, DVec3};
use serde::Serialize;

use super::{ReconOptions, reconstruct};
use crate::error::{Error, Result};
use crate::geom::objects::bundled_object;
use crate::geom::pose_from_rows;
use crate::gpu::Backend;
use crate::linalg::median;
use crate::synth::{CaptureTruth, Scene, synthesize};

/// Errors of one reconstructed capture (medians over frames).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct ReconErrors {
    /// Scene name.
    pub scene: String,
    /// In-the-wild capture (gravity estimated).
    pub in_the_wild: bool,
    /// |estimated / true scale − 1|.
    pub scale_error: f64,
    /// Object translation error, metres.
    pub translation_error: f64,
    /// Object rotation error up to symmetry, degrees.
    pub rotation_error_deg: f64,
    /// Hand root depth error of the perception output alone, metres.
    pub hand_depth_before: f64,
    /// … after the depth correction, metres.
    pub hand_depth_after: f64,
    /// Gravity direction error, degrees (in-the-wild captures).
    pub gravity_error_deg: Option<f64>,
    /// Estimated minus true t1, frames.
    pub t1_error: i64,
    /// Estimated minus true t2, frames.
    pub t2_error: i64,
    /// Frames flagged.
    pub flagged_frames: usize,
}

/// Reconstructs the synthetic capture in `dir` and compares it with its `truth/`.
pub fn eval_capture(backend: &Backend, dir: &Path, options: &ReconOptions) -> Result<ReconErrors> {
    let truth = CaptureTruth::read(dir)?;
    let trajectory = reconstruct(backend, dir, options)?;
    let object = bundled_object(&truth.object)?;
    let object_T_mesh = pose_from_rows(&truth.object_t_mesh);
    let mesh_R_object = DQuat::from_affine3(&object_T_mesh.inverse());
    let world_T_cam = pose_from_rows(&truth.world_t_cam);
    if truth.frames.len() != trajectory.frames {
        return Err(Error::Format {
            path: dir.join("truth/truth.json"),
            message: format!("{} frames, the capture has {}", truth.frames.len(), trajectory.frames),
        });
    }
    let cam_T_world = world_T_cam.inverse();
    let (mut translation, mut rotation, mut before, mut after) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (f, result) in trajectory.per_frame.iter().enumerate() {
        let cam_T_mesh = pose_from_rows(&truth.frames[f].cam_t_mesh);
        translation.push((result.cam_T_mesh.translation - cam_T_mesh.translation).length());
        let estimated = DQuat::from_affine3(&result.cam_T_mesh) * mesh_R_object;
        let true_rotation = DQuat::from_affine3(&cam_T_mesh) * mesh_R_object;
        rotation.push(object.symmetry.angle_between(estimated, true_rotation).to_degrees());
        // The true joints are never missing: a synthetic hand is always there.
        let Some(true_joints) = truth.hand_joints[f] else { continue };
        let root = cam_T_world.transform_point3(true_joints[0]);
        if let (Some(raw), Some(corrected)) = (result.hand_raw_cam, result.hand_cam) {
            before.push((raw[0].z - root.z).abs());
            after.push((corrected[0].z - root.z).abs());
        }
    }
    let gravity_error =
        DVec3::from_array(trajectory.gravity_cam).angle_between(DVec3::from_array(truth.gravity_cam)).to_degrees();
    Ok(ReconErrors {
        scene: truth.scene.clone(),
        in_the_wild: truth.in_the_wild,
        scale_error: (trajectory.scale / truth.mesh_scale - 1.0).abs(),
        translation_error: median(translation),
        rotation_error_deg: median(rotation),
        hand_depth_before: median(before),
        hand_depth_after: median(after),
        gravity_error_deg: truth.in_the_wild.then_some(gravity_error),
        t1_error: trajectory.t1 as i64 - truth.t1 as i64,
        t2_error: trajectory.t2 as i64 - truth.t2 as i64,
        flagged_frames: trajectory.per_frame.iter().filter(|r| r.flags.iter().any(|f| f.starts_with("object"))).count(),
    })
}

/// The file in a scene's work folder that keeps its evaluation for [`crate::io::resume`].
pub const EVAL_RECORD: &str = "eval_recon.json";

/// Synthesizes every scene into `work/NAME` and evaluates its reconstruction. A scene evaluated
/// before into the same folder by this build with the same scene and options is not redone (its
/// [`EVAL_RECORD`]), so a run stopped part way finishes the rest; the count reused is returned
/// beside the rows.
pub fn eval_scenes(
    backend: &Backend,
    scenes: &[Scene],
    work: &Path,
    options: &ReconOptions,
) -> Result<(Vec<ReconErrors>, usize)> {
    std::fs::create_dir_all(work).map_err(|e| Error::io(work, e))?;
    let progress = crate::progress::Progress::new("eval recon", scenes.len() as u64, "scenes");
    let mut reused = 0;
    let rows = scenes
        .iter()
        .map(|scene| {
            progress.set_message(scene.name.as_str());
            let dir = work.join(&scene.name);
            let inputs = serde_json::json!({ "scene": scene, "options": options, "backend": backend.adapter_name() });
            let (errors, kept) = crate::io::resume(&dir.join(EVAL_RECORD), &inputs, || {
                if crate::synth::up_to_date(backend, scene, &dir, None).is_none() {
                    synthesize(backend, scene, &dir, None)?;
                }
                eval_capture(backend, &dir, options)
            })?;
            reused += usize::from(kept);
            progress.inc(1);
            Ok(errors)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((rows, reused))
}

/// The errors as a table ([`crate::table`]), with medians over scenes and a legend.
pub fn format_table(rows: &[ReconErrors]) -> String {
    let mut table = crate::table::Table::new([
        "scene",
        "wild",
        "scale %",
        "trans mm",
        "rot deg",
        "hand mm 0",
        "hand mm 1",
        "grav deg",
        "dt1",
        "dt2",
        "flag",
    ]);
    for r in rows {
        table.row([
            r.scene.clone(),
            (if r.in_the_wild { "yes" } else { "no" }).to_string(),
            format!("{:.2}", 100.0 * r.scale_error),
            format!("{:.1}", 1e3 * r.translation_error),
            format!("{:.2}", r.rotation_error_deg),
            format!("{:.1}", 1e3 * r.hand_depth_before),
            format!("{:.1}", 1e3 * r.hand_depth_after),
            r.gravity_error_deg.map_or("-".to_string(), |g| format!("{g:.2}")),
            r.t1_error.to_string(),
            r.t2_error.to_string(),
            r.flagged_frames.to_string(),
        ]);
    }
    let m = |f: &dyn Fn(&ReconErrors) -> f64| median(rows.iter().map(f).collect());
    let gravity = median(rows.iter().filter_map(|r| r.gravity_error_deg).collect());
    table.row([
        "**median**".to_string(),
        "-".into(),
        format!("{:.2}", 100.0 * m(&|r| r.scale_error)),
        format!("{:.1}", 1e3 * m(&|r| r.translation_error)),
        format!("{:.2}", m(&|r| r.rotation_error_deg)),
        format!("{:.1}", 1e3 * m(&|r| r.hand_depth_before)),
        format!("{:.1}", 1e3 * m(&|r| r.hand_depth_after)),
        if gravity.is_nan() { "-".to_string() } else { format!("{gravity:.2}") },
        frames(m(&|r| r.t1_error as f64)),
        frames(m(&|r| r.t2_error as f64)),
        "-".into(),
    ]);
    table.legend(
        "scale %, trans mm, rot deg: object scale, translation and rotation error; hand mm 0/1: hand depth \
         error before/after correction; grav deg: gravity direction error (in-the-wild captures); \
         dt1, dt2: grasp segment start/end error, frames (signed: negative is early); flag: flagged frames",
    );
    table.to_string()
}

/// A median of whole frame counts: whole, or with its half.
fn frames(value: f64) -> String {
    if value.fract() == 0.0 { format!("{value:.0}") } else { format!("{value:.1}") }
}

/// The ground truth of the synthetic capture in `dir` as a trajectory, for measuring what the
/// later stages do with a perfect reconstruction: the true object pose per frame and the true
/// metric mesh (the capture's mesh at its true scale), the true mass, t1 and t2, the true hand
/// joints; no fitted hand model (`hand_q` is empty), every frame's `object_source` `truth`.
/// Errors name the file: a capture without `truth/` or a malformed one.
pub fn truth_trajectory(dir: &Path) -> Result<super::Trajectory> {
    let truth = CaptureTruth::read(dir)?;
    let manifest = crate::capture::read_manifest(dir)?;
    let scale = truth.mesh_scale;
    let world_T_cam = pose_from_rows(&truth.world_t_cam);
    let frame_count = truth.frames.len();
    let hand_world = truth.hand_joints.clone();
    let cam_T_world = world_T_cam.inverse();
    let mut world_T_object = Vec::with_capacity(frame_count);
    let mut per_frame = Vec::with_capacity(frame_count);
    for (frame, joints) in truth.frames.iter().zip(&hand_world) {
        // The poses as the trajectory folder stores them (f32), so that the truth reads the same
        // from memory and from its folder.
        let stored: Vec<f32> = frame.world_t_mesh.iter().flatten().map(|v| *v as f32).collect();
        world_T_object.push(super::trajectory::stored_pose(&stored));
        per_frame.push(super::FrameResult {
            hand_cam: joints.map(|j| j.map(|p| cam_T_world.transform_point3(p))),
            hand_raw_cam: None,
            hand_lambda: None,
            cam_T_mesh: pose_from_rows(&frame.cam_t_mesh),
            object_source: "truth".into(),
            object_confidence: 1.0,
            iou: 1.0,
            depth_residual: 0.0,
            hand_object_distance: None,
            hand_fit_error: None,
            flags: Vec::new(),
        });
    }
    let mesh = crate::geom::TriMesh::load(&dir.join(&manifest.object.mesh))?;
    let hand_scale = truth.hand_size_ratio;
    let human =
        crate::human::HumanHand::new(&crate::human::HandShape::default().scaled(hand_scale), manifest.hand.side)?;
    Ok(super::Trajectory {
        frames: frame_count,
        fps: manifest.fps,
        scale,
        scale_candidates: Vec::new(),
        world_T_cam,
        world_source: "synthetic truth".into(),
        gravity_cam: truth.gravity_cam,
        depth_scale_correction: 1.0,
        t1: truth.t1,
        t2: truth.t2,
        object_mass: Some(truth.mass),
        per_frame,
        options: ReconOptions::default(),
        hand_scale,
        hand_side: manifest.hand.side,
        hand_joint_names: human.model.actuated_names().iter().map(|s| s.to_string()).collect(),
        hand_world,
        hand_q: vec![None; frame_count],
        world_T_object,
        object_mesh: mesh.transformed(glam::Vec3::splat(scale as f32), &glam::DAffine3::IDENTITY),
        target: match (&truth.target, &manifest.target) {
            (Some(t), Some(spec)) => {
                let target_mesh = crate::geom::TriMesh::load(&dir.join(&spec.mesh))?;
                let world_T_mesh =
                    crate::geom::pose_from_rows(&t.world_t_target) * crate::geom::pose_from_rows(&t.target_t_mesh);
                Some(super::trajectory::TargetFit {
                    mesh_file: spec.mesh.clone(),
                    scale: t.mesh_scale,
                    iou: 1.0,
                    depth_residual: 0.0,
                    world_t_target: crate::geom::pose_rows(&world_T_mesh),
                    mesh: target_mesh.transformed(glam::Vec3::splat(t.mesh_scale as f32), &glam::DAffine3::IDENTITY),
                })
            }
            _ => None,
        },
    })
}

#[cfg(test)]
mod table_tests {
    #[test]
    fn frame_medians_keep_their_sign_and_half() {
        let median = |values: &[i64]| super::frames(crate::linalg::median(values.iter().map(|&v| v as f64).collect()));
        assert_eq!(median(&[-3, -1]), "-2");
        assert_eq!(median(&[-3, 0]), "-1.5");
        assert_eq!(median(&[4, 1, 2]), "2");
    }
}
