//! Reconstruction: a capture bundle → one 3-D hand–object trajectory in a gravity-aligned frame.
//!
//! Stages, as in the paper's reconstruction section with classical geometry standing in for the
//! networks we cannot run here:
//!
//! 1. **Depth scale** (in-scene captures): when the manifest's world plane z = 0 is the table the
//!    depth sees, the ratio of the fitted plane's distance to the calibrated one corrects the
//!    depth's global scale. In-the-wild captures keep the depth's scale (the paper's premise:
//!    metric depth).
//! 2. **Frame**: `world_T_cam` from the manifest, or a gravity-aligned frame from the support plane
//!    ([`plane`]): z up, origin under the object, x along the camera's x.
//! 3. **Hand** ([`hand`]): perception joints placed by their camera model, corrected in depth by
//!    metric depth at the 2-D keypoints, smoothed with a zero-phase filter.
//! 4. **Object** ([`object`]): scale by render-and-compare over candidates, pose by ICP, tracked
//!    frame to frame; frames where the object cannot be fitted (hidden by the hand, empty mask,
//!    missing depth) follow the hand's rigid motion and are flagged.
//! 5. **Segments**: t1 (the hand within `t1_distance` of the object), t2 (the fingers have settled
//!    on the object, just before it starts to move), and the manipulation [t2, T].
//!
//! The result, [`Trajectory`], and its folder are described in [`trajectory`].

pub mod eval;
pub mod frames;
pub mod hand;
pub mod object;
pub mod plane;
pub mod trajectory;

use std::path::Path;

use glam::{DAffine3, DQuat, DVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::capture::{Intrinsics, read_manifest};
use crate::error::{Error, Result};
use crate::geom::{TriMesh, pose_from_rows};
use crate::gpu::Backend;
use frames::{Frame, back_project, dilate};
use object::{Agreement, ObjectModel};
pub use trajectory::{FrameResult, Trajectory};

/// Thresholds of reconstruction (defaults suit table-top videos at 30 fps, objects of 5–25 cm
/// at 0.3–1 m from the camera). Written into `trajectory.json`; a field missing there takes its
/// default.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct ReconOptions {
    /// t1: the first frame with the hand's surface (a joint less its skin) this close to the
    /// object surface, metres. Default 8 mm: within the depth noise of touching.
    pub t1_distance: f64,
    /// The object has started to move once displaced this far from its rest pose, metres.
    /// Default 1 cm: above the pose jitter of ICP on a still object (a few mm).
    pub onset_displacement: f64,
    /// A frame can be a key frame when its mask has at least this many pixels with depth.
    /// Default 50: fewer do not constrain a scale.
    pub min_object_pixels: usize,
    /// Key frames the scale is fitted over (the most visible of the first quarter). Default 6:
    /// single masks are biased (a one-pixel dilation changes a 6 cm object's apparent size by 3 %).
    pub key_frames: usize,
    /// Support-plane RANSAC inlier distance, metres. Default 1 cm: depth noise at a metre.
    pub plane_inlier_distance: f64,
    /// The calibrated table corrects the depth scale only when the fitted plane's normal is
    /// within this angle of the calibrated one, degrees. Default 3°.
    pub depth_scale_max_angle_deg: f64,
    /// … and the ratio of their distances is within this range. Default 0.8–1.25: a larger
    /// disagreement means the plane seen is not the calibrated table.
    pub depth_scale_ratio: (f64, f64),
    /// Object depth points sampled per frame for ICP. Default 800.
    pub icp_points: usize,
    /// ICP iterations at the first key frame (from the scale fit's pose). Default 10.
    pub icp_iterations_first: usize,
    /// ICP iterations per tracked frame (from the previous frame's pose). Default 15.
    pub icp_iterations: usize,
    /// ICP trimming distance: correspondences farther apart are dropped, metres. Default 2 cm.
    pub icp_trim: f64,
    /// Frames with fewer object points are not fitted (they follow the hand or keep the pose).
    /// Default 30.
    pub min_fit_points: usize,
    /// Points for full confidence: a fit's confidence is its inlier fraction × min(1, points /
    /// this). Default 200.
    pub confident_points: usize,
    /// A tracked fit is kept when its inlier fraction exceeds this. Default 0.3.
    pub track_min_inliers: f64,
    /// … it moved less than this from the previous frame, metres. Default 5 cm (1.5 m/s at 30 fps).
    pub track_max_step: f64,
    /// … and turned less than this, degrees. Default 30°.
    pub track_max_turn_deg: f64,
    /// An unfitted frame follows the hand's rigid motion when a hand joint is this close to the
    /// object, metres. Default 3 cm.
    pub hand_carry_distance: f64,
    /// Range of the fitted hand size relative to the default adult hand. Default 0.6–1.5
    /// (children to large adults).
    pub hand_scale_range: (f64, f64),
    /// Track a frame from the pose the hand's rigid motion predicts when the hand is at the
    /// object (within `hand_carry_distance`), not from the previous pose. Default true: depth
    /// cannot see a body of revolution turn about its axis (a bulb screwed in), the hand can.
    pub track_with_hand: bool,
    /// Keep a body of revolution's turn about its axis out of ICP (left to the start pose).
    /// Default true: the data cannot see it, and without this it random-walks.
    pub revolution_symmetry: bool,
    /// With a size hint in the manifest, the scale search spans this many steps of 2^(1/6)
    /// either side of the hint's scale (2: ±26 %; without a hint 6: 0.5–2×). Default 2: a hint
    /// within a few per cent need not compete with scales a third off, which a mostly hidden
    /// object (a drawer in its cabinet) can fit as well.
    pub hinted_scale_steps: i32,
    /// ICP matches observed points only to surface facing the camera. Default true: the inside
    /// of a thin wall is a centimetre from its outside, and matching to it pulls the fit
    /// through the wall.
    pub front_faces_only: bool,
    /// Scale candidates that sink more than 1 cm into the table are dropped. Default true.
    pub on_the_table: bool,
    /// An in-the-wild video (no `world_T_cam` in the manifest) is reconstructed in a
    /// gravity-aligned frame found from the support plane. Default true; `false` is the paper's
    /// ablation: the world is the camera's own frame, levelled as if the camera were (x right,
    /// y forward, z up in the picture), with its origin on the table under the object, so
    /// everything downstream takes the camera's tilt for the horizontal; scale candidates are
    /// then not held to a table (there is none in that frame).
    pub gravity_align: bool,
}

impl ReconOptions {
    /// `model` with these options' fitting switches applied.
    fn prepare(&self, mut model: ObjectModel) -> ObjectModel {
        if !self.revolution_symmetry {
            model.revolution_axis = None;
        }
        model.front_faces_only = self.front_faces_only;
        model
    }

    /// The support for [`object::fit_scale`]: `world_T_cam` when fits must stand on the table.
    fn support<'a>(&self, world_T_cam: &'a DAffine3) -> Option<&'a DAffine3> {
        (self.on_the_table && self.gravity_align).then_some(world_T_cam)
    }

    /// Reads options from a JSON file (missing fields take their defaults); the defaults
    /// without a file. Errors name the file.
    pub fn load(path: Option<&Path>) -> Result<ReconOptions> {
        let Some(path) = path else { return Ok(ReconOptions::default()) };
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })
    }
}

impl Default for ReconOptions {
    fn default() -> Self {
        ReconOptions {
            t1_distance: 0.008,
            onset_displacement: 0.01,
            min_object_pixels: 50,
            key_frames: 6,
            plane_inlier_distance: 0.01,
            depth_scale_max_angle_deg: 3.0,
            depth_scale_ratio: (0.8, 1.25),
            icp_points: 800,
            icp_iterations_first: 10,
            icp_iterations: 15,
            icp_trim: 0.02,
            min_fit_points: 30,
            confident_points: 200,
            track_min_inliers: 0.3,
            track_max_step: 0.05,
            track_max_turn_deg: 30.0,
            hand_carry_distance: 0.03,
            hand_scale_range: (0.6, 1.5),
            track_with_hand: true,
            revolution_symmetry: true,
            hinted_scale_steps: 2,
            front_faces_only: true,
            on_the_table: true,
            gravity_align: true,
        }
    }
}

/// Joints that move rigidly with the palm (wrist and finger bases).
const PALM: [usize; 6] = [0, 1, 5, 9, 13, 17];

/// Reconstructs the capture in `dir`.
///
/// Errors: a malformed manifest or file (naming it), no intrinsics, an object never visible in
/// the first quarter of the video, a hand never within `t1_distance` of the object. Frames with an
/// empty mask, missing depth or no hand are flagged and bridged, not errors.
pub fn reconstruct(backend: &Backend, dir: &Path, options: &ReconOptions) -> Result<Trajectory> {
    let manifest = read_manifest(dir)?;
    let manifest_path = dir.join("capture.toml");
    let k: Intrinsics = manifest.intrinsics.ok_or_else(|| Error::Format {
        path: manifest_path.clone(),
        message: "no intrinsics: reconstruction needs them (MoGe-2 gives them with the depth)".into(),
    })?;
    let (w, h) = (manifest.width as usize, manifest.height as usize);
    let mesh_path = dir.join(&manifest.object.mesh);
    let mesh = TriMesh::load(&mesh_path)?;
    let model = options.prepare(ObjectModel::new(mesh.clone())?);
    let mut frames: Vec<Frame> =
        (0..manifest.frames).into_par_iter().map(|f| frames::read_frame(dir, &manifest, f)).collect::<Result<_>>()?;
    let camera = k.camera(manifest.width, manifest.height, 0.02);

    // Key frames: early frames where most of the object is visible (the object rests until the
    // grasp; the hand is farther away early on).
    let visible = |f: &Frame| f.seen(false);
    let early = (manifest.frames / 4).max(3).min(manifest.frames);
    let mut ranked: Vec<(usize, usize)> = (0..early).map(|f| (visible(&frames[f]), f)).collect();
    ranked.sort_by(|a, b| b.cmp(a));
    if ranked.first().is_none_or(|r| r.0 < options.min_object_pixels) {
        return Err(Error::InvalidValue {
            what: format!("capture {}", dir.display()),
            problem: format!("the object is not visible in any of the first {early} frames (empty masks or no depth)"),
        });
    }
    let keyframes: Vec<usize> = ranked
        .iter()
        .take(options.key_frames.max(1))
        .filter(|r| r.0 >= options.min_object_pixels)
        .map(|r| r.1)
        .collect();

    // Support plane in the first key frame, from pixels away from object and hand.
    let plane_points = |frame: &Frame, object_depth: f64| -> Vec<DVec3> {
        let object = dilate(&frame.object_mask, w, h, 4);
        let hand = frame.occluders().map(|m| dilate(&m, w, h, 4));
        (0..w * h)
            .step_by(3)
            .filter(|&at| !object[at] && hand.as_ref().is_none_or(|m| !m[at]) && frame.depth[at].is_finite())
            .map(|at| back_project(&k, (at % w) as f64 + 0.5, (at / w) as f64 + 0.5, f64::from(frame.depth[at])))
            .filter(|p| p.z < 2.0 * object_depth + 0.3)
            .collect()
    };
    let object_depth = {
        let f = &frames[keyframes[0]];
        let mut z: Vec<f64> = (0..w * h)
            .filter(|&at| f.object_mask[at] && f.depth[at].is_finite())
            .map(|at| f64::from(f.depth[at]))
            .collect();
        z.sort_by(f64::total_cmp);
        z[z.len() / 2]
    };
    let known_up = manifest.gravity_cam.map(|g| -DVec3::from_array(g).normalize());
    let plane = plane::support_plane(
        &plane_points(&frames[keyframes[0]], object_depth),
        options.plane_inlier_distance,
        known_up,
        7,
    );

    // Depth scale from a calibrated table.
    let mut depth_scale_correction = 1.0;
    if let (Some(rows), Some(plane)) = (manifest.world_t_cam, plane) {
        let cam_T_world = pose_from_rows(&rows).inverse();
        let mut normal = cam_T_world.transform_vector3(DVec3::Z);
        let mut offset = normal.dot(cam_T_world.translation);
        if offset > 0.0 {
            (normal, offset) = (-normal, -offset);
        }
        let ratio = plane.offset / offset;
        let (lo, hi) = options.depth_scale_ratio;
        if normal.angle_between(plane.normal) < options.depth_scale_max_angle_deg.to_radians()
            && (lo..hi).contains(&ratio)
        {
            depth_scale_correction = ratio;
            let factor = (1.0 / ratio) as f32;
            frames.par_iter_mut().for_each(|f| f.depth.iter_mut().for_each(|z| *z *= factor));
        }
    }

    // World frame.
    let (world_T_cam, world_source) = match (manifest.world_t_cam, plane) {
        (Some(rows), _) => (pose_from_rows(&rows), "manifest world_T_cam".to_string()),
        (None, plane) if !options.gravity_align => {
            let anchor = frames::back_project(&k, k.cx, k.cy, object_depth / depth_scale_correction);
            let foot = plane.map_or(anchor, |p| anchor - p.normal * p.distance(anchor));
            (plane::level_camera_frame(foot), "the camera's own frame, levelled (gravity alignment off)".to_string())
        }
        (None, Some(p)) => {
            let p = plane::Plane { offset: p.offset / depth_scale_correction, ..p };
            let anchor = frames::back_project(&k, k.cx, k.cy, object_depth / depth_scale_correction);
            let source = if known_up.is_some() {
                "support plane with the manifest's gravity"
            } else {
                "support plane (RANSAC on depth)"
            };
            (plane::gravity_frame(&p, anchor), source.to_string())
        }
        (None, None) => {
            return Err(Error::InvalidValue {
                what: format!("capture {}", dir.display()),
                problem: "no world_T_cam and no support plane found in the depth: cannot align gravity".into(),
            });
        }
    };
    let gravity_cam = world_T_cam.inverse().transform_vector3(DVec3::NEG_Z);

    // Hand.
    let estimates: Vec<Option<hand::HandEstimate>> =
        frames.par_iter().map(|f| hand::estimate(f, &k, manifest.width, manifest.height)).collect();
    let lambdas: Vec<f64> = estimates.iter().map(|e| e.as_ref().map_or(f64::NAN, |e| e.lambda)).collect();
    let lambda_smooth = hand::smooth_series(&lambdas, 5);
    let mut hand_cam: Vec<Option<[DVec3; 21]>> = estimates
        .iter()
        .zip(&lambda_smooth)
        .map(|(e, l)| e.as_ref().filter(|_| l.is_finite()).map(|e| e.joints_raw.map(|p| p * *l)))
        .collect();
    // Zero-phase smoothing of each joint coordinate.
    for j in 0..21 {
        for axis in 0..3 {
            let series: Vec<f64> = hand_cam.iter().map(|h| h.map_or(f64::NAN, |h| h[j][axis])).collect();
            let smooth = hand::smooth_series(&series, 0);
            for (hand, v) in hand_cam.iter_mut().zip(smooth) {
                if let Some(hand) = hand {
                    hand[j][axis] = v;
                }
            }
        }
    }

    // Object scale and pose.
    let hint = manifest.object.size_hint.unwrap_or_else(|| object::typical_size(manifest.object.category.as_deref()));
    let coarse = hint / model.extent;
    let steps = if manifest.object.size_hint.is_some() { options.hinted_scale_steps.clamp(1, 6) } else { 6 };
    let key_refs: Vec<&Frame> = keyframes.iter().map(|&f| &frames[f]).collect();
    let scale_fit =
        object::fit_scale(backend, &camera, &k, &model, &key_refs, coarse, steps, options.support(&world_T_cam))?
            .ok_or_else(|| Error::InvalidValue {
                what: format!("capture {}", dir.display()),
                problem: "too few object points in the key frames to fit the mesh".into(),
            })?;
    let scale = scale_fit.scale;
    let target = match &manifest.target {
        Some(spec) => Some(fit_target(backend, dir, spec, &frames, &camera, &k, &world_T_cam, options)?),
        None => None,
    };

    // Tracking, forwards and backwards from the first key frame.
    let n = manifest.frames;
    let mut poses = vec![scale_fit.cam_T_mesh; n];
    let mut sources = vec!["icp"; n];
    let mut confidence = vec![0.0; n];
    let start = keyframes[0];
    let order: Vec<(usize, usize)> =
        (start + 1..n).map(|f| (f - 1, f)).chain((0..start).rev().map(|f| (f + 1, f))).collect();
    {
        let points = object::observed_points(&frames[start], &k, w, h, options.icp_points);
        let fit =
            object::icp(&model, scale, &points, scale_fit.cam_T_mesh, options.icp_iterations_first, options.icp_trim);
        poses[start] = fit.cam_T_mesh;
        confidence[start] = fit.inliers * (points.len() as f64 / options.confident_points as f64).min(1.0);
    }
    for (previous, frame) in order {
        let prior = poses[previous];
        // Where the hand's rigid motion takes the object when the hand is at it.
        let carried = hand_cam[frame]
            .zip(hand_cam[previous])
            .filter(|(a, _)| {
                a.iter().any(|p| {
                    object::placed_distance(&model, scale, &prior, *p).is_some_and(|d| d < options.hand_carry_distance)
                })
            })
            .map(|(now, before)| crate::geom::rigid_fit(&PALM.map(|j| before[j]), &PALM.map(|j| now[j])) * prior);
        let start = match carried {
            Some(pose) if options.track_with_hand => pose,
            _ => prior,
        };
        let points = object::observed_points(&frames[frame], &k, w, h, options.icp_points);
        let fit = (points.len() >= options.min_fit_points)
            .then(|| object::icp(&model, scale, &points, start, options.icp_iterations, options.icp_trim));
        let plausible = fit.is_some_and(|f| {
            let moved = (f.cam_T_mesh.translation - start.translation).length();
            let turned =
                crate::geom::rotation_angle_between(DQuat::from_affine3(&f.cam_T_mesh), DQuat::from_affine3(&start));
            f.inliers > options.track_min_inliers
                && moved < options.track_max_step
                && turned < options.track_max_turn_deg.to_radians()
        });
        if let (true, Some(fit)) = (plausible, fit) {
            poses[frame] = fit.cam_T_mesh;
            confidence[frame] = fit.inliers * (points.len() as f64 / options.confident_points as f64).min(1.0);
            continue;
        }
        // Follow the hand's rigid motion when it is at the object, else keep the pose.
        match carried {
            Some(pose) => {
                poses[frame] = pose;
                sources[frame] = "hand";
            }
            None => {
                poses[frame] = prior;
                sources[frame] = "held";
            }
        }
        frames[frame].flags.push("object pose not fitted (too few or inconsistent object points)".into());
    }

    // Diagnostics: every frame rendered at its pose.
    let all: Vec<&Frame> = frames.iter().collect();
    let views: Vec<(f64, DAffine3, usize)> = (0..n).map(|f| (scale, poses[f], f)).collect();
    let agreement: Vec<Agreement> = object::agreements(backend, &camera, &model, &all, &views)?;

    // Segments.
    let distance: Vec<Option<f64>> = (0..n)
        .map(|f| {
            hand_cam[f].and_then(|joints| {
                joints
                    .iter()
                    .zip(hand::SKIN)
                    .filter_map(|(p, skin)| object::placed_distance(&model, scale, &poses[f], *p).map(|d| d - skin))
                    .reduce(f64::min)
            })
        })
        .collect();
    let Some(t1) = distance.iter().position(|d| d.is_some_and(|d| d <= options.t1_distance)) else {
        let closest =
            distance.iter().enumerate().filter_map(|(f, d)| d.map(|d| (d, f))).min_by(|a, b| a.0.total_cmp(&b.0));
        return Err(Error::InvalidValue {
            what: format!("capture {}", dir.display()),
            problem: match closest {
                Some((d, f)) => format!(
                    "the hand never comes within {:.0} mm of the object (closest {:.0} mm at frame {f}): no grasp to reconstruct",
                    1e3 * options.t1_distance,
                    1e3 * d
                ),
                None => "no frame has both a hand and an object pose: no grasp to reconstruct".into(),
            },
        });
    };
    let t2 = grasp_end(&model, scale, &poses, &hand_cam, t1, options);
    tracing::debug!(t1, t2, scale, candidates = ?scale_fit.candidates, "segments and scale");

    // The human hand model fitted to the joints in the world frame: surface and joint values.
    let bone_sum = |j: &[DVec3; 21]| -> f64 {
        (0..5)
            .map(|finger| {
                (0..4)
                    .map(|b| {
                        let a = if b == 0 { 0 } else { 1 + 4 * finger + b - 1 };
                        (j[1 + 4 * finger + b] - j[a]).length()
                    })
                    .sum::<f64>()
            })
            .sum()
    };
    let default_shape = crate::human::HandShape::default();
    let default_hand = crate::human::HumanHand::new(&default_shape, manifest.hand.side)?;
    let default_sum = bone_sum(&default_hand.keypoints(&default_hand.model.configuration(&Default::default())?));
    let mut ratios: Vec<f64> = hand_cam.iter().flatten().map(|j| bone_sum(j) / default_sum).collect();
    ratios.sort_by(f64::total_cmp);
    let hand_scale = ratios
        .get(ratios.len() / 2)
        .copied()
        .unwrap_or(1.0)
        .clamp(options.hand_scale_range.0, options.hand_scale_range.1);
    let human = crate::human::HumanHand::new(&default_shape.scaled(hand_scale), manifest.hand.side)?;
    let fitter = crate::robot::ik::Retargeter::for_human(&human, Default::default())?;
    let world_targets: Vec<Option<[DVec3; 21]>> =
        hand_cam.iter().map(|h| h.map(|j| j.map(|p| world_T_cam.transform_point3(p)))).collect();
    let rest = human.model.configuration(&Default::default())?;
    let fits = fitter.solve_sequence(&world_targets, &rest)?;

    let per_frame: Vec<FrameResult> = (0..n)
        .map(|f| FrameResult {
            hand_cam: hand_cam[f],
            hand_raw_cam: estimates[f].as_ref().map(|e| e.joints_raw),
            hand_lambda: lambda_smooth[f].is_finite().then_some(lambda_smooth[f]),
            cam_T_mesh: poses[f],
            object_source: sources[f].to_string(),
            object_confidence: confidence[f],
            iou: agreement[f].iou,
            depth_residual: agreement[f].depth_residual,
            hand_object_distance: distance[f],
            hand_fit_error: fits[f].as_ref().map(|s| s.errors.iter().sum::<f64>() / s.errors.len() as f64),
            flags: std::mem::take(&mut frames[f].flags),
        })
        .collect();
    let hand_world = Trajectory::hand_world_from_cam(&world_T_cam, &per_frame);
    let world_T_object = per_frame.iter().map(|r| world_T_cam * r.cam_T_mesh).collect();
    Ok(Trajectory {
        frames: n,
        fps: manifest.fps,
        scale,
        scale_candidates: scale_fit.candidates,
        world_T_cam,
        world_source,
        gravity_cam: gravity_cam.to_array(),
        depth_scale_correction,
        t1,
        t2,
        object_mass: manifest.object.mass,
        per_frame,
        options: options.clone(),
        object_mesh: mesh.transformed(Vec3::splat(scale as f32), &DAffine3::IDENTITY),
        hand_scale,
        hand_side: manifest.hand.side,
        hand_joint_names: human.model.actuated_names().iter().map(|s| s.to_string()).collect(),
        hand_q: fits.into_iter().map(|s| s.map(|s| s.q)).collect(),
        hand_world,
        world_T_object,
        target,
    })
}

/// The static target object of `spec`: scale and pose fitted as the object's are (render and
/// compare over candidate scales, ICP), over the frames where most of it is seen (anywhere in
/// the video: it does not move), with the hand and the grasped object as occluders.
#[allow(clippy::too_many_arguments)]
fn fit_target(
    backend: &Backend,
    dir: &Path,
    spec: &crate::capture::ObjectSpec,
    frames: &[Frame],
    camera: &crate::kernels::raster::Camera,
    k: &Intrinsics,
    world_T_cam: &DAffine3,
    options: &ReconOptions,
) -> Result<trajectory::TargetFit> {
    let mesh = TriMesh::load(&dir.join(&spec.mesh))?;
    let model = options.prepare(ObjectModel::new(mesh.clone())?);
    // Ranked on the frames as read: only the key frames are copied for the fit.
    let mut ranked: Vec<(usize, usize)> = frames.iter().enumerate().map(|(i, frame)| (frame.seen(true), i)).collect();
    ranked.sort_by(|a, b| b.cmp(a));
    let seen: Vec<Frame> = ranked
        .iter()
        .take(options.key_frames.max(1))
        .filter(|r| r.0 >= options.min_object_pixels)
        .filter_map(|r| frames[r.1].for_other())
        .collect();
    let keyframes: Vec<&Frame> = seen.iter().collect();
    let not_seen = || Error::InvalidValue {
        what: format!("capture {}: target {}", dir.display(), spec.mesh),
        problem: "too few target pixels with depth in any frame to fit its mesh".into(),
    };
    if keyframes.is_empty() {
        return Err(not_seen());
    }
    let hint = spec.size_hint.unwrap_or_else(|| object::typical_size(spec.category.as_deref()));
    let steps = if spec.size_hint.is_some() { options.hinted_scale_steps.clamp(1, 6) } else { 6 };
    let fit = object::fit_scale(
        backend,
        camera,
        k,
        &model,
        &keyframes,
        hint / model.extent,
        steps,
        options.support(world_T_cam),
    )?
    .ok_or_else(not_seen)?;
    let points = object::observed_points(keyframes[0], k, camera.width as usize, camera.height as usize, 2000);
    let refined =
        object::icp(&model, fit.scale, &points, fit.cam_T_mesh, options.icp_iterations_first, options.icp_trim);
    tracing::debug!(scale = fit.scale, iou = fit.agreement.iou, inliers = refined.inliers, "target fitted");
    Ok(trajectory::TargetFit {
        mesh_file: spec.mesh.clone(),
        scale: fit.scale,
        iou: fit.agreement.iou,
        depth_residual: fit.agreement.depth_residual,
        world_t_target: crate::geom::pose_rows(&(*world_T_cam * refined.cam_T_mesh)),
        mesh: mesh.transformed(Vec3::splat(fit.scale as f32), &DAffine3::IDENTITY),
    })
}

/// Least-squares line through `(x, y)` points: `(slope, intercept)`.
fn line_fit(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let (mx, my) = (points.iter().map(|p| p.0).sum::<f64>() / n, points.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| (sxy / sxx, my - sxy / sxx * mx))
}

/// t2: the last frame of the stable grasp before the object moves.
///
/// If the object moves (displaced by more than `onset_displacement` from where it rested at t1),
/// motion onsets are smooth (people accelerate gently), so the cube root of the displacement
/// grows about linearly from the onset: a line through it over the first 2–30 mm, extrapolated
/// to zero, gives the onset without the lag a threshold would have. Otherwise (a grasp-only
/// video) t2 is where the fingers stop closing: the end of a min-jerk ramp (human reach and grasp
/// movements are close to minimum-jerk) fitted to the fingertips' mean distance from the object.
fn grasp_end(
    model: &ObjectModel,
    scale: f64,
    poses: &[DAffine3],
    hand_cam: &[Option<[DVec3; 21]>],
    t1: usize,
    options: &ReconOptions,
) -> usize {
    let n = poses.len();
    let rest = poses[t1].translation;
    let displacement: Vec<f64> =
        hand::smooth_series(&poses.iter().map(|p| (p.translation - rest).length()).collect::<Vec<_>>(), 0);
    tracing::debug!(?displacement, "object displacement from its pose at t1, metres");
    if let Some(onset) = (t1 + 1..n).find(|&f| displacement[f] > options.onset_displacement) {
        // d(f) ≈ floor + a · max(0, f − t0)³ up to the onset: the noise floor and a gentle start,
        // fitted by least squares over t0 in quarter frames (floor and a are linear).
        let window: Vec<(f64, f64)> = (t1..=onset).map(|f| (f as f64, displacement[f])).collect();
        let mut best = (f64::INFINITY, onset as f64 - 1.0);
        let mut t0 = t1 as f64;
        while t0 < onset as f64 {
            let basis: Vec<(f64, f64)> = window.iter().map(|(f, d)| ((f - t0).max(0.0).powi(3), *d)).collect();
            if let Some((a, floor)) = line_fit(&basis).filter(|(a, _)| *a > 0.0) {
                let sse: f64 = basis.iter().map(|(x, d)| (d - floor - a * x).powi(2)).sum();
                if sse < best.0 {
                    best = (sse, t0);
                }
            }
            t0 += 0.25;
        }
        // An onset right after t1 leaves no frame between them: t2 is the onset itself.
        return (best.1.round() as usize).clamp(t1 + 1, (onset - 1).max(t1 + 1));
    }
    let tips = [4usize, 8, 12, 16, 20];
    let closure: Vec<f64> = (0..n)
        .map(|f| {
            hand_cam[f].map_or(f64::NAN, |joints| {
                let d: Vec<f64> =
                    tips.iter().filter_map(|&j| object::placed_distance(model, scale, &poses[f], joints[j])).collect();
                if d.is_empty() { f64::NAN } else { d.iter().map(|v| v.max(0.0)).sum::<f64>() / d.len() as f64 }
            })
        })
        .collect();
    // Closing follows a smooth (min-jerk) profile from a to b, then the fingers rest: fit
    // c0 + (c1 − c0) · minjerk((f − a) / (b − a)) over half-frame grids of a and b.
    let first = t1.saturating_sub(3);
    let valid: Vec<(f64, f64)> =
        (first..n).filter(|&f| closure[f].is_finite()).map(|f| (f as f64, closure[f])).collect();
    let mut best = (f64::INFINITY, (n - 1) as f64);
    let mut a = first as f64;
    while a < (n - 2) as f64 {
        let mut b = a + 2.0;
        while b <= (n - 1) as f64 {
            let basis: Vec<(f64, f64)> =
                valid.iter().map(|(f, y)| (crate::geom::min_jerk((f - a) / (b - a)), *y)).collect();
            if let Some((slope, intercept)) = line_fit(&basis) {
                let sse: f64 = basis.iter().map(|(x, y)| (y - intercept - slope * x).powi(2)).sum();
                if sse < best.0 {
                    best = (sse, b);
                }
            }
            b += 0.5;
        }
        a += 0.5;
    }
    (best.1.round() as usize).clamp(t1, n - 1)
}

#[cfg(test)]
mod tests;
