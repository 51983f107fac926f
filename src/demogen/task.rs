//! A task with the frames its success tests ([`crate::task`]) are stated in, as DemoGen
//! stores it with its demos and the rollout evaluation reads it.

use glam::DAffine3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
pub use crate::task::{SuccessTest, Verdict, check_all};

/// A task as the rollout evaluation and DemoGen read it: its success tests and the frames they
/// are stated in, relative to the meshes whose poses an episode gives.
///
/// An episode's poses are those of the grasped object's and the target's meshes (a
/// trajectory's `object.obj` and `target.obj`); tests are written in the objects' own frames
/// (for the bundled objects of a scene: z up, the symmetry axis). `mesh_T_object` and
/// `mesh_T_target` (rigid, row-major) bring the one to the other; identity when the tests are
/// written in the meshes' frames. In TOML:
///
/// ```toml
/// name = "pour_tea"
/// [[success]]
/// kind = "near"
/// point = [0.0, 0.0, 0.0]
/// target_point = [0.0, 0.0, 0.1]
/// distance = 0.02
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Task {
    /// Task name.
    pub name: String,
    /// Every test must pass.
    pub success: Vec<SuccessTest>,
    /// The tests' object frame in the grasped object's mesh frame.
    #[serde(rename = "mesh_T_object", default = "identity_rows")]
    pub mesh_t_object: [[f64; 4]; 4],
    /// The tests' target frame in the target's mesh frame.
    #[serde(rename = "mesh_T_target", default = "identity_rows")]
    pub mesh_t_target: [[f64; 4]; 4],
}

fn identity_rows() -> [[f64; 4]; 4] {
    crate::geom::pose_rows(&DAffine3::IDENTITY)
}

impl Task {
    /// Reads a task file (TOML as above). Errors name the file: malformed, no tests, invalid
    /// tests, frames that are not rigid.
    pub fn load(path: &std::path::Path) -> Result<Task> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let task: Task =
            toml::from_str(&text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
        task.validate().map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
        Ok(task)
    }

    /// Checks the tests and that both frames are rigid.
    pub fn validate(&self) -> Result<()> {
        if self.success.is_empty() {
            return Err(Error::Empty { what: format!("success tests of task {:?}", self.name) });
        }
        for test in &self.success {
            test.validate()?;
        }
        for (name, rows) in [("mesh_T_object", &self.mesh_t_object), ("mesh_T_target", &self.mesh_t_target)] {
            if let Some(problem) = crate::geom::rigid_problem(rows, 1e-6) {
                return Err(Error::InvalidValue {
                    what: format!("task {:?}: {name}", self.name),
                    problem: problem.into(),
                });
            }
        }
        Ok(())
    }

    /// The task of a synthetic capture `capture` (its scene's tests, in the bundled objects'
    /// frames) in the frames of `trajectory`'s meshes, reconstructed from that capture: the
    /// truth's mesh rotation, and its offsets at the reconstructed scales (a scale error of a
    /// few per cent moves a test point by as much of its distance from the mesh's centre).
    /// Errors: a capture without truth, task or target, a trajectory without a target.
    pub fn for_capture(capture: &std::path::Path, trajectory: &crate::recon::Trajectory) -> Result<Task> {
        let truth = crate::synth::CaptureTruth::read(capture)?;
        let path = capture.join("truth/truth.json");
        let missing =
            |what: &str| Error::Format { path: path.clone(), message: format!("no {what}: not a task scene") };
        let task = truth.task.as_ref().ok_or_else(|| missing("task"))?;
        let target = truth.target.as_ref().ok_or_else(|| missing("target"))?;
        let fitted = trajectory.target.as_ref().ok_or_else(|| Error::InvalidValue {
            what: "trajectory".into(),
            problem: "has no reconstructed target (its capture has no [target])".into(),
        })?;
        // object_T_mesh is metric: p_object = object_T_mesh · (u · true scale) for exported
        // units u; the trajectory's mesh holds u · fitted scale.
        let mesh_T_frame = |frame_T_mesh: &[[f64; 4]; 4], fitted_scale: f64, true_scale: f64| {
            let metric_T_frame = crate::geom::pose_from_rows(frame_T_mesh).inverse();
            let k = fitted_scale / true_scale;
            crate::geom::pose_rows(&DAffine3::from_mat3_translation(
                metric_T_frame.matrix3,
                metric_T_frame.translation * k,
            ))
        };
        let task = Task {
            name: task.name.clone(),
            success: task.success.clone(),
            mesh_t_object: mesh_T_frame(&truth.object_t_mesh, trajectory.scale, truth.mesh_scale),
            mesh_t_target: mesh_T_frame(&target.target_t_mesh, fitted.scale, target.mesh_scale),
        };
        task.validate()?;
        Ok(task)
    }

    /// The task on an episode of mesh poses: `world_T_object_mesh` per frame and the target
    /// mesh's `world_T_target_mesh`. As [`check_all`].
    pub fn check(
        &self,
        world_T_object_mesh: &[DAffine3],
        world_T_target_mesh: &DAffine3,
    ) -> Result<(bool, Vec<Verdict>)> {
        let mesh_T_object = crate::geom::pose_from_rows(&self.mesh_t_object);
        let world_T_object: Vec<DAffine3> = world_T_object_mesh.iter().map(|p| *p * mesh_T_object).collect();
        let world_T_target = *world_T_target_mesh * crate::geom::pose_from_rows(&self.mesh_t_target);
        check_all(&self.success, &world_T_object, &world_T_target)
    }
}
