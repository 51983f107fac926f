//! The task scenes through the chain: a scene with a target and a task is synthesised,
//! reconstructed (the grasped object tracked, the target fitted once) and retargeted onto a
//! robot hand; the DemoGen source built from that is checked against the task — done on the
//! source itself, not done with the target moved 10 cm either way along x or y (a test that
//! cannot fail measures nothing).

use std::path::Path;

use glam::{DAffine3, DVec3};
use serde::Serialize;

use super::source::{self, SourceOptions, TargetObject};
use super::task::Task;
use crate::error::{Error, Result};
use crate::gpu::Backend;
use crate::synth::{CaptureTruth, Scene};

/// Where the target is moved for the negative checks: ±10 cm along world x and y.
pub const TARGET_SHIFTS: [[f64; 2]; 4] = [[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]];

/// One task scene through the chain.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct TaskSceneRow {
    /// Scene name.
    pub scene: String,
    /// Task name.
    pub task: String,
    /// Frames of the video.
    pub frames: usize,
    /// The source's segments (kind and frames).
    pub segments: Vec<String>,
    /// Frames the retargeting left without a hand (filled from the nearest solved frame).
    pub unretargeted_frames: usize,
    /// The task on the scripted (true) motion.
    pub truth_done: bool,
    /// The task on the source from the reconstructed, retargeted video.
    pub source_done: bool,
    /// What the tests measured on that source.
    pub measured: Vec<String>,
    /// The task on the source with the target moved by each of [`TARGET_SHIFTS`].
    pub moved_done: Vec<bool>,
    /// Distance of the reconstructed target from the true one (mesh origins, camera frame), m.
    pub target_error: f64,
    /// Relative error of the target's reconstructed scale.
    pub target_scale_error: f64,
    /// Seconds of reconstruction, retargeting and checking (synthesis excluded).
    pub seconds: f64,
}

impl TaskSceneRow {
    /// What the issue asks of a task scene: done on the source, and not done with the target
    /// moved.
    pub fn passes(&self) -> bool {
        self.truth_done && self.source_done && self.moved_done.iter().all(|d| !d)
    }
}

/// Runs `scene` (with a `[target]` and a `[task]`) through synth, reconstruct (with `recon`) and
/// retarget onto the hand `hand` (bundled name or hand.toml) under `work/SCENE/` (capture,
/// trajectory and robot folders, kept for inspection), builds its DemoGen source with `options`
/// and checks the task. Errors: a scene without a task, any stage's error (naming its folder).
pub fn evaluate(
    backend: &Backend,
    scene: &Scene,
    hand: &str,
    work: &Path,
    options: &SourceOptions,
    recon: &crate::recon::ReconOptions,
) -> Result<TaskSceneRow> {
    let task_spec = scene.task.as_ref().ok_or_else(|| Error::InvalidValue {
        what: format!("scene {:?}", scene.name),
        problem: "has no [task]: not a task scene".into(),
    })?;
    let folder = work.join(&scene.name);
    let capture = folder.join("capture");
    crate::synth::synthesize(backend, scene, &capture, None)?;
    let started = std::time::Instant::now();
    let trajectory = crate::recon::reconstruct(backend, &capture, recon)?;
    trajectory.write(&folder.join("trajectory"))?;
    let setup =
        crate::retarget::RetargetSetup::new(crate::retarget::RobotSpec::Hand(hand), trajectory.hand_side, None)?;
    let robot = crate::retarget::retarget_trajectory(&setup.retargeter()?, &trajectory)?;
    robot.write(&folder.join("robot"))?;
    let side_hand = setup.side_hand().expect("a hand spec");
    let fitted = trajectory.target.as_ref().ok_or_else(|| Error::InvalidValue {
        what: format!("trajectory of {}", capture.display()),
        problem: "no target was reconstructed".into(),
    })?;
    let target = TargetObject { mesh: fitted.mesh.clone(), world_T_target: fitted.world_T_target() };
    let (source, unretargeted_frames) =
        source::from_video(&side_hand.hand.model, &trajectory, &robot, Some(&target), options)?;
    let task = Task::for_capture(&capture, &trajectory)?;
    let (source_done, verdicts) = task.check(&source.world_T_object, &target.world_T_target)?;
    let moved_done = TARGET_SHIFTS
        .iter()
        .map(|[x, y]| {
            let moved = DAffine3::from_translation(DVec3::new(*x, *y, 0.0)) * target.world_T_target;
            Ok(task.check(&source.world_T_object, &moved)?.0)
        })
        .collect::<Result<Vec<bool>>>()?;
    let truth = CaptureTruth::read(&capture)?;
    let truth_done = {
        let target_truth = truth.target.as_ref().expect("a task scene's capture has a target");
        let world_T_target = crate::geom::pose_from_rows(&target_truth.world_t_target);
        crate::demogen::task::check_all(&task_spec.success, &truth.world_T_object(), &world_T_target)?.0
    };
    let (target_error, target_scale_error) = target_errors(&truth, &trajectory)?;
    Ok(TaskSceneRow {
        scene: scene.name.clone(),
        task: task_spec.name.clone(),
        frames: trajectory.frames,
        segments: source
            .segments
            .iter()
            .map(|s| format!("{:?} {}..{}", s.kind, s.frames.start, s.frames.end))
            .collect(),
        unretargeted_frames,
        truth_done,
        source_done,
        measured: verdicts.into_iter().map(|v| v.measured).collect(),
        moved_done,
        target_error,
        target_scale_error,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The reconstructed target against the truth: distance of the mesh origins in the camera
/// frame (in-the-wild worlds differ; the camera is shared) and the relative scale error.
fn target_errors(truth: &CaptureTruth, trajectory: &crate::recon::Trajectory) -> Result<(f64, f64)> {
    let (Some(t), Some(fitted)) = (&truth.target, &trajectory.target) else {
        return Err(Error::InvalidValue { what: "target".into(), problem: "missing from truth or trajectory".into() });
    };
    let cam_T_world_truth = crate::geom::pose_from_rows(&truth.world_t_cam).inverse();
    let true_cam_T_mesh = cam_T_world_truth
        * crate::geom::pose_from_rows(&t.world_t_target)
        * crate::geom::pose_from_rows(&t.target_t_mesh);
    let cam_T_mesh = trajectory.world_T_cam.inverse() * fitted.world_T_target();
    Ok(((cam_T_mesh.translation - true_cam_T_mesh.translation).length(), fitted.scale / t.mesh_scale - 1.0))
}

/// Every scene of `scenes` through [`evaluate`] (reconstructed with `recon`); `progress(row)`
/// after each. The first error stops the run. A scene evaluated before into `work` by this
/// build with the same inputs is kept ([`crate::io::resume`]), so a stopped run finishes the
/// rest.
pub fn evaluate_all(
    backend: &Backend,
    scenes: &[Scene],
    hand: &str,
    work: &Path,
    recon: &crate::recon::ReconOptions,
    mut progress: impl FnMut(&TaskSceneRow),
) -> Result<Vec<TaskSceneRow>> {
    scenes
        .iter()
        .map(|scene| {
            // A scene finished before by this build with the same inputs is kept (`task_row.json`).
            let options = SourceOptions::default();
            let inputs = serde_json::json!({
                "scene": scene,
                "hand": hand,
                "options": format!("{options:?}"),
                "recon": recon,
                "backend": backend.adapter_name(),
            });
            let record = work.join(&scene.name).join("task_row.json");
            let (row, _) =
                crate::io::resume(&record, &inputs, || evaluate(backend, scene, hand, work, &options, recon))?;
            progress(&row);
            Ok(row)
        })
        .collect()
}

/// How [`demos_for_scene`] makes a task scene's demonstrations.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct SceneDemos {
    /// Demonstrations.
    pub n: usize,
    /// Half range of the grasped object's (and the target's) placement in x and y, m.
    pub range: f64,
    /// Half range of their turn about gravity, degrees.
    pub yaw_range_deg: f64,
    /// Points per cloud: object, target, hand.
    pub points: [usize; 3],
    /// Seed of the placements and the clouds.
    pub seed: u64,
    /// The action form.
    pub actions: super::ActionForm,
}

/// DemoGen on a task scene as [`evaluate`] leaves it in `folder` (`capture`, `trajectory`,
/// `robot`): the source with its reconstructed target, the scene's task stated in the
/// reconstruction's frames, `settings.n` random placements (DemoGen's stepped planner; the
/// ranges narrowed where an object would leave the table, [`super::PlacementRange::on_table`]), written
/// with the source record as a zarr dataset at `output`. Errors: a folder without those
/// stages' files, a trajectory without a reconstructed target, [`super::generate`]'s.
pub fn demos_for_scene(
    backend: &Backend,
    folder: &Path,
    hand: &str,
    settings: &SceneDemos,
    output: &Path,
) -> Result<super::GenerateReport> {
    use super::{GenerateOptions, PlacementRange, Planner, Sampling, record::DemoSetup};
    let video = crate::recon::Trajectory::read(&folder.join("trajectory"))?;
    let robot = crate::retarget::RobotTrajectory::read(&folder.join("robot"))?;
    let side_hand = crate::retarget::hand_for_trajectory(hand, video.hand_side)?;
    let fitted = video.target.as_ref().ok_or_else(|| Error::InvalidValue {
        what: format!("trajectory {}", folder.join("trajectory").display()),
        problem: "no target was reconstructed".into(),
    })?;
    let target = TargetObject { mesh: fitted.mesh.clone(), world_T_target: fitted.world_T_target() };
    let [object_points, target_points, hand_points] = settings.points;
    let options =
        SourceOptions { object_points, target_points, hand_points, seed: settings.seed, ..Default::default() };
    let (source, _) = source::from_video(&side_hand.hand.model, &video, &robot, Some(&target), &options)?;
    let task = Task::for_capture(&folder.join("capture"), &video)?;
    let table = super::Table::default();
    let (object_pivot, target_pivot) = source.pivots();
    let half_yaw = settings.yaw_range_deg.to_radians();
    let object_range = PlacementRange::on_table(object_pivot, settings.range, half_yaw, &table);
    let target_range = PlacementRange::on_table(target_pivot.unwrap_or(object_pivot), settings.range, half_yaw, &table);
    let placements = super::placements(
        &source,
        &object_range,
        &target_range,
        settings.n,
        Sampling::Random { seed: settings.seed },
        &table,
    )?;
    let setup = DemoSetup { hand: hand.to_string(), side: video.hand_side, object_range, target_range };
    let options = GenerateOptions {
        planner: Planner::Stepped { vertical_step: 0.015 },
        actions: settings.actions,
        zstd_level: 1,
        task: Some(task),
        setup: Some(setup),
    };
    super::generate(backend, &source, &placements, &options, output, |_, _| {})
}

/// A Markdown table of `rows`.
pub fn table(rows: &[TaskSceneRow]) -> String {
    let yes = |b: bool| (if b { "yes" } else { "no" }).to_string();
    let mut table = crate::table::Table::new([
        "scene",
        "task",
        "frames",
        "truth",
        "source",
        "moved ±10 cm (+x −x +y −y)",
        "measured on the source",
        "target error mm",
        "target scale %",
    ]);
    for r in rows {
        let moved: Vec<&str> = r.moved_done.iter().map(|d| if *d { "done" } else { "not" }).collect();
        table.row([
            r.scene.clone(),
            r.task.clone(),
            r.frames.to_string(),
            yes(r.truth_done),
            yes(r.source_done),
            moved.join(" "),
            r.measured.join("; "),
            format!("{:.1}", 1e3 * r.target_error),
            format!("{:+.1}", 100.0 * r.target_scale_error),
        ]);
    }
    table.legend("truth, source: the task is done on the true and on the reconstructed source; moved: with the target moved 10 cm each way (a pass is done on the source and not when moved)");
    let passing = rows.iter().filter(|r| r.passes()).count();
    format!("{table}\n{passing} of {} task scenes pass (done on the source, not with the target moved)\n", rows.len())
}
