//! `vm-engine eval-grasps`: a grasp set under a protocol, success rates per object.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::grasps::{GraspRecord, GraspSet};
use super::{Protocol, SimHand, SimObject, Trial, TrialResult};
use crate::error::{Error, Result};

/// One evaluated grasp.
#[derive(Clone, Debug, Serialize)]
pub struct GraspOutcome {
    /// Index in the grasp file.
    pub grasp: usize,
    /// Object name.
    pub object: String,
    /// The grasp's label.
    pub label: Option<String>,
    /// The trial.
    pub result: TrialResult,
}

/// Success rate of one object (and per label).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct ObjectRate {
    /// Object name.
    pub object: String,
    /// Trials.
    pub trials: usize,
    /// Successful trials.
    pub successes: usize,
    /// successes / trials.
    pub rate: f64,
    /// Trials that started deeper inside the object than the protocol tolerates (not simulated).
    pub start_too_deep: usize,
    /// Median over the trials of the deepest hand point inside the object at the start, m.
    pub median_start_penetration: f64,
    /// `(trials, successes)` per label.
    pub by_label: BTreeMap<String, (usize, usize)>,
}

/// The name a `--objects` spec is known by in grasp files: a folder's or file's stem, or the
/// bundled name itself.
pub fn object_key(spec: &str) -> String {
    let path = Path::new(spec);
    if path.exists() { path.file_stem().and_then(|s| s.to_str()).unwrap_or(spec).to_string() } else { spec.to_string() }
}

/// The objects `set` (read from `path`) needs: those it names by mesh
/// ([`GraspSet::mesh_objects`]), the `specs` given (`--objects`), and bundled objects it names
/// that neither gives. A spec's key that a mesh entry also names is an error (two meshes for one
/// name); an object found nowhere is left for [`evaluate`] to report.
pub fn resolve_objects(set: &GraspSet, path: &Path, specs: &[String]) -> Result<BTreeMap<String, SimObject>> {
    let mut objects = set.mesh_objects(path)?;
    for (key, object) in super::objects::load_objects(specs)? {
        if objects.contains_key(&key) {
            return Err(Error::Format {
                path: path.to_path_buf(),
                message: format!("object {key:?} has its own mesh in the grasp file and is also given by --objects"),
            });
        }
        let _ = objects.insert(key, object);
    }
    let bundled: Vec<&str> = set
        .grasps
        .iter()
        .map(|g| g.object.as_str())
        .filter(|name| !objects.contains_key(*name) && crate::geom::objects::bundled_object(name).is_ok())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    for name in bundled {
        let _ = objects.insert(name.to_string(), super::objects::load_object(name)?);
    }
    Ok(objects)
}

/// Builds the trials of `set` (read from `path`) for `hand`, runs them under `protocol` in
/// parallel and sums them up per object. Errors name the grasp file: an object not among
/// `objects`, a joint the hand lacks; a failing trial's error names its grasp.
pub fn evaluate(
    backend: &crate::Backend,
    hand: &SimHand,
    objects: &BTreeMap<String, SimObject>,
    set: &GraspSet,
    path: &Path,
    protocol: &Protocol,
    record: bool,
) -> Result<(Vec<GraspOutcome>, Vec<ObjectRate>)> {
    let mut by_object: BTreeMap<&str, Vec<(usize, &GraspRecord, Trial)>> = BTreeMap::new();
    for (g, grasp) in set.grasps.iter().enumerate() {
        if !objects.contains_key(&grasp.object) {
            return Err(Error::Format {
                path: path.to_path_buf(),
                message: format!(
                    "grasp {g}: object {:?} is not among the objects given ({})",
                    grasp.object,
                    objects.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            });
        }
        let q = grasp.configuration(hand.model, g, path)?;
        by_object.entry(&grasp.object).or_default().push((
            g,
            grasp,
            Trial { q, world_T_object: grasp.world_T_object() },
        ));
    }
    let mut outcomes = Vec::new();
    let mut rates = Vec::new();
    let progress = crate::progress::Progress::new("eval-grasps", set.grasps.len() as u64, "trials");
    for (name, entries) in by_object {
        let object = &objects[name];
        progress.set_message(name);
        let trials: Vec<Trial> = entries.iter().map(|e| e.2.clone()).collect();
        let results = super::simulate_batch_with(backend, hand, object, &trials, protocol, record, &progress)?;
        let mut rate = ObjectRate {
            object: name.into(),
            trials: 0,
            successes: 0,
            rate: 0.0,
            start_too_deep: 0,
            median_start_penetration: 0.0,
            by_label: BTreeMap::new(),
        };
        let mut start_depths = Vec::with_capacity(entries.len());
        for ((g, grasp, _), result) in entries.into_iter().zip(results) {
            let result = result.map_err(|e| Error::InvalidValue {
                what: format!("grasp {g} of {}", path.display()),
                problem: e.to_string(),
            })?;
            rate.trials += 1;
            rate.successes += usize::from(result.success);
            rate.start_too_deep += usize::from(result.verdict == super::Verdict::StartTooDeep);
            start_depths.push(result.start.max_penetration);
            let label = rate.by_label.entry(grasp.label.clone().unwrap_or_else(|| "-".into())).or_default();
            label.0 += 1;
            label.1 += usize::from(result.success);
            outcomes.push(GraspOutcome { grasp: g, object: name.into(), label: grasp.label.clone(), result });
        }
        rate.rate = rate.successes as f64 / rate.trials.max(1) as f64;
        start_depths.sort_by(f64::total_cmp);
        rate.median_start_penetration = start_depths.get(start_depths.len() / 2).copied().unwrap_or(0.0);
        rates.push(rate);
    }
    outcomes.sort_by_key(|o| o.grasp);
    Ok((outcomes, rates))
}

/// Trials and successes over every object of `rates`, and the success rate (0 without trials).
pub fn overall(rates: &[ObjectRate]) -> (usize, usize, f64) {
    let trials: usize = rates.iter().map(|r| r.trials).sum();
    let successes: usize = rates.iter().map(|r| r.successes).sum();
    (trials, successes, if trials == 0 { 0.0 } else { successes as f64 / trials as f64 })
}

/// The Markdown table of `rates`: per object its trials, success rate, trials that started too
/// deep, the median start depth, then successes over trials per label.
pub fn table(rates: &[ObjectRate]) -> String {
    let mut labels: Vec<&String> = rates.iter().flat_map(|r| r.by_label.keys()).collect();
    labels.sort();
    labels.dedup();
    let mut headers: Vec<String> =
        ["object", "trials", "success %", "start too deep", "median start depth mm"].map(String::from).to_vec();
    headers.extend(labels.iter().map(|l| l.to_string()));
    let mut table = crate::table::Table::new(headers);
    for r in rates {
        let mut cells = vec![
            r.object.clone(),
            r.trials.to_string(),
            format!("{:.1}", 100.0 * r.rate),
            r.start_too_deep.to_string(),
            format!("{:.1}", 1e3 * r.median_start_penetration),
        ];
        cells.extend(labels.iter().map(|label| match r.by_label.get(*label) {
            Some((n, s)) => format!("{s}/{n}"),
            None => "-".into(),
        }));
        table.row(cells);
    }
    if !labels.is_empty() {
        table.legend("label columns: trials held / trials with that label");
    }
    table.to_string()
}
