//! Stages of a run and when they are skipped.
//!
//! Every stage has a key: a hash of the build (version, executable size and time), the stage's
//! name, its settings and the keys of the stages it reads from (so a changed upstream result
//! re-runs everything downstream; a user's capture enters by the digest of its files). A
//! finished stage stores its key, its result and its time in `RUN/stages/NAME.json`, written
//! atomically after everything it made is in place. On a re-run a stage whose stored key is its
//! key again is not run: its stored result is taken. A run stopped mid-stage therefore re-runs
//! that stage (the long ones keep their own finished units: a chain video, a training
//! checkpoint) and nothing before it.
//!
//! A stage that fails is reported with its error; the stages that read from it are reported as
//! blocked, and every other stage still runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// What became of a stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageStatus {
    /// It ran in this invocation.
    Ran,
    /// Its stored result was taken (same key).
    Kept,
    /// It failed; the message says why.
    Failed,
    /// A stage it reads from failed or was blocked.
    Blocked,
}

/// One stage in the report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    /// The stage's name.
    pub name: String,
    /// What became of it.
    pub status: StageStatus,
    /// Seconds its computation took when it ran (for a kept stage: when it was made).
    pub seconds: f64,
    /// The error (failed) or the failed stage (blocked).
    pub message: Option<String>,
}

/// What a finished stage stores.
#[derive(Serialize, Deserialize)]
struct Stored<T> {
    key: String,
    seconds: f64,
    value: T,
}

/// Runs stages in a run folder, skipping those whose key is unchanged.
pub struct Runner {
    dir: PathBuf,
    build: serde_json::Value,
    keys: BTreeMap<String, String>,
    /// Every stage so far, in order.
    pub stages: Vec<StageReport>,
    /// Other run folders whose finished stages may be taken when their key is this stage's
    /// (the earlier points of one sweep shard).
    pub shared: Vec<PathBuf>,
    /// Called with a line when a stage starts, is kept, fails or is blocked.
    pub log: Box<dyn FnMut(&str)>,
}

impl Runner {
    /// A runner on the run folder `dir` (created; kept as an absolute path). Errors: a folder
    /// that cannot be made.
    pub fn new(dir: &Path) -> Result<Runner> {
        std::fs::create_dir_all(dir.join("stages")).map_err(|e| Error::io(dir, e))?;
        // Absolute: results name the files they made, and a re-run from another folder finds them.
        let dir = std::fs::canonicalize(dir).map_err(|e| Error::io(dir, e))?;
        Ok(Runner {
            dir,
            build: crate::io::build_identity().unwrap_or(serde_json::Value::Null),
            keys: BTreeMap::new(),
            stages: Vec::new(),
            shared: Vec::new(),
            log: Box::new(|_| {}),
        })
    }

    /// The run folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Runs the stage `name` (or takes its stored result), reading from the stages `needs`, with
    /// `settings` (everything else that decides its result), computing with `compute(folder)`
    /// where `folder` is `RUN/NAME` (created). Returns its result, or `None` when it failed or
    /// a stage in `needs` has no result (both reported).
    pub fn stage<T: Serialize + DeserializeOwned>(
        &mut self,
        name: &str,
        needs: &[&str],
        settings: &impl Serialize,
        compute: impl FnOnce(&Path) -> Result<T>,
    ) -> Option<T> {
        if let Some(missing) = needs.iter().find(|n| !self.keys.contains_key(**n)) {
            self.block(name, missing);
            return None;
        }
        let upstream: BTreeMap<&str, &String> = needs.iter().map(|n| (*n, &self.keys[*n])).collect();
        let settings = serde_json::to_value(settings).unwrap_or(serde_json::Value::Null);
        let identity = serde_json::json!({
            "build": self.build, "stage": name, "settings": settings, "needs": upstream,
        });
        let key = format!("{:016x}", crate::io::fnv1a(identity.to_string().as_bytes(), crate::io::FNV_OFFSET));
        let record = self.dir.join("stages").join(format!("{name}.json"));
        let candidates = std::iter::once(record.clone())
            .chain(self.shared.iter().map(|d| d.join("stages").join(format!("{name}.json"))));
        for candidate in candidates {
            if let Ok(text) = std::fs::read_to_string(&candidate)
                && let Ok(stored) = serde_json::from_str::<Stored<T>>(&text)
                && stored.key == key
            {
                if candidate != record && crate::io::write_atomically(&record, text.as_bytes()).is_err() {
                    continue;
                }
                (self.log)(&format!("{name}: kept (inputs and settings unchanged)"));
                self.keys.insert(name.to_string(), key);
                self.report(name, StageStatus::Kept, stored.seconds, None);
                return Some(stored.value);
            }
        }
        (self.log)(&format!("{name}: running"));
        let folder = self.dir.join(name);
        let started = std::time::Instant::now();
        let outcome =
            std::fs::create_dir_all(&folder).map_err(|e| Error::io(&folder, e)).and_then(|()| compute(&folder));
        let seconds = started.elapsed().as_secs_f64();
        let stored = outcome.and_then(|value| {
            let text = serde_json::to_string_pretty(&Stored { key: key.clone(), seconds, value })
                .map_err(|e| Error::Format { path: record.clone(), message: e.to_string() })?;
            crate::io::write_atomically(&record, text.as_bytes())?;
            // Read back: the result later stages see is the stored one, in a run or a re-run.
            serde_json::from_str::<Stored<T>>(&text)
                .map_err(|e| Error::Format { path: record.clone(), message: e.to_string() })
        });
        match stored {
            Ok(stored) => {
                (self.log)(&format!("{name}: done in {seconds:.1} s"));
                self.keys.insert(name.to_string(), key);
                self.report(name, StageStatus::Ran, seconds, None);
                Some(stored.value)
            }
            Err(e) => {
                let message = e.to_string();
                (self.log)(&format!("{name}: FAILED: {message}"));
                self.report(name, StageStatus::Failed, seconds, Some(message));
                None
            }
        }
    }

    /// Reports the stage `name` as blocked by the stage `missing`, which has no result (it
    /// failed, was blocked itself, or never ran), without running it.
    pub fn block(&mut self, name: &str, missing: &str) {
        let message = format!("needs stage {missing}, which has no result");
        (self.log)(&format!("{name}: blocked ({message})"));
        self.report(name, StageStatus::Blocked, 0.0, Some(message));
    }

    fn report(&mut self, name: &str, status: StageStatus, seconds: f64, message: Option<String>) {
        self.stages.push(StageReport { name: name.to_string(), status, seconds, message });
    }
}
