//! The run's configuration: one TOML file, every key optional, defaults documented in the bundled
//! `datasets/run/default.toml` (what `vm-engine run --print-config` prints; a test checks that
//! the file and [`RunConfig::default`] agree).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The documented default configuration, as `vm-engine run --print-config` prints it.
pub const DEFAULT_TOML: &str = include_str!("../../datasets/run/default.toml");

/// Everything `vm-engine run` does, section by section (see [`DEFAULT_TOML`] for each key's
/// meaning and default).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Seed of the learned stages and of DemoGen's placements.
    pub seed: u64,
    /// The grasp chain on videos.
    pub grasps: GraspsConfig,
    /// DRO trained on the chain's grasps.
    pub dro: DroConfig,
    /// The manipulation task scenes and their DemoGen demonstrations.
    pub tasks: TasksConfig,
    /// DP3 trained on each task's demonstrations.
    pub policy: PolicyConfig,
    /// The paper's ablations.
    pub ablations: AblationsConfig,
    /// What the report holds.
    pub report: ReportConfig,
}

/// `[grasps]`: the chain from a video to a judged robot grasp.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GraspsConfig {
    /// Whether the section runs.
    pub enabled: bool,
    /// The robot hand: a bundled name or a hand.toml.
    pub hand: String,
    /// Synthesised scenes: `"bundled"`, bundled names or scene files.
    pub scenes: Vec<String>,
    /// The user's capture folders.
    pub captures: Vec<PathBuf>,
    /// Videos per synthesised scene.
    pub seeds: usize,
    /// The disturbance protocol (a name or a TOML file).
    pub protocol: String,
    /// ContactOpt's Adam iterations per restart.
    pub contactopt_iterations: usize,
    /// ContactOpt's restarts.
    pub contactopt_restarts: usize,
}

/// `[dro]`: DRO trained on the chain's grasps, its predictions judged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DroConfig {
    /// Whether the section runs.
    pub enabled: bool,
    /// The small network instead of DRO's.
    pub small: bool,
    /// Epochs.
    pub epochs: usize,
    /// Grasps per step.
    pub batch: usize,
    /// Adam's (peak) learning rate.
    pub learning_rate: f64,
    /// `constant` or `cosine`.
    pub schedule: String,
    /// Grasps predicted per object.
    pub grasps_per_object: usize,
}

/// `[tasks]`: the task scenes through the chain into DemoGen demonstrations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TasksConfig {
    /// Whether the section runs.
    pub enabled: bool,
    /// The robot hand: a bundled name or a hand.toml.
    pub hand: String,
    /// Task scenes: `"bundled"`, bundled names or scene files with a `[task]`.
    pub scenes: Vec<String>,
    /// Demonstrations per task.
    pub demos: usize,
    /// Half range of the object's placement in x and y, m.
    pub range: f64,
    /// Half range of the object's turn about gravity, degrees.
    pub yaw_range_deg: f64,
    /// Points per cloud: object, target, hand.
    pub points: [usize; 3],
}

/// `[policy]`: DP3 per task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// Whether the section runs.
    pub enabled: bool,
    /// `small`, `simple` or `dp3`.
    pub size: String,
    /// Training steps.
    pub steps: u64,
    /// Windows per step.
    pub batch: usize,
    /// Learning rate after warm-up.
    pub learning_rate: f64,
    /// Warm-up steps.
    pub warmup: u64,
    /// Rollout placements per task.
    pub placements: usize,
}

/// `[ablations]`: the paper's ablations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AblationsConfig {
    /// Report ContactOpt on vs off.
    pub contactopt: bool,
    /// More seeds of each scene whose grasp failed (0: off).
    pub more_videos: usize,
    /// DemoGen counts the first task's policy is also trained on.
    pub demo_counts: Vec<usize>,
    /// Reconstruct the in-the-wild scenes without gravity alignment too.
    pub gravity: bool,
}

/// `[report]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReportConfig {
    /// Whether the report draws pictures.
    pub pictures: bool,
}

impl Default for GraspsConfig {
    fn default() -> GraspsConfig {
        GraspsConfig {
            enabled: true,
            hand: "inspire".into(),
            scenes: vec![BUNDLED.into()],
            captures: Vec::new(),
            seeds: 1,
            protocol: "videomanip".into(),
            contactopt_iterations: 250,
            contactopt_restarts: 8,
        }
    }
}

impl Default for DroConfig {
    fn default() -> DroConfig {
        DroConfig {
            enabled: true,
            small: true,
            epochs: 6,
            batch: 8,
            learning_rate: 2e-3,
            schedule: "cosine".into(),
            grasps_per_object: 8,
        }
    }
}

impl Default for TasksConfig {
    fn default() -> TasksConfig {
        TasksConfig {
            enabled: true,
            hand: "leap".into(),
            scenes: vec![BUNDLED.into()],
            demos: 100,
            range: 0.1,
            yaw_range_deg: 30.0,
            points: [192, 64, 256],
        }
    }
}

impl Default for PolicyConfig {
    fn default() -> PolicyConfig {
        PolicyConfig {
            enabled: true,
            size: "small".into(),
            steps: 40,
            batch: 32,
            learning_rate: 1e-3,
            warmup: 10,
            placements: 8,
        }
    }
}

impl Default for AblationsConfig {
    fn default() -> AblationsConfig {
        AblationsConfig { contactopt: true, more_videos: 2, demo_counts: vec![1, 10], gravity: true }
    }
}

impl Default for ReportConfig {
    fn default() -> ReportConfig {
        ReportConfig { pictures: true }
    }
}

/// The scene list entry that stands for the bundled scenes of a section.
pub const BUNDLED: &str = "bundled";

impl RunConfig {
    /// Reads a config file; its relative paths (captures, scene and hand files, a protocol file)
    /// are taken relative to the file's folder. Errors: an unreadable file, TOML that does not
    /// parse, an unknown key or a value of the wrong type (naming the file and the key), and
    /// the checks of [`RunConfig::check`].
    pub fn read(path: &Path) -> Result<RunConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let value: toml::Value =
            toml::from_str(&text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
        let mut config = RunConfig::from_value(value, path)?;
        let base = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        config.resolve_paths(base);
        Ok(config)
    }

    /// The config from a TOML value (`what` names it in errors), checked.
    pub fn from_value(value: toml::Value, what: &Path) -> Result<RunConfig> {
        let config: RunConfig = value
            .try_into()
            .map_err(|e: toml::de::Error| Error::Format { path: what.to_path_buf(), message: e.to_string() })?;
        config.check(what)?;
        Ok(config)
    }

    /// This config as a TOML value (the form sweeps edit).
    pub fn to_value(&self) -> Result<toml::Value> {
        toml::Value::try_from(self)
            .map_err(|e| Error::Format { path: PathBuf::from("run config"), message: e.to_string() })
    }

    /// Range checks the types cannot state: positive counts and rates, a known schedule and
    /// network size, a seed count of at least one.
    pub fn check(&self, what: &Path) -> Result<()> {
        let fail = |key: &str, problem: &str| {
            Err(Error::InvalidValue { what: format!("{}: {key}", what.display()), problem: problem.into() })
        };
        if self.grasps.seeds == 0 {
            return fail("grasps.seeds", "must be at least 1");
        }
        if self.grasps.contactopt_restarts == 0 {
            return fail("grasps.contactopt_restarts", "must be at least 1");
        }
        if self.dro.epochs == 0 || self.dro.batch == 0 || self.dro.grasps_per_object == 0 {
            return fail("dro.epochs, dro.batch, dro.grasps_per_object", "must be at least 1");
        }
        if !matches!(self.dro.schedule.as_str(), "constant" | "cosine") {
            return fail("dro.schedule", "constant or cosine");
        }
        if !(self.dro.learning_rate > 0.0 && self.policy.learning_rate > 0.0) {
            return fail("dro.learning_rate, policy.learning_rate", "must be positive");
        }
        if self.tasks.demos == 0 || self.ablations.demo_counts.contains(&0) {
            return fail("tasks.demos, ablations.demo_counts", "must be at least 1");
        }
        if !(self.tasks.range >= 0.0 && self.tasks.yaw_range_deg >= 0.0) {
            return fail("tasks.range, tasks.yaw_range_deg", "must be zero or positive");
        }
        if self.tasks.points.contains(&0) {
            return fail("tasks.points", "every cloud needs at least one point");
        }
        if !matches!(self.policy.size.as_str(), "small" | "simple" | "dp3") {
            return fail("policy.size", "small, simple or dp3");
        }
        if self.policy.steps == 0 || self.policy.batch == 0 || self.policy.placements == 0 {
            return fail("policy.steps, policy.batch, policy.placements", "must be at least 1");
        }
        Ok(())
    }

    /// Makes the relative paths absolute against `base`: capture folders always, scene and hand
    /// entries and the protocol where they name an existing file there (a bundled name stays).
    fn resolve_paths(&mut self, base: &Path) {
        let file_or_name = |entry: &mut String| {
            let candidate = base.join(&*entry);
            if Path::new(entry.as_str()).is_relative() && candidate.exists() {
                *entry = candidate.display().to_string();
            }
        };
        for capture in &mut self.grasps.captures {
            if capture.is_relative() {
                *capture = base.join(&*capture);
            }
        }
        self.grasps.scenes.iter_mut().for_each(file_or_name);
        self.tasks.scenes.iter_mut().for_each(file_or_name);
        file_or_name(&mut self.grasps.hand);
        file_or_name(&mut self.tasks.hand);
        file_or_name(&mut self.grasps.protocol);
    }
}

/// Sets the dotted `key` (`policy.steps`, `grasps.scenes`) of a config value to `value`.
/// Errors: a key that names no section or no key of one (the config's own keys only, so a typo
/// in a sweep is caught before anything runs).
pub fn set_key(config: &mut toml::Value, key: &str, value: toml::Value) -> Result<()> {
    let unknown = || Error::InvalidValue { what: format!("config key {key:?}"), problem: "no such key".into() };
    let mut at = config;
    let parts: Vec<&str> = key.split('.').collect();
    let (last, sections) = parts.split_last().ok_or_else(unknown)?;
    for part in sections {
        at = at.get_mut(*part).ok_or_else(unknown)?;
    }
    let table = at.as_table_mut().ok_or_else(unknown)?;
    let slot = table.get_mut(*last).ok_or_else(unknown)?;
    *slot = value;
    Ok(())
}
