//! Capture bundles: the per-frame perception outputs vm-engine starts from, read and checked.
//!
//! A capture is a folder with a `capture.toml` manifest:
//!
//! ```toml
//! fps = 30.0
//! frames = 120
//! width = 640              # image size, pixels
//! height = 480
//! intrinsics = { fx = 600.0, fy = 600.0, cx = 320.0, cy = 240.0 }   # optional (estimated later)
//! world_T_cam = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]           # optional, in-scene videos
//! gravity_cam = [0.0, 1.0, 0.0]                                     # optional, unit, camera frame
//!
//! [hand]
//! source = "hamer"         # or "mediapipe"
//! side = "right"           # the person's hand to follow
//! mediapipe_mirrored = true  # MediaPipe labels handedness as seen in a mirrored (selfie) image
//!
//! [object]
//! mesh = "object.obj"      # image-to-mesh output: OBJ, GLB/glTF, PLY or STL; unknown scale and frame
//! size_hint = 0.2          # optional: largest extent, metres
//! mass = 0.35              # optional, kilograms
//! category = "bottle"      # optional
//!
//! [target]                 # optional: the static second object of a task (the bowl poured into)
//! mesh = "target.obj"      # as [object]: unknown scale and frame; size_hint, mass, category too
//!
//! [files]                  # per-frame paths; {frame} is the frame number, zero-padded to 5 digits
//! depth = "depth/{frame}.npy"        # H × W float32 metres (MoGe-2 style); 0 or NaN = invalid
//! object_mask = "mask/{frame}.png"   # SAM2 mask: nonzero = object
//! hand = "hand/{frame}.json"         # hand outputs, see below
//! rgb = "rgb/{frame}.png"            # optional
//! hand_mask = "hand_mask/{frame}.png" # optional
//! target_mask = "target_mask/{frame}.png" # with a [target]: its SAM2 mask
//! ```
//!
//! Hand files hold `{"hands": [...]}`. HaMeR entries: `is_right`, `global_orient` (3×3),
//! `hand_pose` (15×3×3), `betas` (10), `pred_cam` (weak-perspective `s, tx, ty`), `box_center`
//! (pixels), `box_size` (pixels), `keypoints_3d` (21×3, no translation, OpenPose order) and
//! `keypoints_2d` (21×2 in crop units, −0.5…0.5; left hands flipped). MediaPipe entries:
//! `handedness` (`"Left"`/`"Right"`, as MediaPipe labels it), `score`, `image_landmarks` (21×3:
//! x, y normalised by image width and height, z relative) and `world_landmarks` (21×3, metres).
//! A frame without a detected hand has an empty list (or no file).
//!
//! [`check`] reads everything and reports each problem with its file and frame.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub mod render;

use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::io::{read_npy_f32, read_png};

/// Pinhole intrinsics, pixels.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl Intrinsics {
    /// The rasterizer's camera for these intrinsics, an image of `width × height` pixels and a
    /// near plane of `near` metres.
    pub fn camera(&self, width: u32, height: u32, near: f32) -> crate::kernels::raster::Camera {
        crate::kernels::raster::Camera {
            fx: self.fx as f32,
            fy: self.fy as f32,
            cx: self.cx as f32,
            cy: self.cy as f32,
            width,
            height,
            near,
        }
    }
}

/// Where the hand comes from.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum HandSource {
    /// HaMeR outputs (MANO parameters, weak-perspective camera, crop keypoints).
    Hamer,
    /// MediaPipe Hands landmarks.
    Mediapipe,
}

/// The person's hand (defined with the hand model, [`crate::human::Side`]).
pub use crate::human::Side;

/// `[hand]` of the manifest.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HandSpec {
    /// HaMeR or MediaPipe.
    pub source: HandSource,
    /// Which hand to follow.
    pub side: Side,
    /// Whether MediaPipe's handedness labels refer to a mirrored image (its default).
    #[serde(default = "yes")]
    pub mediapipe_mirrored: bool,
}

fn yes() -> bool {
    true
}

/// `[object]` of the manifest.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// Mesh file, relative to the capture folder.
    pub mesh: String,
    /// Largest extent, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub size_hint: Option<f64>,
    /// Mass, kilograms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mass: Option<f64>,
    /// Category name (for a typical size when there is no hint).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub category: Option<String>,
}

/// `[files]` of the manifest: per-frame path patterns with `{frame}`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FileSpec {
    /// Metric depth `.npy`.
    pub depth: String,
    /// Object mask PNG.
    pub object_mask: String,
    /// Hand outputs JSON.
    pub hand: String,
    /// RGB PNG.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rgb: Option<String>,
    /// Hand mask PNG.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hand_mask: Option<String>,
    /// Target object mask PNG (captures with a `[target]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_mask: Option<String>,
}

/// `capture.toml`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Frames per second.
    pub fps: f64,
    /// Number of frames.
    pub frames: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Camera intrinsics, if known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub intrinsics: Option<Intrinsics>,
    /// `world_T_cam` (row-major 4×4) for in-scene videos.
    #[serde(rename = "world_T_cam")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub world_t_cam: Option<[[f64; 4]; 4]>,
    /// Gravity direction in the camera frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gravity_cam: Option<[f64; 3]>,
    /// The hand.
    pub hand: HandSpec,
    /// The grasped object.
    pub object: ObjectSpec,
    /// The static target object of a two-object task (the bowl poured into), if any: its mesh
    /// (unknown scale, like the object's) and, in `[files]`, `target_mask`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<ObjectSpec>,
    /// Per-frame files.
    pub files: FileSpec,
}

/// One HaMeR hand of one frame.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HamerHand {
    /// Right hand (left hands were flipped before the network).
    pub is_right: bool,
    /// Wrist rotation (3×3).
    pub global_orient: [[f64; 3]; 3],
    /// 15 joint rotations (3×3 each).
    pub hand_pose: Vec<[[f64; 3]; 3]>,
    /// MANO shape (10).
    pub betas: Vec<f64>,
    /// Weak-perspective camera `(s, tx, ty)`.
    pub pred_cam: [f64; 3],
    /// Crop box centre, pixels.
    pub box_center: [f64; 2],
    /// Crop box size, pixels.
    pub box_size: f64,
    /// 21 joints without translation, metres.
    pub keypoints_3d: Vec<[f64; 3]>,
    /// 21 joints in crop units (−0.5…0.5).
    pub keypoints_2d: Vec<[f64; 2]>,
}

impl HamerHand {
    /// The 2-D keypoints in full-image pixels: `box_center + box_size · k`, x negated first for
    /// left hands (HaMeR flips them).
    pub fn keypoints_pixels(&self) -> Vec<[f64; 2]> {
        let flip = if self.is_right { 1.0 } else { -1.0 };
        self.keypoints_2d
            .iter()
            .map(|k| [self.box_center[0] + self.box_size * flip * k[0], self.box_center[1] + self.box_size * k[1]])
            .collect()
    }
}

/// One MediaPipe hand of one frame.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MediapipeHand {
    /// `"Left"` or `"Right"` as MediaPipe labels it.
    pub handedness: String,
    /// Detection confidence.
    pub score: f64,
    /// 21 × (x, y normalised to the image, z relative).
    pub image_landmarks: Vec<[f64; 3]>,
    /// 21 × metres, hand-centred.
    pub world_landmarks: Vec<[f64; 3]>,
}

impl MediapipeHand {
    /// The person's hand: MediaPipe's label, flipped when it refers to a mirrored image.
    pub fn side(&self, mirrored: bool) -> Option<Side> {
        let labelled = match self.handedness.as_str() {
            "Left" | "left" => Side::Left,
            "Right" | "right" => Side::Right,
            _ => return None,
        };
        Some(match (labelled, mirrored) {
            (Side::Left, true) => Side::Right,
            (Side::Right, true) => Side::Left,
            (side, false) => side,
        })
    }
}

#[derive(Deserialize, Serialize)]
pub(crate) struct HandFile<T> {
    pub(crate) hands: Vec<T>,
}

/// A problem found in a capture.
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    /// The file concerned.
    pub file: PathBuf,
    /// The frame, if per-frame.
    pub frame: Option<usize>,
    /// What is wrong.
    pub what: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.frame {
            Some(frame) => write!(f, "{} (frame {frame}): {}", self.file.display(), self.what),
            None => write!(f, "{}: {}", self.file.display(), self.what),
        }
    }
}

/// What [`check`] found.
#[derive(Clone, Debug)]
pub struct CheckReport {
    /// The manifest.
    pub manifest: Manifest,
    /// Every problem, in frame order.
    pub problems: Vec<Problem>,
    /// Frames whose object mask is empty (flagged, not an error: the object may be occluded).
    pub empty_mask_frames: Vec<usize>,
    /// Frames with the followed hand detected.
    pub hand_frames: usize,
    /// Mean fraction of valid depth pixels.
    pub valid_depth: f64,
    /// Object mesh vertex and triangle counts.
    pub mesh_size: (usize, usize),
}

impl CheckReport {
    /// A summary for people.
    pub fn summary(&self) -> String {
        let m = &self.manifest;
        format!(
            "{} frames at {} fps, {} x {} px, intrinsics {}, hand {:?} ({:?}) in {} frames, depth {:.1} % valid, object mesh {} vertices / {} triangles, {} frames with an empty object mask, {} problems",
            m.frames,
            m.fps,
            m.width,
            m.height,
            if m.intrinsics.is_some() { "given" } else { "to estimate" },
            m.hand.side,
            m.hand.source,
            self.hand_frames,
            100.0 * self.valid_depth,
            self.mesh_size.0,
            self.mesh_size.1,
            self.empty_mask_frames.len(),
            self.problems.len()
        )
    }
}

/// The path of `pattern` for `frame` inside `dir`.
pub fn frame_path(dir: &Path, pattern: &str, frame: usize) -> PathBuf {
    dir.join(pattern.replace("{frame}", &format!("{frame:05}")))
}

/// Reads `dir/capture.toml`; errors name the file and the field.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join("capture.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let manifest: Manifest =
        toml::from_str(&text).map_err(|e| Error::Format { path: path.clone(), message: e.to_string() })?;
    let fail = |message: String| Err(Error::Format { path: path.clone(), message });
    if !(manifest.fps.is_finite() && manifest.fps > 0.0) {
        return fail(format!("fps {} must be positive", manifest.fps));
    }
    if manifest.frames == 0 || manifest.width == 0 || manifest.height == 0 {
        return fail("frames, width and height must be positive".into());
    }
    if let Some(k) = manifest.intrinsics
        && (![k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite()) || k.fx <= 0.0 || k.fy <= 0.0)
    {
        return fail(format!("intrinsics {k:?} must be finite with fx, fy > 0"));
    }
    if let Some(g) = manifest.gravity_cam {
        let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
            return fail(format!("gravity_cam {g:?} must be a unit vector"));
        }
    }
    if let Some(t) = manifest.world_t_cam
        && (t.iter().flatten().any(|v| !v.is_finite()) || t[3] != [0.0, 0.0, 0.0, 1.0])
    {
        return fail("world_T_cam must be a finite 4x4 rigid transform with last row 0 0 0 1".into());
    }
    for (name, value) in [("size_hint", manifest.object.size_hint), ("mass", manifest.object.mass)] {
        if let Some(v) = value
            && !(v.is_finite() && v > 0.0)
        {
            return fail(format!("object.{name} {v} must be positive"));
        }
    }
    if let Some(target) = &manifest.target {
        if manifest.files.target_mask.is_none() {
            return fail("a [target] needs files.target_mask (its masks)".into());
        }
        for (name, value) in [("size_hint", target.size_hint), ("mass", target.mass)] {
            if let Some(v) = value
                && !(v.is_finite() && v > 0.0)
            {
                return fail(format!("target.{name} {v} must be positive"));
            }
        }
    }
    Ok(manifest)
}

fn finite_rows<const N: usize>(rows: &[[f64; N]]) -> bool {
    rows.iter().flatten().all(|v| v.is_finite())
}

/// Checks a HaMeR entry's shapes and values.
fn check_hamer(hand: &HamerHand) -> std::result::Result<(), String> {
    if hand.hand_pose.len() != 15 {
        return Err(format!("hand_pose has {} rotations, expected 15", hand.hand_pose.len()));
    }
    if hand.betas.len() != 10 {
        return Err(format!("betas has {} values, expected 10", hand.betas.len()));
    }
    if hand.keypoints_3d.len() != 21 || hand.keypoints_2d.len() != 21 {
        return Err(format!(
            "keypoints_3d/2d have {}/{} joints, expected 21",
            hand.keypoints_3d.len(),
            hand.keypoints_2d.len()
        ));
    }
    let finite = finite_rows(&hand.global_orient)
        && hand.hand_pose.iter().all(|r| finite_rows(r))
        && hand.betas.iter().all(|v| v.is_finite())
        && finite_rows(&hand.keypoints_3d)
        && finite_rows(&hand.keypoints_2d)
        && hand.pred_cam.iter().chain(&hand.box_center).all(|v| v.is_finite());
    if !finite {
        return Err("a value is NaN or infinite".into());
    }
    if hand.pred_cam[0] <= 0.0 || hand.box_size <= 0.0 || !hand.box_size.is_finite() {
        return Err(format!("pred_cam scale {} and box_size {} must be positive", hand.pred_cam[0], hand.box_size));
    }
    if hand.keypoints_2d.iter().flatten().any(|v| v.abs() > 1.0) {
        return Err("keypoints_2d are not in crop units (|k| <= 0.5 expected)".into());
    }
    Ok(())
}

fn check_mediapipe(hand: &MediapipeHand, mirrored: bool) -> std::result::Result<(), String> {
    if hand.side(mirrored).is_none() {
        return Err(format!("handedness {:?} is neither Left nor Right", hand.handedness));
    }
    if hand.image_landmarks.len() != 21 || hand.world_landmarks.len() != 21 {
        return Err(format!(
            "{} image / {} world landmarks, expected 21",
            hand.image_landmarks.len(),
            hand.world_landmarks.len()
        ));
    }
    if !finite_rows(&hand.image_landmarks) || !finite_rows(&hand.world_landmarks) || !hand.score.is_finite() {
        return Err("a value is NaN or infinite".into());
    }
    Ok(())
}

/// The message of an error without the path it starts with (a [`Problem`] names the file).
fn message(error: &Error) -> String {
    match error {
        Error::Format { message, .. } => message.clone(),
        Error::Io { source, .. } => source.to_string(),
        other => other.to_string(),
    }
}

/// Reads and checks every part of the capture in `dir`. A missing or malformed manifest is an
/// error; everything else is reported as [`Problem`]s (file, frame, what) so that all of them can
/// be fixed in one go.
pub fn check(dir: &Path) -> Result<CheckReport> {
    let manifest = read_manifest(dir)?;
    let mut problems = Vec::new();
    let mut problem = |file: &Path, frame: Option<usize>, what: String| {
        problems.push(Problem { file: file.to_path_buf(), frame, what })
    };
    let mesh_path = dir.join(&manifest.object.mesh);
    let mesh_size = match TriMesh::load(&mesh_path) {
        Ok(mesh) => (mesh.vertices.len(), mesh.triangles.len()),
        Err(e) => {
            problem(&mesh_path, None, message(&e));
            (0, 0)
        }
    };
    let (w, h) = (manifest.width as usize, manifest.height as usize);
    let mut empty_mask_frames = Vec::new();
    let mut hand_frames = 0;
    let mut valid_depth = 0.0;
    for frame in 0..manifest.frames {
        let depth_path = frame_path(dir, &manifest.files.depth, frame);
        match read_npy_f32(&depth_path) {
            Ok((shape, values)) if shape == [h, w] => {
                if let Some(v) = values.iter().find(|v| v.is_infinite() || **v < 0.0) {
                    problem(
                        &depth_path,
                        Some(frame),
                        format!("depth {v} is negative or infinite (0 or NaN mark invalid pixels)"),
                    );
                }
                valid_depth +=
                    values.iter().filter(|v| v.is_finite() && **v > 0.0).count() as f64 / values.len() as f64;
            }
            Ok((shape, _)) => problem(&depth_path, Some(frame), format!("depth shape {shape:?}, expected [{h}, {w}]")),
            Err(e) => problem(&depth_path, Some(frame), message(&e)),
        }
        for (pattern, required, is_object_mask) in [
            (Some(&manifest.files.object_mask), true, true),
            (manifest.files.hand_mask.as_ref(), false, false),
            (manifest.files.rgb.as_ref(), false, false),
        ] {
            let Some(pattern) = pattern else { continue };
            let path = frame_path(dir, pattern, frame);
            if !required && !path.exists() {
                continue;
            }
            match read_png(&path) {
                Ok(image) if (image.width as usize, image.height as usize) != (w, h) => problem(
                    &path,
                    Some(frame),
                    format!("image is {} x {}, expected {w} x {h}", image.width, image.height),
                ),
                Ok(image) => {
                    if is_object_mask
                        && !image.data.chunks(image.channels as usize).any(|p| p.iter().take(3).any(|&c| c > 0))
                    {
                        empty_mask_frames.push(frame);
                    }
                }
                Err(e) => problem(&path, Some(frame), message(&e)),
            }
        }
        let hand_path = frame_path(dir, &manifest.files.hand, frame);
        if !hand_path.exists() {
            continue;
        }
        let text = match std::fs::read_to_string(&hand_path) {
            Ok(text) => text,
            Err(e) => {
                problem(&hand_path, Some(frame), e.to_string());
                continue;
            }
        };
        let found = match manifest.hand.source {
            HandSource::Hamer => {
                serde_json::from_str::<HandFile<HamerHand>>(&text).map_err(|e| e.to_string()).and_then(|file| {
                    for (k, hand) in file.hands.iter().enumerate() {
                        check_hamer(hand).map_err(|e| format!("hand {k}: {e}"))?;
                    }
                    Ok(file.hands.iter().any(|hand| hand.is_right == (manifest.hand.side == Side::Right)))
                })
            }
            HandSource::Mediapipe => {
                serde_json::from_str::<HandFile<MediapipeHand>>(&text).map_err(|e| e.to_string()).and_then(|file| {
                    for (k, hand) in file.hands.iter().enumerate() {
                        check_mediapipe(hand, manifest.hand.mediapipe_mirrored)
                            .map_err(|e| format!("hand {k}: {e}"))?;
                    }
                    Ok(file
                        .hands
                        .iter()
                        .any(|hand| hand.side(manifest.hand.mediapipe_mirrored) == Some(manifest.hand.side)))
                })
            }
        };
        match found {
            Ok(true) => hand_frames += 1,
            Ok(false) => {}
            Err(e) => problem(&hand_path, Some(frame), e),
        }
    }
    Ok(CheckReport {
        valid_depth: valid_depth / manifest.frames as f64,
        manifest,
        problems,
        empty_mask_frames,
        hand_frames,
        mesh_size,
    })
}
#[cfg(test)]
mod tests;
