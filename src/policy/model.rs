//! A trained policy on disk, and training one from a zarr dataset with checkpoints.
//!
//! The folder holds `policy.json` (format, sizes, steps, normalisers, options, the loss
//! history), `weights.bpk` (the EMA weights, what prediction loads), and for resuming
//! `model.bpk` (the raw weights) and `optimizer.bpk` (AdamW's state). A checkpoint is written
//! every `checkpoint_every` steps and at the end, each file under a temporary name and renamed.
//! A policy trained on a DemoGen dataset also holds the dataset's source
//! ([`crate::demogen::record::FILE`]), the scene its rollouts run in.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::net::{Dp3Net, UnetConfig};
use super::train::{Normalizers, PolicyData, PolicyTrainer, TrainOptions};
use super::windows::Steps;
use crate::demogen::record::SourceRecord;
use crate::error::{Error, Result};

/// The format string of `policy.json`.
pub const FORMAT: &str = "vm-engine policy 1";

/// `policy.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyInfo {
    /// [`FORMAT`].
    pub format: String,
    /// Network sizes.
    pub config: UnetConfig,
    /// Horizon and step counts.
    pub steps: Steps,
    /// Points per cloud the policy was trained on.
    pub points: usize,
    /// The normalisers fitted on the training data.
    pub normalizers: Normalizers,
    /// Training options.
    pub train: TrainOptions,
    /// Steps trained.
    pub step: u64,
    /// The dataset trained on.
    pub dataset: String,
    /// (step, mean loss over the steps since the previous entry).
    pub history: Vec<(u64, f64)>,
}

/// A trained policy: its description and EMA network (no autodiff).
pub struct Policy {
    /// `policy.json`.
    pub info: PolicyInfo,
    /// The EMA weights.
    pub net: Dp3Net,
    /// The DemoGen source of its training data, if the dataset carried one: its rollout scene.
    pub source: Option<SourceRecord>,
}

fn record_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Format { path: path.to_path_buf(), message: e.to_string() }
}

fn read_info(dir: &Path) -> Result<PolicyInfo> {
    crate::io::read_versioned_json(&dir.join("policy.json"), FORMAT, |i: &PolicyInfo| &i.format)
}

impl Policy {
    /// Loads the policy in `dir` onto `device`. Errors name the file: not a policy, weights of
    /// another configuration.
    pub fn read(dir: &Path, device: &Device) -> Result<Policy> {
        let info = read_info(dir)?;
        let weights = dir.join("weights.bpk");
        let record = burn::store::ModuleRecord::load(&weights).map_err(|e| record_error(&weights, e))?;
        let net = Dp3Net::new(&info.config, device)?.try_load_record(record).map_err(|e| {
            record_error(&weights, format!("{e} (weights of another configuration than policy.json's?)"))
        })?;
        let source =
            if dir.join(crate::demogen::record::FILE).exists() { Some(SourceRecord::read(dir)?) } else { None };
        Ok(Policy { info, net, source })
    }
}

fn write_checkpoint(trainer: &PolicyTrainer, info: &PolicyInfo, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let save = |name: &str, module: &Dp3Net| -> Result<()> {
        let (path, temporary) = (dir.join(name), dir.join(format!(".{name}.tmp")));
        let _unfinished = crate::io::Unfinished::new(&temporary);
        module.clone().into_record().save(&temporary).map_err(|e| record_error(&path, e))?;
        std::fs::rename(&temporary, &path).map_err(|e| Error::io(&path, e))
    };
    save("weights.bpk", &trainer.ema)?;
    save("model.bpk", trainer.model())?;
    let (path, temporary) = (dir.join("optimizer.bpk"), dir.join(".optimizer.bpk.tmp"));
    let _unfinished = crate::io::Unfinished::new(&temporary);
    trainer.save_optimizer(&temporary).map_err(|e| record_error(&path, e))?;
    std::fs::rename(&temporary, &path).map_err(|e| Error::io(&path, e))?;
    crate::io::write_json(&dir.join("policy.json"), info)
}

/// Trains a policy of `config` on `data` (from `dataset`, its name recorded) into `dir` until
/// `total_steps` steps, checkpointing every `checkpoint_every` (with `source`, the dataset's
/// DemoGen source, written into `dir` once); a `dir` holding a policy of the
/// same sizes and steps resumes from it (weights, EMA, AdamW, step count; the batches continue
/// from a fresh stream). `progress(step, total, loss)` after every step. Errors: a `dir` that
/// holds something else, a policy of other sizes there, a failing step or write.
#[allow(clippy::too_many_arguments)]
pub fn train(
    data: &PolicyData,
    dataset: &str,
    config: UnetConfig,
    options: TrainOptions,
    total_steps: u64,
    checkpoint_every: u64,
    dir: &Path,
    source: Option<&SourceRecord>,
    device: &Device,
    mut progress: impl FnMut(u64, u64, f64),
) -> Result<PolicyInfo> {
    let mut trainer = PolicyTrainer::new(config.clone(), device, options.clone())?;
    let mut info = PolicyInfo {
        format: FORMAT.into(),
        config,
        steps: data.steps,
        points: data.points,
        normalizers: data.normalizers.clone(),
        train: options,
        step: 0,
        dataset: dataset.to_string(),
        history: Vec::new(),
    };
    if dir.join("policy.json").exists() {
        let previous = read_info(dir)?;
        if previous.config != info.config || previous.steps != info.steps {
            return Err(Error::InvalidValue {
                what: format!("policy folder {}", dir.display()),
                problem: "holds a policy of other sizes or steps; give another folder to train a new one".into(),
            });
        }
        trainer.resume(dir)?;
        info.step = previous.step;
        info.history = previous.history;
    } else if dir.exists() && std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.next().is_some() {
        return Err(Error::InvalidValue {
            what: format!("output folder {}", dir.display()),
            problem: "is not empty and holds no policy.json: not replaced".into(),
        });
    }
    if let Some(record) = source {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        record.write(dir)?;
    }
    let (mut sum, mut count) = (0.0, 0u64);
    while trainer.step < total_steps {
        let loss = trainer.step(data)?;
        (sum, count) = (sum + loss, count + 1);
        info.step = trainer.step;
        progress(trainer.step, total_steps, loss);
        if trainer.step % checkpoint_every.max(1) == 0 || trainer.step == total_steps {
            info.history.push((trainer.step, sum / count.max(1) as f64));
            (sum, count) = (0.0, 0);
            write_checkpoint(&trainer, &info, dir)?;
        }
    }
    Ok(info)
}
