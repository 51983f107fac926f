//! DP3's zarr layout (the `ReplayBuffer` of 3D Diffusion Policy), written and read with
//! `zarrs`: zarr v2, Blosc zstd with byte shuffle (level 1 by default, DP3's own files use 3),
//! which DP3's and DemoGen's Python loaders open unchanged.
//!
//! ```text
//! demos.zarr/
//!   data/point_cloud   T × N × 3  float32, chunks (100, N, 3)
//!   data/state         T × D      float32 (DP3's loaders)
//!   data/agent_pos     T × D      float32 (the same rows: DemoGen's generated files and loaders)
//!   data/action        T × Dₐ     float32
//!   meta/episode_ends  E          int64, cumulative end (exclusive) of each episode
//! ```
//!
//! `T` is the frames of all episodes together. The writer streams: rows are buffered until eight
//! chunks of 100 frames are full and then compressed (in parallel) and stored, so memory stays
//! at a few chunks per array whatever the dataset's size. [`crate::demogen::generate`] writes it
//! through [`crate::io::write_dir_atomically`], so an interrupted run leaves no half-written
//! dataset.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use zarrs::array::{Array, ArrayMetadata, ArraySubset};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::Group;
use zarrs::metadata::v2::{ArrayMetadataV2, GroupMetadataV2};
use zarrs::storage::store::MemoryStore;
use zarrs::storage::{ReadableStorageTraits, WritableStorageTraits};

use crate::error::{Error, Result};

/// Frames per chunk (DP3's).
pub const CHUNK_FRAMES: usize = 100;
/// Chunks buffered per store call: `zarrs` compresses the chunks of one call in parallel.
const FLUSH_CHUNKS: usize = 8;

fn zarr_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Format { path: path.to_path_buf(), message: e.to_string() }
}

/// One array being written: its rows buffered up to [`FLUSH_CHUNKS`] chunks.
///
/// Chunks are encoded by `zarrs` into a memory store and then written as plain files:
/// `zarrs`' filesystem store syncs every file to disk before returning (`fsync` per chunk),
/// which made writing a thousand demos I/O-bound at a few hundred MB/s; like the engine's
/// other output folders ([`crate::io::write_dir_atomically`]) the dataset is left to the OS
/// to write back.
struct RowWriter {
    array: Array<MemoryStore>,
    store: Arc<MemoryStore>,
    /// The dataset's folder (chunk keys are relative to it).
    root: PathBuf,
    /// Values per row (N × 3 for clouds, D for states).
    row: usize,
    /// The trailing dimensions of the array (after the frame axis).
    trailing: Vec<u64>,
    buffer: Vec<f32>,
    /// Frames stored so far.
    stored: u64,
}

impl RowWriter {
    fn push(&mut self, rows: &[f32], path: &Path) -> Result<()> {
        let mut rest = rows;
        while !rest.is_empty() {
            let room = FLUSH_CHUNKS * CHUNK_FRAMES * self.row - self.buffer.len();
            let take = room.min(rest.len());
            self.buffer.extend_from_slice(&rest[..take]);
            rest = &rest[take..];
            if self.buffer.len() == FLUSH_CHUNKS * CHUNK_FRAMES * self.row {
                self.flush(path)?;
            }
        }
        Ok(())
    }

    fn flush(&mut self, path: &Path) -> Result<()> {
        if self.buffer.is_empty() {
            return Ok(());
        }
        use rayon::prelude::*;
        let frames = (self.buffer.len() / self.row) as u64;
        let start = self.stored;
        debug_assert_eq!(start % CHUNK_FRAMES as u64, 0, "flushes start on chunk boundaries");
        // Whole chunks are compressed in parallel (one rayon task each: Blosc runs on one
        // thread per call); the last, partial chunk of the array goes through a subset write,
        // which pads it with the fill value as zarr v2 stores edge chunks.
        let chunk_len = CHUNK_FRAMES * self.row;
        let whole = self.buffer.len() / chunk_len;
        let first_chunk = start / CHUNK_FRAMES as u64;
        let zeros = vec![0u64; self.trailing.len()];
        let move_to_disk = |index: &[u64]| -> Result<()> {
            let key = self.array.chunk_key(index);
            let file = self.root.join(key.as_str());
            let bytes = self
                .store
                .get(&key)
                .map_err(|e| zarr_error(path, e))?
                .ok_or_else(|| zarr_error(path, "chunk not encoded"))?;
            std::fs::write(&file, &bytes[..]).map_err(|e| Error::io(&file, e))?;
            self.store.erase(&key).map_err(|e| zarr_error(path, e))
        };
        self.buffer[..whole * chunk_len].par_chunks(chunk_len).enumerate().try_for_each(|(c, data)| {
            let mut index = vec![first_chunk + c as u64];
            index.extend(&zeros);
            self.array.store_chunk(&index, data).map_err(|e| zarr_error(path, e))?;
            move_to_disk(&index)
        })?;
        if whole * chunk_len < self.buffer.len() {
            let from = start + (whole * CHUNK_FRAMES) as u64;
            let ranges: Vec<std::ops::Range<u64>> =
                std::iter::once(from..start + frames).chain(self.trailing.iter().map(|&d| 0..d)).collect();
            self.array
                .store_array_subset(&ArraySubset::new_with_ranges(&ranges), &self.buffer[whole * chunk_len..])
                .map_err(|e| zarr_error(path, e))?;
            let mut index = vec![first_chunk + whole as u64];
            index.extend(&zeros);
            move_to_disk(&index)?;
        }
        self.buffer.clear();
        self.stored += frames;
        Ok(())
    }
}

/// The zstd level DP3's own datasets use.
pub const DP3_ZSTD_LEVEL: u8 = 3;

/// The v2 metadata of an array `shape` of `dtype` chunked by [`CHUNK_FRAMES`] frames, Blosc
/// zstd at `level` with byte shuffle.
fn metadata(shape: &[u64], dtype: &str, level: u8) -> Result<ArrayMetadata> {
    let mut chunks = shape.to_vec();
    chunks[0] = (CHUNK_FRAMES as u64).min(shape[0].max(1));
    let json = serde_json::json!({
        "zarr_format": 2,
        "shape": shape,
        "chunks": chunks,
        "dtype": dtype,
        "compressor": { "id": "blosc", "cname": "zstd", "clevel": level, "shuffle": 1, "blocksize": 0 },
        "fill_value": 0,
        "order": "C",
        "filters": null,
    });
    let v2: ArrayMetadataV2 = serde_json::from_value(json)
        .map_err(|e| Error::InvalidValue { what: "zarr array metadata".into(), problem: e.to_string() })?;
    Ok(ArrayMetadata::V2(v2))
}

/// Shapes (and compression) of a DP3 dataset to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dp3Shape {
    /// zstd level of the Blosc chunks (1–9; DP3's own files: [`DP3_ZSTD_LEVEL`]; 1 writes
    /// about 1.7× faster for about 15 % more disk).
    pub zstd_level: u8,
    /// Frames of all episodes together.
    pub frames: usize,
    /// Points per cloud.
    pub points: usize,
    /// State width.
    pub state: usize,
    /// Action width.
    pub action: usize,
}

/// A streaming writer of a DP3 zarr dataset (see the module doc) into an empty folder; make
/// the folder with [`crate::io::write_dir_atomically`] so that the dataset appears whole or not
/// at all.
pub struct Dp3Writer {
    folder: PathBuf,
    shape: Dp3Shape,
    cloud: RowWriter,
    state: RowWriter,
    agent_pos: RowWriter,
    action: RowWriter,
    episode_ends: Vec<i64>,
    written: usize,
}

impl Dp3Writer {
    /// Starts a dataset of `shape` in `folder` (existing and empty). Errors: a zero
    /// dimension, a folder that cannot be written.
    pub fn create(folder: &Path, shape: Dp3Shape) -> Result<Dp3Writer> {
        if shape.frames == 0 || shape.points == 0 || shape.state == 0 || shape.action == 0 {
            return Err(Error::InvalidValue {
                what: format!("zarr dataset {}", folder.display()),
                problem: format!("{shape:?} has an empty dimension"),
            });
        }
        if !(1..=9).contains(&shape.zstd_level) {
            return Err(Error::InvalidValue {
                what: format!("zarr dataset {}", folder.display()),
                problem: format!("zstd level {} (1 to 9)", shape.zstd_level),
            });
        }
        let temporary = folder.to_path_buf();
        let store = Arc::new(FilesystemStore::new(&temporary).map_err(|e| zarr_error(&temporary, e))?);
        for group in ["/", "/data", "/meta"] {
            Group::new_with_metadata(store.clone(), group, GroupMetadataV2::new().into())
                .map_err(|e| zarr_error(&temporary, e))?
                .store_metadata()
                .map_err(|e| zarr_error(&temporary, e))?;
        }
        let frames = shape.frames as u64;
        let writer = |name: &str, trailing: Vec<u64>| -> Result<RowWriter> {
            let mut full = vec![frames];
            full.extend(&trailing);
            let meta = metadata(&full, "<f4", shape.zstd_level)?;
            Array::new_with_metadata(store.clone(), name, meta.clone())
                .map(|a| a.store_metadata())
                .map_err(|e| zarr_error(&temporary, e))?
                .map_err(|e| zarr_error(&temporary, e))?;
            let memory = Arc::new(MemoryStore::new());
            let array = Array::new_with_metadata(memory.clone(), name, meta).map_err(|e| zarr_error(&temporary, e))?;
            let row = trailing.iter().product::<u64>() as usize;
            Ok(RowWriter {
                array,
                store: memory,
                root: temporary.clone(),
                row,
                trailing,
                buffer: Vec::with_capacity(FLUSH_CHUNKS * CHUNK_FRAMES * row),
                stored: 0,
            })
        };
        Ok(Dp3Writer {
            cloud: writer("/data/point_cloud", vec![shape.points as u64, 3])?,
            state: writer("/data/state", vec![shape.state as u64])?,
            agent_pos: writer("/data/agent_pos", vec![shape.state as u64])?,
            action: writer("/data/action", vec![shape.action as u64])?,
            folder: temporary,
            shape,
            episode_ends: Vec::new(),
            written: 0,
        })
    }

    /// Appends one episode: `frames × points × 3` cloud values, `frames × state` states and
    /// `frames × action` actions. Errors: lengths that disagree with the shape, more frames
    /// than the dataset was created for.
    pub fn push_episode(&mut self, clouds: &[f32], states: &[f32], actions: &[f32]) -> Result<()> {
        let frames = states.len() / self.shape.state;
        let mismatch = |what: &str, expected: usize, got: usize| Error::ShapeMismatch {
            what: format!("zarr episode {} {what}", self.episode_ends.len()),
            expected,
            got,
        };
        if states.len() != frames * self.shape.state || frames == 0 {
            return Err(mismatch("states", frames.max(1) * self.shape.state, states.len()));
        }
        if clouds.len() != frames * self.shape.points * 3 {
            return Err(mismatch("clouds", frames * self.shape.points * 3, clouds.len()));
        }
        if actions.len() != frames * self.shape.action {
            return Err(mismatch("actions", frames * self.shape.action, actions.len()));
        }
        if self.written + frames > self.shape.frames {
            return Err(Error::InvalidValue {
                what: format!("zarr dataset {}", self.folder.display()),
                problem: format!("{} frames written, created for {}", self.written + frames, self.shape.frames),
            });
        }
        let path = self.folder.clone();
        self.cloud.push(clouds, &path)?;
        self.state.push(states, &path)?;
        self.agent_pos.push(states, &path)?;
        self.action.push(actions, &path)?;
        self.written += frames;
        self.episode_ends.push(self.written as i64);
        Ok(())
    }

    /// Stores the last chunks and `meta/episode_ends`. Errors: fewer frames written than the
    /// dataset was created for.
    pub fn finish(mut self) -> Result<()> {
        if self.written != self.shape.frames {
            return Err(Error::InvalidValue {
                what: format!("zarr dataset {}", self.folder.display()),
                problem: format!("{} frames written, created for {}", self.written, self.shape.frames),
            });
        }
        let path = self.folder.clone();
        for writer in [&mut self.cloud, &mut self.state, &mut self.agent_pos, &mut self.action] {
            writer.flush(&path)?;
        }
        let store = Arc::new(FilesystemStore::new(&path).map_err(|e| zarr_error(&path, e))?);
        let ends = Array::new_with_metadata(
            store,
            "/meta/episode_ends",
            metadata(&[self.episode_ends.len() as u64], "<i8", self.shape.zstd_level)?,
        )
        .map_err(|e| zarr_error(&path, e))?;
        ends.store_metadata().map_err(|e| zarr_error(&path, e))?;
        ends.store_array_subset(
            &ArraySubset::new_with_ranges(std::slice::from_ref(&(0..self.episode_ends.len() as u64))),
            self.episode_ends.as_slice(),
        )
        .map_err(|e| zarr_error(&path, e))
    }
}

/// A DP3 dataset read back: every array as f32 (int64 episode ends), row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Dp3Dataset {
    /// `frames × points × channels` cloud values.
    pub point_cloud: Vec<f32>,
    /// Points per cloud.
    pub points: usize,
    /// Channels per point (3: xyz, 6: xyz + rgb).
    pub channels: usize,
    /// `frames × state_width` (`data/state`, else `data/agent_pos`).
    pub state: Vec<f32>,
    /// State width.
    pub state_width: usize,
    /// `frames × action_width`.
    pub action: Vec<f32>,
    /// Action width.
    pub action_width: usize,
    /// Cumulative episode ends (exclusive).
    pub episode_ends: Vec<i64>,
}

impl Dp3Dataset {
    /// Frames of all episodes.
    pub fn frames(&self) -> usize {
        self.episode_ends.last().map_or(0, |&e| e as usize)
    }
}

/// Reads a DP3-layout zarr folder: ours, DP3's (`data/state`) or DemoGen's (`data/agent_pos`;
/// its source demos carry 6-channel clouds), float32 or float64. Errors name the folder and
/// the array: a missing key, an unsupported dtype, shapes that disagree, episode ends that do
/// not increase or do not end at the frame count.
pub fn read_dp3(path: &Path) -> Result<Dp3Dataset> {
    if !path.join(".zgroup").exists() && !path.join("data").exists() {
        return Err(Error::Format {
            path: path.to_path_buf(),
            message: "not a zarr v2 group (no .zgroup, no data/)".into(),
        });
    }
    let store = Arc::new(FilesystemStore::new(path).map_err(|e| zarr_error(path, e))?);
    let fail = |message: String| Error::Format { path: path.to_path_buf(), message };
    let open = |key: &str| -> Result<(Vec<u64>, String, Array<FilesystemStore>)> {
        let meta_path = path.join(key.trim_start_matches('/')).join(".zarray");
        let text = std::fs::read_to_string(&meta_path).map_err(|e| fail(format!("{key}: {e}")))?;
        let meta: serde_json::Value = serde_json::from_str(&text).map_err(|e| fail(format!("{key}/.zarray: {e}")))?;
        let dtype = meta["dtype"].as_str().unwrap_or_default().to_string();
        // The values are read whole, a chunk at a time: refuse a shape or chunk shape the machine
        // cannot hold, or whose element count overflows, before zarrs allocates for it (it
        // multiplies the chunk shape unchecked).
        for field in ["shape", "chunks"] {
            let dims: Option<Vec<u64>> =
                meta[field].as_array().map(|a| a.iter().filter_map(serde_json::Value::as_u64).collect());
            let dims = dims
                .filter(|d| Some(d.len()) == meta[field].as_array().map(Vec::len))
                .ok_or_else(|| fail(format!("{key}/.zarray: {field} is not a list of whole numbers")))?;
            let elements =
                dims.iter().try_fold(1u64, |n, &d| n.checked_mul(d)).and_then(|n| usize::try_from(n).ok()).ok_or_else(
                    || fail(format!("{key}/.zarray: {field} {dims:?} has more elements than can be counted")),
                )?;
            crate::limits::check_allocation(&format!("{}: {key} {field} elements", path.display()), elements, 8)?;
        }
        let array = Array::open(store.clone(), key).map_err(|e| fail(format!("{key}: {e}")))?;
        Ok((array.shape().to_vec(), dtype, array))
    };
    // `expect`: the shape the array must have, checked before its values are read (a cloud of
    // nine million channels is refused at once, not read for a minute).
    let floats = |key: &str, expect: &dyn Fn(&[u64]) -> Option<String>| -> Result<(Vec<u64>, Vec<f32>)> {
        let (shape, dtype, array) = open(key)?;
        if let Some(problem) = expect(&shape) {
            return Err(fail(format!("{key}: shape {shape:?}; {problem}")));
        }
        let all = array.subset_all();
        let values = match dtype.as_str() {
            "<f4" => array.retrieve_array_subset::<Vec<f32>>(&all).map_err(|e| fail(format!("{key}: {e}")))?,
            "<f8" => array
                .retrieve_array_subset::<Vec<f64>>(&all)
                .map_err(|e| fail(format!("{key}: {e}")))?
                .into_iter()
                .map(|v| v as f32)
                .collect(),
            other => return Err(fail(format!("{key}: dtype {other:?}; float32 or float64 expected"))),
        };
        Ok((shape, values))
    };
    let cloud = |shape: &[u64]| {
        (shape.len() != 3 || !(shape[2] == 3 || shape[2] == 6)).then(|| "T × N × 3 or × 6 expected".to_string())
    };
    let (cloud_shape, point_cloud) = floats("/data/point_cloud", &cloud)?;
    let frames = cloud_shape[0];
    let rows = |shape: &[u64]| {
        (shape.len() != 2 || shape[0] != frames).then(|| format!("{frames} × D expected (as data/point_cloud)"))
    };
    let state_key = if path.join("data/state/.zarray").exists() { "/data/state" } else { "/data/agent_pos" };
    let (state_shape, state) = floats(state_key, &rows)?;
    let (action_shape, action) = floats("/data/action", &rows)?;
    let (ends_shape, ends_dtype, ends_array) = open("/meta/episode_ends")?;
    let episode_ends: Vec<i64> = match ends_dtype.as_str() {
        "<i8" => ends_array
            .retrieve_array_subset::<Vec<i64>>(&ends_array.subset_all())
            .map_err(|e| fail(format!("meta/episode_ends: {e}")))?,
        "<i4" => ends_array
            .retrieve_array_subset::<Vec<i32>>(&ends_array.subset_all())
            .map_err(|e| fail(format!("meta/episode_ends: {e}")))?
            .into_iter()
            .map(i64::from)
            .collect(),
        other => return Err(fail(format!("meta/episode_ends: dtype {other:?}; int64 expected"))),
    };
    if ends_shape.len() != 1
        || episode_ends.windows(2).any(|w| w[0] >= w[1])
        || episode_ends.first().is_some_and(|&e| e <= 0)
    {
        return Err(fail(format!("meta/episode_ends: {episode_ends:?} do not increase from above 0")));
    }
    if episode_ends.last().copied() != Some(frames as i64) {
        return Err(fail(format!(
            "meta/episode_ends end at {:?}, the arrays have {frames} frames",
            episode_ends.last()
        )));
    }
    Ok(Dp3Dataset {
        point_cloud,
        points: cloud_shape[1] as usize,
        channels: cloud_shape[2] as usize,
        state,
        state_width: state_shape[1] as usize,
        action,
        action_width: action_shape[1] as usize,
        episode_ends,
    })
}

/// The task [`super::generate`] wrote into the zarr root's attributes (`.zattrs`, key
/// `vm_engine_task`), or `None` when there is none (a dataset written without a task, or by
/// DP3 or DemoGen). Errors name the file: malformed JSON, an invalid task.
pub fn read_task(folder: &Path) -> Result<Option<super::task::Task>> {
    let path = folder.join(".zattrs");
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let bad = |message: String| Error::Format { path: path.clone(), message };
    let attributes: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    let Some(value) = attributes.get("vm_engine_task") else { return Ok(None) };
    let task: super::task::Task = serde_json::from_value(value.clone()).map_err(|e| bad(e.to_string()))?;
    task.validate().map_err(|e| bad(e.to_string()))?;
    Ok(Some(task))
}
