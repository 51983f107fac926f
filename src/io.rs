//! Output files: every file is written under a temporary name beside its destination and renamed
//! when complete, so a reader never sees a half-written file.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};

/// Writes `bytes` to `path` atomically (temporary file in the same folder, synced, renamed).
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let file_name = path.file_name().ok_or_else(|| Error::Format { path: path.to_path_buf(), message: "not a file path".into() })?;
    let tmp = path.with_file_name(format!(".{}.tmp", file_name.to_string_lossy()));
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// An ASCII PLY point cloud with normals (`x y z nx ny nz` per vertex), written atomically.
/// Positions in metres. `positions` and `normals` are `[x, y, z, _]` and must have equal lengths.
pub fn write_points_ply(path: &Path, positions: &[[f32; 4]], normals: &[[f32; 4]]) -> Result<()> {
    if positions.len() != normals.len() {
        return Err(Error::ShapeMismatch { what: "normals (one per point)".into(), expected: positions.len(), got: normals.len() });
    }
    let mut text = format!(
        "ply\nformat ascii 1.0\ncomment vm-engine points, metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n",
        positions.len()
    );
    for (p, n) in positions.iter().zip(normals) {
        text.push_str(&format!("{} {} {} {} {} {}\n", p[0], p[1], p[2], n[0], n[1], n[2]));
    }
    write_atomically(path, text.as_bytes())
}
