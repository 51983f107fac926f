//! Signed distance grids of closed meshes: what the simulator's contacts test hand points
//! against.
//!
//! The grid covers the mesh's bounding box grown by a margin. Near the surface (within `band`)
//! each node holds the exact distance to the nearest triangle; farther out the magnitude is
//! clamped to `band` (contacts never look that far). The sign comes from the winding number along
//! each node column: a ray in +z crossing a triangle whose outward normal points down enters the
//! solid (+1), one pointing up leaves it (−1); a node is inside where the count is positive. That
//! is exact for closed, outward-oriented meshes, including unions of overlapping closed parts
//! (convex decompositions such as YCB's `collision_vhacd.obj`), where a parity count would not be.
//! Queries interpolate trilinearly and return the analytic gradient of the interpolant.

use glam::Vec3;

use super::TriMesh;
use crate::error::{Error, Result};

/// Most nodes a grid allocates; finer requests are coarsened.
const MAX_NODES: usize = 1 << 23;

/// A signed distance grid (metres, positive outside) in the mesh's frame.
#[derive(Clone, Debug)]
pub struct SdfGrid {
    origin: Vec3,
    cell: f32,
    dims: [usize; 3],
    band: f32,
    values: Vec<f32>,
}

/// The point of triangle `abc` nearest to `p` (Ericson, Real-Time Collision Detection §5.1.5).
pub fn closest_point_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> Vec3 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

/// Inside the solid, nodes farther than the band from the surface were clamped to −band, which
/// has no gradient: a hand point pushed that deep would feel no force out. Two chamfer sweeps
/// (26 neighbours, weights of the cell times 1, √2, √3) carry the distance inwards from the
/// band's exact values, so depth keeps growing towards the middle (within a few per cent of the
/// true distance) and the gradient points out.
fn deepen_interior(values: &mut [f32], dims: [usize; 3], cell: f32, band: f32) {
    let index = |x: usize, y: usize, z: usize| (z * dims[1] + y) * dims[0] + x;
    let mut depth: Vec<f32> =
        values.iter().map(|&v| if v <= -band * (1.0 - 1e-6) { f32::INFINITY } else { -v }).collect();
    let deep: Vec<bool> = depth.iter().map(|d| d.is_infinite()).collect();
    if !deep.iter().any(|&d| d) {
        return;
    }
    let offsets: Vec<(isize, isize, isize, f32)> = (-1..=1)
        .flat_map(|dz| (-1..=1).flat_map(move |dy| (-1..=1).map(move |dx| (dx, dy, dz))))
        .filter(|&(dx, dy, dz): &(isize, isize, isize)| (dz, dy, dx) < (0, 0, 0))
        .map(|(dx, dy, dz)| (dx, dy, dz, cell * ((dx * dx + dy * dy + dz * dz) as f32).sqrt()))
        .collect();
    for backward in [false, true] {
        for zi in 0..dims[2] {
            let z = if backward { dims[2] - 1 - zi } else { zi };
            for yi in 0..dims[1] {
                let y = if backward { dims[1] - 1 - yi } else { yi };
                for xi in 0..dims[0] {
                    let x = if backward { dims[0] - 1 - xi } else { xi };
                    let here = index(x, y, z);
                    if !deep[here] {
                        continue;
                    }
                    let mut best = depth[here];
                    for &(dx, dy, dz, w) in &offsets {
                        let sign = if backward { -1 } else { 1 };
                        let (nx, ny, nz) = (x as isize + sign * dx, y as isize + sign * dy, z as isize + sign * dz);
                        if nx < 0
                            || ny < 0
                            || nz < 0
                            || nx >= dims[0] as isize
                            || ny >= dims[1] as isize
                            || nz >= dims[2] as isize
                        {
                            continue;
                        }
                        let neighbour = depth[index(nx as usize, ny as usize, nz as usize)];
                        // Only interior neighbours (positive depth) carry distance inwards.
                        if neighbour > 0.0 {
                            best = best.min(neighbour + w);
                        }
                    }
                    depth[here] = best;
                }
            }
        }
    }
    for (v, (d, is_deep)) in values.iter_mut().zip(depth.iter().zip(&deep)) {
        if *is_deep && d.is_finite() {
            *v = -d;
        }
    }
}

impl SdfGrid {
    /// The grid of `mesh` with nodes `cell` metres apart (coarsened past 2²³ nodes), exact within
    /// `band` of the surface, over the bounding box grown by `band`.
    ///
    /// Errors: a mesh that is not closed and outward-oriented ([`crate::geom::shapes::is_watertight`]),
    /// `what` naming it; a cell or band that is not positive.
    pub fn from_mesh(mesh: &TriMesh, cell: f32, band: f32, what: &str) -> Result<SdfGrid> {
        use rayon::prelude::*;
        if !(cell > 0.0 && band > 0.0 && cell.is_finite() && band.is_finite()) {
            return Err(Error::InvalidValue {
                what: format!("{what}: distance grid"),
                problem: format!("cell {cell} and band {band} must be positive"),
            });
        }
        if !super::shapes::is_watertight(mesh) {
            return Err(Error::InvalidValue {
                what: format!("{what}: mesh"),
                problem: "is not watertight (every edge shared by two opposite triangles, outward normals): inside and outside are undefined".into(),
            });
        }
        let (lo, hi) = mesh.bounds();
        let origin = lo - Vec3::splat(band);
        let extent = hi - lo + Vec3::splat(2.0 * band);
        if !(extent.is_finite() && origin.is_finite()) {
            return Err(Error::InvalidValue {
                what: format!("{what}: mesh"),
                problem: format!("spans {lo:?} to {hi:?}, beyond what a distance grid can index"),
            });
        }
        let mut cell = cell;
        // Node counts in f64: a huge extent over a small cell must coarsen, not overflow.
        let dims = loop {
            let counts = [0, 1, 2].map(|a| (f64::from(extent[a]) / f64::from(cell)).ceil() + 1.0);
            if counts.iter().product::<f64>() <= MAX_NODES as f64 {
                break counts.map(|c| c as usize);
            }
            cell *= 1.25;
        };
        let node = |x: usize, y: usize, z: usize| origin + Vec3::new(x as f32, y as f32, z as f32) * cell;
        let triangles: Vec<[Vec3; 3]> = (0..mesh.triangles.len()).map(|t| mesh.corners(t)).collect();
        // Triangles binned by the node columns their xy-extent (grown by the band) covers, in bins
        // of `bin` nodes: the candidates for both the winding count and the distances.
        let bin = 4usize;
        let bins = [dims[0].div_ceil(bin), dims[1].div_ceil(bin)];
        let mut column_bins: Vec<Vec<u32>> = vec![Vec::new(); bins[0] * bins[1]];
        let bin_of = |v: f32, axis: usize| (((v - origin[axis]) / cell).max(0.0) as usize / bin).min(bins[axis] - 1);
        for (t, [a, b, c]) in triangles.iter().enumerate() {
            let (tlo, thi) = (a.min(*b).min(*c) - Vec3::splat(band), a.max(*b).max(*c) + Vec3::splat(band));
            for by in bin_of(tlo.y, 1)..=bin_of(thi.y, 1) {
                for bx in bin_of(tlo.x, 0)..=bin_of(thi.x, 0) {
                    column_bins[by * bins[0] + bx].push(t as u32);
                }
            }
        }
        // Columns (x, y) in parallel: crossings along z for the sign, then distances near the surface.
        let columns: Vec<Vec<f32>> = (0..dims[0] * dims[1])
            .into_par_iter()
            .map(|column| {
                let (x, y) = (column % dims[0], column / dims[0]);
                let p = node(x, y, 0);
                // A tiny irrational offset keeps the ray off shared edges and vertices.
                let (rx, ry) = (p.x + 1.234_567e-7, p.y + 2.345_678e-7);
                let candidates = &column_bins[(y / bin) * bins[0] + x / bin];
                let mut crossings: Vec<(f32, i32)> = Vec::new();
                for &t in candidates {
                    let [a, b, c] = triangles[t as usize];
                    // Barycentric coordinates of (rx, ry) in the xy-projection.
                    let det = (b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y);
                    if det == 0.0 {
                        continue;
                    }
                    let u = ((rx - a.x) * (c.y - a.y) - (c.x - a.x) * (ry - a.y)) / det;
                    let v = ((b.x - a.x) * (ry - a.y) - (rx - a.x) * (b.y - a.y)) / det;
                    if u < 0.0 || v < 0.0 || u + v > 1.0 {
                        continue;
                    }
                    let z = a.z + u * (b.z - a.z) + v * (c.z - a.z);
                    // det > 0: the normal points up (+z), the ray leaves the solid there.
                    crossings.push((z, if det > 0.0 { -1 } else { 1 }));
                }
                crossings.sort_by(|a, b| a.0.total_cmp(&b.0));
                let mut values = Vec::with_capacity(dims[2]);
                let (mut next, mut winding) = (0, 0);
                for z in 0..dims[2] {
                    let q = node(x, y, z);
                    while next < crossings.len() && crossings[next].0 <= q.z {
                        winding += crossings[next].1;
                        next += 1;
                    }
                    let mut distance2 = band * band;
                    for &t in candidates {
                        let [a, b, c] = triangles[t as usize];
                        let (tlo, thi) = (a.min(b).min(c), a.max(b).max(c));
                        // Skip triangles whose box is farther than the best so far.
                        let gap = (tlo - q).max(q - thi).max(Vec3::ZERO);
                        if gap.length_squared() >= distance2 {
                            continue;
                        }
                        distance2 = distance2.min(closest_point_on_triangle(q, a, b, c).distance_squared(q));
                    }
                    let distance = distance2.sqrt();
                    values.push(if winding > 0 { -distance } else { distance });
                }
                values
            })
            .collect();
        // Node (x, y, z) at ((z · dims[1]) + y) · dims[0] + x.
        let mut values = vec![0.0; dims[0] * dims[1] * dims[2]];
        for (column, column_values) in columns.iter().enumerate() {
            for (z, v) in column_values.iter().enumerate() {
                values[z * dims[0] * dims[1] + column] = *v;
            }
        }
        deepen_interior(&mut values, dims, cell, band);
        Ok(SdfGrid { origin, cell, dims, band, values })
    }

    /// A lower bound on the distance from `p` (mesh frame) to the mesh, metres, for points
    /// [`SdfGrid::sample`] has no value for: the band plus `p`'s distance to the grid's box (the
    /// grid holds the mesh's bounding box grown by the band, and a point that far from the grown
    /// box is at least that plus the band from the mesh). Inside the box, the band alone.
    pub fn distance_bound_outside(&self, p: Vec3) -> f32 {
        let far = self.origin + Vec3::from_array(self.dims.map(|d| d.saturating_sub(1) as f32)) * self.cell;
        self.band + (self.origin - p).max(p - far).max(Vec3::ZERO).length()
    }

    /// Distance beyond which values are clamped, metres.
    pub fn band(&self) -> f32 {
        self.band
    }

    /// Node spacing, metres.
    pub fn cell(&self) -> f32 {
        self.cell
    }

    /// The grid corner (node 0) in the mesh frame, metres.
    pub fn origin(&self) -> Vec3 {
        self.origin
    }

    /// Nodes along x, y and z.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Node values, x fastest (node (x, y, z) at `(z·dims[1] + y)·dims[0] + x`), metres.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// Signed distance at `p` (mesh frame) and its gradient (the outward normal near the
    /// surface, not normalised), trilinearly interpolated; `None` outside the grid (farther than
    /// the band from the mesh's bounding box, so never in contact).
    ///
    /// This is the CPU twin of `shaders/sdf_sample.wgsl` ([`crate::kernels::sdf`]): keep the two
    /// in step.
    #[inline]
    pub fn sample(&self, p: Vec3) -> Option<(f32, Vec3)> {
        let rel = (p - self.origin) / self.cell;
        if !(rel.cmpge(Vec3::ZERO).all()) {
            return None;
        }
        let base = [rel.x as usize, rel.y as usize, rel.z as usize];
        if base[0] + 1 >= self.dims[0] || base[1] + 1 >= self.dims[1] || base[2] + 1 >= self.dims[2] {
            return None;
        }
        let f = rel - Vec3::new(base[0] as f32, base[1] as f32, base[2] as f32);
        let (sx, sy) = (1, self.dims[0]);
        let sz = self.dims[0] * self.dims[1];
        let i = base[2] * sz + base[1] * sy + base[0];
        let v = |o: usize| self.values[i + o];
        let (c000, c100, c010, c110) = (v(0), v(sx), v(sy), v(sx + sy));
        let (c001, c101, c011, c111) = (v(sz), v(sx + sz), v(sy + sz), v(sx + sy + sz));
        let (c00, c10) = (c000 + (c100 - c000) * f.x, c010 + (c110 - c010) * f.x);
        let (c01, c11) = (c001 + (c101 - c001) * f.x, c011 + (c111 - c011) * f.x);
        let (c0, c1) = (c00 + (c10 - c00) * f.y, c01 + (c11 - c01) * f.y);
        let value = c0 + (c1 - c0) * f.z;
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let dx = lerp(lerp(c100 - c000, c110 - c010, f.y), lerp(c101 - c001, c111 - c011, f.y), f.z);
        let dy = lerp(c10 - c00, c11 - c01, f.z);
        let dz = c1 - c0;
        Some((value, Vec3::new(dx, dy, dz) / self.cell))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_and_overlapping_boxes_have_exact_distances_and_signs() {
        let sphere = TriMesh::sphere(0.05, 64);
        let grid = SdfGrid::from_mesh(&sphere, 0.002, 0.01, "sphere").unwrap();
        let mut rng = crate::rng::Rng::new(3);
        for _ in 0..500 {
            let p = rng.point_in_box(Vec3::ZERO, 0.058);
            let Some((d, g)) = grid.sample(p) else { continue };
            let truth = p.length() - 0.05;
            if truth.abs() < 0.008 {
                // Tessellation (64 segments) and interpolation: under half a millimetre.
                assert!((d - truth).abs() < 5e-4, "{p}: {d} vs {truth}");
                assert!(g.normalize().dot(p.normalize()) > 0.98, "{p}: gradient {g}");
            } else {
                assert_eq!(d > 0.0, truth > 0.0, "{p}: {d} vs {truth}");
            }
        }
        // Where the grid has no value, the bound never exceeds the true distance, and grows
        // with the way out (the sphere's mesh lies within its radius).
        for _ in 0..500 {
            let p = rng.point_in_box(Vec3::ZERO, 0.3);
            if grid.sample(p).is_some() {
                continue;
            }
            let bound = grid.distance_bound_outside(p);
            assert!(bound >= grid.band() && bound <= p.length() - 0.05, "{p}: bound {bound}");
        }
        assert!(grid.distance_bound_outside(Vec3::new(0.3, 0.0, 0.0)) > 0.2);
        // Deeper than the band, depth keeps growing towards the centre.
        let ball = TriMesh::sphere(0.05, 48);
        let grid = SdfGrid::from_mesh(&ball, 0.002, 0.01, "ball").unwrap();
        let (d, g) = grid.sample(Vec3::new(0.021, 0.0, 0.0)).unwrap();
        assert!((d + 0.029).abs() < 0.0015 && g.x > 0.5, "{d} {g}");
        // Two overlapping closed boxes (a convex decomposition): inside the overlap is inside.
        let mut parts = TriMesh::cuboid(Vec3::new(0.04, 0.02, 0.02));
        parts.append(&TriMesh::cuboid(Vec3::new(0.02, 0.04, 0.02)));
        let grid = SdfGrid::from_mesh(&parts, 0.002, 0.01, "parts").unwrap();
        let (d, _) = grid.sample(Vec3::new(0.001, 0.0015, 0.0005)).unwrap();
        assert!(d < -0.008, "{d}");
        // In the concave corner between the parts, 5 mm from both (interpolation across the
        // crease where the nearest part switches reads low by under a cell's fraction).
        let (d, _) = grid.sample(Vec3::new(0.015, 0.015, 0.0)).unwrap();
        assert!((d - 0.005).abs() < 7e-4, "{d}");
        let (d, _) = grid.sample(Vec3::new(0.0251, 0.0, 0.0)).unwrap();
        assert!((d - 0.0051).abs() < 2e-4, "{d}");
        // Not closed: refused, naming the mesh.
        let mut open = TriMesh::cuboid(Vec3::splat(0.02));
        open.triangles.pop();
        let err = SdfGrid::from_mesh(&open, 0.002, 0.01, "lid-less box").unwrap_err().to_string();
        assert!(err.contains("lid-less box") && err.contains("watertight"), "{err}");
    }
}
