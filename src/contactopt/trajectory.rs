//! ContactOpt over the grasp segment of a reconstructed trajectory, on the fitted human hand or
//! on a robot hand's retargeted joints, with built-in or user-given contact targets.

use std::path::{Path, PathBuf};

use glam::{DAffine3, Vec3};
use rayon::prelude::*;

use super::{ContactOptOptions, ContactProblem, HandGeometry, Measures, ObjectGeometry, estimate_targets, optimize};
use crate::Backend;
use crate::error::{Error, Result};
use crate::geom::grid::PointGrid;
use crate::robot::RobotModel;

/// Hand points ContactOpt places on the hand (human or robot).
pub const HAND_POINTS: usize = 800;
/// Object samples ContactOpt compares against (DeepContact's count).
pub const OBJECT_POINTS: usize = 2048;

/// Which hand a trajectory is refined on.
#[derive(Clone, Copy, Debug)]
pub enum TrajectoryHand<'a> {
    /// The human hand model fitted by `reconstruct` (`hand_q.npy` of the trajectory); writes
    /// `hand_q_opt.npy`.
    Human,
    /// A robot hand (loaded with a floating wrist) and its joint values per frame (`robot_q.npy`
    /// from `vm-engine retarget` on the same trajectory); writes `robot_q_opt.npy`. Refining the
    /// robot's own joints removes the penetration retargeting adds.
    Robot {
        /// The robot model.
        model: &'a RobotModel,
        /// Its joint values, frames × actuated joints.
        q_path: &'a Path,
    },
}

/// Where the contact targets come from.
#[derive(Clone, Debug)]
pub enum TargetSource {
    /// [`estimate_targets`] with this reach (metres) on every frame.
    Estimate {
        /// Proximity taken for contact.
        reach: f64,
    },
    /// Targets predicted elsewhere (DeepContact), in a folder holding:
    ///
    /// * `object_points.npy`: `N × 3` points on the object in the frame of the trajectory's
    ///   `object.obj` (metres);
    /// * `object_contact.npy`: contact 0…1 at those points, `N` (every frame) or `F × N` (one row
    ///   per frame of [t1, t2]);
    /// * optionally `hand_contact.npy`: contact 0…1 on the hand's 800 surface points (`M` or
    ///   `F × M`); without it the hand targets are the built-in estimate's.
    ///
    /// Each object sample takes the value of the nearest given point.
    File(PathBuf),
}

/// One refined frame of a trajectory.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FrameRefinement {
    /// Frame index.
    pub frame: usize,
    /// Penetration and gap before.
    pub before: Measures,
    /// … and after.
    pub after: Measures,
}

/// User-given targets, per frame of the segment (one row repeated if given once).
struct FileTargets {
    object: Vec<Vec<f32>>,
    hand: Option<Vec<Vec<f32>>>,
}

/// Reads a `what` array of `width` columns, one row or `frames` rows, values 0…1.
fn read_rows(path: &Path, width: usize, frames: usize) -> Result<Vec<Vec<f32>>> {
    let (shape, values) = crate::io::read_npy_f32(path)?;
    let rows = match shape.as_slice() {
        [n] if *n == width => 1,
        [f, n] if *n == width && (*f == frames || *f == 1) => *f,
        _ => {
            return Err(Error::Format {
                path: path.to_path_buf(),
                message: format!("shape {shape:?}: expected [{width}] or [{frames}, {width}] (frames of [t1, t2])"),
            });
        }
    };
    if let Some(i) = values.iter().position(|v| !(0.0..=1.0).contains(v)) {
        return Err(Error::Format {
            path: path.to_path_buf(),
            message: format!("entry {i} is {}; contact values are 0..1", values[i]),
        });
    }
    let rows: Vec<Vec<f32>> = values.chunks(width).take(rows).map(<[f32]>::to_vec).collect();
    Ok((0..frames).map(|f| rows[f.min(rows.len() - 1)].clone()).collect())
}

impl FileTargets {
    fn load(dir: &Path, object: &ObjectGeometry, hand_points: usize, frames: usize) -> Result<FileTargets> {
        let points_path = dir.join("object_points.npy");
        let (shape, flat) = crate::io::read_npy_f32(&points_path)?;
        if shape.len() != 2 || shape[1] != 3 || shape[0] == 0 {
            return Err(Error::Format { path: points_path, message: format!("shape {shape:?}: expected [N, 3]") });
        }
        let given: Vec<Vec3> = flat.chunks(3).map(Vec3::from_slice).collect();
        let grid = PointGrid::new(&given, 0.005)
            .map_err(|e| Error::Format { path: points_path.clone(), message: e.to_string() })?;
        // Each of our samples takes its nearest given point; if they do not lie on our mesh the
        // file is in another frame or for another object.
        let nearest: Vec<(usize, f32)> = object
            .surface
            .points
            .iter()
            .map(|s| grid.nearest(s.position, f32::INFINITY).unwrap_or((0, f32::INFINITY)))
            .collect();
        let mean = nearest.iter().map(|n| n.1).sum::<f32>() / nearest.len() as f32;
        if !(mean < 0.01) {
            return Err(Error::Format {
                path: points_path,
                message: format!(
                    "the points are on average {:.1} mm from object.obj's surface; are they in its frame?",
                    1e3 * mean
                ),
            });
        }
        let contact = read_rows(&dir.join("object_contact.npy"), given.len(), frames)?;
        let object_rows = contact.iter().map(|row| nearest.iter().map(|(i, _)| row[*i]).collect()).collect();
        let hand_path = dir.join("hand_contact.npy");
        let hand = if hand_path.exists() { Some(read_rows(&hand_path, hand_points, frames)?) } else { None };
        Ok(FileTargets { object: object_rows, hand })
    }
}

/// Refines every frame of [t1, t2] of the trajectory folder `dir` (from `vm-engine reconstruct`)
/// on `hand`, frames in parallel, and writes `out/`: `contactopt.json` (per frame before/after)
/// and `hand_q_opt.npy` or `robot_q_opt.npy` (`(t2 − t1 + 1) × joints`; frames without a hand or
/// away from the object are copied unchanged).
///
/// Errors name the file: a missing or malformed trajectory, joint values of the wrong width,
/// targets that do not fit; the object mesh must have area (not being watertight only warns).
pub fn refine_trajectory(
    dir: &Path,
    out: &Path,
    options: &ContactOptOptions,
    hand: TrajectoryHand,
    targets: &TargetSource,
) -> Result<Vec<FrameRefinement>> {
    refine_trajectory_on(&Backend::Cpu, dir, out, options, hand, targets)
}

/// One frame of [t1, t2]: its starting configuration and, if it is refined, the object pose and
/// the targets.
struct FramePlan {
    frame: usize,
    q0: Vec<f64>,
    refine: Option<(DAffine3, Vec<f32>, Vec<f32>)>,
}

/// [`refine_trajectory`] on `backend`: on the CPU frame by frame in parallel, on a GPU every
/// frame's restarts in one lockstep batch ([`super::optimize_batch_on`]). Errors as
/// [`refine_trajectory`].
pub fn refine_trajectory_on(
    backend: &Backend,
    dir: &Path,
    out: &Path,
    options: &ContactOptOptions,
    hand: TrajectoryHand,
    targets: &TargetSource,
) -> Result<Vec<FrameRefinement>> {
    let summary_path = dir.join("trajectory.json");
    let text = std::fs::read_to_string(&summary_path).map_err(|e| Error::io(&summary_path, e))?;
    let summary: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::Format { path: summary_path.clone(), message: e.to_string() })?;
    let field = |key: &str| {
        summary
            .get(key)
            .cloned()
            .ok_or_else(|| Error::Format { path: summary_path.clone(), message: format!("no {key}") })
    };
    let (t1, t2) = (field("t1")?.as_u64().unwrap_or(0) as usize, field("t2")?.as_u64().unwrap_or(0) as usize);
    let human;
    let (model, q_path, q_name, points): (&RobotModel, PathBuf, &str, _) = match hand {
        TrajectoryHand::Human => {
            let scale = field("hand_scale")?.as_f64().unwrap_or(1.0);
            let side = if field("hand_side")?.as_str() == Some("left") {
                crate::human::Side::Left
            } else {
                crate::human::Side::Right
            };
            human = crate::human::HumanHand::new(&crate::human::HandShape::default().scaled(scale), side)?;
            (&human.model, dir.join("hand_q.npy"), "hand_q_opt.npy", human.surface(HAND_POINTS)?.as_ref().clone())
        }
        TrajectoryHand::Robot { model, q_path } => {
            let options = crate::robot::SurfaceOptions { count: HAND_POINTS, ..Default::default() };
            (model, q_path.to_path_buf(), "robot_q_opt.npy", model.surface_points(&options)?.as_ref().clone())
        }
    };
    let dof = model.actuated_len();
    let (shape, q_all) = crate::io::read_npy_f32(&q_path)?;
    if shape.len() != 2 || shape[1] != dof || t2 >= shape[0] || t1 > t2 {
        return Err(Error::Format {
            path: q_path,
            message: format!("shape {shape:?} does not fit {dof} joints of {:?} and frames {t1}..={t2}", model.name),
        });
    }
    let (shape, poses) = crate::io::read_npy_f32(&dir.join("object_poses.npy"))?;
    if shape != [q_all.len() / dof, 4, 4] {
        return Err(Error::Format {
            path: dir.join("object_poses.npy"),
            message: format!("shape {shape:?}, expected [{}, 4, 4]", q_all.len() / dof),
        });
    }
    let mesh_path = dir.join("object.obj");
    let mesh = crate::geom::TriMesh::load(&mesh_path)?;
    let object = ObjectGeometry::from_mesh(&mesh, OBJECT_POINTS, 3, &mesh_path.display().to_string())?;
    let hand_geometry = HandGeometry::new(model, points)?;
    let frames = t2 - t1 + 1;
    let given = match targets {
        TargetSource::File(path) => Some(FileTargets::load(path, &object, HAND_POINTS, frames)?),
        TargetSource::Estimate { .. } => None,
    };
    let reach = match targets {
        TargetSource::Estimate { reach } => *reach,
        TargetSource::File(_) => 0.01,
    };
    // Per frame: the start and targets, or nothing to refine (kept as it is).
    let plans: Vec<FramePlan> = (t1..=t2)
        .into_par_iter()
        .map(|frame| -> Result<FramePlan> {
            let q0: Vec<f64> = q_all[frame * dof..(frame + 1) * dof].iter().map(|v| f64::from(*v)).collect();
            let rows: [[f64; 4]; 4] =
                std::array::from_fn(|r| std::array::from_fn(|c| f64::from(poses[frame * 16 + r * 4 + c])));
            let world_T_object: DAffine3 = crate::geom::pose_from_rows(&rows);
            if q0.iter().any(|v| !v.is_finite()) || !world_T_object.is_finite() {
                // No hand (or no object pose) in this frame: nothing to refine.
                return Ok(FramePlan { frame, q0, refine: None });
            }
            // The estimate fills in whatever the file does not give.
            let (object_targets, hand_targets) = match &given {
                Some(FileTargets { object: rows, hand: Some(hand) }) => {
                    (rows[frame - t1].clone(), hand[frame - t1].clone())
                }
                Some(FileTargets { object: rows, hand: None }) => (
                    rows[frame - t1].clone(),
                    estimate_targets(&hand_geometry, &object, &world_T_object, &q0, reach)?.1,
                ),
                None => estimate_targets(&hand_geometry, &object, &world_T_object, &q0, reach)?,
            };
            if object_targets.iter().chain(&hand_targets).all(|t| *t == 0.0) {
                // The hand is nowhere near the object in this frame: nothing to refine.
                return Ok(FramePlan { frame, q0, refine: None });
            }
            Ok(FramePlan { frame, q0, refine: Some((world_T_object, object_targets, hand_targets)) })
        })
        .collect::<Result<_>>()?;
    let refined_plans: Vec<&FramePlan> = plans.iter().filter(|p| p.refine.is_some()).collect();
    let problems: Vec<ContactProblem> = refined_plans
        .iter()
        .filter_map(|plan| plan.refine.as_ref())
        .map(|(world_T_object, object_targets, hand_targets)| ContactProblem {
            hand: &hand_geometry,
            object: &object,
            world_T_object: *world_T_object,
            object_targets,
            hand_targets,
        })
        .collect();
    let outcomes: Vec<super::ContactOptResult> = match backend {
        // Frames in parallel, frame `f` seeded `f`.
        Backend::Cpu => problems
            .par_iter()
            .zip(&refined_plans)
            .map(|(problem, plan)| optimize(problem, &plan.q0, options, plan.frame as u64))
            .collect::<Result<_>>()?,
        // Every frame's restarts in one lockstep batch, the k-th refined frame seeded t1 + k.
        Backend::Gpu(_) => {
            let starts: Vec<Vec<f64>> = refined_plans.iter().map(|plan| plan.q0.clone()).collect();
            super::optimize_batch_on(backend, &problems, &starts, options, t1 as u64)?
                .into_iter()
                .collect::<Result<_>>()?
        }
    };
    let mut outcomes = outcomes.into_iter();
    let results: Vec<(Vec<f32>, Option<FrameRefinement>)> = plans
        .iter()
        .map(|plan| match plan.refine {
            None => (plan.q0.iter().map(|v| *v as f32).collect(), None),
            Some(_) => {
                let result = outcomes.next().expect("one outcome per refined frame");
                (
                    result.q.iter().map(|v| *v as f32).collect(),
                    Some(FrameRefinement {
                        frame: plan.frame,
                        before: result.before.into(),
                        after: result.after.into(),
                    }),
                )
            }
        })
        .collect();
    let q_out: Vec<f32> = results.iter().flat_map(|(q, _)| q.iter().copied()).collect();
    let refined: Vec<FrameRefinement> = results.into_iter().filter_map(|(_, r)| r).collect();
    crate::io::write_dir_atomically(out, "contactopt.json", |staging| {
        let json = serde_json::to_string_pretty(&serde_json::json!({
            "format": "vm-engine contactopt 1",
            "hand": model.name,
            "t1": t1,
            "t2": t2,
            "joint_names": model.actuated_names(),
            "frames": refined,
        }))
        .map_err(|e| Error::Format { path: staging.join("contactopt.json"), message: e.to_string() })?;
        crate::io::write_atomically(&staging.join("contactopt.json"), json.as_bytes())?;
        crate::io::write_npy_f32(&staging.join(q_name), &[frames, dof], &q_out)
    })?;
    Ok(refined)
}
