//! Triangle meshes: loading from OBJ, STL, PLY and glTF/GLB files, primitive shapes, transforms.

use std::path::Path;

use glam::{DAffine3, Vec3};

use crate::error::{Error, Result};

/// An indexed triangle mesh in metres, in its own frame. Triangles are counter-clockwise seen
/// from outside where the source is consistently oriented.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<Vec3>,
    /// Vertex indices of each triangle.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Loads a mesh file by extension, then [`TriMesh::validate`]s it: OBJ (`.obj`, all objects
    /// merged, materials ignored), STL (`.stl`, ASCII or binary), PLY (`.ply`, ASCII or binary,
    /// polygons fanned into triangles), glTF (`.gltf` with embedded or neighbouring buffers, or
    /// binary `.glb`; every mesh of the default scene placed by its node transforms).
    ///
    /// Errors name the file: a missing file ([`Error::Io`]), an unknown extension or a file the
    /// parser rejects, NaN vertices, out-of-range indices, or no triangle of positive area
    /// ([`Error::Format`]).
    pub fn load(path: &Path) -> Result<Self> {
        let extension = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        let mesh = match extension.as_deref() {
            Some("obj") => load_obj(path)?,
            Some("stl") => load_stl(path)?,
            Some("ply") => load_ply(path)?,
            Some("gltf" | "glb") => load_gltf(path)?,
            _ => {
                return Err(Error::Format {
                    path: path.to_path_buf(),
                    message: "unsupported mesh format (expected .obj, .stl, .ply, .gltf or .glb)".into(),
                });
            }
        };
        mesh.validate().map_err(|message| Error::Format { path: path.to_path_buf(), message })?;
        Ok(mesh)
    }

    /// Checks that every vertex is finite, every index is in range and at least one triangle has
    /// positive area; the message says what is wrong.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if let Some(i) = self.vertices.iter().position(|v| !v.is_finite()) {
            return Err(format!("vertex {i} is not finite: {:?}", self.vertices[i]));
        }
        let n = self.vertices.len() as u32;
        if let Some(t) = self.triangles.iter().position(|t| t.iter().any(|&i| i >= n)) {
            return Err(format!("triangle {t} indexes a vertex past the {n} vertices"));
        }
        if self.total_area() <= 0.0 {
            return Err(format!("no triangle of positive area ({} triangles)", self.triangles.len()));
        }
        Ok(())
    }

    /// The three corners of triangle `t`.
    pub fn corners(&self, t: usize) -> [Vec3; 3] {
        self.triangles[t].map(|i| self.vertices[i as usize])
    }

    /// Area of triangle `t`, m².
    pub fn triangle_area(&self, t: usize) -> f32 {
        let [a, b, c] = self.corners(t);
        0.5 * (b - a).cross(c - a).length()
    }

    /// Sum of triangle areas, m².
    pub fn total_area(&self) -> f32 {
        (0..self.triangles.len()).map(|t| self.triangle_area(t)).sum()
    }

    /// Axis-aligned bounding box `(min, max)`; zeros for an empty mesh.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        if self.vertices.is_empty() {
            return (Vec3::ZERO, Vec3::ZERO);
        }
        self.vertices.iter().fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)))
    }

    /// This mesh with every vertex scaled per axis, then moved by `pose`.
    pub fn transformed(&self, scale: Vec3, pose: &DAffine3) -> TriMesh {
        let vertices = self.vertices.iter().map(|&v| pose.transform_point3((v * scale).as_dvec3()).as_vec3()).collect();
        // A mirroring scale (odd number of negative axes) flips orientation: swap to keep it.
        let mirrored = scale.x * scale.y * scale.z < 0.0;
        let triangles = self.triangles.iter().map(|&[a, b, c]| if mirrored { [a, c, b] } else { [a, b, c] }).collect();
        TriMesh { vertices, triangles }
    }

    /// Appends `other`'s triangles to this mesh.
    pub fn append(&mut self, other: &TriMesh) {
        let base = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles.extend(other.triangles.iter().map(|t| t.map(|i| i + base)));
    }

    /// An axis-aligned box of the given full extents, centred at the origin (12 triangles).
    pub fn cuboid(size: Vec3) -> TriMesh {
        let h = size * 0.5;
        let vertices = (0..8)
            .map(|i| {
                Vec3::new(
                    if i & 1 == 0 { -h.x } else { h.x },
                    if i & 2 == 0 { -h.y } else { h.y },
                    if i & 4 == 0 { -h.z } else { h.z },
                )
            })
            .collect();
        // Faces as quads (outward, counter-clockwise), two triangles each.
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles = quads.iter().flat_map(|&[a, b, c, d]| [[a, b, c], [a, c, d]]).collect();
        TriMesh { vertices, triangles }
    }

    /// A sphere of `radius` as a latitude–longitude mesh (`segments` around, `segments / 2` rings).
    pub fn sphere(radius: f32, segments: u32) -> TriMesh {
        TriMesh::capsule(radius, 0.0, segments)
    }

    /// A capsule along z: a cylinder of `length` capped by hemispheres of `radius` (total length
    /// `length + 2 radius`), centred at the origin. `length = 0` gives a sphere.
    pub fn capsule(radius: f32, length: f32, segments: u32) -> TriMesh {
        let segments = segments.max(6);
        let rings = (segments / 2).max(3) | 1; // odd: the equator is a ring, split into two caps
        let mut vertices = vec![Vec3::new(0.0, 0.0, -radius - length * 0.5)];
        for ring in 1..rings {
            let polar = std::f32::consts::PI * ring as f32 / rings as f32; // from the bottom pole
            let z = -radius * polar.cos();
            let shift = if ring <= rings / 2 { -length * 0.5 } else { length * 0.5 };
            let r = radius * polar.sin();
            for s in 0..segments {
                let a = std::f32::consts::TAU * s as f32 / segments as f32;
                vertices.push(Vec3::new(r * a.cos(), r * a.sin(), z + shift));
            }
            if ring == rings / 2 && length > 0.0 {
                // Duplicate the equator ring at the top of the cylinder part.
                for s in 0..segments {
                    let a = std::f32::consts::TAU * s as f32 / segments as f32;
                    vertices.push(Vec3::new(r * a.cos(), r * a.sin(), z + length * 0.5));
                }
            }
        }
        vertices.push(Vec3::new(0.0, 0.0, radius + length * 0.5));
        let ring_count = (vertices.len() as u32 - 2) / segments;
        let ring_start = |k: u32| 1 + k * segments;
        let mut triangles = Vec::new();
        for s in 0..segments {
            let next = (s + 1) % segments;
            triangles.push([0, ring_start(0) + next, ring_start(0) + s]);
            let top = vertices.len() as u32 - 1;
            let last = ring_start(ring_count - 1);
            triangles.push([top, last + s, last + next]);
        }
        for k in 0..ring_count - 1 {
            for s in 0..segments {
                let next = (s + 1) % segments;
                let (a, b) = (ring_start(k) + s, ring_start(k) + next);
                let (c, d) = (ring_start(k + 1) + s, ring_start(k + 1) + next);
                triangles.push([a, b, d]);
                triangles.push([a, d, c]);
            }
        }
        TriMesh { vertices, triangles }
    }

    /// A closed cylinder along z of `radius` and `length`, centred at the origin.
    pub fn cylinder(radius: f32, length: f32, segments: u32) -> TriMesh {
        let segments = segments.max(6);
        let h = length * 0.5;
        let mut vertices = vec![Vec3::new(0.0, 0.0, -h), Vec3::new(0.0, 0.0, h)];
        for z in [-h, h] {
            for s in 0..segments {
                let a = std::f32::consts::TAU * s as f32 / segments as f32;
                vertices.push(Vec3::new(radius * a.cos(), radius * a.sin(), z));
            }
        }
        let (bottom, top) = (2, 2 + segments);
        let mut triangles = Vec::new();
        for s in 0..segments {
            let next = (s + 1) % segments;
            triangles.push([0, bottom + next, bottom + s]);
            triangles.push([1, top + s, top + next]);
            triangles.push([bottom + s, bottom + next, top + next]);
            triangles.push([bottom + s, top + next, top + s]);
        }
        TriMesh { vertices, triangles }
    }
}

fn format_error(path: &Path, message: impl Into<String>) -> Error {
    Error::Format { path: path.to_path_buf(), message: message.into() }
}

fn load_obj(path: &Path) -> Result<TriMesh> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = std::io::BufReader::new(file);
    // Position indices as written (not one index per position/uv/normal combination), so that
    // triangles sharing a corner share its vertex and closed meshes stay closed.
    let options = tobj::LoadOptions { single_index: false, triangulate: true, ignore_points: true, ignore_lines: true };
    // Materials are irrelevant to geometry: never open .mtl files.
    let (models, _) = tobj::load_obj_buf(&mut reader, &options, |_| Ok(Default::default()))
        .map_err(|e| format_error(path, format!("OBJ: {e}")))?;
    let mut mesh = TriMesh::default();
    for model in models {
        let base = mesh.vertices.len() as u32;
        mesh.vertices.extend(model.mesh.positions.chunks_exact(3).map(|p| Vec3::new(p[0], p[1], p[2])));
        mesh.triangles.extend(model.mesh.indices.chunks_exact(3).map(|t| [t[0] + base, t[1] + base, t[2] + base]));
    }
    Ok(mesh)
}

fn load_stl(path: &Path) -> Result<TriMesh> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = std::io::BufReader::new(file);
    let stl = stl_io::read_stl(&mut reader).map_err(|e| format_error(path, format!("STL: {e}")))?;
    let vertices = stl.vertices.iter().map(|v| Vec3::new(v[0], v[1], v[2])).collect();
    let mut triangles = Vec::with_capacity(stl.faces.len());
    for (index, face) in stl.faces.iter().enumerate() {
        let t = face.vertices.map(|i| u32::try_from(i).unwrap_or(u32::MAX));
        if t.contains(&u32::MAX) {
            return Err(format_error(path, format!("STL face {index} has an index beyond u32")));
        }
        triangles.push(t);
    }
    Ok(TriMesh { vertices, triangles })
}

fn load_ply(path: &Path) -> Result<TriMesh> {
    use ply_rs_bw::ply::Property;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = std::io::BufReader::new(file);
    let parser = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new();
    let ply = parser.read_ply(&mut reader).map_err(|e| format_error(path, format!("PLY: {e}")))?;
    let scalar = |p: Option<&Property>| -> Option<f32> {
        Some(match p? {
            Property::Float(v) => *v,
            Property::Double(v) => *v as f32,
            Property::Int(v) => *v as f32,
            Property::UInt(v) => *v as f32,
            Property::Short(v) => f32::from(*v),
            Property::UShort(v) => f32::from(*v),
            Property::Char(v) => f32::from(*v),
            Property::UChar(v) => f32::from(*v),
            _ => return None,
        })
    };
    let mut mesh = TriMesh::default();
    let vertices = ply.payload.get("vertex").ok_or_else(|| format_error(path, "PLY has no vertex element"))?;
    for (i, v) in vertices.iter().enumerate() {
        match (scalar(v.get("x")), scalar(v.get("y")), scalar(v.get("z"))) {
            (Some(x), Some(y), Some(z)) => mesh.vertices.push(Vec3::new(x, y, z)),
            _ => return Err(format_error(path, format!("PLY vertex {i} lacks numeric x, y, z"))),
        }
    }
    for (f, face) in ply.payload.get("face").map(Vec::as_slice).unwrap_or_default().iter().enumerate() {
        let indices: Vec<i64> = match face.get("vertex_indices").or_else(|| face.get("vertex_index")) {
            Some(Property::ListInt(v)) => v.iter().map(|&i| i64::from(i)).collect(),
            Some(Property::ListUInt(v)) => v.iter().map(|&i| i64::from(i)).collect(),
            Some(Property::ListShort(v)) => v.iter().map(|&i| i64::from(i)).collect(),
            Some(Property::ListUShort(v)) => v.iter().map(|&i| i64::from(i)).collect(),
            Some(Property::ListChar(v)) => v.iter().map(|&i| i64::from(i)).collect(),
            Some(Property::ListUChar(v)) => v.iter().map(|&i| i64::from(i)).collect(),
            _ => return Err(format_error(path, format!("PLY face {f} has no integer vertex_indices list"))),
        };
        if indices.iter().any(|&i| i < 0 || i > i64::from(u32::MAX)) {
            return Err(format_error(path, format!("PLY face {f} has a negative or oversized index")));
        }
        // Polygons as triangle fans.
        for k in 1..indices.len().saturating_sub(1) {
            mesh.triangles.push([indices[0] as u32, indices[k] as u32, indices[k + 1] as u32]);
        }
    }
    Ok(mesh)
}

fn load_gltf(path: &Path) -> Result<TriMesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    // A GLB header's total length below the header's own 12 bytes underflows in the gltf crate.
    if bytes.starts_with(b"glTF") {
        let length = bytes.get(8..12).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
        if !length.is_some_and(|n| (12..=bytes.len()).contains(&n)) {
            return Err(format_error(
                path,
                format!("GLB header gives a length of {length:?} bytes for a {}-byte file", bytes.len()),
            ));
        }
    }
    // The gltf crate's own validation indexes a primitive's accessors before checking that they
    // exist (and panics on a bad index; found by fuzzing): check the references first.
    let unchecked =
        gltf::Gltf::from_slice_without_validation(&bytes).map_err(|e| format_error(path, format!("glTF: {e}")))?;
    let root = unchecked.document.as_json();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            let references = primitive.attributes.values().chain(primitive.indices.as_ref());
            if let Some(bad) = references.map(|i| i.value()).find(|&i| i >= root.accessors.len()) {
                return Err(format_error(
                    path,
                    format!("glTF mesh {m} primitive {p} names accessor {bad}; there are {}", root.accessors.len()),
                ));
            }
        }
    }
    let gltf = gltf::Gltf::from_slice(&bytes).map_err(|e| format_error(path, format!("glTF: {e}")))?;
    let mut buffers = Vec::new();
    for buffer in gltf.buffers() {
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => {
                gltf.blob.clone().ok_or_else(|| format_error(path, "glTF buffer refers to a missing BIN chunk"))?
            }
            gltf::buffer::Source::Uri(uri) => match uri.strip_prefix("data:") {
                Some(data) => {
                    let (_, payload) =
                        data.split_once(";base64,").ok_or_else(|| format_error(path, "glTF data URI is not base64"))?;
                    decode_base64(payload).ok_or_else(|| format_error(path, "glTF data URI has invalid base64"))?
                }
                None => {
                    let file = path.parent().unwrap_or(Path::new(".")).join(uri);
                    std::fs::read(&file).map_err(|e| Error::io(file, e))?
                }
            },
        };
        if data.len() < buffer.length() {
            return Err(format_error(
                path,
                format!("glTF buffer {} holds {} of {} bytes", buffer.index(), data.len(), buffer.length()),
            ));
        }
        buffers.push(data);
    }
    let mut mesh = TriMesh::default();
    let roots: Vec<gltf::Node<'_>> = match gltf.default_scene().or_else(|| gltf.scenes().next()) {
        Some(scene) => scene.nodes().collect(),
        None => Vec::new(),
    };
    let mut stack: Vec<(gltf::Node<'_>, glam::Mat4)> = roots.into_iter().map(|n| (n, glam::Mat4::IDENTITY)).collect();
    while let Some((node, parent)) = stack.pop() {
        let world = parent * glam::Mat4::from_cols_array_2d(&node.transform().matrix());
        if let Some(node_mesh) = node.mesh() {
            for primitive in node_mesh.primitives() {
                if primitive.mode() != gltf::mesh::Mode::Triangles {
                    continue;
                }
                // The gltf crate's readers trust the accessors' counts, strides and types
                // (debug assertions and unchecked arithmetic; found by fuzzing): check them first.
                let position = primitive.get(&gltf::Semantic::Positions);
                if let Some(accessor) = &position {
                    let is_vec3_f32 = accessor.data_type() == gltf::accessor::DataType::F32
                        && accessor.dimensions() == gltf::accessor::Dimensions::Vec3;
                    if !is_vec3_f32 {
                        return Err(format_error(
                            path,
                            format!("glTF POSITION accessor {} is not float VEC3", accessor.index()),
                        ));
                    }
                }
                for accessor in position.iter().chain(primitive.indices().as_ref()) {
                    accessor_fits(accessor, &buffers).map_err(|problem| {
                        format_error(path, format!("glTF accessor {}: {problem}", accessor.index()))
                    })?;
                }
                let reader = primitive.reader(|b| buffers.get(b.index()).map(Vec::as_slice));
                let Some(positions) = reader.read_positions() else { continue };
                let base = mesh.vertices.len() as u32;
                mesh.vertices.extend(positions.map(|p| world.transform_point3(Vec3::from_array(p))));
                let count = mesh.vertices.len() as u32 - base;
                // Indices must be unsigned integers (the gltf crate's reader panics on others).
                if let Some(accessor) = primitive.indices()
                    && (accessor.dimensions() != gltf::accessor::Dimensions::Scalar
                        || !matches!(
                            accessor.data_type(),
                            gltf::accessor::DataType::U8
                                | gltf::accessor::DataType::U16
                                | gltf::accessor::DataType::U32
                        ))
                {
                    return Err(format_error(
                        path,
                        format!(
                            "glTF index accessor {} is {:?} {:?}, not unsigned integer scalars",
                            accessor.index(),
                            accessor.data_type(),
                            accessor.dimensions()
                        ),
                    ));
                }
                let indices: Vec<u32> = match reader.read_indices() {
                    Some(indices) => indices.into_u32().collect(),
                    None => (0..count).collect(),
                };
                mesh.triangles.extend(indices.chunks_exact(3).map(|t| [t[0] + base, t[1] + base, t[2] + base]));
            }
        }
        stack.extend(node.children().map(|child| (child, world)));
    }
    Ok(mesh)
}

/// Why the elements of `accessor` do not lie inside its buffer view and buffer, if they do not:
/// no elements, a sparse or view-less accessor, a stride shorter than an element, an end past the
/// view (all in checked arithmetic).
fn accessor_fits(accessor: &gltf::Accessor<'_>, buffers: &[Vec<u8>]) -> std::result::Result<(), String> {
    if accessor.sparse().is_some() {
        return Err("sparse accessors are not read".into());
    }
    let view = accessor.view().ok_or("has no buffer view")?;
    let (count, size) = (accessor.count(), accessor.size());
    if count == 0 || size == 0 {
        return Err(format!("{count} elements of {size} bytes"));
    }
    let stride = view.stride().unwrap_or(size);
    if stride < size {
        return Err(format!("stride {stride} is shorter than an element ({size} bytes)"));
    }
    let end = stride
        .checked_mul(count - 1)
        .and_then(|n| n.checked_add(size))
        .and_then(|n| n.checked_add(accessor.offset()))
        .ok_or("its extent overflows")?;
    if end > view.length() {
        return Err(format!("its elements end at byte {end} of a {}-byte view", view.length()));
    }
    let view_end = view.offset().checked_add(view.length()).ok_or("its view's extent overflows")?;
    let buffer = buffers.get(view.buffer().index()).map_or(0, Vec::len);
    if view_end > buffer {
        return Err(format!("its view ends at byte {view_end} of a {buffer}-byte buffer"));
    }
    Ok(())
}

/// Standard base64 (RFC 4648, padding optional); `None` on any other character.
fn decode_base64(text: &str) -> Option<Vec<u8>> {
    let value = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        } as u32)
    };
    let digits: Vec<u8> = text.bytes().filter(|&c| c != b'=' && !c.is_ascii_whitespace()).collect();
    let mut out = Vec::with_capacity(digits.len() * 3 / 4);
    for chunk in digits.chunks(4) {
        let mut bits = 0u32;
        for (k, &c) in chunk.iter().enumerate() {
            bits |= value(c)? << (18 - 6 * k);
        }
        let bytes = bits.to_be_bytes();
        out.extend_from_slice(&bytes[1..chunk.len()]);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_have_the_right_area_and_bounds() {
        let cube = TriMesh::cuboid(Vec3::new(1.0, 2.0, 3.0));
        assert!((cube.total_area() - 22.0).abs() < 1e-5);
        assert_eq!(cube.bounds(), (Vec3::new(-0.5, -1.0, -1.5), Vec3::new(0.5, 1.0, 1.5)));
        let sphere = TriMesh::sphere(1.0, 64);
        let area = 4.0 * std::f32::consts::PI;
        assert!((sphere.total_area() - area).abs() / area < 0.01, "{}", sphere.total_area());
        let capsule = TriMesh::capsule(0.5, 2.0, 64);
        let area = 4.0 * std::f32::consts::PI * 0.25 + std::f32::consts::TAU * 0.5 * 2.0;
        assert!((capsule.total_area() - area).abs() / area < 0.01, "{}", capsule.total_area());
        assert!((capsule.bounds().1.z - 1.5).abs() < 1e-6);
        let cylinder = TriMesh::cylinder(1.0, 2.0, 128);
        let area = std::f32::consts::TAU * 2.0 + 2.0 * std::f32::consts::PI;
        assert!((cylinder.total_area() - area).abs() / area < 0.01);
        for mesh in [cube, sphere, capsule, cylinder] {
            mesh.validate().unwrap();
        }
    }

    fn temp_file(name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("vm-engine-mesh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        path
    }

    #[test]
    fn every_format_loads_the_same_square() {
        // A unit square in z = 0 as two triangles (PLY: one quad, fanned).
        let obj = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n";
        let stl = "solid s\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 1 1 0\nendloop\nendfacet\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 1 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid s\n";
        let ply = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";
        // glTF with an embedded buffer: 4 float3 positions (48 bytes) + 6 u16 indices (12 bytes),
        // and a node that moves the square up by 2.
        let mut buffer = Vec::new();
        for p in [[0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]] {
            for v in p {
                buffer.extend_from_slice(&v.to_le_bytes());
            }
        }
        for i in [0u16, 1, 2, 0, 2, 3] {
            buffer.extend_from_slice(&i.to_le_bytes());
        }
        let encoded = encode_base64_for_tests(&buffer);
        let gltf = format!(
            r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0,"translation":[0,0,2]}}],
            "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"indices":1}}]}}],
            "buffers":[{{"byteLength":60,"uri":"data:application/octet-stream;base64,{encoded}"}}],
            "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":48}},{{"buffer":0,"byteOffset":48,"byteLength":12}}],
            "accessors":[{{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}},
                         {{"bufferView":1,"componentType":5123,"count":6,"type":"SCALAR"}}]}}"#
        );
        for (name, text) in [
            ("square.obj", obj.to_string()),
            ("square.stl", stl.to_string()),
            ("square.ply", ply.to_string()),
            ("square.gltf", gltf),
        ] {
            let mesh = TriMesh::load(&temp_file(name, text.as_bytes())).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(mesh.triangles.len(), 2, "{name}");
            assert!((mesh.total_area() - 1.0).abs() < 1e-6, "{name}: area {}", mesh.total_area());
            let expected_z = if name.ends_with("gltf") { 2.0 } else { 0.0 };
            assert!(mesh.vertices.iter().all(|v| v.z == expected_z), "{name}");
        }
        let err = TriMesh::load(&temp_file("empty.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n")).unwrap_err();
        assert!(err.to_string().contains("empty.ply") && err.to_string().contains("no triangle"), "{err}");
        let err = TriMesh::load(&temp_file("bad.gltf", b"{ not json")).unwrap_err();
        assert!(err.to_string().contains("bad.gltf: glTF"), "{err}");
        let err = TriMesh::load(Path::new("/nonexistent/mesh.obj")).unwrap_err();
        assert!(err.to_string().starts_with("/nonexistent/mesh.obj"), "{err}");
    }

    fn encode_base64_for_tests(bytes: &[u8]) -> String {
        const ALPHABET: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
        let mut out = String::new();
        for chunk in bytes.chunks(3) {
            let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
            let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
            for k in 0..=chunk.len() {
                out.push(ALPHABET[((n >> (18 - 6 * k)) & 63) as usize] as char);
            }
        }
        out
    }

    #[test]
    fn base64_round_trips() {
        for len in 0..10 {
            let bytes: Vec<u8> = (0..len).map(|i| (i * 37 + 5) as u8).collect();
            assert_eq!(decode_base64(&encode_base64_for_tests(&bytes)).unwrap(), bytes);
        }
        assert!(decode_base64("ab$c").is_none());
    }

    #[test]
    fn validation_names_the_problem() {
        let mut mesh = TriMesh::cuboid(Vec3::ONE);
        mesh.vertices[3].y = f32::NAN;
        assert!(mesh.validate().unwrap_err().contains("vertex 3"));
        let flat = TriMesh { vertices: vec![Vec3::ZERO; 3], triangles: vec![[0, 1, 2]] };
        assert!(flat.validate().unwrap_err().contains("no triangle of positive area"));
        let bad = TriMesh { vertices: vec![Vec3::ZERO; 3], triangles: vec![[0, 1, 7]] };
        assert!(bad.validate().unwrap_err().contains("triangle 0"));
    }
}
