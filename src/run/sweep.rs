//! `vm-engine sweep`: a grid of runs over config keys, split into shards for a cluster.
//!
//! A sweep file names a base config (optional), fixed settings and a grid:
//!
//! ```toml
//! base = "run.toml"            # relative to the sweep file; default: the bundled default
//! [set]                        # applied to every point
//! "grasps.enabled" = false
//! [grid]                       # every combination of these values is one point
//! "policy.steps" = [20, 40]
//! "tasks.demos" = [10, 100]
//! ```
//!
//! Points are numbered in the grid's order (keys sorted, the last key varying fastest). Point
//! `p` runs into `OUT/points/pNNNN` (its `point.json` says which values it has); shard `I` of
//! `N` runs the points with `p % N == I`, so shards on a shared file system write disjoint
//! folders and may run at once. A point takes the finished stage of any other point in the
//! sweep folder whose key is its own (the same build, inputs and settings: the same result),
//! copying only the record into its own folder; stage records are written atomically, so a
//! shard running beside it is read either before or after, never half-way. A sweep over policy
//! settings thus reconstructs each video once. `sweep merge OUT` gathers every point's metrics into
//! `OUT/sweep.csv` and a chart; timings stay in each point's report, so merged shards give the
//! table the unsplit sweep gives.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::RunConfig;
use crate::error::{Error, Result};

/// A sweep file.
#[derive(Clone, Debug)]
pub struct Sweep {
    /// The base config as a TOML value, the fixed settings applied.
    pub base: toml::Value,
    /// `(key, values)` of the grid, keys sorted.
    pub grid: Vec<(String, Vec<toml::Value>)>,
    /// Where the sweep file is (named in errors).
    pub path: PathBuf,
}

/// One point of a sweep: its number and its grid values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Point {
    /// The point's number in the grid.
    pub index: usize,
    /// `(key, value)` per grid key, in the grid's order (values as TOML text).
    pub values: Vec<(String, String)>,
}

/// A shard: `index` of `count` (0-based, as a Slurm array's task id).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// This shard, 0 ≤ index < count.
    pub index: usize,
    /// Shards in all.
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = Error;
    /// `I/N` with `0 ≤ I < N`.
    fn from_str(text: &str) -> Result<Shard> {
        let bad = || Error::InvalidSetting {
            name: "--shard".into(),
            value: text.into(),
            expected: "I/N with 0 <= I < N (I as a Slurm array task id, from 0)".into(),
        };
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) =
            (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Sweep {
    /// Reads a sweep file. Errors: unreadable or malformed TOML, an unknown top-level key, a
    /// grid key that is not a config key or whose values are not a non-empty array, a base
    /// config that does not read, a point whose config does not check (all naming the file).
    pub fn read(path: &Path) -> Result<Sweep> {
        let fail = |message: String| Error::Format { path: path.to_path_buf(), message };
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let table: toml::Table = toml::from_str(&text).map_err(|e| fail(e.to_string()))?;
        if let Some(key) = table.keys().find(|k| !["base", "set", "grid"].contains(&k.as_str())) {
            return Err(fail(format!("unknown key {key:?} (base, set, grid)")));
        }
        let folder = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let base_config = match table.get("base") {
            Some(toml::Value::String(base)) => RunConfig::read(&folder.join(base))?,
            Some(_) => return Err(fail("base: a config file name".into())),
            None => RunConfig::default(),
        };
        let mut base = base_config.to_value()?;
        if let Some(set) = table.get("set") {
            let set = set.as_table().ok_or_else(|| fail("[set]: a table of config keys".into()))?;
            for (key, value) in set {
                super::config::set_key(&mut base, key, value.clone()).map_err(|e| fail(format!("[set] {e}")))?;
            }
        }
        let mut grid = Vec::new();
        if let Some(entries) = table.get("grid") {
            let entries = entries.as_table().ok_or_else(|| fail("[grid]: a table of config keys".into()))?;
            for (key, values) in entries {
                let values = match values {
                    toml::Value::Array(values) if !values.is_empty() => values.clone(),
                    _ => return Err(fail(format!("[grid] {key:?}: a non-empty array of values"))),
                };
                grid.push((key.clone(), values));
            }
        }
        grid.sort_by(|a, b| a.0.cmp(&b.0));
        let sweep = Sweep { base, grid, path: path.to_path_buf() };
        for p in 0..sweep.points() {
            sweep.config(p)?;
        }
        Ok(sweep)
    }

    /// Points in the grid (1 for an empty grid: the base itself).
    pub fn points(&self) -> usize {
        self.grid.iter().map(|(_, v)| v.len()).product()
    }

    /// Point `p`'s value of each grid key, in the grid's order (the last key varying fastest).
    fn values(&self, p: usize) -> Vec<(&str, &toml::Value)> {
        let mut rest = p;
        let mut values: Vec<(&str, &toml::Value)> = self
            .grid
            .iter()
            .rev()
            .map(|(key, options)| {
                let value = &options[rest % options.len()];
                rest /= options.len();
                (key.as_str(), value)
            })
            .collect();
        values.reverse();
        values
    }

    /// Point `p`'s grid values.
    pub fn point(&self, p: usize) -> Point {
        let values = self.values(p).into_iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        Point { index: p, values }
    }

    /// Point `p`'s config. Errors: a grid key that is no config key, a value of the wrong type.
    pub fn config(&self, p: usize) -> Result<RunConfig> {
        let mut value = self.base.clone();
        for (key, option) in self.values(p) {
            super::config::set_key(&mut value, key, option.clone())
                .map_err(|e| Error::Format { path: self.path.clone(), message: format!("[grid] {e}") })?;
        }
        RunConfig::from_value(value, &self.path)
    }

    /// The points of `shard` (all without one).
    pub fn shard_points(&self, shard: Option<Shard>) -> Vec<usize> {
        (0..self.points()).filter(|p| shard.is_none_or(|s| p % s.count == s.index)).collect()
    }
}

/// The folder of point `p` in the sweep folder `out`.
pub fn point_dir(out: &Path, p: usize) -> PathBuf {
    out.join("points").join(format!("p{p:04}"))
}

/// The folders of the points in the sweep folder `out` other than point `p` (those started so
/// far, by any shard): where point `p` may find finished stages.
pub fn other_points(out: &Path, p: usize) -> Vec<PathBuf> {
    let own = point_dir(out, p);
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(out.join("points"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|d| d.is_dir() && *d != own)
        .collect();
    dirs.sort();
    dirs
}

/// Writes `point.json` for `point` into its folder (made).
pub fn write_point(out: &Path, point: &Point) -> Result<PathBuf> {
    let dir = point_dir(out, point.index);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    crate::io::write_json(&dir.join("point.json"), point)?;
    Ok(dir)
}

/// The merged sweep: one row per point, its grid values and metrics.
#[derive(Clone, Debug, PartialEq)]
pub struct Merged {
    /// Grid keys, in order.
    pub keys: Vec<String>,
    /// Metric names (the union over points), sorted.
    pub metrics: Vec<String>,
    /// Per point: its values and its metrics (`None` where a point has no such metric).
    pub rows: Vec<(Point, Vec<Option<f64>>)>,
}

/// Gathers every point of the sweep folder `out` (each `point.json` with its `report.json`).
/// Errors: no points, a point without its report (not run yet, or still running: named).
pub fn merge(out: &Path) -> Result<Merged> {
    let points_dir = out.join("points");
    let entries = std::fs::read_dir(&points_dir).map_err(|e| Error::io(&points_dir, e))?;
    let mut dirs: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
    dirs.sort();
    if dirs.is_empty() {
        return Err(Error::Empty { what: format!("{}: sweep points", points_dir.display()) });
    }
    let mut rows = Vec::new();
    let mut names = std::collections::BTreeSet::new();
    for dir in &dirs {
        let point: Point = read_json(&dir.join("point.json"))?;
        let report_path = dir.join("report.json");
        if !report_path.exists() {
            return Err(Error::InvalidValue {
                what: format!("sweep point {}", dir.display()),
                problem: "has no report.json: its shard has not finished".into(),
            });
        }
        #[derive(Deserialize)]
        struct Metrics {
            metrics: BTreeMap<String, f64>,
        }
        let metrics: Metrics = read_json(&report_path)?;
        names.extend(metrics.metrics.keys().cloned());
        rows.push((point, metrics.metrics));
    }
    rows.sort_by_key(|(p, _)| p.index);
    let metrics: Vec<String> = names.into_iter().collect();
    let keys = rows[0].0.values.iter().map(|(k, _)| k.clone()).collect();
    let rows = rows
        .into_iter()
        .map(|(point, m)| {
            let values = metrics.iter().map(|name| m.get(name).copied()).collect();
            (point, values)
        })
        .collect();
    Ok(Merged { keys, metrics, rows })
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })
}

impl Merged {
    /// The rows as CSV: `point`, the grid keys, then the metrics (empty where a point has none).
    pub fn csv(&self) -> String {
        let quote = |s: &str| {
            if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
        };
        let mut header = vec!["point".to_string()];
        header.extend(self.keys.iter().map(|k| quote(k)));
        header.extend(self.metrics.iter().map(|k| quote(k)));
        let mut text = header.join(",") + "\n";
        for (point, values) in &self.rows {
            let mut cells = vec![point.index.to_string()];
            cells.extend(point.values.iter().map(|(_, v)| quote(v)));
            cells.extend(values.iter().map(|v| v.map_or(String::new(), |v| format!("{v}"))));
            text += &(cells.join(",") + "\n");
        }
        text
    }

    /// The rows as a Markdown table (rates as percentages).
    pub fn table(&self) -> String {
        let mut header = vec!["point".to_string()];
        header.extend(self.keys.iter().cloned());
        header.extend(self.metrics.iter().cloned());
        let mut table = crate::table::Table::new(header);
        for (point, values) in &self.rows {
            let mut cells = vec![point.index.to_string()];
            cells.extend(point.values.iter().map(|(_, v)| v.clone()));
            cells.extend(values.iter().map(|v| v.map_or("-".into(), |v| format!("{v:.3}"))));
            table.row(cells);
        }
        table.to_string()
    }

    /// A bar chart of `metric` per point. Errors: a metric no point has.
    pub fn chart(&self, metric: &str) -> Result<crate::io::Image8> {
        let column = self.metrics.iter().position(|m| m == metric).ok_or_else(|| Error::InvalidValue {
            what: format!("metric {metric:?}"),
            problem: format!("not in the sweep's reports (they have: {})", self.metrics.join(", ")),
        })?;
        let bars: Vec<(String, f64)> = self
            .rows
            .iter()
            .map(|(point, values)| {
                let label: Vec<String> = point.values.iter().map(|(k, v)| format!("{k}={v}")).collect();
                (
                    if label.is_empty() { format!("p{}", point.index) } else { label.join(" ") },
                    values[column].unwrap_or(0.0),
                )
            })
            .collect();
        let max = bars.iter().map(|b| b.1).fold(0.0, f64::max);
        let max = if max > 0.0 { max * 1.05 } else { 1.0 };
        crate::view::plot::bar_chart(&format!("sweep: {metric}"), metric, &bars, max, 720)
    }
}
