//! `vm-engine run`: the whole pipeline in one command, into one run folder, with its report.
//!
//! The stages, each a folder of the run with its record in `stages/` ([`stages`] says when a
//! stage is skipped and what a failure does):
//!
//! | stage | reads | does |
//! | --- | --- | --- |
//! | `capture_check` | the user's captures | checks every capture bundle, digests its files |
//! | `grasp_chain` | the grasp scenes | per video: synth → reconstruct → retarget → ContactOpt → grasp at t2 → disturbance check ([`crate::sim::chain`]) |
//! | `capture_chain` | `capture_check` | the same chain on the user's captures |
//! | `more_videos` | `grasp_chain` | ablation: more seeds of every scene whose grasp failed |
//! | `dro_train` | the chains | DRO on the chain's ContactOpt grasps that hold |
//! | `dro_grasps` | `dro_train` | grasps predicted for every object, judged by the protocol |
//! | `tasks` | the task scenes | synth → reconstruct → retarget → DemoGen source and task check |
//! | `demogen_SCENE` | `tasks` | one task's demonstrations (zarr) |
//! | `policy_SCENE` | `demogen_SCENE` | DP3 trained on one task's demos and rolled out |
//! | `demos_N` | `tasks` | ablation: the first task's policy on N demos |
//! | `gravity_off` | the scenes | ablation: the in-the-wild scenes reconstructed without gravity alignment |
//!
//! The report ([`report`]) is written after the stages, from their results, every time.

pub mod config;
pub mod report;
pub mod stages;
pub mod sweep;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use config::RunConfig;
use stages::Runner;

use crate::error::{Error, Result};
use crate::gpu::Backend;
use crate::sim::chain::{ChainOptions, ChainReport, ChainVideo};
use crate::synth::Scene;

/// The chain's results and where each video's files are.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ChainStage {
    /// The chain's report.
    pub report: ChainReport,
    /// Per video (in the report's order): its folder and the object it grasps (a bundled name,
    /// or the reconstructed mesh file of a user's capture).
    pub videos: Vec<(PathBuf, String)>,
}

/// The more-videos ablation: per scene whose first videos' grasp all failed, whether one of the
/// extra videos' grasps holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MoreVideos {
    /// Scenes of the chain.
    pub scenes: usize,
    /// Scenes whose `contactopt` grasp held in one of the first videos.
    pub held_first: usize,
    /// Per failed scene: its name and, per extra video, whether its grasp held.
    pub retried: Vec<(String, Vec<bool>)>,
    /// Scenes with a holding grasp among the first videos and the extra ones.
    pub held_with_more: usize,
    /// The extra videos.
    pub videos: Vec<ChainVideo>,
}

/// The gravity ablation: the in-the-wild scenes reconstructed without gravity alignment.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GravityOff {
    /// The in-the-wild grasp scenes through the chain so (their rates beside the main run's).
    pub grasps: Option<ChainReport>,
    /// The in-the-wild task scenes so.
    pub tasks: Vec<crate::demogen::scenes::TaskSceneRow>,
}

/// DRO's training.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DroTrained {
    /// The model folder.
    pub model: PathBuf,
    /// The grasp files trained on.
    pub files: Vec<PathBuf>,
    /// Grasps trained on.
    pub grasps: usize,
    /// Optimiser steps.
    pub steps: u64,
    /// Per epoch: mean loss and mean matrix L1 (m).
    pub history: Vec<[f64; 2]>,
}

/// DRO's predicted grasps, judged.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DroGrasps {
    /// The predicted grasp set.
    pub grasps: PathBuf,
    /// Per object its trials and successes.
    pub rates: Vec<crate::sim::eval::ObjectRate>,
    /// Successes over trials.
    pub rate: f64,
}

/// The task scenes through the chain.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TasksStage {
    /// Where every scene's folders are (`work/SCENE/{capture,trajectory,robot}`).
    pub work: PathBuf,
    /// One row per scene.
    pub rows: Vec<crate::demogen::scenes::TaskSceneRow>,
}

/// One task's demonstrations.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TaskDemos {
    /// Scene name.
    pub scene: String,
    /// The zarr dataset.
    pub zarr: PathBuf,
    /// What DemoGen did.
    pub generated: crate::demogen::GenerateReport,
}

/// One trained, rolled-out policy.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PolicyResult {
    /// Scene name.
    pub scene: String,
    /// Demonstrations trained on.
    pub demos: usize,
    /// The policy folder.
    pub policy: PathBuf,
    /// Training steps.
    pub steps: u64,
    /// Mean training loss of the last steps.
    pub final_loss: f64,
    /// Training loss every checkpoint: `(step, mean loss)`.
    pub history: Vec<(u64, f64)>,
    /// One row per rollout placement.
    pub rollouts: Vec<crate::policy::eval::EvalRow>,
    /// Rollouts that did the task.
    pub successes: usize,
    /// The picture of the rollouts seen from above.
    pub picture: Option<PathBuf>,
}

/// Everything a run produced, stage by stage (`None`: the stage did not run or failed).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Results {
    /// The grasp chain on the synthesised scenes.
    pub grasp_chain: Option<ChainStage>,
    /// The grasp chain on the user's captures.
    pub capture_chain: Option<ChainStage>,
    /// The more-videos ablation.
    pub more_videos: Option<MoreVideos>,
    /// The gravity ablation.
    pub gravity_off: Option<GravityOff>,
    /// DRO's training.
    pub dro_train: Option<DroTrained>,
    /// DRO's judged predictions.
    pub dro_grasps: Option<DroGrasps>,
    /// The task scenes.
    pub tasks: Option<TasksStage>,
    /// Every task's demonstrations (those whose stage succeeded).
    pub demogen: Vec<TaskDemos>,
    /// One policy per task.
    pub policies: Vec<PolicyResult>,
    /// The demo-count ablation: the first task's policy per count (the main count's included).
    pub demo_counts: Vec<PolicyResult>,
}

/// A stage's error for scenes of the config that could not be found (found before the stage,
/// reported by it, so that the stages that need no scenes still run).
fn scenes_error(e: &Error) -> Error {
    Error::InvalidValue { what: "scenes of the config".into(), problem: e.to_string() }
}

/// The scenes a section names: `"bundled"` expands to `bundled()`.
fn scenes_of(entries: &[String], bundled: fn() -> Result<Vec<Scene>>) -> Result<Vec<Scene>> {
    let mut scenes = Vec::new();
    for entry in entries {
        if entry == config::BUNDLED {
            scenes.extend(bundled()?);
        } else {
            scenes.push(Scene::find(entry)?);
        }
    }
    Ok(scenes)
}

/// Runs the pipeline of `config` into the run folder `out` on `backend` (kernels; DRO and DP3
/// train on burn's device for it), `log` told of every stage. Returns every stage's result and
/// the stage reports; the report files are [`report::write`]'s. Errors: only a run folder that
/// cannot be made or a hand or protocol that cannot be loaded; a stage's failure is in its
/// report, and the stages that do not need it still run.
pub fn run(
    backend: &Backend,
    config: &RunConfig,
    out: &Path,
    shared: Vec<PathBuf>,
    log: Box<dyn FnMut(&str)>,
) -> Result<(Results, Vec<stages::StageReport>)> {
    let mut runner = Runner::new(out)?;
    runner.shared = shared;
    runner.log = log;
    let mut results = Results::default();
    let grasps = &config.grasps;
    // Found once (read from disk) for the main stages and the gravity ablation; an error is the
    // failure of the stages that need them.
    let grasp_scenes = scenes_of(&grasps.scenes, Scene::bundled_grasps);
    let task_scenes = scenes_of(&config.tasks.scenes, Scene::bundled_tasks);
    if grasps.enabled {
        let hand = crate::robot::Hand::find(&grasps.hand)?;
        let chain_options = |work: PathBuf| chain_options(config, work, crate::recon::ReconOptions::default());
        let scenes = &grasp_scenes;
        let settings = serde_json::json!({ "grasps": grasps, "scenes": scenes.as_ref().ok() });
        if !grasps.scenes.is_empty() {
            results.grasp_chain = runner.stage("grasp_chain", &[], &settings, |folder| {
                let scenes = scenes.as_ref().map_err(scenes_error)?;
                let options = chain_options(folder.join("videos"))?;
                let progress =
                    crate::progress::Progress::new("grasp chain", (scenes.len() * grasps.seeds) as u64, "videos");
                let report =
                    crate::sim::chain::evaluate_chain(backend, &hand, &grasps.hand, scenes, &options, &mut |_| {
                        progress.inc(1);
                    })?;
                let videos = report
                    .videos
                    .iter()
                    .map(|v| {
                        let dir = crate::sim::chain::video_dir(&options.work, &v.scene, &grasps.hand, v.seed);
                        let object = scenes.iter().find(|s| s.name == v.scene).map(|s| s.object.name.clone());
                        (dir, object.unwrap_or_else(|| v.object.clone()))
                    })
                    .collect();
                Ok(ChainStage { report, videos })
            });
        }
        if !grasps.captures.is_empty() {
            let digests = runner.stage("capture_check", &[], &grasps.captures, |_| {
                grasps
                    .captures
                    .iter()
                    .map(|dir| {
                        let checked = crate::capture::check(dir)?;
                        if !checked.problems.is_empty() {
                            return Err(Error::InvalidValue {
                                what: format!("capture {}", dir.display()),
                                problem: checked
                                    .problems
                                    .iter()
                                    .map(ToString::to_string)
                                    .collect::<Vec<_>>()
                                    .join("; "),
                            });
                        }
                        Ok((dir.clone(), crate::io::folder_digest(dir)?))
                    })
                    .collect::<Result<Vec<(PathBuf, String)>>>()
            });
            let settings = serde_json::json!({ "grasps": grasps, "digests": digests });
            results.capture_chain = runner.stage("capture_chain", &["capture_check"], &settings, |folder| {
                let options = chain_options(folder.join("videos"))?;
                let progress = crate::progress::Progress::new("capture chain", grasps.captures.len() as u64, "videos");
                let videos = crate::sim::chain::evaluate_captures(
                    backend,
                    &hand,
                    &grasps.hand,
                    &grasps.captures,
                    &options,
                    &mut |_| progress.inc(1),
                )?;
                let report = crate::sim::chain::summarise(&grasps.hand, &options.protocol.name, videos);
                // Each capture's reconstructed mesh under the capture's name: every trajectory
                // calls its mesh object.obj, and grasp sets know objects by file stem.
                let objects = folder.join("objects");
                std::fs::create_dir_all(&objects).map_err(|e| Error::io(&objects, e))?;
                let videos = report
                    .videos
                    .iter()
                    .map(|v| {
                        let dir = crate::sim::chain::capture_video_dir(&options.work, &v.scene, &grasps.hand);
                        let mesh = crate::recon::Trajectory::object_mesh_path(&dir.join("trajectory"));
                        let named = objects.join(format!("{}.obj", v.scene));
                        let bytes = std::fs::read(&mesh).map_err(|e| Error::io(&mesh, e))?;
                        crate::io::write_atomically(&named, &bytes)?;
                        Ok((dir, named.display().to_string()))
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(ChainStage { report, videos })
            });
        }
        if config.ablations.more_videos > 0
            && let Some(chain) = &results.grasp_chain
        {
            let settings = serde_json::json!({ "grasps": grasps, "more_videos": config.ablations.more_videos });
            results.more_videos = runner.stage("more_videos", &["grasp_chain"], &settings, |folder| {
                let scenes = grasp_scenes.as_ref().map_err(scenes_error)?;
                more_videos(backend, &hand, config, scenes, chain, &chain_options(folder.join("videos"))?)
            });
        }
        #[cfg(feature = "learn")]
        if config.dro.enabled {
            learned::dro(&mut runner, backend, config, &mut results);
        }
    }
    if config.tasks.enabled {
        let scenes = &task_scenes;
        let settings = serde_json::json!({ "hand": config.tasks.hand, "scenes": scenes.as_ref().ok() });
        results.tasks = runner.stage("tasks", &[], &settings, |folder| {
            let scenes = scenes.as_ref().map_err(scenes_error)?;
            let work = folder.join("scenes");
            let progress = crate::progress::Progress::new("tasks", scenes.len() as u64, "scenes");
            let rows = crate::demogen::scenes::evaluate_all(
                backend,
                scenes,
                &config.tasks.hand,
                &work,
                &Default::default(),
                |_| {
                    progress.inc(1);
                },
            )?;
            Ok(TasksStage { work, rows })
        });
        let settings = serde_json::json!({ "tasks": config.tasks, "seed": config.seed });
        match &results.tasks {
            Some(tasks) => {
                for row in &tasks.rows {
                    let name = format!("demogen_{}", row.scene);
                    if let Some(demos) = runner.stage(&name, &["tasks"], &settings, |folder| {
                        let zarr = folder.join(format!("{}.zarr", row.scene));
                        let folder = tasks.work.join(&row.scene);
                        let generated = scene_demos(backend, config, &folder, config.tasks.demos, &zarr)?;
                        Ok(TaskDemos { scene: row.scene.clone(), zarr, generated })
                    }) {
                        results.demogen.push(demos);
                    }
                }
            }
            None => {
                runner.block("demogen", "tasks");
            }
        }
        #[cfg(feature = "learn")]
        if config.policy.enabled {
            learned::policies(&mut runner, backend, config, &mut results);
        }
    }
    if config.ablations.gravity {
        let wild = |enabled: bool, scenes: &Result<Vec<Scene>>| match (enabled, scenes) {
            (false, _) => Ok(Vec::new()),
            (true, Ok(scenes)) => Ok(in_the_wild(scenes)),
            (true, Err(e)) => Err(scenes_error(e)),
        };
        let (grasps, tasks) = (wild(grasps.enabled, &grasp_scenes), wild(config.tasks.enabled, &task_scenes));
        results.gravity_off = gravity_off(&mut runner, backend, config, grasps, tasks);
    }
    Ok((results, runner.stages))
}

/// The grasp chain's options of `config`, writing into `work`, reconstructing with `recon`.
fn chain_options(config: &RunConfig, work: PathBuf, recon: crate::recon::ReconOptions) -> Result<ChainOptions> {
    let grasps = &config.grasps;
    Ok(ChainOptions {
        seeds: grasps.seeds,
        protocol: crate::sim::Protocol::find(&grasps.protocol)?,
        contactopt: crate::contactopt::ContactOptOptions {
            iterations: grasps.contactopt_iterations,
            restarts: grasps.contactopt_restarts,
            ..Default::default()
        },
        work,
        recon,
    })
}

/// The in-the-wild scenes among `scenes`.
fn in_the_wild(scenes: &[Scene]) -> Vec<Scene> {
    scenes.iter().filter(|s| s.camera.kind == crate::synth::scene::CameraKind::InTheWild).cloned().collect()
}

/// The gravity ablation's stage: the in-the-wild grasp scenes (`grasp_scenes`) through the
/// chain and the in-the-wild task scenes (`task_scenes`) through theirs, reconstructed in the
/// camera's levelled frame.
fn gravity_off(
    runner: &mut Runner,
    backend: &Backend,
    config: &RunConfig,
    grasp_scenes: Result<Vec<Scene>>,
    task_scenes: Result<Vec<Scene>>,
) -> Option<GravityOff> {
    let recon = crate::recon::ReconOptions { gravity_align: false, ..Default::default() };
    let settings = serde_json::json!({
        "grasps": config.grasps, "tasks_hand": config.tasks.hand, "recon": recon,
        "grasp_scenes": grasp_scenes.as_ref().ok(), "task_scenes": task_scenes.as_ref().ok(),
    });
    runner.stage("gravity_off", &[], &settings, |folder| {
        let (grasp_scenes, task_scenes) = (&grasp_scenes?, &task_scenes?);
        let grasps = if grasp_scenes.is_empty() {
            None
        } else {
            let hand = crate::robot::Hand::find(&config.grasps.hand)?;
            let options = chain_options(config, folder.join("grasps"), recon.clone())?;
            let progress = crate::progress::Progress::new(
                "gravity off: grasps",
                (grasp_scenes.len() * options.seeds) as u64,
                "videos",
            );
            Some(crate::sim::chain::evaluate_chain(
                backend,
                &hand,
                &config.grasps.hand,
                grasp_scenes,
                &options,
                &mut |_| {
                    progress.inc(1);
                },
            )?)
        };
        let progress = crate::progress::Progress::new("gravity off: tasks", task_scenes.len() as u64, "scenes");
        let tasks = crate::demogen::scenes::evaluate_all(
            backend,
            task_scenes,
            &config.tasks.hand,
            &folder.join("tasks"),
            &recon,
            |_| {
                progress.inc(1);
            },
        )?;
        Ok(GravityOff { grasps, tasks })
    })
}

/// DemoGen's settings of a run for `n` demos of the task scene in `folder`, into `zarr`.
fn scene_demos(
    backend: &Backend,
    config: &RunConfig,
    folder: &Path,
    n: usize,
    zarr: &Path,
) -> Result<crate::demogen::GenerateReport> {
    let settings = crate::demogen::scenes::SceneDemos {
        n,
        range: config.tasks.range,
        yaw_range_deg: config.tasks.yaw_range_deg,
        points: config.tasks.points,
        seed: config.seed,
        // Absolute actions: a delta policy's errors carry from step to step (policy tests).
        actions: crate::demogen::ActionForm::Absolute,
    };
    crate::demogen::scenes::demos_for_scene(backend, folder, &config.tasks.hand, &settings, zarr)
}

/// Whether a video's `contactopt` grasp held.
fn held(video: &ChainVideo) -> bool {
    matches!(video.variants.get("contactopt"), Some(Ok(r)) if r.success)
}

/// The more-videos ablation: `config.ablations.more_videos` more seeds of every scene of `chain`
/// (of `scenes`, the scenes it ran) none of whose videos' `contactopt` grasp held.
fn more_videos(
    backend: &Backend,
    hand: &crate::robot::Hand,
    config: &RunConfig,
    scenes: &[Scene],
    chain: &ChainStage,
    options: &ChainOptions,
) -> Result<MoreVideos> {
    let mut by_scene: BTreeMap<&str, bool> = BTreeMap::new();
    for video in &chain.report.videos {
        *by_scene.entry(&video.scene).or_default() |= held(video);
    }
    // The scene itself, not found again by name: a scene given as a file has no bundled name.
    let failed: Vec<Scene> = scenes
        .iter()
        .filter(|scene| by_scene.get(scene.name.as_str()) == Some(&false))
        .map(|scene| Scene { seed: scene.seed + config.grasps.seeds as u64, ..scene.clone() })
        .collect();
    let options = ChainOptions { seeds: config.ablations.more_videos, ..options.clone() };
    let progress = crate::progress::Progress::new("more videos", (failed.len() * options.seeds) as u64, "videos");
    let report = crate::sim::chain::evaluate_chain(backend, hand, &config.grasps.hand, &failed, &options, &mut |_| {
        progress.inc(1);
    })?;
    let retried: Vec<(String, Vec<bool>)> = failed
        .iter()
        .map(|scene| (scene.name.clone(), report.videos.iter().filter(|v| v.scene == scene.name).map(held).collect()))
        .collect();
    let held_first = by_scene.values().filter(|h| **h).count();
    let recovered = retried.iter().filter(|(_, held)| held.iter().any(|h| *h)).count();
    Ok(MoreVideos {
        scenes: by_scene.len(),
        held_first,
        retried,
        held_with_more: held_first + recovered,
        videos: report.videos,
    })
}

/// The learned stages (burn): DRO and DP3.
#[cfg(feature = "learn")]
mod learned {
    use super::*;

    /// DRO trained on the chains' held ContactOpt grasps, then its predictions judged.
    pub(super) fn dro(runner: &mut Runner, backend: &Backend, config: &RunConfig, results: &mut Results) {
        use crate::dro::model::{
            DroModel, Schedule, TrainOptions, burn_device, objects_for_prediction, predict, train,
        };
        let chains: Vec<&ChainStage> = [&results.grasp_chain, &results.capture_chain].into_iter().flatten().collect();
        let needs: Vec<&str> = [("grasp_chain", &results.grasp_chain), ("capture_chain", &results.capture_chain)]
            .into_iter()
            .filter(|(_, r)| r.is_some())
            .map(|(n, _)| n)
            .collect();
        if needs.is_empty() {
            runner.block("dro_train", if config.grasps.captures.is_empty() { "grasp_chain" } else { "capture_chain" });
            return;
        }
        let (device, _) = burn_device(backend);
        let dro = &config.dro;
        let mut objects: Vec<String> = Vec::new();
        let mut files = Vec::new();
        for chain in &chains {
            for (video, (dir, object)) in chain.report.videos.iter().zip(&chain.videos) {
                if held(video) {
                    files.push(dir.join("grasps.json"));
                }
                if !objects.contains(object) {
                    objects.push(object.clone());
                }
            }
        }
        let settings =
            serde_json::json!({ "dro": dro, "hand": config.grasps.hand, "seed": config.seed, "files": files });
        let trained = runner.stage("dro_train", &needs, &settings, |folder| {
            if files.is_empty() {
                return Err(Error::Empty { what: "held ContactOpt grasps of the chain to train DRO on".into() });
            }
            let model = folder.join("model");
            // From scratch on every run of the stage: a result that does not depend on where an
            // earlier run was stopped.
            if model.exists() {
                std::fs::remove_dir_all(&model).map_err(|e| Error::io(&model, e))?;
            }
            let mut net =
                if dro.small { crate::dro::net::DroConfig::small() } else { crate::dro::net::DroConfig::full() };
            net.robot_input = crate::dro::net::RobotInput::Wrist;
            let labels = vec!["contactopt".to_string()];
            let dataset = crate::dro::data::GraspDataset::from_files(
                &files,
                &config.grasps.hand,
                net.points,
                config.seed,
                &labels,
            )?;
            let schedule = if dro.schedule == "cosine" { Schedule::Cosine } else { Schedule::Constant };
            let options = TrainOptions {
                config: net,
                epochs: dro.epochs,
                batch: dro.batch,
                learning_rate: dro.learning_rate,
                schedule,
                seed: config.seed,
            };
            let progress = crate::progress::Progress::new("dro train", dro.epochs as u64, "epochs");
            let info = train(&dataset, &files, &model, &options, &device, |epoch, _, _, _| {
                progress.set_position(epoch as u64);
            })?;
            Ok(DroTrained {
                model,
                files: files.clone(),
                grasps: dataset.grasps.len(),
                steps: info.steps,
                history: info.history,
            })
        });
        let Some(trained) = trained else {
            runner.block("dro_grasps", "dro_train");
            return;
        };
        let settings = serde_json::json!({ "dro": dro, "objects": objects, "protocol": config.grasps.protocol });
        results.dro_grasps = runner.stage("dro_grasps", &["dro_train"], &settings, |folder| {
            let model = DroModel::read(&trained.model, &device)?;
            let surfaces = objects_for_prediction(&objects, config.seed)?;
            let (set, _) = predict(&model, backend, &surfaces, dro.grasps_per_object, 8, config.seed)?;
            let path = folder.join("predicted.json");
            set.write(&path)?;
            let (hand, _) = crate::robot::Hand::find(&config.grasps.hand)?.for_hand_named(&set.hand);
            let sim_hand = crate::sim::SimHand::new(&hand.model, &hand.closing, crate::sim::CONTACT_POINTS)?;
            let protocol = crate::sim::Protocol::find(&config.grasps.protocol)?;
            // The set names its mesh files itself; bundled names are found by it.
            let loaded = crate::sim::eval::resolve_objects(&set, &path, &[])?;
            let (_, rates) = crate::sim::eval::evaluate(backend, &sim_hand, &loaded, &set, &path, &protocol, false)?;
            let (_, _, rate) = crate::sim::eval::overall(&rates);
            Ok(DroGrasps { grasps: path, rates, rate })
        });
        results.dro_train = Some(trained);
    }

    /// One policy per task (stage `policy_SCENE`), and the demo-count ablation on the first task.
    pub(super) fn policies(runner: &mut Runner, backend: &Backend, config: &RunConfig, results: &mut Results) {
        let demos = results.demogen.clone();
        for task in &demos {
            let name = format!("policy_{}", task.scene);
            let settings = serde_json::json!({ "policy": config.policy, "seed": config.seed });
            if let Some(result) = runner.stage(&name, &[&format!("demogen_{}", task.scene)], &settings, |folder| {
                train_and_roll_out(backend, config, &task.scene, &task.zarr, task.generated.demos, folder)
            }) {
                results.policies.push(result);
            }
        }
        let Some(first) = demos.first() else { return };
        for &count in &config.ablations.demo_counts {
            if count == config.tasks.demos {
                continue;
            }
            let name = format!("demos_{count}");
            let settings = serde_json::json!({ "policy": config.policy, "tasks": config.tasks, "seed": config.seed, "count": count, "scene": first.scene });
            let tasks = results.tasks.as_ref().map(|t| t.work.join(&first.scene));
            if let Some(result) = runner.stage(&name, &["tasks"], &settings, |folder| {
                let scene_folder = tasks.as_ref().ok_or_else(|| Error::Empty { what: "task scenes".into() })?;
                let zarr = folder.join(format!("{}.zarr", first.scene));
                let generated = scene_demos(backend, config, scene_folder, count, &zarr)?;
                train_and_roll_out(backend, config, &first.scene, &zarr, generated.demos, folder)
            }) {
                results.demo_counts.push(result);
            }
        }
        if config.ablations.demo_counts.is_empty() {
            return;
        }
        if let Some(main) = results.policies.iter().find(|p| p.scene == first.scene) {
            results.demo_counts.push(main.clone());
        }
        results.demo_counts.sort_by_key(|p| p.demos);
    }

    /// DP3 trained from scratch on the zarr `zarr` into `folder/policy`, then rolled out from
    /// `config.policy.placements` new placements; the picture is `folder/rollouts.png`.
    fn train_and_roll_out(
        backend: &Backend,
        config: &RunConfig,
        scene: &str,
        zarr: &Path,
        demos: usize,
        folder: &Path,
    ) -> Result<PolicyResult> {
        use crate::policy::net::UnetConfig;
        use crate::policy::train::{PolicyData, TrainOptions};
        use crate::policy::windows::Steps;
        let policy = &config.policy;
        let (device, _) = crate::dro::model::burn_device(backend);
        let dir = folder.join("policy");
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        let dataset = crate::demogen::zarr::read_dp3(zarr)?;
        let window = Steps { horizon: 8, n_obs_steps: 2, n_action_steps: 5 };
        let prepared = PolicyData::new(&dataset, &window)?;
        let (a, d) = (prepared.action_dim, prepared.state_dim);
        let mut net = match policy.size.as_str() {
            "simple" => UnetConfig::simple(a, d),
            "dp3" => UnetConfig::dp3(a, d),
            _ => UnetConfig::small(a, d),
        };
        net.n_obs_steps = window.n_obs_steps;
        let record = crate::demogen::record::SourceRecord::read(zarr)?;
        let options = TrainOptions {
            batch: policy.batch,
            learning_rate: policy.learning_rate,
            warmup: policy.warmup,
            seed: config.seed,
        };
        let checkpoint_every = (policy.steps / 4).max(1);
        let progress = crate::progress::Progress::new(&format!("policy {scene}"), policy.steps, "steps");
        let info = crate::policy::model::train(
            &prepared,
            &zarr.display().to_string(),
            net,
            options,
            policy.steps,
            checkpoint_every,
            &dir,
            Some(&record),
            &device,
            |step, _, _| progress.set_position(step),
        )?;
        drop(progress);
        let loaded = crate::policy::model::Policy::read(&dir, &device)?;
        let source = record.source()?;
        let task = record.task.clone().ok_or_else(|| Error::InvalidValue {
            what: format!("dataset {}", zarr.display()),
            problem: "generated without a task".into(),
        })?;
        let placements = crate::policy::eval::evaluation_placements(
            &source,
            &record.setup.object_range,
            &record.setup.target_range,
            policy.placements,
            config.seed + 1,
        )?;
        let evaluation = crate::policy::eval::evaluate(
            &loaded,
            &source,
            record.actions,
            record.planner,
            &task,
            &placements,
            config.seed + 1,
            backend,
        )?;
        let picture = folder.join("rollouts.png");
        let done: Vec<bool> = evaluation.rows.iter().map(|r| r.done).collect();
        crate::policy::rollout::rollout_png(&source, &evaluation.episodes, &done, &picture)?;
        Ok(PolicyResult {
            scene: scene.to_string(),
            demos,
            policy: dir,
            steps: info.step,
            final_loss: info.history.last().map_or(f64::NAN, |h| h.1),
            history: info.history,
            successes: evaluation.successes(),
            rollouts: evaluation.rows,
            picture: Some(picture),
        })
    }
}

#[cfg(test)]
mod tests;
