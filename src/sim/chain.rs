//! `vm-engine eval grasps`: the chain from a video to a robot grasp, run end to end on
//! synthesised scenes and judged by the disturbance protocol.
//!
//! For every scene and seed (independent sensor noise): `synth` makes the capture; the chain
//! then runs as a user would run it — `reconstruct`, `retarget` onto the robot hand, and the
//! grasp taken at t2 ([`super::video`]) — and each variant of the grasp goes through the
//! protocol:
//!
//! * `truth`: the synthetic person's true hand joints retargeted, on the true object mesh and
//!   pose, then robot-hand ContactOpt and the settled placement, as `contactopt` below: the same
//!   chain without reconstruction errors (an upper reference);
//! * `raw`: the reconstructed, retargeted grasp as it is (no contact step);
//! * `placed`: `raw` placed and settled ([`super::video::place_settled`]) without ContactOpt;
//! * `contactopt`: robot-hand ContactOpt on the retargeted joints of [t1, t2], then the settled
//!   placement; where the squeeze settles no placement of ContactOpt's joints, the retargeted
//!   joints' settled placement is taken (ContactOpt first, the raw joints second, as
//!   `grasps from-video --contactopt DIR --robot DIR` does);
//! * `human_contactopt`: the paper's order — ContactOpt on the reconstructed human hand over
//!   [t1, t2], its refined keypoints retargeted, then the settled placement (no robot-hand
//!   ContactOpt).
//!
//! Everything a video's chain writes stays in the work folder (capture, trajectory, robot and
//! ContactOpt folders, the grasp set with its results), so a user can look at any step.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::video::{JointSource, VideoPlacement, grasps_from_video};
use super::{Protocol, SimHand, TrialResult};
use crate::error::{Error, Result};
use crate::gpu::Backend;
use crate::recon::Trajectory;
use crate::robot::Hand;
use crate::synth::Scene;

/// The grasp variants, in table order.
pub const VARIANTS: [&str; 5] = ["truth", "raw", "placed", "contactopt", "human_contactopt"];

/// Settings of the chain evaluation.
#[derive(Clone, Debug)]
pub struct ChainOptions {
    /// Seeds per scene: seed `k` is the scene's own seed plus `k`.
    pub seeds: usize,
    /// The protocol that judges (and whose squeeze settles) the grasps.
    pub protocol: Protocol,
    /// ContactOpt on the robot hand.
    pub contactopt: crate::contactopt::ContactOptOptions,
    /// Folder the chain writes into (one folder per scene and seed).
    pub work: PathBuf,
    /// Reconstruction options.
    pub recon: crate::recon::ReconOptions,
}

/// One video through the chain.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct ChainVideo {
    /// Scene name.
    pub scene: String,
    /// The object's category (the table's rows).
    pub object: String,
    /// The seed.
    pub seed: u64,
    /// Seconds of the chain (reconstruct → grasps), synth excluded.
    pub seconds: f64,
    /// Per variant its trial, or the error that stopped its chain.
    pub variants: BTreeMap<String, std::result::Result<TrialResult, String>>,
}

/// One row of the table: an object category over its scenes and seeds.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct ChainRow {
    /// Object category.
    pub object: String,
    /// Videos (scenes × seeds).
    pub trials: usize,
    /// Success rate per variant, 0…1 (a variant whose chain failed counts as a failure).
    pub rates: BTreeMap<String, f64>,
}

/// The whole evaluation.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct ChainReport {
    /// The robot hand.
    pub hand: String,
    /// The protocol's name.
    pub protocol: String,
    /// One row per object category.
    pub rows: Vec<ChainRow>,
    /// Success rate per variant over every video.
    pub overall: BTreeMap<String, f64>,
    /// Mean seconds of the chain per video (synth excluded).
    pub seconds_per_video: f64,
    /// Every video.
    pub videos: Vec<ChainVideo>,
}

/// Retargets the hand joints of the trajectory folder `trajectory` onto `hand` (position mode,
/// the suggested scaling) into the robot trajectory folder `out`.
fn retarget(hand: &Hand, trajectory: &Path, out: &Path) -> Result<()> {
    use crate::retarget::{RetargetOptions, Retargeter};
    let trajectory = Trajectory::read(trajectory)?;
    let scaling = Retargeter::suggested_scaling(hand)?;
    let solver = Retargeter::for_hand(hand, RetargetOptions { scaling_factor: scaling, ..Default::default() })?;
    crate::retarget::retarget_trajectory(&solver, &trajectory)?.write(out)
}

/// Robot-hand ContactOpt (rigid-hand preset with `options`' schedule) on [t1, t2] of
/// `trajectory` with the retargeted joints of `robot`, into `out`.
fn robot_contactopt(
    hand: &Hand,
    trajectory: &Path,
    robot: &Path,
    out: &Path,
    options: &crate::contactopt::ContactOptOptions,
) -> Result<()> {
    use crate::contactopt::{TargetSource, TrajectoryHand, refine_trajectory};
    let joints = crate::retarget::RobotTrajectory::read(robot)?;
    refine_trajectory(
        &Backend::Cpu,
        &Trajectory::read(trajectory)?,
        TrajectoryHand::Robot { model: &hand.model, joints: &joints },
        options,
        &TargetSource::Estimate { reach: 0.01 },
    )?
    .write(out)
}

/// The paper's order: ContactOpt on the reconstructed *human* hand of `trajectory` over
/// [t1, t2] (into `dir/human_contactopt`), its refined keypoints written into a copy of the
/// trajectory (`dir/human_opt_trajectory`, the other frames as they were), retargeted onto
/// `hand` (`dir/human_opt_robot`). Returns the copied trajectory folder.
fn human_contactopt_then_retarget(
    hand: &Hand,
    trajectory: &Path,
    dir: &Path,
    options: &crate::contactopt::ContactOptOptions,
) -> Result<PathBuf> {
    use crate::contactopt::{TargetSource, TrajectoryHand, refine_trajectory};
    let mut copy = Trajectory::read(trajectory)?;
    let refined = refine_trajectory(
        &Backend::Cpu,
        &copy,
        TrajectoryHand::Human,
        options,
        &TargetSource::Estimate { reach: 0.01 },
    )?;
    refined.write(&dir.join("human_contactopt"))?;
    let human = copy.human()?;
    let cam_T_world = copy.world_T_cam.inverse();
    for frame in copy.grasp_segment() {
        if let Some(q) = refined.q_at(frame) {
            let joints: [glam::DVec3; 21] = human.keypoints(q);
            // As the folder stores them (f32): the copy reads back what it holds.
            let joints = joints.map(|p| p.as_vec3().as_dvec3());
            copy.hand_world[frame] = Some(joints);
            copy.per_frame[frame].hand_cam = Some(joints.map(|p| cam_T_world.transform_point3(p)));
        }
    }
    let out = dir.join("human_opt_trajectory");
    copy.write(&out)?;
    retarget(hand, &out, &dir.join("human_opt_robot"))?;
    Ok(out)
}

/// The chain on the capture in `capture`, as a user runs it, writing into `dir`: reconstruct
/// (`dir/trajectory`), retarget (`dir/robot`), robot-hand ContactOpt (`dir/contactopt`), and the
/// grasp at t2 of the `raw`, `placed` and `contactopt` variants (module doc), their meshes named
/// relative to `grasp_file`. A step that fails leaves its error in the variants it stops.
pub fn chain_from_capture(
    backend: &Backend,
    hand: &Hand,
    sim_hand: &SimHand,
    capture: &Path,
    dir: &Path,
    grasp_file: &Path,
    options: &ChainOptions,
) -> BTreeMap<String, std::result::Result<super::grasps::GraspRecord, String>> {
    let settle = VideoPlacement::Settle(options.protocol.clone());
    let take = |trajectory: &Path, joints: &[JointSource], placement: &VideoPlacement| {
        grasps_from_video(sim_hand, trajectory, joints, None, placement, "recon", grasp_file)
            .map(|mut e| e.remove(0).record)
    };
    let mut entries = BTreeMap::new();
    let recon = dir.join("trajectory");
    let reconstructed = crate::recon::reconstruct(backend, capture, &options.recon)
        .and_then(|t| t.write(&recon))
        .and_then(|()| retarget(hand, &recon, &dir.join("robot")));
    match reconstructed {
        Ok(()) => {
            let robot = JointSource::read_retargeted(&dir.join("robot")).map_err(|e| e.to_string());
            let with_robot = |sources: &dyn Fn(&JointSource) -> Result<Vec<JointSource>>,
                              placement: &VideoPlacement|
             -> std::result::Result<super::grasps::GraspRecord, String> {
                let robot = robot.as_ref().map_err(Clone::clone)?;
                sources(robot).and_then(|s| take(&recon, &s, placement)).map_err(|e| e.to_string())
            };
            entries.insert("raw".into(), with_robot(&|r| Ok(vec![r.clone()]), &VideoPlacement::AsIs));
            entries.insert("placed".into(), with_robot(&|r| Ok(vec![r.clone()]), &settle));
            let refined =
                robot_contactopt(hand, &recon, &dir.join("robot"), &dir.join("contactopt"), &options.contactopt)
                    .map_err(|e| e.to_string())
                    .and_then(|()| {
                        with_robot(
                            &|r| Ok(vec![JointSource::read_contactopt(&dir.join("contactopt"))?, r.clone()]),
                            &settle,
                        )
                    });
            entries.insert("contactopt".into(), refined);
            // The copied trajectory's mesh is the reconstruction's: the entry names that one, so
            // that the set names one mesh per object (as `GraspSet::read` requires).
            let human_first = human_contactopt_then_retarget(hand, &recon, dir, &options.contactopt)
                .and_then(|out| take(&out, &[JointSource::read_retargeted(&dir.join("human_opt_robot"))?], &settle))
                .and_then(|mut record| {
                    let base = grasp_file.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
                    record.mesh = Some(super::video::relative_path(&Trajectory::object_mesh_path(&recon), base)?);
                    Ok(record)
                });
            entries.insert("human_contactopt".into(), human_first.map_err(|e| e.to_string()));
        }
        Err(e) => {
            for variant in &VARIANTS[1..] {
                entries.insert(variant.to_string(), Err(e.to_string()));
            }
        }
    }
    entries
}

/// The robot hand of one side: the model, its name in grasp files, its simulator hand.
struct SideHand<'a> {
    hand: &'a Hand,
    name: &'a str,
    sim: SimHand<'a>,
}

/// `hand` (named `hand_name`) for a human hand of side `left`: the mirror image of the other
/// side's hand ([`Hand::for_side`]), then named `NAME_left` or `NAME_right`.
fn hand_of_side(hand: &Hand, hand_name: &str, left: bool) -> (Hand, String) {
    let (chosen, mirrored) = hand.for_side(left);
    let name =
        if mirrored { format!("{hand_name}_{}", if left { "left" } else { "right" }) } else { hand_name.to_string() };
    (chosen, name)
}

/// The right and the left hand of `sides` (from [`hand_of_side`]) with their simulator hands;
/// index with `usize::from(left)`.
fn side_hands(sides: &[(Hand, String); 2]) -> Result<Vec<SideHand<'_>>> {
    sides
        .iter()
        .map(|(hand, name)| {
            Ok(SideHand { hand, name, sim: SimHand::new(&hand.model, &hand.closing, super::CONTACT_POINTS)? })
        })
        .collect()
}

/// One video of `scene` at seed `seed` through the chain, in `dir`, on the robot hand of the
/// scene's side: synthesised into `dir/capture`, then [`judge_capture`] with the truth variant.
fn run_video(
    backend: &Backend,
    side_hand: &SideHand<'_>,
    scene: &Scene,
    seed: u64,
    dir: &Path,
    options: &ChainOptions,
) -> Result<ChainVideo> {
    let capture = dir.join("capture");
    let _ = crate::synth::synthesize(backend, scene, &capture, Some(seed))?;
    let category = crate::geom::objects::bundled_object(&scene.object.name)?.category;
    let mut video = judge_capture(backend, side_hand, &capture, dir, true, options)?;
    (video.scene, video.object, video.seed) = (scene.name.clone(), category, seed);
    Ok(video)
}

/// The chain on the capture `capture` ([`chain_from_capture`], plus the `truth` variant where
/// `truth` is set and the capture is synthetic), every variant's grasp judged together; the
/// grasp set (`grasps.json`) and the verdicts (`results.json`) are written into `dir`. The
/// returned video is named after the capture's folder, seed 0.
fn judge_capture(
    backend: &Backend,
    side_hand: &SideHand<'_>,
    capture: &Path,
    dir: &Path,
    truth: bool,
    options: &ChainOptions,
) -> Result<ChainVideo> {
    let SideHand { hand, name: hand_name, sim: sim_hand } = side_hand;
    let grasp_file = dir.join("grasps.json");
    let started = std::time::Instant::now();
    let mut entries = chain_from_capture(backend, hand, sim_hand, capture, dir, &grasp_file, options);
    let seconds = started.elapsed().as_secs_f64();
    let settle = VideoPlacement::Settle(options.protocol.clone());
    let take = |trajectory: &Path, joints: &[JointSource], placement: &VideoPlacement, name: &str| {
        grasps_from_video(sim_hand, trajectory, joints, None, placement, name, &grasp_file)
            .map(|mut e| e.remove(0).record)
    };
    if truth {
        let truth = dir.join("truth_trajectory");
        let truth_entry = crate::recon::eval::truth_trajectory(capture)
            .and_then(|t| t.write(&truth))
            .and_then(|()| retarget(hand, &truth, &dir.join("truth_robot")))
            .and_then(|()| {
                robot_contactopt(
                    hand,
                    &truth,
                    &dir.join("truth_robot"),
                    &dir.join("truth_contactopt"),
                    &options.contactopt,
                )
            })
            .and_then(|()| {
                let sources = [
                    JointSource::read_contactopt(&dir.join("truth_contactopt"))?,
                    JointSource::read_retargeted(&dir.join("truth_robot"))?,
                ];
                take(&truth, &sources, &settle, "truth")
            });
        entries.insert("truth".into(), truth_entry.map_err(|e| e.to_string()));
    }
    // The variants that have a grasp, as one grasp set (kept in `dir`), judged together.
    let mut set = super::grasps::GraspSet {
        format: super::grasps::FORMAT.into(),
        hand: hand_name.to_string(),
        grasps: Vec::new(),
    };
    let mut order = Vec::new();
    for (variant, entry) in &entries {
        if let Ok(record) = entry {
            let mut record = record.clone();
            record.label = Some(variant.clone());
            set.grasps.push(record);
            order.push(variant.clone());
        }
    }
    let mut variants: BTreeMap<String, std::result::Result<TrialResult, String>> = BTreeMap::new();
    if !set.grasps.is_empty() {
        set.write(&grasp_file)?;
        let objects = set.mesh_objects(&grasp_file)?;
        let (outcomes, _) =
            super::eval::evaluate(&Backend::Cpu, sim_hand, &objects, &set, &grasp_file, &options.protocol, false)?;
        for (variant, outcome) in order.iter().zip(outcomes) {
            variants.insert(variant.clone(), Ok(outcome.result));
        }
    }
    for (variant, entry) in entries {
        if let Err(e) = entry {
            variants.insert(variant, Err(e));
        }
    }
    crate::io::write_json(&dir.join("results.json"), &variants)?;
    let name = capture.file_name().map_or_else(|| capture.display().to_string(), |n| n.to_string_lossy().into_owned());
    Ok(ChainVideo { scene: name.clone(), object: name, seed: 0, seconds, variants })
}

/// The folder [`evaluate_captures`] gives the capture folder named `name` for the hand named
/// `hand_name` in `work`.
pub fn capture_video_dir(work: &Path, name: &str, hand_name: &str) -> PathBuf {
    work.join(format!("{name}-{hand_name}"))
}

/// The chain on the user's capture folders (no truth variant), each into `work/NAME`
/// (the folder's name), on the robot hand of the capture's side. Videos finished before by
/// this build from the same capture files and options are kept. `progress` is told of each.
/// Errors: an unreadable capture manifest, a work folder that cannot be written.
pub fn evaluate_captures(
    backend: &Backend,
    hand: &Hand,
    hand_name: &str,
    captures: &[PathBuf],
    options: &ChainOptions,
    progress: &mut dyn FnMut(&ChainVideo),
) -> Result<Vec<ChainVideo>> {
    let sides = [hand_of_side(hand, hand_name, false), hand_of_side(hand, hand_name, true)];
    let hands = side_hands(&sides)?;
    let mut videos = Vec::with_capacity(captures.len());
    for capture in captures {
        let manifest = crate::capture::read_manifest(capture)?;
        let side_hand = &hands[usize::from(manifest.hand.side == crate::capture::Side::Left)];
        let name = capture.file_name().map_or_else(|| "capture".into(), |n| n.to_string_lossy().into_owned());
        let dir = capture_video_dir(&options.work, &name, hand_name);
        let inputs = serde_json::json!({
            "capture": crate::io::folder_digest(capture)?,
            "hand": hand_name,
            "model": side_hand.hand.model.name,
            "options": format!("{options:?}"),
            "backend": backend.adapter_name(),
        });
        let (video, _) = crate::io::resume(&dir.join("video.json"), &inputs, || {
            judge_capture(backend, side_hand, capture, &dir, false, options)
        })?;
        progress(&video);
        videos.push(video);
    }
    Ok(videos)
}

/// The folder [`evaluate_chain`] gives the video of scene `scene` at seed `seed` for the hand
/// named `hand_name` in `work`: its capture, every stage's folder and `grasps.json`.
pub fn video_dir(work: &Path, scene: &str, hand_name: &str, seed: u64) -> PathBuf {
    work.join(format!("{scene}-{hand_name}-{seed}"))
}

/// Runs the chain on every scene of `scenes` with `options.seeds` seeds each, for `hand`
/// (`hand_name` as grasp files name it), and sums the verdicts up per object category.
/// `progress` is told of each finished video. Errors: a work folder that cannot be written, a
/// hand the simulator cannot use; a video whose synthesis fails (a broken scene). A chain step
/// that fails on a video (reconstruction, a grasp that cannot be placed) counts as a failed
/// trial of its variants, with the error kept in the report.
pub fn evaluate_chain(
    backend: &Backend,
    hand: &Hand,
    hand_name: &str,
    scenes: &[Scene],
    options: &ChainOptions,
    progress: &mut dyn FnMut(&ChainVideo),
) -> Result<ChainReport> {
    let sides = [hand_of_side(hand, hand_name, false), hand_of_side(hand, hand_name, true)];
    let hands = side_hands(&sides)?;
    std::fs::create_dir_all(&options.work).map_err(|e| Error::io(&options.work, e))?;
    let mut videos = Vec::new();
    // Seed by seed over every scene: a run cut short still covers every scene.
    for k in 0..options.seeds {
        for scene in scenes {
            let seed = scene.seed + k as u64;
            let dir = video_dir(&options.work, &scene.name, hand_name, seed);
            let side_hand = &hands[usize::from(scene.hand.side == crate::capture::Side::Left)];
            // A video finished before by this build with the same inputs is kept (`video.json`).
            let inputs = serde_json::json!({
                "scene": scene,
                "seed": seed,
                "hand": hand_name,
                "model": side_hand.hand.model.name,
                "options": format!("{options:?}"),
                "backend": backend.adapter_name(),
            });
            let (video, _) = crate::io::resume(&dir.join("video.json"), &inputs, || {
                run_video(backend, side_hand, scene, seed, &dir, options)
            })?;
            progress(&video);
            videos.push(video);
        }
    }
    Ok(summarise(hand_name, &options.protocol.name, videos))
}

/// The report of `videos` judged by the protocol named `protocol` for the hand `hand_name`:
/// per object category the success rate of each variant (a variant whose chain failed counts
/// as a failure), overall rates, and the mean seconds per video.
pub fn summarise(hand_name: &str, protocol: &str, videos: Vec<ChainVideo>) -> ChainReport {
    let rate = |videos: &[&ChainVideo], variant: &str| {
        let held = videos.iter().filter(|v| matches!(v.variants.get(variant), Some(Ok(r)) if r.success)).count();
        held as f64 / videos.len().max(1) as f64
    };
    let mut by_object: BTreeMap<&str, Vec<&ChainVideo>> = BTreeMap::new();
    for video in &videos {
        by_object.entry(&video.object).or_default().push(video);
    }
    let rows = by_object
        .iter()
        .map(|(object, vs)| ChainRow {
            object: object.to_string(),
            trials: vs.len(),
            rates: VARIANTS.iter().map(|v| (v.to_string(), rate(vs, v))).collect(),
        })
        .collect();
    let all: Vec<&ChainVideo> = videos.iter().collect();
    let overall = VARIANTS.iter().map(|v| (v.to_string(), rate(&all, v))).collect();
    let seconds_per_video = videos.iter().map(|v| v.seconds).sum::<f64>() / videos.len().max(1) as f64;
    ChainReport { hand: hand_name.into(), protocol: protocol.into(), rows, overall, seconds_per_video, videos }
}

/// The Markdown table of `report`: per object category its videos and the success rate of each
/// variant, then the overall rates and the chain's seconds per video.
pub fn table(report: &ChainReport) -> String {
    let mut headers = vec!["object".to_string(), "videos".into()];
    headers.extend(VARIANTS.iter().map(|v| format!("{v} %")));
    let mut table = crate::table::Table::new(headers);
    for row in &report.rows {
        let mut cells = vec![row.object.clone(), row.trials.to_string()];
        cells.extend(VARIANTS.iter().map(|v| format!("{:.0}", 100.0 * row.rates[*v])));
        table.row(cells);
    }
    let mut overall = vec!["**overall**".to_string(), report.videos.len().to_string()];
    overall.extend(VARIANTS.iter().map(|v| format!("**{:.1}**", 100.0 * report.overall[*v])));
    table.row(overall);
    table.legend("VARIANT %: share of the videos whose grasp of that variant held");
    format!(
        "{} on {}: success % per variant\n\n{table}\nchain (reconstruct → grasp, synth excluded): {:.1} s per video\n",
        report.protocol, report.hand, report.seconds_per_video
    )
}
