//! ContactOpt over the grasp segment of a reconstructed trajectory, on the fitted human hand or
//! on a robot hand's retargeted joints, with built-in or user-given contact targets.

use std::path::{Path, PathBuf};

use glam::{DAffine3, Vec3};
use rayon::prelude::*;

use super::{ContactOptOptions, ContactProblem, HandGeometry, Measures, ObjectGeometry, estimate_targets, optimize};
use crate::Backend;
use crate::error::{Error, Result};
use crate::geom::grid::PointGrid;
use crate::recon::Trajectory;
use crate::retarget::RobotTrajectory;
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
    /// A robot hand (loaded with a floating wrist) and its joints retargeted from the same
    /// trajectory; writes `robot_q_opt.npy`. Refining the robot's own joints removes the
    /// penetration retargeting adds.
    Robot {
        /// The robot model.
        model: &'a RobotModel,
        /// Its joints per frame of the trajectory.
        joints: &'a RobotTrajectory,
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
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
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

/// Which hand a refinement's joints belong to; names its joint file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RefinedHand {
    /// The fitted human hand model: `hand_q_opt.npy`.
    Human,
    /// A robot hand: `robot_q_opt.npy`.
    Robot,
}

impl RefinedHand {
    /// The joint file of this kind in a ContactOpt folder.
    pub fn q_file(self) -> &'static str {
        match self {
            RefinedHand::Human => "hand_q_opt.npy",
            RefinedHand::Robot => "robot_q_opt.npy",
        }
    }
}

/// The format string of `contactopt.json`.
pub const CONTACTOPT_FORMAT: &str = "vm-engine contactopt 1";
/// The file that marks a ContactOpt folder.
pub const CONTACTOPT_FILE: &str = "contactopt.json";

/// The contact → grasp hand-off: a trajectory's grasp segment [t1, t2] refined by ContactOpt.
///
/// Folder (documented in `docs/formats.md`): `contactopt.json` (hand, segment, joint names, per
/// refined frame the measures before and after) and `hand_q_opt.npy` or `robot_q_opt.npy`
/// (`(t2 − t1 + 1) × joints`; frames without a hand or away from the object are copied
/// unchanged, NaN where there was no hand).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct RefinedTrajectory {
    /// The hand model's name.
    pub hand: String,
    /// First frame of the segment.
    pub t1: usize,
    /// Last frame of the segment.
    pub t2: usize,
    /// Actuated joint names, the columns of [`RefinedTrajectory::q`].
    pub joint_names: Vec<String>,
    /// The refined frames' measures (frames left as they were are not listed).
    pub frames: Vec<FrameRefinement>,
    /// Human or robot joints.
    #[serde(skip)]
    pub kind: Option<RefinedHand>,
    /// Joint values of frames t1..=t2 (None: no hand in that frame).
    #[serde(skip)]
    pub q: Vec<Option<Vec<f64>>>,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct RefinedSummary<T> {
    format: String,
    #[serde(flatten)]
    refined: T,
}

impl RefinedTrajectory {
    /// The joints of frame `frame` (in t1..=t2; None: no hand there or outside the segment).
    pub fn q_at(&self, frame: usize) -> Option<&[f64]> {
        frame.checked_sub(self.t1).and_then(|row| self.q.get(row)).and_then(|q| q.as_deref())
    }

    /// Per measure its median over the refined frames, before and after (NaN: none refined).
    pub fn medians(&self) -> (Measures, Measures) {
        let median = |f: &dyn Fn(&FrameRefinement) -> f64| {
            let mut v: Vec<f64> = self.frames.iter().map(f).collect();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        let of = |m: &dyn Fn(&FrameRefinement) -> &Measures| Measures {
            loss: median(&|r| m(r).loss),
            max_penetration_mm: median(&|r| m(r).max_penetration_mm),
            median_penetration_mm: median(&|r| m(r).median_penetration_mm),
            median_contact_gap_mm: median(&|r| m(r).median_contact_gap_mm),
        };
        (of(&|r| &r.before), of(&|r| &r.after))
    }

    /// Writes the folder `out` (assembled under `out.partial`, then renamed).
    pub fn write(&self, out: &Path) -> Result<()> {
        let kind = self.kind.ok_or_else(|| Error::InvalidValue {
            what: format!("ContactOpt result for {}", out.display()),
            problem: "says neither human nor robot joints".into(),
        })?;
        let dof = self.joint_names.len();
        if self.t1 > self.t2 || self.q.len() != self.t2 - self.t1 + 1 || self.q.iter().flatten().any(|q| q.len() != dof)
        {
            return Err(Error::InvalidValue {
                what: format!("ContactOpt result for {}", out.display()),
                problem: format!("{} joint rows for frames {}..={} of {dof} joints", self.q.len(), self.t1, self.t2),
            });
        }
        crate::io::write_dir_atomically(out, CONTACTOPT_FILE, |staging| {
            let summary = RefinedSummary { format: CONTACTOPT_FORMAT.to_string(), refined: self };
            crate::io::write_json(&staging.join(CONTACTOPT_FILE), &summary)?;
            let q: Vec<f32> = self
                .q
                .iter()
                .flat_map(|q| match q {
                    Some(q) => q.iter().map(|v| *v as f32).collect::<Vec<_>>(),
                    None => vec![f32::NAN; dof],
                })
                .collect();
            crate::io::write_npy_f32(&staging.join(kind.q_file()), &[self.q.len(), dof], &q)
        })
    }

    /// Reads the folder `dir`. Errors name the file: missing or malformed, another format, no
    /// joint file or one that is not `(t2 − t1 + 1) × joints`.
    pub fn read(dir: &Path) -> Result<RefinedTrajectory> {
        let path = dir.join(CONTACTOPT_FILE);
        let summary: RefinedSummary<RefinedTrajectory> =
            crate::io::read_versioned_json(&path, CONTACTOPT_FORMAT, |s: &RefinedSummary<RefinedTrajectory>| {
                &s.format
            })?;
        let mut refined = summary.refined;
        if refined.t1 > refined.t2 {
            return Err(Error::Format { path, message: format!("t1 {} after t2 {}", refined.t1, refined.t2) });
        }
        let kind = [RefinedHand::Robot, RefinedHand::Human]
            .into_iter()
            .find(|k| dir.join(k.q_file()).exists())
            .ok_or_else(|| Error::Format {
                path: path.clone(),
                message: "no robot_q_opt.npy or hand_q_opt.npy beside it".into(),
            })?;
        let dof = refined.joint_names.len();
        let segment = refined.t2 - refined.t1 + 1;
        let (_, q) = crate::io::read_npy_f32_shaped(&dir.join(kind.q_file()), &[Some(segment), Some(dof)])?;
        refined.q = if dof == 0 { vec![None; segment] } else { crate::io::finite_rows(&q, dof) };
        refined.kind = Some(kind);
        Ok(refined)
    }
}

/// One frame of [t1, t2]: its starting configuration and, if it is refined, the object pose and
/// the targets.
struct FramePlan {
    frame: usize,
    q0: Vec<f64>,
    refine: Option<(DAffine3, Vec<f32>, Vec<f32>)>,
}

/// Refines every frame of [t1, t2] of `trajectory` on `hand` with `options`. On the CPU frames
/// run in parallel (frame `f` seeded `f`); on a GPU every frame's restarts step in one lockstep
/// batch ([`super::optimize_batch`], the k-th refined frame seeded t1 + k). Frames without a
/// hand or with the hand away from the object are kept as they are.
///
/// Errors: robot joints that are not the model's or not one row per frame, targets that do not
/// fit (naming their file); the object mesh must have area (not being watertight only warns).
pub fn refine_trajectory(
    backend: &Backend,
    trajectory: &Trajectory,
    hand: TrajectoryHand,
    options: &ContactOptOptions,
    targets: &TargetSource,
) -> Result<RefinedTrajectory> {
    let (t1, t2) = (trajectory.t1, trajectory.t2);
    let human;
    let (model, rows, kind, points): (&RobotModel, &[Option<Vec<f64>>], RefinedHand, _) = match hand {
        TrajectoryHand::Human => {
            human = trajectory.human()?;
            (&human.model, &trajectory.hand_q, RefinedHand::Human, human.surface(HAND_POINTS)?.as_ref().clone())
        }
        TrajectoryHand::Robot { model, joints } => {
            if joints.joint_names != model.actuated_names() || joints.q.len() != trajectory.frames {
                return Err(Error::InvalidValue {
                    what: format!("robot trajectory of {:?}", joints.robot),
                    problem: format!(
                        "{} frames of joints {:?}; ContactOpt on {:?} over the trajectory's {} frames needs its joints {:?}",
                        joints.q.len(),
                        joints.joint_names,
                        model.name,
                        trajectory.frames,
                        model.actuated_names()
                    ),
                });
            }
            let options = crate::robot::SurfaceOptions { count: HAND_POINTS, ..Default::default() };
            (model, &joints.q, RefinedHand::Robot, model.surface_points(&options)?.as_ref().clone())
        }
    };
    let dof = model.actuated_len();
    let object = ObjectGeometry::from_mesh(&trajectory.object_mesh, OBJECT_POINTS, 3, "the trajectory's object.obj")?;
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
            let q0: Vec<f64> = rows[frame].clone().unwrap_or_else(|| vec![f64::NAN; dof]);
            let world_T_object = trajectory.object_pose(frame);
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
        Backend::Cpu => problems
            .par_iter()
            .zip(&refined_plans)
            .map(|(problem, plan)| optimize(problem, &plan.q0, options, plan.frame as u64))
            .collect::<Result<_>>()?,
        Backend::Gpu(_) => {
            let starts: Vec<Vec<f64>> = refined_plans.iter().map(|plan| plan.q0.clone()).collect();
            super::optimize_batch(backend, &problems, &starts, options, t1 as u64)?
                .into_iter()
                .collect::<Result<_>>()?
        }
    };
    let mut outcomes = outcomes.into_iter();
    let mut refined = Vec::new();
    let q = plans
        .iter()
        .map(|plan| match plan.refine {
            None => plan.q0.iter().all(|v| v.is_finite()).then(|| plan.q0.clone()),
            Some(_) => {
                let result = outcomes.next().expect("one outcome per refined frame");
                refined.push(FrameRefinement {
                    frame: plan.frame,
                    before: result.before.into(),
                    after: result.after.into(),
                });
                // Stored as f32: the values a reader of the folder gets.
                Some(result.q.iter().map(|v| f64::from(*v as f32)).collect())
            }
        })
        .collect();
    Ok(RefinedTrajectory {
        hand: model.name.clone(),
        t1,
        t2,
        joint_names: model.actuated_names().iter().map(|s| s.to_string()).collect(),
        frames: refined,
        kind: Some(kind),
        q,
    })
}
