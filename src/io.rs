//! Output files: every file is written under a temporary name beside its destination and renamed
//! when complete, so a reader never sees a half-written file. While a temporary file or staging
//! folder exists it is registered ([`Unfinished`]), so an interrupted process can remove it
//! ([`remove_in_progress`], used by [`crate::interrupt`]).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::error::{Error, Result};

/// The temporary files and staging folders being written now.
static IN_PROGRESS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn in_progress() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    // A panic elsewhere while the list was held leaves it valid; keep using it.
    IN_PROGRESS.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A temporary output (file or folder) registered for as long as this value lives: create it
/// before writing to `path`, and drop it after the rename into place (or after removing `path` on
/// failure).
#[derive(Debug)]
pub struct Unfinished(PathBuf);

impl Unfinished {
    /// Registers `path` as an output being written.
    pub fn new(path: &Path) -> Unfinished {
        in_progress().push(path.to_path_buf());
        Unfinished(path.to_path_buf())
    }
}

impl Drop for Unfinished {
    fn drop(&mut self) {
        let mut list = in_progress();
        if let Some(at) = list.iter().rposition(|p| *p == self.0) {
            list.swap_remove(at);
        }
    }
}

/// Removes every registered temporary output (files and folders) and returns how many existed.
/// For a process about to exit (see [`crate::interrupt`]): the register stays locked afterwards,
/// so no thread can start or finish an output between the removal and the exit.
pub fn remove_in_progress() -> usize {
    let list = in_progress();
    let mut removed = 0;
    for path in list.iter() {
        let gone = if path.is_dir() { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) };
        removed += usize::from(gone.is_ok());
    }
    // Left locked on purpose when the caller exits next: nothing can start a new output.
    std::mem::forget(list);
    removed
}

/// Reads and parses the JSON file `path`, then checks its format tag (`format_of` picks it
/// from the parsed value) against `expected`: every versioned hand-off file's first step.
/// Errors name the file: missing or unreadable, malformed, another format or version.
pub fn read_versioned_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    expected: &str,
    format_of: impl FnOnce(&T) -> &str,
) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let value: T =
        serde_json::from_str(&text).map_err(|e| Error::Format { path: path.to_path_buf(), message: e.to_string() })?;
    let found = format_of(&value);
    if found != expected {
        return Err(Error::Format {
            path: path.to_path_buf(),
            message: format!("format {found:?}; this engine reads {expected:?}"),
        });
    }
    Ok(value)
}

/// Writes `bytes` to `path` atomically (temporary file in the same folder, synced, renamed).
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomically_with(path, |out| out.write_all(bytes))
}

/// Writes `path` atomically as it is produced: `fill` streams into a buffered temporary file in
/// the same folder, which is then synced and renamed into place. Large outputs (a grasp set of a
/// million grasps, a dense point cloud) never exist whole in memory, and on any error, or an
/// interrupt while `fill` runs, the temporary file goes and `path` is left as it was. Errors name
/// `path`.
pub fn write_atomically_with(path: &Path, fill: impl FnOnce(&mut dyn Write) -> std::io::Result<()>) -> Result<()> {
    let file_name = path
        .file_name()
        .ok_or_else(|| Error::Format { path: path.to_path_buf(), message: "not a file path".into() })?;
    let tmp = path.with_file_name(format!(".{}.tmp", file_name.to_string_lossy()));
    let _unfinished = Unfinished::new(&tmp);
    let result = (|| {
        let mut out = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&tmp)?);
        fill(&mut out)?;
        let file = out.into_inner().map_err(std::io::IntoInnerError::into_error)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Writes `value` to `path` as pretty-printed JSON, streamed and atomic
/// ([`write_atomically_with`]): the same bytes as `serde_json::to_string_pretty`, without the
/// whole text in memory.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    write_atomically_with(path, |out| serde_json::to_writer_pretty(out, value).map_err(std::io::Error::from))
}

/// Builds the folder `out` whole or not at all: `fill` writes into `OUT.partial` (cleared first);
/// on success the result is renamed to `out`, replacing an earlier one. An existing `out` is
/// replaced only if it holds the file `marker` (it is one of ours) or is empty — checked before
/// `fill` runs, so nothing is computed for an output that would be refused. On failure the
/// partial folder is removed and `out` is untouched.
pub fn write_dir_atomically(out: &Path, marker: &str, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if out.exists() {
        let empty = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?.next().is_none();
        if !empty && !out.join(marker).exists() {
            return Err(Error::InvalidValue {
                what: format!("output folder {}", out.display()),
                problem: format!("exists and is not one of ours (no {marker}); refusing to replace it"),
            });
        }
    }
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "output".into());
    let staging = out.with_file_name(format!("{name}.partial"));
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
    }
    let _unfinished = Unfinished::new(&staging);
    std::fs::create_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
    if let Err(e) = fill(&staging) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| Error::io(out, e))?;
    }
    std::fs::rename(&staging, out).map_err(|e| Error::io(out, e))
}

/// An ASCII PLY point cloud with normals (`x y z nx ny nz` per vertex), written atomically.
/// Positions in metres. `positions` and `normals` are `[x, y, z, _]` and must have equal lengths.
pub fn write_points_ply(path: &Path, positions: &[[f32; 4]], normals: &[[f32; 4]]) -> Result<()> {
    if positions.len() != normals.len() {
        return Err(Error::ShapeMismatch {
            what: "normals (one per point)".into(),
            expected: positions.len(),
            got: normals.len(),
        });
    }
    write_atomically_with(path, |out| {
        write!(
            out,
            "ply\nformat ascii 1.0\ncomment vm-engine points, metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n",
            positions.len()
        )?;
        for (p, n) in positions.iter().zip(normals) {
            writeln!(out, "{} {} {} {} {} {}", p[0], p[1], p[2], n[0], n[1], n[2])?;
        }
        Ok(())
    })
}

/// A decoded 8-bit image: `height × width × channels` bytes, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Image8 {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// 1 (gray), 2 (gray + alpha), 3 (RGB) or 4 (RGBA).
    pub channels: u32,
    /// Pixel bytes.
    pub data: Vec<u8>,
}

/// What identifies the running build: the package version, the executable's size and its
/// modification time (a rebuild changes them). `None` where the executable cannot be found.
/// Read once per process, so that a rebuild while a long run goes on does not change the
/// identity its records are keyed by half-way through.
pub fn build_identity() -> Option<serde_json::Value> {
    static IDENTITY: std::sync::OnceLock<Option<serde_json::Value>> = std::sync::OnceLock::new();
    IDENTITY
        .get_or_init(|| {
            let exe = std::env::current_exe().ok()?;
            let meta = std::fs::metadata(exe).ok()?;
            let modified = meta.modified().ok()?.duration_since(std::time::UNIX_EPOCH).ok()?.as_nanos();
            Some(serde_json::json!({
                "version": env!("CARGO_PKG_VERSION"), "bytes": meta.len(), "modified_ns": modified.to_string(),
            }))
        })
        .clone()
}

/// What makes a stored result reusable by [`resume`]: the running build (the executable's size
/// and modification time, so a rebuilt engine never reuses an older build's results) and the
/// inputs that made it. `None` where the executable cannot be inspected (then nothing is reused).
fn resume_key(inputs: &serde_json::Value) -> Option<serde_json::Value> {
    Some(serde_json::json!({ "build": build_identity()?, "inputs": inputs }))
}

/// FNV-1a, 64 bits: a fast, stable content hash (the same bytes give the same value on every
/// machine and build), for telling whether inputs changed; not for security.
pub fn fnv1a(bytes: &[u8], mut hash: u64) -> u64 {
    for &b in bytes {
        hash ^= u64::from(b);
        hash = hash.wrapping_mul(0x0000_0100_0000_01B3);
    }
    hash
}

/// The FNV-1a offset basis, the hash of nothing.
pub const FNV_OFFSET: u64 = 0xCBF2_9CE4_8422_2325;

/// A digest of every file under `dir` (relative paths in sorted order, each file's bytes), as
/// 16 hex digits: two folders with the same files give the same digest. Errors: an unreadable
/// folder or file (naming it).
pub fn folder_digest(dir: &Path) -> Result<String> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        for entry in entries {
            let path = entry.map_err(|e| Error::io(dir, e))?.path();
            if path.is_dir() {
                walk(&path, out)?;
            } else {
                out.push(path);
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(dir, &mut files)?;
    files.sort();
    let mut hash = FNV_OFFSET;
    for file in &files {
        let relative = file.strip_prefix(dir).unwrap_or(file);
        hash = fnv1a(relative.to_string_lossy().as_bytes(), hash);
        hash = fnv1a(&[0], hash);
        hash = fnv1a(&std::fs::read(file).map_err(|e| Error::io(file, e))?, hash);
    }
    Ok(format!("{hash:016x}"))
}

/// The result of one unit of a long evaluation (a scene, a video), kept at `path` so that a run
/// stopped part way and started again redoes only the units it had not finished: the value
/// stored there if it was made by this build from the same `inputs`, else `compute()`'s, then
/// stored (atomically, so an interrupted unit leaves nothing). Returns the value and whether it
/// was reused. A stored file that is unreadable or from other inputs is recomputed and replaced.
pub fn resume<T: serde::Serialize + serde::de::DeserializeOwned>(
    path: &Path,
    inputs: &serde_json::Value,
    compute: impl FnOnce() -> Result<T>,
) -> Result<(T, bool)> {
    #[derive(serde::Deserialize)]
    struct Stored<T> {
        key: serde_json::Value,
        value: T,
    }
    let key = resume_key(inputs);
    if let Some(key) = &key
        && let Ok(text) = std::fs::read_to_string(path)
        && let Ok(stored) = serde_json::from_str::<Stored<T>>(&text)
        && &stored.key == key
    {
        return Ok((stored.value, true));
    }
    let value = compute()?;
    if let Some(key) = key {
        write_json(path, &serde_json::json!({ "key": key, "value": &value }))?;
    }
    Ok((value, false))
}

/// Writes RGB `frames` (all one size) as a looping animated GIF, each shown `delay_cs`
/// hundredths of a second, atomically. Colours are quantised per frame (NeuQuant), which suits
/// flat-shaded pictures. Errors: no frames, frames of different sizes or not RGB, a picture wider
/// or higher than GIF's 65 535 pixels.
pub fn write_gif(path: &Path, frames: &[Image8], delay_cs: u16) -> Result<()> {
    let fail = |message: String| Error::Format { path: path.to_path_buf(), message };
    let first = frames.first().ok_or_else(|| Error::Empty { what: format!("{}: GIF frames", path.display()) })?;
    if frames.iter().any(|f| (f.width, f.height, f.channels) != (first.width, first.height, 3)) {
        return Err(fail("GIF frames must all be RGB and of one size".into()));
    }
    let (width, height) = (
        u16::try_from(first.width).map_err(|_| fail(format!("{} pixels wide; GIF allows 65535", first.width)))?,
        u16::try_from(first.height).map_err(|_| fail(format!("{} pixels high; GIF allows 65535", first.height)))?,
    );
    let mut bytes = Vec::new();
    {
        let mut encoder = gif::Encoder::new(&mut bytes, width, height, &[]).map_err(|e| fail(format!("GIF: {e}")))?;
        encoder.set_repeat(gif::Repeat::Infinite).map_err(|e| fail(format!("GIF: {e}")))?;
        for image in frames {
            let mut frame = gif::Frame::from_rgb_speed(width, height, &image.data, 10);
            frame.delay = delay_cs;
            encoder.write_frame(&frame).map_err(|e| fail(format!("GIF: {e}")))?;
        }
    }
    write_atomically(path, &bytes)
}

/// Reads a PNG of any colour type and depth as 8-bit channels (palettes expanded, 16-bit cut).
pub fn read_png(path: &Path) -> Result<Image8> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let fail = |message: String| Error::Format { path: path.to_path_buf(), message };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(|e| fail(format!("PNG: {e}")))?;
    let size = reader.output_buffer_size().ok_or_else(|| fail("PNG too large".into()))?;
    let mut data = vec![0; size];
    let info = reader.next_frame(&mut data).map_err(|e| fail(format!("PNG: {e}")))?;
    data.truncate(info.buffer_size());
    let channels = info.color_type.samples() as u32;
    Ok(Image8 { width: info.width, height: info.height, channels, data })
}

/// Writes an 8-bit PNG (`channels` 1, 3 or 4) atomically.
pub fn write_png(path: &Path, width: u32, height: u32, channels: u32, data: &[u8]) -> Result<()> {
    let color = match channels {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        _ => {
            return Err(Error::InvalidValue {
                what: "PNG channels".into(),
                problem: format!("{channels} (expected 1, 3 or 4)"),
            });
        }
    };
    if data.len() != (width * height * channels) as usize {
        return Err(Error::ShapeMismatch {
            what: format!("{}: PNG bytes", path.display()),
            expected: (width * height * channels) as usize,
            got: data.len(),
        });
    }
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(color);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder
            .write_header()
            .map_err(|e| Error::Format { path: path.to_path_buf(), message: format!("PNG: {e}") })?;
        writer
            .write_image_data(data)
            .map_err(|e| Error::Format { path: path.to_path_buf(), message: format!("PNG: {e}") })?;
    }
    write_atomically(path, &bytes)
}

/// Reads a `.npy` array of `f32` or `f64` (C order) as `f32`, with its shape.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let fail = |message: String| Error::Format { path: path.to_path_buf(), message };
    // npyz's header parser backtracks without bound on deeply nested brackets; a header of a
    // float array nests two levels (the dict, the shape tuple), so refuse deep ones first.
    if npy_header_nesting(&bytes) > MAX_NPY_HEADER_NESTING {
        return Err(fail(format!("the header nests brackets deeper than {MAX_NPY_HEADER_NESTING} levels")));
    }
    // npyz multiplies the header's dimensions unchecked (also into strides, so the product of
    // the non-zero ones counts even when another is 0): refuse what would overflow first, and
    // any shape that is not a tuple of plain integers.
    match npy_header_shape(&bytes) {
        Some(None) => return Err(fail("the header's shape is not a tuple of non-negative integers".into())),
        Some(Some(dims))
            if dims.iter().filter(|&&d| d > 0).try_fold(8u64, |total, &d| total.checked_mul(d)).is_none() =>
        {
            return Err(fail(format!("the header's shape {dims:?} has more elements than memory can address")));
        }
        _ => {}
    }
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| fail(format!("not a .npy file: {e}")))?;
    if npy.order() != npyz::Order::C {
        return Err(fail("Fortran-ordered arrays are not supported (save with C order)".into()));
    }
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let descr = npy.dtype().descr().trim_matches('\'').to_string();
    // The header's shape must match the data the file holds, checked before the reader
    // allocates for it (a huge shape in a small file is a malformed file, not an allocation).
    let count = shape.iter().try_fold(1usize, |total, &d| total.checked_mul(d));
    let item = if descr == "<f8" { 8 } else { 4 };
    if count.and_then(|c| c.checked_mul(item)).is_none_or(|needed| needed > bytes.len()) {
        return Err(fail(format!("shape {shape:?} needs more data than the file's {} bytes", bytes.len())));
    }
    let values = match descr.as_str() {
        "<f4" => npy.into_vec::<f32>().map_err(|e| fail(e.to_string()))?,
        "<f8" => npy.into_vec::<f64>().map_err(|e| fail(e.to_string()))?.into_iter().map(|v| v as f32).collect(),
        other => return Err(fail(format!("dtype {other} (expected float32 <f4 or float64 <f8)"))),
    };
    Ok((shape, values))
}

/// Deepest bracket nesting a `.npy` header may have (a float array's has 2).
const MAX_NPY_HEADER_NESTING: usize = 8;

/// A `.npy` file's header text: after the magic `\x93NUMPY`, the version bytes and the header's
/// length (2 bytes little-endian in version 1, 4 after). Empty if the preamble is malformed
/// (npyz then says what is wrong).
fn npy_header(bytes: &[u8]) -> &[u8] {
    if bytes.len() < 10 || !bytes.starts_with(b"\x93NUMPY") {
        return &[];
    }
    let (start, len) = if bytes[6] == 1 {
        (10usize, usize::from(u16::from_le_bytes([bytes[8], bytes[9]])))
    } else if bytes.len() >= 12 {
        (12, u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize)
    } else {
        return &[];
    };
    &bytes[start..bytes.len().min(start.saturating_add(len))]
}

/// The deepest nesting of `(`, `[` and `{` in a `.npy` file's header.
fn npy_header_nesting(bytes: &[u8]) -> usize {
    let (mut depth, mut deepest) = (0usize, 0usize);
    for &b in npy_header(bytes) {
        match b {
            b'(' | b'[' | b'{' => {
                depth += 1;
                deepest = deepest.max(depth);
            }
            b')' | b']' | b'}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    deepest
}

/// The dimensions in a `.npy` header's `'shape': (…)`: `None` without a `'shape'` key (npyz
/// then says what is missing), `Some(None)` when the value is not a tuple of plain integers.
fn npy_header_shape(bytes: &[u8]) -> Option<Option<Vec<u64>>> {
    let header = npy_header(bytes);
    let key = b"'shape'";
    let start = header.windows(key.len()).position(|w| w == key)? + key.len();
    let rest = &header[start..];
    let tuple = || {
        let open = rest.iter().position(|&b| b == b'(')?;
        let close = rest[open..].iter().position(|&b| b == b')')? + open;
        let inside = std::str::from_utf8(&rest[open + 1..close]).ok()?;
        inside
            .split(',')
            .map(str::trim)
            .filter(|d| !d.is_empty())
            .map(|d| if d.bytes().all(|b| b.is_ascii_digit()) { d.parse().ok() } else { None })
            .collect()
    };
    Some(tuple())
}

/// `values` as rows of `width` (`f32` widened to `f64`); a row with any non-finite value is
/// `None` (NaN marks a frame without a value in the engine's arrays). Width 0 gives no rows.
pub fn finite_rows(values: &[f32], width: usize) -> Vec<Option<Vec<f64>>> {
    if width == 0 {
        return Vec::new();
    }
    values
        .chunks(width)
        .map(|row| {
            let row: Vec<f64> = row.iter().map(|v| f64::from(*v)).collect();
            row.iter().all(|v| v.is_finite()).then_some(row)
        })
        .collect()
}

/// Reads an `f32` `.npy` whose shape must match `expected` (`None`: any length along that
/// axis). Errors name the file and both shapes.
pub fn read_npy_f32_shaped(path: &Path, expected: &[Option<usize>]) -> Result<(Vec<usize>, Vec<f32>)> {
    let (shape, values) = read_npy_f32(path)?;
    let fits = shape.len() == expected.len() && shape.iter().zip(expected).all(|(n, e)| e.is_none_or(|e| e == *n));
    if !fits {
        let wanted: Vec<String> = expected.iter().map(|e| e.map_or("*".to_string(), |n| n.to_string())).collect();
        return Err(Error::Format {
            path: path.to_path_buf(),
            message: format!("shape {shape:?}, expected [{}]", wanted.join(", ")),
        });
    }
    Ok((shape, values))
}

/// Writes a C-order little-endian `float32` `.npy` array of `shape`, atomically.
pub fn write_npy_f32(path: &Path, shape: &[usize], values: &[f32]) -> Result<()> {
    let count: usize = shape.iter().product();
    if count != values.len() {
        return Err(Error::ShapeMismatch {
            what: format!("{}: values for shape {shape:?}", path.display()),
            expected: count,
            got: values.len(),
        });
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Magic (6) + version (2) + length (2) + header, padded with spaces to a multiple of 64, '\n'-ended.
    let total = (10 + header.len() + 1).div_ceil(64) * 64;
    header.push_str(&" ".repeat(total - 10 - header.len() - 1));
    header.push('\n');
    // Streamed: the array is not copied into a second buffer of its size first.
    write_atomically_with(path, |out| {
        out.write_all(b"\x93NUMPY\x01\x00")?;
        out.write_all(&(header.len() as u16).to_le_bytes())?;
        out.write_all(header.as_bytes())?;
        for v in values {
            out.write_all(&v.to_le_bytes())?;
        }
        Ok(())
    })
}

/// Writes `mesh` as a Wavefront OBJ (vertices and triangles, 1-based), atomically.
pub fn write_obj(path: &Path, mesh: &crate::geom::TriMesh) -> Result<()> {
    write_atomically_with(path, |out| {
        writeln!(out, "# vm-engine mesh, metres")?;
        for v in &mesh.vertices {
            writeln!(out, "v {} {} {}", v.x, v.y, v.z)?;
        }
        for t in &mesh.triangles {
            writeln!(out, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_streamed_write_that_fails_leaves_the_old_file_and_no_temporary() {
        let dir = std::env::temp_dir().join(format!("vm-engine-stream-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("set.json");
        let value = serde_json::json!({ "format": "x", "grasps": [{ "q": [0.5, -1.0] }, { "q": [] }] });
        write_json(&path, &value).unwrap();
        // The same bytes as the in-memory pretty printer.
        assert_eq!(std::fs::read_to_string(&path).unwrap(), serde_json::to_string_pretty(&value).unwrap());
        // More than the buffer holds has reached the temporary file when the writer fails.
        let e = write_atomically_with(&path, |out| {
            out.write_all(&vec![b'x'; 3 << 20])?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("set.json") && e.contains("disk full"), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), serde_json::to_string_pretty(&value).unwrap());
        let names: Vec<String> =
            std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert_eq!(names, ["set.json"], "no temporary file left");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn resume_keeps_a_result_made_from_the_same_inputs_only() {
        let dir = std::env::temp_dir().join(format!("vm-engine-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("unit.json");
        let calls = std::cell::Cell::new(0);
        let compute = |v: f64| {
            calls.set(calls.get() + 1);
            Ok(vec![v, f64::from(calls.get())])
        };
        let inputs = serde_json::json!({ "scene": "mug", "seed": 3 });
        let (first, kept) = resume(&path, &inputs, || compute(1.5)).unwrap();
        assert!(!kept && calls.get() == 1);
        let (again, kept) = resume(&path, &inputs, || compute(9.0)).unwrap();
        assert!(kept && again == first && calls.get() == 1, "same inputs: kept, not recomputed");
        let other = serde_json::json!({ "scene": "mug", "seed": 4 });
        let (changed, kept) = resume(&path, &other, || compute(2.0)).unwrap();
        assert!(!kept && changed[0] == 2.0 && calls.get() == 2, "other inputs: recomputed");
        std::fs::write(&path, "{ not json").unwrap();
        let (_, kept) = resume(&path, &other, || compute(2.0)).unwrap();
        assert!(!kept && calls.get() == 3, "an unreadable record is recomputed");
        let failed: Result<(Vec<f64>, bool)> =
            resume(&dir.join("failed.json"), &inputs, || Err(Error::Empty { what: "nothing".into() }));
        assert!(failed.is_err() && !dir.join("failed.json").exists(), "a failed unit leaves no record");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn npy_and_png_round_trip() {
        let dir = std::env::temp_dir().join(format!("vm-engine-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let values: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        write_npy_f32(&dir.join("a.npy"), &[3, 4], &values).unwrap();
        assert_eq!(read_npy_f32(&dir.join("a.npy")).unwrap(), (vec![3, 4], values));
        let pixels: Vec<u8> = (0..6 * 4 * 3).map(|i| i as u8).collect();
        write_png(&dir.join("a.png"), 6, 4, 3, &pixels).unwrap();
        assert_eq!(read_png(&dir.join("a.png")).unwrap(), Image8 { width: 6, height: 4, channels: 3, data: pixels });
        let cube = crate::geom::TriMesh::cuboid(glam::Vec3::new(1.0, 2.0, 3.0));
        write_obj(&dir.join("cube.obj"), &cube).unwrap();
        // The loader may renumber vertices (first use order); the triangles' corners must match.
        let loaded = crate::geom::TriMesh::load(&dir.join("cube.obj")).unwrap();
        let corners = |m: &crate::geom::TriMesh| (0..m.triangles.len()).map(|t| m.corners(t)).collect::<Vec<_>>();
        assert_eq!(corners(&loaded), corners(&cube));
        std::fs::write(dir.join("bad.npy"), b"not numpy").unwrap();
        assert!(read_npy_f32(&dir.join("bad.npy")).unwrap_err().to_string().contains("bad.npy: not a .npy file"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
