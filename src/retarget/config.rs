//! dex-retargeting's YAML configs (top-level key `retargeting`), read as they are.
//!
//! Fields and defaults follow dex-retargeting's `RetargetingConfig` (components.md §2): `type`
//! (`vector`, `position`, `dexpilot`), `urdf_path` (relative to a URDF folder, by default the
//! config's own), `add_dummy_free_joint` (our floating wrist: joints `wrist_tx … wrist_rz`),
//! `target_joint_names`, `target_link_names` with `target_link_human_indices` (position: K),
//! `target_origin_link_names` / `target_task_link_names` with `target_link_human_indices`
//! (vector: 2 × K), `wrist_link_name` and `finger_tip_link_names` (DexPilot: human wrist 0 and
//! tips 4, 8, 12, 16, 20 in finger order), `scaling_factor`, `normal_delta`, `huber_delta`,
//! `project_dist`, `escape_dist`, `has_joint_limits`, `ignore_mimic_joint`, `low_pass_alpha`.
//! Unknown keys are refused, as dex-retargeting's dataclass refuses them.
//!
//! `normal_delta` weighs dex-retargeting's temporal term against a loss that is a mean over
//! coordinates (position) or vectors; our objective is a sum, so the weight is multiplied by that
//! count to keep the balance, and in position mode also by `huber_delta` (its loss there is
//! smooth L1, the Huber loss divided by its threshold). Links are used at their origins, as dex-retargeting does.

use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::Deserialize;

use super::{Mode, RetargetOptions, Retargeter};
use crate::error::{Error, Result};
use crate::robot::{LoadOptions, RobotModel};

/// The `retargeting:` section.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DexConfig {
    /// `vector`, `position` or `dexpilot`.
    #[serde(rename = "type")]
    pub kind: String,
    /// URDF, relative to the URDF folder.
    pub urdf_path: String,
    /// Add the 6-DoF floating wrist.
    #[serde(default)]
    pub add_dummy_free_joint: bool,
    /// Joints to optimise (all if absent).
    pub target_joint_names: Option<Vec<String>>,
    /// Position mode: links.
    pub target_link_names: Option<Vec<String>>,
    /// Vector mode: origin links.
    pub target_origin_link_names: Option<Vec<String>>,
    /// Vector mode: task links.
    pub target_task_link_names: Option<Vec<String>>,
    /// Human keypoints: K (position) or 2 × K (vector: origins, tasks).
    pub target_link_human_indices: Option<serde_yaml_ng::Value>,
    /// DexPilot: the wrist link.
    pub wrist_link_name: Option<String>,
    /// DexPilot: fingertip links, thumb first.
    pub finger_tip_link_names: Option<Vec<String>>,
    /// Human keypoints are scaled by this.
    #[serde(default = "one")]
    pub scaling_factor: f64,
    /// Temporal regulariser weight.
    #[serde(default = "normal_delta")]
    pub normal_delta: f64,
    /// Huber threshold, metres.
    #[serde(default = "huber_delta")]
    pub huber_delta: f64,
    /// DexPilot projection distance, metres.
    #[serde(default = "project_dist")]
    pub project_dist: f64,
    /// DexPilot release distance, metres.
    #[serde(default = "escape_dist")]
    pub escape_dist: f64,
    /// Respect the URDF's joint limits.
    #[serde(default = "yes")]
    pub has_joint_limits: bool,
    /// Accepted for compatibility (mimic joints are always folded into their sources).
    #[serde(default)]
    pub ignore_mimic_joint: bool,
    /// Output low-pass filter.
    #[serde(default = "low_pass_alpha")]
    pub low_pass_alpha: f64,
}

fn one() -> f64 {
    1.0
}
fn normal_delta() -> f64 {
    4e-3
}
fn huber_delta() -> f64 {
    0.02
}
fn project_dist() -> f64 {
    0.03
}
fn escape_dist() -> f64 {
    0.05
}
fn yes() -> bool {
    true
}
fn low_pass_alpha() -> f64 {
    0.1
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ConfigFile {
    retargeting: DexConfig,
}

/// A config with the robot it names, loaded.
#[derive(Clone, Debug)]
pub struct LoadedConfig {
    /// The file.
    pub path: PathBuf,
    /// Its settings.
    pub config: DexConfig,
    /// The robot (with the floating wrist if `add_dummy_free_joint`).
    pub model: RobotModel,
}

impl LoadedConfig {
    /// Reads `path` and loads its URDF from `urdf_dir` (default: the config's folder). Errors
    /// name the file and the field.
    pub fn load(path: &Path, urdf_dir: Option<&Path>) -> Result<LoadedConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let file: ConfigFile = serde_yaml_ng::from_str(&text)
            .map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
        let config = file.retargeting;
        let base =
            urdf_dir.map(Path::to_path_buf).unwrap_or_else(|| path.parent().unwrap_or(Path::new(".")).to_path_buf());
        let model = RobotModel::load(
            &base.join(&config.urdf_path),
            &LoadOptions { floating_wrist: config.add_dummy_free_joint, ..Default::default() },
        )?;
        Ok(LoadedConfig { path: path.to_path_buf(), config, model })
    }

    /// The retargeter the config describes. Errors (naming the file): an unknown type, a link the
    /// URDF lacks, human indices of the wrong shape, a joint name the URDF lacks.
    pub fn retargeter(&self) -> Result<Retargeter<'_>> {
        let c = &self.config;
        let fail = |message: String| Error::Format { path: self.path.clone(), message };
        let link = |name: &String| {
            self.model.link_index(name).map(|l| (l, DVec3::ZERO)).ok_or_else(|| {
                fail(format!("names link {name:?}, which the URDF of {:?} does not have", self.model.name))
            })
        };
        let links = |field: &str, names: &Option<Vec<String>>| -> Result<Vec<(usize, DVec3)>> {
            names.as_ref().ok_or_else(|| fail(format!("type {} needs {field}", c.kind)))?.iter().map(link).collect()
        };
        let indices = |rows: usize| -> Result<Vec<Vec<usize>>> {
            let value =
                c.target_link_human_indices.as_ref().ok_or_else(|| fail("needs target_link_human_indices".into()))?;
            let parsed: Vec<Vec<usize>> = if rows == 1 {
                serde_yaml_ng::from_value::<Vec<usize>>(value.clone()).map(|v| vec![v])
            } else {
                serde_yaml_ng::from_value::<Vec<Vec<usize>>>(value.clone())
            }
            .map_err(|e| fail(format!("target_link_human_indices: {e}")))?;
            if parsed.len() != rows {
                return Err(fail(format!("target_link_human_indices has {} rows, expected {rows}", parsed.len())));
            }
            Ok(parsed)
        };
        let (points, mode, count) = match c.kind.to_ascii_lowercase().as_str() {
            "position" => {
                let points = links("target_link_names", &c.target_link_names)?;
                let human = indices(1)?.remove(0);
                if human.len() != points.len() {
                    return Err(fail(format!("{} links but {} human indices", points.len(), human.len())));
                }
                let count = 3 * points.len();
                (points, Mode::Position { human }, count)
            }
            "vector" => {
                let origins = links("target_origin_link_names", &c.target_origin_link_names)?;
                let tasks = links("target_task_link_names", &c.target_task_link_names)?;
                let human = indices(2)?;
                let k = origins.len();
                if tasks.len() != k || human[0].len() != k || human[1].len() != k {
                    return Err(fail(format!(
                        "{k} origin links, {} task links and {} x {} human indices must agree",
                        tasks.len(),
                        human[0].len(),
                        human[1].len()
                    )));
                }
                let mut points = origins;
                points.extend(tasks);
                let pairs = (0..k).map(|i| (i, k + i, human[0][i], human[1][i])).collect();
                (points, Mode::Vector { pairs }, k)
            }
            "dexpilot" => {
                let wrist = link(
                    c.wrist_link_name.as_ref().ok_or_else(|| fail("type dexpilot needs wrist_link_name".into()))?,
                )?;
                let tips = links("finger_tip_link_names", &c.finger_tip_link_names)?;
                if !(2..=5).contains(&tips.len()) {
                    return Err(fail(format!("dexpilot needs 2 to 5 finger_tip_link_names, got {}", tips.len())));
                }
                let human: Vec<usize> = std::iter::once(0).chain((0..tips.len()).map(|f| 4 + 4 * f)).collect();
                let count = tips.len() * (tips.len() - 1) / 2 + tips.len();
                let mut points = vec![wrist];
                points.extend(tips);
                (points, Mode::DexPilot { human }, count)
            }
            other => return Err(fail(format!("type {other:?} is not vector, position or dexpilot"))),
        };
        // Position mode's loss is PyTorch's smooth L1 per coordinate, `x² / 2β` below β: the
        // Huber loss divided by β. Ours is the Huber loss itself, so the temporal term shrinks by
        // β with it (without this the regulariser is 50× too strong and the wrist lags centimetres
        // behind a moving hand).
        let loss_scale = if matches!(mode, Mode::Position { .. }) { c.huber_delta } else { 1.0 };
        let options = RetargetOptions {
            huber_delta: c.huber_delta,
            scaling_factor: c.scaling_factor,
            temporal_weight: c.normal_delta * count as f64 * loss_scale,
            low_pass_alpha: c.low_pass_alpha,
            project_dist: c.project_dist,
            escape_dist: c.escape_dist,
            temporal_in_cost: false,
            ..Default::default()
        };
        let mut retargeter =
            Retargeter::with_mode(&self.model, points, mode, options).map_err(|e| fail(e.to_string()))?;
        if let Some(names) = &c.target_joint_names {
            retargeter.restrict_to(names).map_err(|e| fail(e.to_string()))?;
        }
        if !c.has_joint_limits {
            retargeter.without_limits();
        }
        Ok(retargeter)
    }
}
