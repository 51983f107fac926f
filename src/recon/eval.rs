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
use crate::io::read_npy_f32;
use crate::linalg::median;
use crate::synth::{Scene, synthesize};

/// Errors of one reconstructed capture (medians over frames).
#[derive(Clone, Debug, Serialize)]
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
    let truth_path = dir.join("truth/truth.json");
    let text = std::fs::read_to_string(&truth_path).map_err(|e| Error::io(&truth_path, e))?;
    let truth: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::Format { path: truth_path.clone(), message: e.to_string() })?;
    let bad = |what: &str| Error::Format { path: truth_path.clone(), message: format!("missing or malformed {what}") };
    let rows = |v: &serde_json::Value, what: &str| -> Result<glam::DAffine3> {
        let rows: [[f64; 4]; 4] = serde_json::from_value(v.clone()).map_err(|_| bad(what))?;
        Ok(pose_from_rows(&rows))
    };
    let trajectory = reconstruct(backend, dir, options)?;
    let object = bundled_object(truth["object"].as_str().ok_or_else(|| bad("object"))?)?;
    let mesh_scale = truth["mesh_scale"].as_f64().ok_or_else(|| bad("mesh_scale"))?;
    let object_T_mesh = rows(&truth["object_T_mesh"], "object_T_mesh")?;
    let mesh_R_object = DQuat::from_affine3(&object_T_mesh.inverse());
    let world_T_cam = rows(&truth["world_T_cam"], "world_T_cam")?;
    let frames = truth["frames"].as_array().ok_or_else(|| bad("frames"))?;
    let (shape, joints) = read_npy_f32(&dir.join("truth/hand_joints.npy"))?;
    if shape != [trajectory.frames, 21, 3] || frames.len() != trajectory.frames {
        return Err(bad("frames (count differs from the capture)"));
    }
    let cam_T_world = world_T_cam.inverse();
    let (mut translation, mut rotation, mut before, mut after) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (f, result) in trajectory.per_frame.iter().enumerate() {
        let cam_T_mesh = rows(&frames[f]["cam_T_mesh"], "cam_T_mesh")?;
        translation.push((result.cam_T_mesh.translation - cam_T_mesh.translation).length());
        let estimated = DQuat::from_affine3(&result.cam_T_mesh) * mesh_R_object;
        let true_rotation = DQuat::from_affine3(&cam_T_mesh) * mesh_R_object;
        rotation.push(object.symmetry.angle_between(estimated, true_rotation).to_degrees());
        let o = f * 63;
        let root =
            cam_T_world.transform_point3(DVec3::new(joints[o].into(), joints[o + 1].into(), joints[o + 2].into()));
        if let (Some(raw), Some(corrected)) = (result.hand_raw_cam, result.hand_cam) {
            before.push((raw[0].z - root.z).abs());
            after.push((corrected[0].z - root.z).abs());
        }
    }
    let in_the_wild = truth["in_the_wild"].as_bool().unwrap_or(false);
    let gravity: [f64; 3] = serde_json::from_value(truth["gravity_cam"].clone()).map_err(|_| bad("gravity_cam"))?;
    let gravity_error =
        DVec3::from_array(trajectory.gravity_cam).angle_between(DVec3::from_array(gravity)).to_degrees();
    let t = |key: &str| truth[key].as_i64().ok_or_else(|| bad(key));
    Ok(ReconErrors {
        scene: truth["scene"].as_str().unwrap_or("?").to_string(),
        in_the_wild,
        scale_error: (trajectory.scale / mesh_scale - 1.0).abs(),
        translation_error: median(translation),
        rotation_error_deg: median(rotation),
        hand_depth_before: median(before),
        hand_depth_after: median(after),
        gravity_error_deg: in_the_wild.then_some(gravity_error),
        t1_error: trajectory.t1 as i64 - t("t1")?,
        t2_error: trajectory.t2 as i64 - t("t2")?,
        flagged_frames: trajectory.per_frame.iter().filter(|r| r.flags.iter().any(|f| f.starts_with("object"))).count(),
    })
}

/// Synthesizes every scene into `work/NAME` and evaluates its reconstruction.
pub fn eval_scenes(
    backend: &Backend,
    scenes: &[Scene],
    work: &Path,
    options: &ReconOptions,
) -> Result<Vec<ReconErrors>> {
    std::fs::create_dir_all(work).map_err(|e| Error::io(work, e))?;
    scenes
        .iter()
        .map(|scene| {
            let dir = work.join(&scene.name);
            synthesize(backend, scene, &dir, None)?;
            eval_capture(backend, &dir, options)
        })
        .collect()
}

/// The errors as a table, with medians over scenes.
pub fn format_table(rows: &[ReconErrors]) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<24} {:>6} {:>8} {:>8} {:>8} {:>10} {:>10} {:>9} {:>4} {:>4} {:>5}",
        "scene", "wild", "scale%", "trans mm", "rot deg", "hand mm 0", "hand mm 1", "grav deg", "dt1", "dt2", "flag"
    );
    for r in rows {
        let _ = writeln!(
            out,
            "{:<24} {:>6} {:>8.2} {:>8.1} {:>8.2} {:>10.1} {:>10.1} {:>9} {:>4} {:>4} {:>5}",
            r.scene,
            if r.in_the_wild { "yes" } else { "no" },
            100.0 * r.scale_error,
            1e3 * r.translation_error,
            r.rotation_error_deg,
            1e3 * r.hand_depth_before,
            1e3 * r.hand_depth_after,
            r.gravity_error_deg.map_or("-".to_string(), |g| format!("{g:.2}")),
            r.t1_error,
            r.t2_error,
            r.flagged_frames
        );
    }
    let m = |f: &dyn Fn(&ReconErrors) -> f64| median(rows.iter().map(f).collect());
    let gravity = median(rows.iter().filter_map(|r| r.gravity_error_deg).collect());
    let _ = writeln!(
        out,
        "{:<24} {:>6} {:>8.2} {:>8.1} {:>8.2} {:>10.1} {:>10.1} {:>9.2} {:>4} {:>4}",
        "median",
        "",
        100.0 * m(&|r| r.scale_error),
        1e3 * m(&|r| r.translation_error),
        m(&|r| r.rotation_error_deg),
        1e3 * m(&|r| r.hand_depth_before),
        1e3 * m(&|r| r.hand_depth_after),
        gravity,
        m(&|r| r.t1_error.abs() as f64),
        m(&|r| r.t2_error.abs() as f64)
    );
    out
}
