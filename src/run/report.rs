//! The run's report: `report.json` (the config, every stage's status and time, every result and
//! the headline metrics) and `report.md` (the same as tables, with PNG pictures in `pictures/`:
//! charts drawn with plotters, scenes with the engine's rasterizer).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::stages::{StageReport, StageStatus};
use super::{Results, RunConfig};
use crate::error::{Error, Result};
use crate::gpu::Backend;
use crate::io::Image8;

/// `report.json`'s format tag.
pub const FORMAT: &str = "vm-engine-run-report-1";

/// One picture of the report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Picture {
    /// What it shows.
    pub title: String,
    /// The PNG, relative to the run folder.
    pub file: PathBuf,
}

/// `report.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    /// [`FORMAT`].
    pub format: String,
    /// The config the run used.
    pub config: RunConfig,
    /// Every stage: status, seconds, error.
    pub stages: Vec<StageReport>,
    /// The headline numbers, by name (rates 0…1, counts): what sweeps tabulate.
    pub metrics: BTreeMap<String, f64>,
    /// Every stage's result.
    pub results: Results,
    /// The pictures.
    pub pictures: Vec<Picture>,
}

/// The headline numbers of `results`, named `section.what` (rates are fractions, 0…1).
pub fn metrics(results: &Results) -> BTreeMap<String, f64> {
    let mut m = BTreeMap::new();
    if let Some(chain) = &results.grasp_chain {
        for (variant, rate) in &chain.report.overall {
            m.insert(format!("grasps.{variant}"), *rate);
        }
        m.insert("grasps.videos".into(), chain.report.videos.len() as f64);
    }
    if let Some(chain) = &results.capture_chain {
        for (variant, rate) in &chain.report.overall {
            m.insert(format!("captures.{variant}"), *rate);
        }
    }
    if let Some(more) = &results.more_videos {
        let scenes = more.scenes.max(1) as f64;
        m.insert("more_videos.held_first".into(), more.held_first as f64 / scenes);
        m.insert("more_videos.held_with_more".into(), more.held_with_more as f64 / scenes);
    }
    if let Some(dro) = &results.dro_grasps {
        m.insert("dro.success".into(), dro.rate);
    }
    if let Some(off) = &results.gravity_off {
        for row in gravity_rows(results, off) {
            let key = if row.kind == "task" { "tasks" } else { "grasps" };
            *m.entry(format!("gravity.{key}_aligned")).or_insert(0.0) += f64::from(u8::from(row.aligned == Some(true)));
            *m.entry(format!("gravity.{key}_off")).or_insert(0.0) += f64::from(u8::from(row.off));
            *m.entry(format!("gravity.{key}_scenes")).or_insert(0.0) += 1.0;
        }
    }
    if let Some(tasks) = &results.tasks {
        m.insert("tasks.passing".into(), tasks.rows.iter().filter(|r| r.passes()).count() as f64);
        m.insert("tasks.scenes".into(), tasks.rows.len() as f64);
    }
    for policy in &results.policies {
        m.insert(format!("policy.{}", policy.scene), rollout_rate(policy));
    }
    if !results.policies.is_empty() {
        let mean = results.policies.iter().map(rollout_rate).sum::<f64>() / results.policies.len() as f64;
        m.insert("policy.mean".into(), mean);
    }
    for policy in &results.demo_counts {
        m.insert(format!("demos.{}", policy.demos), rollout_rate(policy));
    }
    m
}

/// One in-the-wild scene of the gravity ablation: the main run's verdict (aligned; `None`
/// where the main run did not get that far) and the ablation's (off).
pub struct GravityRow {
    /// Scene name.
    pub scene: String,
    /// `grasp` (the ContactOpt grasp of its first video holds) or `task` (done on the source).
    pub kind: &'static str,
    /// With gravity alignment (the main run).
    pub aligned: Option<bool>,
    /// Without.
    pub off: bool,
    /// What the task tests measured without alignment (tasks only).
    pub measured: String,
}

/// The gravity ablation's scenes beside the main run's results for them.
pub fn gravity_rows(results: &Results, off: &super::GravityOff) -> Vec<GravityRow> {
    let mut rows = Vec::new();
    if let Some(report) = &off.grasps {
        for video in &report.videos {
            let aligned = results.grasp_chain.as_ref().and_then(|c| {
                c.report.videos.iter().find(|v| v.scene == video.scene && v.seed == video.seed).map(super::held)
            });
            let scene = format!("{} (seed {})", video.scene, video.seed);
            rows.push(GravityRow { scene, kind: "grasp", aligned, off: super::held(video), measured: String::new() });
        }
    }
    for row in &off.tasks {
        let aligned =
            results.tasks.as_ref().and_then(|t| t.rows.iter().find(|r| r.scene == row.scene).map(|r| r.source_done));
        rows.push(GravityRow {
            scene: row.scene.clone(),
            kind: "task",
            aligned,
            off: row.source_done,
            measured: row.measured.join("; "),
        });
    }
    rows
}

fn rollout_rate(policy: &super::PolicyResult) -> f64 {
    policy.successes as f64 / policy.rollouts.len().max(1) as f64
}

/// Writes `report.json`, `report.md` and (with `config.report.pictures`) the pictures into the
/// run folder `dir`, atomically each. A picture that cannot be drawn is left out with a line in
/// the report saying why; the report itself is always written. Errors: a file that cannot be
/// written.
pub fn write(
    backend: &Backend,
    dir: &Path,
    config: &RunConfig,
    stages: Vec<StageReport>,
    results: Results,
) -> Result<Report> {
    let mut notes = Vec::new();
    let pictures = if config.report.pictures {
        draw_pictures(backend, dir, config, &results, &stages, &mut notes)
    } else {
        Vec::new()
    };
    let report =
        Report { format: FORMAT.into(), config: config.clone(), stages, metrics: metrics(&results), results, pictures };
    crate::io::write_json(&dir.join("report.json"), &report)?;
    crate::io::write_atomically(&dir.join("report.md"), markdown(&report, &notes).as_bytes())?;
    Ok(report)
}

fn percent(rate: f64) -> String {
    format!("{:.1}", 100.0 * rate)
}

/// `report.md`.
fn markdown(report: &Report, notes: &[String]) -> String {
    use std::fmt::Write;
    let results = &report.results;
    let mut md = String::from("# vm-engine run\n\n");
    let total: f64 = report.stages.iter().filter(|s| s.status == StageStatus::Ran).map(|s| s.seconds).sum();
    let _ = writeln!(md, "{} stages; {:.0} s of computation in this invocation.\n", report.stages.len(), total);
    md.push_str("## Stages\n\n");
    let mut table = crate::table::Table::new(["stage", "status", "seconds", "note"]);
    for stage in &report.stages {
        let status = match stage.status {
            StageStatus::Ran => "ran",
            StageStatus::Kept => "kept",
            StageStatus::Failed => "FAILED",
            StageStatus::Blocked => "blocked",
        };
        table.row([
            stage.name.clone(),
            status.into(),
            format!("{:.1}", stage.seconds),
            stage.message.clone().unwrap_or_default(),
        ]);
    }
    table.legend(
        "kept: inputs and settings unchanged since the stage last ran, its result reused (seconds: when it ran)",
    );
    let _ = writeln!(md, "{table}");
    for (title, chain) in [
        ("Grasps from the synthesised videos", &results.grasp_chain),
        ("Grasps from your captures", &results.capture_chain),
    ] {
        if let Some(chain) = chain {
            let _ = writeln!(md, "## {title}\n\n{}", crate::sim::chain::table(&chain.report));
        }
    }
    if let Some(chain) = &results.grasp_chain {
        let o = &chain.report.overall;
        let get = |k: &str| o.get(k).copied().unwrap_or(f64::NAN);
        let _ = writeln!(
            md,
            "### Ablation: ContactOpt on vs off\n\nOver {} videos: with robot-hand ContactOpt {} % of the grasps hold, without it (placed and settled only) {} %, the retargeted grasp as it is {} %; the paper's order (ContactOpt on the human hand, then retargeting) {} %.\n",
            chain.report.videos.len(),
            percent(get("contactopt")),
            percent(get("placed")),
            percent(get("raw")),
            percent(get("human_contactopt"))
        );
    }
    if let Some(more) = &results.more_videos {
        let _ = writeln!(
            md,
            "### Ablation: more videos for the failed objects\n\n{} of {} scenes have a holding ContactOpt grasp from their first videos; with {} more videos of each of the other {}, {} of {}.\n",
            more.held_first,
            more.scenes,
            report.config.ablations.more_videos,
            more.retried.len(),
            more.held_with_more,
            more.scenes
        );
        let mut table = crate::table::Table::new(["scene", "extra videos that hold"]);
        for (scene, held) in &more.retried {
            table.row([scene.clone(), format!("{} of {}", held.iter().filter(|h| **h).count(), held.len())]);
        }
        let _ = writeln!(md, "{table}");
    }
    if let Some(off) = &results.gravity_off {
        let yes = |b: bool| if b { "yes" } else { "no" };
        let mut table = crate::table::Table::new(["scene", "kind", "aligned", "not aligned", "measured not aligned"]);
        for row in gravity_rows(results, off) {
            table.row([
                row.scene,
                row.kind.into(),
                row.aligned.map_or("-", yes).into(),
                yes(row.off).into(),
                row.measured,
            ]);
        }
        table.legend("grasp: the video's ContactOpt grasp holds; task: the task is done on the DemoGen source (every demo of a source that fails it fails it too)");
        let _ = writeln!(
            md,
            "### Ablation: gravity alignment on vs off (in-the-wild videos)\n\nThe in-the-wild scenes reconstructed once more in the camera's own frame, levelled (x right, y forward, z up in the picture), as if gravity had not been found; everything downstream takes the camera's tilt for the horizontal.\n\n{table}"
        );
    }
    if let Some(dro) = &results.dro_grasps {
        let trained = results.dro_train.as_ref();
        let _ = writeln!(
            md,
            "## DRO\n\nTrained on {} held ContactOpt grasps ({} steps; matrix L1 of the last epoch {:.1} mm); {} % of the predicted grasps hold.\n\n{}",
            trained.map_or(0, |t| t.grasps),
            trained.map_or(0, |t| t.steps),
            trained.and_then(|t| t.history.last()).map_or(f64::NAN, |h| 1e3 * h[1]),
            percent(dro.rate),
            crate::sim::eval::table(&dro.rates)
        );
    }
    if let Some(tasks) = &results.tasks {
        let _ = writeln!(md, "## Tasks\n\n{}", crate::demogen::scenes::table(&tasks.rows));
    }
    if !results.demogen.is_empty() {
        let demos = &results.demogen;
        let mut table = crate::table::Table::new(["scene", "demos", "frames", "points", "task done in demos"]);
        for d in demos {
            let done = d.generated.task_successes.map_or("-".into(), |s| format!("{s} of {}", d.generated.demos));
            table.row([
                d.scene.clone(),
                d.generated.demos.to_string(),
                d.generated.frames.to_string(),
                d.generated.points.to_string(),
                done,
            ]);
        }
        let _ = writeln!(md, "## DemoGen\n\n{table}");
    }
    if !results.policies.is_empty() {
        let _ = writeln!(md, "## Policies (DP3)\n\n{}", policy_table(&results.policies));
    }
    if !results.demo_counts.is_empty() {
        let _ = writeln!(
            md,
            "### Ablation: the number of DemoGen demonstrations\n\n{}",
            policy_table(&results.demo_counts)
        );
    }
    if !report.pictures.is_empty() {
        md.push_str("## Pictures\n\n");
        for p in &report.pictures {
            let _ = writeln!(md, "### {}\n\n![{}]({})\n", p.title, p.title, p.file.display());
        }
    }
    for note in notes {
        let _ = writeln!(md, "Note: {note}\n");
    }
    md
}

fn policy_table(policies: &[super::PolicyResult]) -> String {
    let mut table = crate::table::Table::new(["scene", "demos", "steps", "final loss", "rollouts done"]);
    for p in policies {
        table.row([
            p.scene.clone(),
            p.demos.to_string(),
            p.steps.to_string(),
            format!("{:.4}", p.final_loss),
            format!("{} of {}", p.successes, p.rollouts.len()),
        ]);
    }
    table.to_string()
}

/// Draws every picture it can into `dir/pictures`; a failure adds a note instead.
fn draw_pictures(
    backend: &Backend,
    dir: &Path,
    config: &RunConfig,
    results: &Results,
    stages: &[StageReport],
    notes: &mut Vec<String>,
) -> Vec<Picture> {
    let mut pictures = Vec::new();
    // Results name their files by absolute path (the runner's folder is canonical).
    let absolute = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    let save =
        |pictures: &mut Vec<Picture>, notes: &mut Vec<String>, title: String, name: &str, image: Result<Image8>| {
            let file = PathBuf::from("pictures").join(name);
            let saved = image.and_then(|image| {
                let folder = dir.join("pictures");
                std::fs::create_dir_all(&folder).map_err(|e| Error::io(&folder, e))?;
                crate::io::write_png(&dir.join(&file), image.width, image.height, 3, &image.data)
            });
            match saved {
                Ok(()) => pictures.push(Picture { title, file }),
                Err(e) => notes.push(format!("picture {name} left out: {e}")),
            }
        };
    use crate::view::plot::{Series, bar_chart, line_chart};
    if let Some(chain) = &results.grasp_chain {
        let bars: Vec<(String, f64)> = chain
            .report
            .rows
            .iter()
            .map(|r| (r.object.clone(), 100.0 * r.rates.get("contactopt").copied().unwrap_or(0.0)))
            .collect();
        let title = format!("{} grasps from videos that hold ({} protocol)", chain.report.hand, chain.report.protocol);
        save(
            &mut pictures,
            notes,
            title.clone(),
            "grasp_success.png",
            bar_chart(&title, "success %", &bars, 100.0, 640),
        );
        let variants: Vec<(String, f64)> = chain.report.overall.iter().map(|(v, r)| (v.clone(), 100.0 * r)).collect();
        let title = "ContactOpt on vs off: grasps that hold per variant".to_string();
        save(
            &mut pictures,
            notes,
            title.clone(),
            "ablation_contactopt.png",
            bar_chart(&title, "success %", &variants, 100.0, 640),
        );
        for (video, (video_dir, _)) in chain.report.videos.iter().zip(&chain.videos).take(2) {
            save(
                &mut pictures,
                notes,
                format!("{}: reconstruction over the capture at t2 (mesh points yellow, hand joints red)", video.scene),
                &format!("overlay_{}.png", video.scene),
                overlay(video_dir),
            );
            save(
                &mut pictures,
                notes,
                format!("{}: the retargeted grasp (raw) and the optimised one (contactopt)", video.scene),
                &format!("grasp_{}.png", video.scene),
                grasp_pair(backend, config, video_dir),
            );
        }
    }
    if let Some(dro) = &results.dro_grasps {
        let bars: Vec<(String, f64)> = dro.rates.iter().map(|r| (r.object.clone(), 100.0 * r.rate)).collect();
        let title = "DRO's predicted grasps that hold".to_string();
        save(&mut pictures, notes, title.clone(), "dro_success.png", bar_chart(&title, "success %", &bars, 100.0, 640));
    }
    if results.demo_counts.len() >= 2 {
        let points: Vec<(f64, f64)> =
            results.demo_counts.iter().map(|p| ((p.demos as f64).log10(), 100.0 * rollout_rate(p))).collect();
        let scene = &results.demo_counts[0].scene;
        let title = format!("{scene}: rollout success against DemoGen demonstrations (log10)");
        let series = [Series { name: "rollouts done %".into(), points }];
        save(
            &mut pictures,
            notes,
            title.clone(),
            "demogen_curve.png",
            line_chart(&title, "log10 demonstrations", "success %", &series, &[], (640, 360)),
        );
    }
    for policy in &results.policies {
        if let Some(picture) = &policy.picture {
            match picture.strip_prefix(&absolute) {
                Ok(relative) if picture.exists() => pictures.push(Picture {
                    title: format!("{}: rollouts from above (green done, red not)", policy.scene),
                    file: relative.to_path_buf(),
                }),
                _ => notes.push(format!("rollout picture {} is not in the run folder", picture.display())),
            }
        }
    }
    let timed: Vec<(String, f64)> =
        stages.iter().filter(|s| s.seconds > 0.0).map(|s| (s.name.clone(), s.seconds)).collect();
    if let Some(longest) = timed.iter().map(|t| t.1).reduce(f64::max) {
        let title = "seconds per stage".to_string();
        save(&mut pictures, notes, title.clone(), "timings.png", bar_chart(&title, "s", &timed, longest * 1.05, 640));
    }
    pictures
}

/// The capture frame t2 of a chain video with the reconstruction drawn over it: the object
/// mesh's vertices (yellow) and the hand's joints (red) projected by the capture's intrinsics.
fn overlay(video_dir: &Path) -> Result<Image8> {
    let capture = video_dir.join("capture");
    let trajectory = crate::recon::Trajectory::read(&video_dir.join("trajectory"))?;
    let manifest = crate::capture::read_manifest(&capture)?;
    let k = manifest.intrinsics.ok_or_else(|| Error::InvalidValue {
        what: format!("capture {}", capture.display()),
        problem: "no intrinsics in the manifest to project with".into(),
    })?;
    let frame = trajectory.t2.min(trajectory.frames.saturating_sub(1));
    let mut image = crate::capture::render::render_frame(&capture, frame, crate::capture::render::Base::Rgb)?;
    let result = &trajectory.per_frame[frame];
    let mut dot = |p: glam::DVec3, colour: [u8; 3], radius: i64| {
        if p.z <= 1e-3 {
            return;
        }
        let (u, v) = ((k.fx * p.x / p.z + k.cx) as i64, (k.fy * p.y / p.z + k.cy) as i64);
        for dy in -radius..=radius {
            for dx in -radius..=radius {
                let (x, y) = (u + dx, v + dy);
                if (0..i64::from(image.width)).contains(&x) && (0..i64::from(image.height)).contains(&y) {
                    let at = 3 * (y as usize * image.width as usize + x as usize);
                    image.data[at..at + 3].copy_from_slice(&colour);
                }
            }
        }
    };
    let vertices = &trajectory.object_mesh.vertices;
    let stride = (vertices.len() / 4000).max(1);
    for v in vertices.iter().step_by(stride) {
        dot(result.cam_T_mesh.transform_point3(v.as_dvec3()), [250, 220, 40], 0);
    }
    if let Some(joints) = &result.hand_cam {
        for j in joints {
            dot(*j, [230, 40, 40], 2);
        }
    }
    Ok(image)
}

/// A chain video's `raw` and `contactopt` grasps side by side, two views each.
fn grasp_pair(backend: &Backend, config: &RunConfig, video_dir: &Path) -> Result<Image8> {
    let path = video_dir.join("grasps.json");
    let set = crate::sim::grasps::GraspSet::read(&path)?;
    let (hand, _) = crate::robot::Hand::find(&config.grasps.hand)?.for_hand_named(&set.hand);
    let mut sheets = Vec::new();
    for label in ["raw", "contactopt"] {
        let Some(g) = set.grasps.iter().position(|g| g.label.as_deref() == Some(label)) else { continue };
        let (mesh, _) = crate::view::grasp_object(&set, &path, g, &[])?;
        let q = set.grasps[g].configuration(&hand.model, g, &path)?;
        let (sheet, _) =
            crate::view::grasp_sheet(backend, &hand.model, &q, &mesh, set.grasps[g].world_T_object(), 2, 240, label)?;
        sheets.push((sheet, label.to_string()));
    }
    if sheets.is_empty() {
        return Err(Error::Empty { what: format!("{}: raw or contactopt grasps", path.display()) });
    }
    crate::view::draw::contact_sheet(
        &sheets,
        1,
        &video_dir.file_name().map_or(String::new(), |n| n.to_string_lossy().into_owned()),
    )
}
