//! The retarget → contact / grasp / demogen hand-off: [`RobotTrajectory`] and its folder.
//!
//! The folder (format `vm-engine robot trajectory 1`, documented in `docs/formats.md`):
//! `robot_trajectory.json` (robot, joint names, scaling, per frame the joint values by name, the
//! residuals and iterations, or null where no hand was seen) and `robot_q.npy` (`F × joints`,
//! actuated joints in model order, NaN where unsolved). Readers take the joints from
//! `robot_q.npy` (`f32`), so a folder reads back the same numbers for every stage.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{Retargeter, Solution};
use crate::error::{Error, Result};
use crate::io::{read_npy_f32_shaped, write_npy_f32};

/// The format string of `robot_trajectory.json`.
pub const ROBOT_TRAJECTORY_FORMAT: &str = "vm-engine robot trajectory 1";
/// The file that marks a robot trajectory folder.
pub const ROBOT_TRAJECTORY_FILE: &str = "robot_trajectory.json";
/// The joint array of a robot trajectory folder.
pub const ROBOT_Q_FILE: &str = "robot_q.npy";

/// One solved frame as `robot_trajectory.json` records it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RobotFrame {
    /// Joint values by name, radians (or metres for prismatic joints and the wrist's translation).
    pub q: BTreeMap<String, f64>,
    /// The solver's residual lengths, metres ([`Solution::errors`]).
    pub residuals: Vec<f64>,
    /// Iterations used.
    pub iterations: usize,
}

/// A robot hand's joint trajectory retargeted from a human hand: `F` frames of the actuated
/// joints (floating wrist first) of `robot`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RobotTrajectory {
    /// The robot model's name.
    pub robot: String,
    /// Actuated joint names, the columns of [`RobotTrajectory::q`].
    pub joint_names: Vec<String>,
    /// The scaling applied to the human hand about its wrist.
    pub scaling_factor: f64,
    /// Per frame what the solver reported (None: no hand, unsolved).
    pub frames: Vec<Option<RobotFrame>>,
    /// Per frame the joint values (`robot_q.npy`; None: unsolved).
    #[serde(skip)]
    pub q: Vec<Option<Vec<f64>>>,
}

#[derive(Serialize, Deserialize)]
struct Summary<T> {
    format: String,
    #[serde(flatten)]
    trajectory: T,
}

impl RobotTrajectory {
    /// The trajectory of `solutions` (one per frame) from `solver`.
    pub fn from_solutions(solver: &Retargeter, solutions: &[Option<Solution>]) -> RobotTrajectory {
        let model = solver.model();
        RobotTrajectory {
            robot: model.name.clone(),
            joint_names: model.actuated_names().iter().map(|s| s.to_string()).collect(),
            scaling_factor: solver.options.scaling_factor,
            frames: solutions
                .iter()
                .map(|s| {
                    s.as_ref().map(|s| RobotFrame {
                        q: model.named(&s.q),
                        residuals: s.errors.clone(),
                        iterations: s.iterations,
                    })
                })
                .collect(),
            q: solutions.iter().map(|s| s.as_ref().map(|s| s.q.clone())).collect(),
        }
    }

    /// Writes the folder `out` (assembled under `out.partial`, then renamed).
    pub fn write(&self, out: &Path) -> Result<()> {
        let dof = self.joint_names.len();
        if self.frames.len() != self.q.len() || self.q.iter().flatten().any(|q| q.len() != dof) {
            return Err(Error::InvalidValue {
                what: format!("robot trajectory for {}", out.display()),
                problem: format!(
                    "{} frames, {} joint rows, rows must have {dof} values",
                    self.frames.len(),
                    self.q.len()
                ),
            });
        }
        crate::io::write_dir_atomically(out, ROBOT_TRAJECTORY_FILE, |staging| {
            let summary = Summary { format: ROBOT_TRAJECTORY_FORMAT.to_string(), trajectory: self };
            crate::io::write_json(&staging.join(ROBOT_TRAJECTORY_FILE), &summary)?;
            let q: Vec<f32> = self
                .q
                .iter()
                .flat_map(|q| match q {
                    Some(q) => q.iter().map(|v| *v as f32).collect::<Vec<_>>(),
                    None => vec![f32::NAN; dof],
                })
                .collect();
            write_npy_f32(&staging.join(ROBOT_Q_FILE), &[self.q.len(), dof], &q)
        })
    }

    /// Reads the folder `dir`. Errors name the file: missing or malformed, another format,
    /// `robot_q.npy` not `F × joints` of the summary.
    pub fn read(dir: &Path) -> Result<RobotTrajectory> {
        let path = dir.join(ROBOT_TRAJECTORY_FILE);
        let summary: Summary<RobotTrajectory> =
            crate::io::read_versioned_json(&path, ROBOT_TRAJECTORY_FORMAT, |s: &Summary<RobotTrajectory>| &s.format)?;
        let mut trajectory = summary.trajectory;
        let dof = trajectory.joint_names.len();
        let q_path = dir.join(ROBOT_Q_FILE);
        let (_, q) = read_npy_f32_shaped(&q_path, &[Some(trajectory.frames.len()), Some(dof)])?;
        trajectory.q = if dof == 0 { vec![None; trajectory.frames.len()] } else { crate::io::finite_rows(&q, dof) };
        Ok(trajectory)
    }

    /// Frames solved.
    pub fn solved(&self) -> usize {
        self.q.iter().flatten().count()
    }

    /// Mean residual length over every solved frame's terms, metres (NaN: nothing solved).
    pub fn mean_residual(&self) -> f64 {
        let residuals: Vec<f64> = self.frames.iter().flatten().flat_map(|f| f.residuals.iter().copied()).collect();
        if residuals.is_empty() { f64::NAN } else { residuals.iter().sum::<f64>() / residuals.len() as f64 }
    }
}
