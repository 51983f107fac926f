//! Object scale and 6-D pose: point-to-plane ICP of the mesh to the masked, back-projected depth,
//! a render-and-compare search over candidate scales, and tracking over the video.
//!
//! The mesh arrives at an unknown scale in its own frame. For each candidate scale (0.5×–2× of a
//! coarse guess from the size hint or the category), ICP from 72 initial rotations fits the pose to
//! the observed points of a key frame; the best fits of every candidate are rendered with the
//! rasterizer in one batch (candidates × key frames) and scored by silhouette IoU with the object
//! mask (ignoring pixels the hand covers) less the depth residual; a finer search around the best
//! follows. ICP's residual alone cannot tell scale well from partial views; silhouettes can, once
//! depth has fixed the distance.

use glam::{DAffine3, DMat3, DQuat, DVec3};

use super::frames::{Frame, back_project, dilate, erode};
use crate::capture::Intrinsics;
use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::geom::grid::SurfaceIndex;
use crate::geom::sampling::sample_surface;
use crate::gpu::Backend;
use crate::kernels::raster::{self, Camera, Instance, MeshSet};
use crate::linalg::solve_spd;
use crate::rng::Rng;

/// The object's mesh prepared for fitting, at unit (file) scale.
#[derive(Clone, Debug)]
pub struct ObjectModel {
    /// The mesh as loaded.
    pub mesh: TriMesh,
    /// Surface samples with normals, indexed.
    pub index: SurfaceIndex,
    /// Largest extent along the principal axes, mesh units.
    pub extent: f64,
    /// Centroid of the surface samples, mesh units.
    pub centroid: DVec3,
    /// Principal axes of the surface (unit, mesh frame; exact, from the triangles).
    pub principal_axes: [DVec3; 3],
    /// The axis of a body of revolution (unit, mesh frame, through the surface's centre), if
    /// the mesh is one: depth cannot see it turn about that axis, so ICP leaves that turn to its start pose
    /// (the previous frame's, or where the hand carried it).
    pub revolution_axis: Option<DVec3>,
    /// Match observed points only to surface facing the camera (default true).
    pub front_faces_only: bool,
}

impl ObjectModel {
    /// Samples and indexes `mesh` (errors: no area).
    pub fn new(mesh: TriMesh) -> Result<ObjectModel> {
        let samples = sample_surface(&mesh, 6000, &mut Rng::new(17));
        let positions: Vec<DVec3> = samples.iter().map(|s| s.position.as_dvec3()).collect();
        // Principal axes of the samples; extent along each.
        let (centroid, axes) = crate::geom::principal_axes(&positions)
            .ok_or_else(|| Error::Empty { what: "object mesh surface (no area to sample)".into() })?;
        let extent = axes
            .iter()
            .map(|a| {
                let (lo, hi) = positions.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                    let x = a.dot(*p);
                    (lo.min(x), hi.max(x))
                });
                hi - lo
            })
            .fold(0.0, f64::max);
        let area = mesh.total_area();
        let index = SurfaceIndex::new(samples, area)?;
        // The axis test needs exact axes: those of 6000 random samples are off by about half a
        // degree, which turns a bottle's top a millimetre off itself.
        let (centre, principal_axes) = crate::geom::surface_axes(&mesh).unwrap_or((centroid, axes));
        let revolution_axis = principal_axes.into_iter().find(|axis| is_revolution_axis(&index, centre, *axis, extent));
        Ok(ObjectModel { index, mesh, extent, centroid, principal_axes, revolution_axis, front_faces_only: true })
    }
}

/// Whether a tenth or more of the object mask's boundary in `frame` lies along (within 3
/// pixels of) the other object's mask: the object may stand partly behind it.
fn runs_along_other(frame: &Frame, width: usize, height: usize) -> bool {
    let Some(other) = &frame.other_mask else { return false };
    let near_other = dilate(other, width, height, 3);
    let inner = erode(&frame.object_mask, width, height, 1);
    let boundary: Vec<usize> = (0..width * height).filter(|&at| frame.object_mask[at] && !inner[at]).collect();
    let along = boundary.iter().filter(|&&at| near_other[at]).count();
    !boundary.is_empty() && along * 10 >= boundary.len()
}

/// Whether the surface of `index` maps onto itself turned about `axis` through `centroid`:
/// samples turned by 40°, 100° and 160° (no multiple of a square's or a hexagon's symmetry)
/// lie on the surface, 95 % of them within 0.5 % of the `extent` (the facets of a tessellated
/// revolve are far closer; a turned box's faces are centimetres off, a mug's handle as much).
fn is_revolution_axis(index: &SurfaceIndex, centroid: DVec3, axis: DVec3, extent: f64) -> bool {
    let tolerance = 0.005 * extent;
    let stride = (index.points.len() / 400).max(1);
    [40f64, 100.0, 160.0].iter().all(|degrees| {
        let turn = DQuat::from_axis_angle(axis, degrees.to_radians());
        let mut distances: Vec<f64> = index
            .points
            .iter()
            .step_by(stride)
            .map(|s| {
                let p = centroid + turn * (s.position.as_dvec3() - centroid);
                index.signed_distance(p.as_vec3(), (0.2 * extent) as f32).map_or(f64::INFINITY, |d| f64::from(d).abs())
            })
            .collect();
        distances.sort_by(f64::total_cmp);
        distances[distances.len() * 19 / 20] < tolerance
    })
}

/// Camera-frame points of the object in `frame`: object-mask pixels eroded by 2 (boundary noise,
/// flying pixels), away from the hand mask grown by 3, with valid depth within 30 cm of the
/// median; every `stride`-th kept so that at most `max_points` remain.
pub fn observed_points(frame: &Frame, k: &Intrinsics, width: usize, height: usize, max_points: usize) -> Vec<DVec3> {
    let core = erode(&frame.object_mask, width, height, 2);
    let hand = frame.occluders().map(|m| dilate(&m, width, height, 3));
    let mut points: Vec<DVec3> = (0..width * height)
        .filter(|&at| core[at] && hand.as_ref().is_none_or(|h| !h[at]) && frame.depth[at].is_finite())
        .map(|at| back_project(k, (at % width) as f64 + 0.5, (at / width) as f64 + 0.5, f64::from(frame.depth[at])))
        .collect();
    if points.is_empty() {
        return points;
    }
    let mut depths: Vec<f64> = points.iter().map(|p| p.z).collect();
    depths.sort_by(f64::total_cmp);
    let median = depths[depths.len() / 2];
    points.retain(|p| (p.z - median).abs() < 0.3);
    let stride = points.len().div_ceil(max_points).max(1);
    points.into_iter().step_by(stride).collect()
}

/// An ICP fit: `cam_T_mesh` (rigid; the mesh is scaled first), trimmed point-to-plane RMS
/// (metres) and the fraction of points matched.
#[derive(Clone, Copy, Debug)]
pub struct Fit {
    /// Pose of the scaled mesh in the camera frame.
    pub cam_T_mesh: DAffine3,
    /// RMS point-to-plane residual of the matched points, metres.
    pub rms: f64,
    /// Fraction of observed points matched within the gate.
    pub inliers: f64,
}

/// Point-to-plane ICP of the mesh at `scale` to `points` from `init`, `iterations` Gauss–Newton
/// steps with Huber weights (δ = 3 mm) and a distance gate that tightens from `gate` metres.
pub fn icp(model: &ObjectModel, scale: f64, points: &[DVec3], init: DAffine3, iterations: usize, gate: f64) -> Fit {
    let mut pose = init;
    let mut fit = Fit { cam_T_mesh: pose, rms: f64::INFINITY, inliers: 0.0 };
    if points.is_empty() {
        return fit;
    }
    let mut gate = gate;
    for iteration in 0..=iterations {
        let mesh_T_cam = pose.inverse();
        let centre = pose.transform_point3(model.centroid * scale);
        let mut matches = Vec::with_capacity(points.len());
        for &o in points {
            let p_unit = mesh_T_cam.transform_point3(o) / scale;
            if let Some((i, _)) = model.index.nearest(p_unit.as_vec3(), (gate / scale) as f32) {
                let sample = &model.index.points[i];
                let x = pose.transform_point3(sample.position.as_dvec3() * scale);
                let n = pose.transform_vector3(sample.normal.as_dvec3());
                // What the camera sees faces it: a point matched to a face turned away (the
                // inside of a thin wall, a centimetre behind the outside it was seen on) would
                // pull the fit through the wall.
                if model.front_faces_only && n.dot(x.normalize_or_zero()) > 0.2 {
                    continue;
                }
                matches.push((o, x, n, (o - x).dot(n)));
            }
        }
        let inliers = matches.len() as f64 / points.len() as f64;
        let rms = if matches.is_empty() {
            f64::INFINITY
        } else {
            (matches.iter().map(|m| m.3 * m.3).sum::<f64>() / matches.len() as f64).sqrt()
        };
        fit = Fit { cam_T_mesh: pose, rms, inliers };
        if iteration == iterations || matches.len() < 6 {
            break;
        }
        let mut a = [0.0; 36];
        let mut b = [0.0; 6];
        for &(_, x, n, r) in &matches {
            let w = if r.abs() < 0.003 { 1.0 } else { 0.003 / r.abs() };
            let row = {
                let c = (x - centre).cross(n);
                [c.x, c.y, c.z, n.x, n.y, n.z]
            };
            for i in 0..6 {
                b[i] += w * row[i] * r;
                for j in 0..6 {
                    a[i * 6 + j] += w * row[i] * row[j];
                }
            }
        }
        let Some(step) = solve_spd(&a, &b, 1e-6) else { break };
        let mut omega = DVec3::new(step[0], step[1], step[2]);
        if let Some(axis) = model.revolution_axis {
            // The data say nothing about a turn about the axis: whatever the solve puts there
            // is noise (a random walk over frames), so the start pose's turn is kept.
            let axis_cam = pose.transform_vector3(axis).normalize();
            omega -= omega.dot(axis_cam) * axis_cam;
        }
        let rotation = if omega.length() > 1e-12 {
            DQuat::from_axis_angle(omega.normalize(), omega.length())
        } else {
            DQuat::IDENTITY
        };
        // Rotate about the model's centre, then translate.
        let about =
            DAffine3::from_translation(centre) * DAffine3::from_quat(rotation) * DAffine3::from_translation(-centre);
        pose = DAffine3::from_translation(DVec3::new(step[3], step[4], step[5])) * about * pose;
        gate = (gate * 0.8).max(0.01);
    }
    fit
}

/// Starting orientations for the global search: the 24 rotations of the cube, each also turned
/// by 45° about the model's x and about its z (72 in all: every rotation is within about 35° of
/// one, inside ICP's basin for most shapes).
pub fn start_rotations() -> Vec<DQuat> {
    let turns = [
        DQuat::IDENTITY,
        DQuat::from_rotation_x(std::f64::consts::FRAC_PI_4),
        DQuat::from_rotation_z(std::f64::consts::FRAC_PI_4),
    ];
    cube_rotations().into_iter().flat_map(|r| turns.map(|t| r * t)).collect()
}

/// The 24 rotations of the cube.
pub fn cube_rotations() -> Vec<DQuat> {
    let axes = [DVec3::X, DVec3::NEG_X, DVec3::Y, DVec3::NEG_Y, DVec3::Z, DVec3::NEG_Z];
    let mut out = Vec::new();
    for &x in &axes {
        for &y in &axes {
            if x.dot(y).abs() < 0.5 {
                out.push(DQuat::from_mat3(&DMat3::from_cols(x, y, x.cross(y))));
            }
        }
    }
    out
}

/// Fits of the mesh at `scale` to `points` from every start rotation (coarse), the best `keep`
/// refined. `partly_hidden`: the object stands partly behind something known (its mask runs
/// along another object's), so what is seen may be one end of it: each rotation is also tried
/// with the model shifted a quarter of its extent either way along each of its principal axes.
pub fn global_fits(model: &ObjectModel, scale: f64, points: &[DVec3], keep: usize, partly_hidden: bool) -> Vec<Fit> {
    let centroid = points.iter().copied().sum::<DVec3>() / points.len().max(1) as f64;
    // The visible surface is the near side: the centre lies about a third of the size behind it.
    let centre = centroid + centroid.normalize_or_zero() * (0.3 * scale * model.extent);
    let coarse_points: Vec<DVec3> = points.iter().copied().step_by(points.len().div_ceil(250).max(1)).collect();
    let mut shifts = vec![DVec3::ZERO];
    if partly_hidden {
        for axis in model.principal_axes {
            shifts.extend([1.0, -1.0].map(|sign| sign * 0.25 * model.extent * axis));
        }
    }
    let starts: Vec<(DQuat, DVec3)> =
        start_rotations().into_iter().flat_map(|r| shifts.iter().map(move |s| (r, *s))).collect();
    let mut coarse: Vec<Fit> = starts
        .into_iter()
        .map(|(r, shift)| {
            let init = DAffine3::from_rotation_translation(r, centre - r * ((model.centroid + shift) * scale));
            icp(model, scale, &coarse_points, init, 12, 0.05)
        })
        .collect();
    let cost = |f: &Fit| f.rms / f.inliers.max(1e-3).powi(2);
    coarse.sort_by(|a, b| cost(a).total_cmp(&cost(b)));
    let mut refined: Vec<Fit> =
        coarse.iter().take(keep).map(|f| icp(model, scale, points, f.cam_T_mesh, 25, 0.02)).collect();
    refined.sort_by(|a, b| cost(a).total_cmp(&cost(b)));
    refined
}

/// Silhouette IoU with the mask and median depth residual of renders of the mesh.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Agreement {
    /// IoU of rendered and observed object pixels, over pixels the hand does not cover.
    pub iou: f64,
    /// Median |rendered − observed| depth where both see the object, metres (∞ if nowhere).
    pub depth_residual: f64,
}

impl Agreement {
    /// One number to rank candidates: IoU less the residual in units of 2 cm.
    pub fn score(&self) -> f64 {
        self.iou - (self.depth_residual / 0.02).min(1.0)
    }
}

/// Renders the mesh at each `(scale, cam_T_mesh, frame index)` and compares with `frames`, in
/// batches of 16 views on `backend`.
pub fn agreements(
    backend: &Backend,
    camera: &Camera,
    model: &ObjectModel,
    frames: &[&Frame],
    views: &[(f64, DAffine3, usize)],
) -> Result<Vec<Agreement>> {
    let mut meshes = MeshSet::new();
    let mesh = meshes.add(&model.mesh)?;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let ignored: Vec<Option<Vec<bool>>> = frames.iter().map(|f| f.occluders().map(|m| dilate(&m, w, h, 2))).collect();
    let mut out = Vec::with_capacity(views.len());
    for batch in views.chunks(16) {
        let instances: Vec<Instance> = batch
            .iter()
            .enumerate()
            .map(|(v, (scale, pose, _))| Instance {
                view: v as u32,
                mesh,
                id: 1,
                cam_T_mesh: glam::Affine3A::from_mat4(
                    glam::DMat4::from(*pose * DAffine3::from_scale(DVec3::splat(*scale))).as_mat4(),
                ),
            })
            .collect();
        let renders = raster::rasterize(backend, camera, batch.len() as u32, &meshes, &instances)?;
        for (v, (_, _, f)) in batch.iter().enumerate() {
            let frame = frames[*f];
            let (mut both, mut either) = (0usize, 0usize);
            let mut residuals = Vec::new();
            for at in 0..w * h {
                if ignored[*f].as_ref().is_some_and(|m| m[at]) {
                    continue;
                }
                let rendered = renders.ids[v * w * h + at] == 1;
                let observed = frame.object_mask[at];
                if rendered || observed {
                    either += 1;
                }
                if rendered && observed {
                    both += 1;
                    let z = frame.depth[at];
                    if z.is_finite() {
                        residuals.push((f64::from(renders.depth[v * w * h + at]) - f64::from(z)).abs());
                    }
                }
            }
            residuals.sort_by(f64::total_cmp);
            out.push(Agreement {
                iou: if either == 0 { 0.0 } else { both as f64 / either as f64 },
                depth_residual: residuals.get(residuals.len() / 2).copied().unwrap_or(f64::INFINITY),
            });
        }
    }
    Ok(out)
}

/// The result of the scale search.
#[derive(Clone, Debug)]
pub struct ScaleFit {
    /// Metres per mesh unit.
    pub scale: f64,
    /// Pose in the first key frame.
    pub cam_T_mesh: DAffine3,
    /// Its agreement with the key frames (mean).
    pub agreement: Agreement,
    /// Every candidate tried: (scale, score).
    pub candidates: Vec<(f64, f64)>,
}

/// Searches scale over `coarse` · 2^(k/6) for k in −`steps`..=`steps` (6: 0.5–2×, 13 steps),
/// then ±3 steps of 2^(1/24) around the best, fitting the pose in `keyframes[0]` and scoring
/// renders against all key frames. With `support` (`world_T_cam` of a world whose z = 0 is the
/// table the object stands on in the key frames), fits that sink more than 1 cm into the table
/// are not candidates (unless every fit does): a shell seen from one side fits upside down,
/// half under the table, nearly as well as upright.
#[allow(clippy::too_many_arguments)]
pub fn fit_scale(
    backend: &Backend,
    camera: &Camera,
    k: &Intrinsics,
    model: &ObjectModel,
    keyframes: &[&Frame],
    coarse: f64,
    steps: i32,
    support: Option<&DAffine3>,
) -> Result<Option<ScaleFit>> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let points = observed_points(keyframes[0], k, w, h, 1000);
    if points.len() < 30 {
        return Ok(None);
    }
    let partly_hidden = runs_along_other(keyframes[0], w, h);
    // A partly hidden object has more poses that fit what is seen: more of them are rendered.
    let per_scale = if partly_hidden { 4 } else { 2 };
    let stands = |scale: f64, fit: &Fit| {
        support.is_none_or(|world_T_cam| {
            let world_T_mesh = *world_T_cam * fit.cam_T_mesh;
            model.mesh.vertices.iter().all(|v| world_T_mesh.transform_point3(v.as_dvec3() * scale).z > -0.01)
        })
    };
    let mut all: Vec<(f64, Fit)> = Vec::new();
    let mut candidates: Vec<(f64, Fit)> = Vec::new();
    for step in -steps..=steps {
        let scale = coarse * 2f64.powf(f64::from(step) / 6.0);
        let fits = global_fits(model, scale, &points, 3 * per_scale, partly_hidden);
        candidates.extend(fits.iter().filter(|f| stands(scale, f)).take(per_scale).map(|f| (scale, *f)));
        all.extend(fits.into_iter().take(per_scale).map(|f| (scale, f)));
    }
    if candidates.is_empty() {
        candidates = all;
    }
    let score_all = |candidates: &[(f64, Fit)]| -> Result<Vec<Agreement>> {
        let views: Vec<(f64, DAffine3, usize)> =
            candidates.iter().flat_map(|(s, f)| (0..keyframes.len()).map(move |kf| (*s, f.cam_T_mesh, kf))).collect();
        let per_view = agreements(backend, camera, model, keyframes, &views)?;
        Ok(per_view
            .chunks(keyframes.len())
            .map(|c| Agreement {
                iou: c.iter().map(|a| a.iou).sum::<f64>() / c.len() as f64,
                depth_residual: c.iter().map(|a| a.depth_residual).sum::<f64>() / c.len() as f64,
            })
            .collect())
    };
    let scores = score_all(&candidates)?;
    let best = (0..candidates.len()).max_by(|&a, &b| scores[a].score().total_cmp(&scores[b].score())).unwrap_or(0);
    let mut tried: Vec<(f64, f64)> = candidates.iter().zip(&scores).map(|((s, _), a)| (*s, a.score())).collect();
    let (best_scale, best_fit) = candidates[best];
    // Finer steps around the best, warm-started from its pose.
    let fine: Vec<(f64, Fit)> = (-3..=3)
        .map(|step| {
            let scale = best_scale * 2f64.powf(f64::from(step) / 24.0);
            (scale, icp(model, scale, &points, best_fit.cam_T_mesh, 20, 0.02))
        })
        .collect();
    let fine_scores = score_all(&fine)?;
    tried.extend(fine.iter().zip(&fine_scores).map(|((s, _), a)| (*s, a.score())));
    let best = (0..fine.len()).max_by(|&a, &b| fine_scores[a].score().total_cmp(&fine_scores[b].score())).unwrap_or(3);
    // Parabolic refinement of the score over log-scale steps.
    let mut scale = fine[best].0;
    if best > 0 && best + 1 < fine.len() {
        let (a, b, c) = (fine_scores[best - 1].score(), fine_scores[best].score(), fine_scores[best + 1].score());
        let denominator = a - 2.0 * b + c;
        if denominator < 0.0 {
            let offset = (0.5 * (a - c) / denominator).clamp(-0.5, 0.5);
            scale *= 2f64.powf(offset / 24.0);
        }
    }
    let fit = icp(model, scale, &points, fine[best].1.cam_T_mesh, 20, 0.02);
    let agreement = score_all(&[(scale, fit)])?[0];
    Ok(Some(ScaleFit { scale, cam_T_mesh: fit.cam_T_mesh, agreement, candidates: tried }))
}

/// Typical largest extent of objects by category, metres: the coarse scale when there is no size
/// hint.
pub fn typical_size(category: Option<&str>) -> f64 {
    match category.unwrap_or("").to_ascii_lowercase().as_str() {
        "bottle" => 0.22,
        "spray bottle" => 0.24,
        "soap dispenser" => 0.19,
        "can" => 0.12,
        "bowl" => 0.16,
        "mug" => 0.12,
        "cup" => 0.10,
        "jar" => 0.11,
        "box" => 0.2,
        "apple" | "ball" => 0.075,
        "pan" => 0.4,
        "hat" => 0.32,
        "glasses case" => 0.16,
        "bag" => 0.35,
        "bulb" => 0.11,
        "drawer" => 0.32,
        "vase" => 0.22,
        "plate" => 0.24,
        "marker" => 0.13,
        _ => 0.15,
    }
}

/// Unit-scale samples of the mesh placed at `scale` and `cam_T_mesh` (for distances to the hand).
pub fn placed_distance(model: &ObjectModel, scale: f64, cam_T_mesh: &DAffine3, p_cam: DVec3) -> Option<f64> {
    let p_unit = cam_T_mesh.inverse().transform_point3(p_cam) / scale;
    model.index.signed_distance(p_unit.as_vec3(), (0.5 / scale) as f32).map(|d| f64::from(d) * scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icp_recovers_a_pose_of_a_partial_view_from_the_start_rotations() {
        let object = crate::geom::objects::bundled_object("mug").unwrap();
        let model = ObjectModel::new(object.mesh.clone()).unwrap();
        let truth = DAffine3::from_rotation_translation(
            DQuat::from_euler(glam::EulerRot::ZYX, 0.5, -0.3, 2.0),
            DVec3::new(0.05, -0.02, 0.6),
        );
        // The half of the surface facing the camera.
        let points: Vec<DVec3> = model
            .index
            .points
            .iter()
            .map(|s| (truth.transform_point3(s.position.as_dvec3()), truth.transform_vector3(s.normal.as_dvec3())))
            .filter(|(p, n)| n.dot(*p) < 0.0)
            .map(|(p, _)| p)
            .step_by(3)
            .collect();
        let at_truth = icp(&model, 1.0, &points, truth, 5, 0.02);
        assert!(at_truth.rms < 1e-4 && at_truth.inliers > 0.99, "{at_truth:?}");
        let fits = global_fits(&model, 1.0, &points, 3, false);
        let fit = &fits[0];
        assert!(fit.rms < 1e-3 && fit.inliers > 0.95, "{fit:?}");
        let error =
            crate::geom::rotation_angle_between(DQuat::from_affine3(&fit.cam_T_mesh), DQuat::from_affine3(&truth));
        assert!(error < 2f64.to_radians(), "rotation error {} deg", error.to_degrees());
        assert!((fit.cam_T_mesh.translation - truth.translation).length() < 2e-3);
        assert_eq!(cube_rotations().len(), 24);
        assert!((0.12..0.15).contains(&model.extent), "extent {}", model.extent);
    }
}
