//! Convex parts of closed meshes, for engines that collide convex shapes (rapier in the
//! simulator's cross-check, PhysX in IsaacGym): a mesh made of convex closed parts keeps them; any
//! other (a reconstructed `object.obj`, a mug with its handle, a bowl) is decomposed by parry's
//! VHACD (voxelise, split along the planes that reduce concavity most, hull each piece from the
//! original triangles it holds).
//!
//! How well the parts stand for the mesh is [`fill`]: the mesh's volume over the sum of the parts'
//! hull volumes (1 when the hulls are the mesh; a mug's single hull, which closes its handle's gap
//! and its hollow, fills well under 1).

use glam::Vec3;
use parry3d::transformation::vhacd::{VHACD, VHACDParameters};

use super::TriMesh;
use crate::error::{Error, Result};

/// Closed parts whose hulls fill them at least this well are kept as they are.
pub const KEEP_PARTS_FILL: f64 = 0.9;
/// Most convex parts a decomposition makes.
pub const MAX_PARTS: u32 = 32;
/// Voxels along the longest side in the decomposition.
pub const RESOLUTION: u32 = 64;

/// The triangles of each closed part of `mesh` (triangles connected through shared vertices),
/// in the order of their first triangle.
pub fn closed_part_triangles(mesh: &TriMesh) -> Vec<Vec<[u32; 3]>> {
    let mut parent: Vec<usize> = (0..mesh.vertices.len()).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for t in &mesh.triangles {
        for k in 1..3 {
            let (a, b) = (root(&mut parent, t[0] as usize), root(&mut parent, t[k] as usize));
            parent[a] = b;
        }
    }
    let mut order: Vec<usize> = Vec::new();
    let mut groups: std::collections::BTreeMap<usize, Vec<[u32; 3]>> = Default::default();
    for t in &mesh.triangles {
        let r = root(&mut parent, t[0] as usize);
        if !groups.contains_key(&r) {
            order.push(r);
        }
        groups.entry(r).or_default().push(*t);
    }
    order.into_iter().filter_map(|r| groups.remove(&r)).collect()
}

/// The closed parts of `mesh` as their vertices; parts with fewer than four vertices (no volume)
/// are left out.
pub fn closed_parts(mesh: &TriMesh) -> Vec<Vec<Vec3>> {
    closed_part_triangles(mesh)
        .into_iter()
        .map(|triangles| {
            let mut used: Vec<u32> = triangles.iter().flatten().copied().collect();
            used.sort_unstable();
            used.dedup();
            used.into_iter().map(|i| mesh.vertices[i as usize]).collect::<Vec<Vec3>>()
        })
        .filter(|vertices| vertices.len() >= 4)
        .collect()
}

/// Volume of the convex hull of `points`, m³ (0 for fewer than four or flat points).
pub fn hull_volume(points: &[Vec3]) -> f64 {
    if points.len() < 4 {
        return 0.0;
    }
    let (vertices, triangles) = parry3d::transformation::convex_hull(points);
    triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| vertices[i as usize].as_dvec3());
            a.dot(b.cross(c)) / 6.0
        })
        .sum::<f64>()
        .abs()
}

/// The convex hull of `points` as a closed, outward-oriented mesh (empty for fewer than four
/// points).
pub fn hull_mesh(points: &[Vec3]) -> TriMesh {
    if points.len() < 4 {
        return TriMesh::default();
    }
    let (vertices, triangles) = parry3d::transformation::convex_hull(points);
    let mut mesh = TriMesh { vertices, triangles };
    // Outward: the signed volume is positive.
    if super::shapes::signed_volume(&mesh) < 0.0 {
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
    }
    mesh
}

/// The mesh's volume over the sum of `parts`' hull volumes.
pub fn fill(mesh: &TriMesh, parts: &[Vec<Vec3>]) -> f64 {
    let volume = super::shapes::mass_properties(mesh).volume;
    volume / parts.iter().map(|p| hull_volume(p)).sum::<f64>().max(f64::MIN_POSITIVE)
}

/// Convex parts standing for `mesh` (closed, outward-oriented), each as the vertices of its hull:
/// the mesh's own closed parts if their hulls fill them ([`KEEP_PARTS_FILL`]), else a VHACD
/// decomposition into at most [`MAX_PARTS`]. Errors: an empty mesh, a mesh that does not validate,
/// a decomposition that finds no part with volume.
pub fn convex_parts(mesh: &TriMesh) -> Result<Vec<Vec<Vec3>>> {
    mesh.validate().map_err(|problem| Error::InvalidValue { what: "mesh to decompose".into(), problem })?;
    if mesh.triangles.is_empty() {
        return Err(Error::Empty { what: "mesh to decompose".into() });
    }
    let parts = closed_parts(mesh);
    if !parts.is_empty() && fill(mesh, &parts) >= KEEP_PARTS_FILL {
        return Ok(parts);
    }
    let params = VHACDParameters { resolution: RESOLUTION, max_convex_hulls: MAX_PARTS, ..Default::default() };
    let hulls = decompose(mesh, &params);
    if hulls.is_empty() {
        return Err(Error::InvalidValue {
            what: "mesh to decompose".into(),
            problem: "the convex decomposition found no part with volume (is it closed?)".into(),
        });
    }
    Ok(hulls)
}

/// VHACD's convex parts of `mesh` under `params`, each as its hull's vertices (hulls of the
/// original triangles each piece holds); parts without volume are left out.
fn decompose(mesh: &TriMesh, params: &VHACDParameters) -> Vec<Vec<Vec3>> {
    VHACD::decompose(params, &mesh.vertices, &mesh.triangles, true)
        .compute_exact_convex_hulls(&mesh.vertices, &mesh.triangles)
        .into_iter()
        .map(|(vertices, _)| vertices)
        .filter(|v| hull_volume(v) > 0.0)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convex_meshes_keep_their_parts_and_concave_ones_are_split_and_fill_better() {
        let cube = TriMesh::cuboid(Vec3::splat(0.05));
        let parts = convex_parts(&cube).unwrap();
        assert_eq!(parts.len(), 1);
        assert!((fill(&cube, &parts) - 1.0).abs() < 1e-6);
        for name in ["mug", "bowl"] {
            let mesh = crate::geom::objects::bundled_object(name).unwrap().mesh;
            let own = closed_parts(&mesh);
            let before = fill(&mesh, &own);
            let parts = convex_parts(&mesh).unwrap();
            let after = fill(&mesh, &parts);
            eprintln!(
                "{name}: {} closed parts fill {before:.2}; {} convex parts fill {after:.2}",
                own.len(),
                parts.len()
            );
            assert!(
                before < KEEP_PARTS_FILL && parts.len() > own.len() && after > before + 0.1,
                "{name}: {before} -> {after}"
            );
            // Every part lies within the mesh's bounds.
            let (lo, hi) = mesh.bounds();
            assert!(parts.iter().flatten().all(|p| p.cmpge(lo - 1e-4).all() && p.cmple(hi + 1e-4).all()));
        }
        assert!(convex_parts(&TriMesh::default()).is_err());
        // Hull meshes are closed and face outwards.
        let hull = hull_mesh(&convex_parts(&cube).unwrap()[0]);
        assert!(crate::geom::shapes::is_watertight(&hull));
        assert!((f64::from(crate::geom::shapes::signed_volume(&hull)) - 1.25e-4).abs() < 1e-9);
    }

    /// How far VHACD's hulls stand out of the mesh (signed distance of points spread over each
    /// hull's surface, 3 cm band), per parameter set: a measurement, not a check. The bundled mug
    /// and bowl, plus `VM_MESHES` (paths joined by `:`); `VM_SETS`: `resolution,concavity,max_parts`
    /// sets joined by spaces. At the defaults (64, 0.01, 32) a mug's hulls stand out by 5 mm at the
    /// 99th percentile and over 1 cm at most (the handle's gap, the hollow); at (128, 0.0005, 128)
    /// by 1 to 1.6 mm and 3 to 7 mm, at 3 to 11 s a mesh.
    #[test]
    #[ignore]
    fn vhacd_hull_overhang_per_parameter_set() {
        let mut meshes: Vec<(String, TriMesh)> = ["mug", "bowl"]
            .iter()
            .map(|n| (n.to_string(), crate::geom::objects::bundled_object(n).unwrap().mesh))
            .collect();
        if let Ok(extra) = std::env::var("VM_MESHES") {
            for path in extra.split(':') {
                meshes.push((path.to_string(), TriMesh::load(std::path::Path::new(path)).unwrap()));
            }
        }
        let sets: Vec<(u32, f32, u32)> = std::env::var("VM_SETS")
            .unwrap_or("64,0.01,32 128,0.01,64 64,0.002,64 128,0.002,64 128,0.0005,128".into())
            .split(' ')
            .map(|t| {
                let v: Vec<&str> = t.split(',').collect();
                (v[0].parse().unwrap(), v[1].parse().unwrap(), v[2].parse().unwrap())
            })
            .collect();
        for (name, mesh) in &meshes {
            let sdf = crate::geom::sdf::SdfGrid::from_mesh(mesh, 0.002, 0.03, name).unwrap();
            for &(resolution, concavity, max) in &sets {
                let started = std::time::Instant::now();
                let params = VHACDParameters { resolution, concavity, max_convex_hulls: max, ..Default::default() };
                let parts = decompose(mesh, &params);
                let seconds = started.elapsed().as_secs_f64();
                let mut bloat = Vec::new();
                for p in &parts {
                    let hm = hull_mesh(p);
                    for t in &hm.triangles {
                        let [a, b, c] = t.map(|i| hm.vertices[i as usize]);
                        for (u, v) in [(0.33, 0.33), (0.8, 0.1), (0.1, 0.8), (0.1, 0.1), (1.0, 0.0), (0.5, 0.5)] {
                            let q = a + u * (b - a) + v * (c - a);
                            bloat.push(sdf.sample(q).map(|s| s.0).unwrap_or(0.03));
                        }
                    }
                }
                bloat.sort_by(f32::total_cmp);
                let pct = |f: f64| 1e3 * bloat[((bloat.len() - 1) as f64 * f) as usize];
                eprintln!(
                    "{name} res {resolution} conc {concavity} max {max}: {} parts fill {:.2} bloat p90 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} mm; {seconds:.1} s",
                    parts.len(),
                    fill(mesh, &parts),
                    pct(0.9),
                    pct(0.99),
                    pct(0.999),
                    pct(1.0)
                );
            }
        }
    }
}
