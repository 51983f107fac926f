//! A uniform-grid index over a point set for exact nearest-point and signed-distance queries.
//!
//! Points are bucketed into cubic cells of side `cell` over their bounding box (a dense grid,
//! cells sorted so each cell's points are contiguous). A nearest query visits the cells in
//! Chebyshev shells around the query's cell and stops once the best distance found is no larger
//! than the distance to any cell not yet visited, so the answer is exact, not approximate. With a
//! cell about the point spacing, a query near the surface touches a few dozen points instead of
//! all of them: this is what makes contact detection and ICP correspondences cheap on the CPU.

use glam::{DVec3, Vec3, Vec3A, Vec4};

use super::sampling::SurfacePoint;
use crate::error::{Error, Result};

/// Most cells a grid allocates; larger extents get coarser cells.
const MAX_CELLS: usize = 1 << 21;

/// Points bucketed in a uniform grid.
#[derive(Clone, Debug)]
pub struct PointGrid {
    origin: Vec3,
    cell: f32,
    dims: [usize; 3],
    /// `cell_start[c]..cell_start[c + 1]` index `order` for cell `c`.
    cell_start: Vec<u32>,
    /// Point indices sorted by cell.
    order: Vec<u32>,
    /// Points in cell order (a copy, for locality).
    sorted: Vec<Vec3>,
}

impl PointGrid {
    /// Indexes `points` with cells of side about `cell` metres (enlarged when the bounding box
    /// would need more than 2²¹ cells). Errors: no points, a non-finite point or cell size.
    pub fn new(points: &[Vec3], cell: f32) -> Result<PointGrid> {
        if points.is_empty() {
            return Err(Error::Empty { what: "point set to index".into() });
        }
        if !(cell.is_finite() && cell > 0.0) {
            return Err(Error::InvalidValue {
                what: "grid cell size".into(),
                problem: format!("{cell} is not positive"),
            });
        }
        if let Some(i) = points.iter().position(|p| !p.is_finite()) {
            return Err(Error::InvalidValue { what: format!("point {i}"), problem: "is not finite".into() });
        }
        let (lo, hi) = points.iter().fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
        let extent = (hi - lo).max(Vec3::splat(1e-6));
        let mut cell = cell;
        let dims = loop {
            let dims = [0, 1, 2].map(|a| (extent[a] / cell).floor() as usize + 1);
            if dims.iter().product::<usize>() <= MAX_CELLS {
                break dims;
            }
            cell *= 1.5;
        };
        let mut grid = PointGrid {
            origin: lo,
            cell,
            dims,
            cell_start: vec![0; dims[0] * dims[1] * dims[2] + 1],
            order: Vec::new(),
            sorted: Vec::new(),
        };
        let keys: Vec<usize> = points.iter().map(|p| grid.key(grid.cell_of(*p))).collect();
        for &k in &keys {
            grid.cell_start[k + 1] += 1;
        }
        for c in 1..grid.cell_start.len() {
            grid.cell_start[c] += grid.cell_start[c - 1];
        }
        let mut fill = grid.cell_start.clone();
        grid.order = vec![0; points.len()];
        for (i, &k) in keys.iter().enumerate() {
            grid.order[fill[k] as usize] = i as u32;
            fill[k] += 1;
        }
        grid.sorted = grid.order.iter().map(|&i| points[i as usize]).collect();
        Ok(grid)
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Whether no points are indexed (never: construction refuses empty sets).
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    fn cell_of(&self, p: Vec3) -> [usize; 3] {
        let rel = (p - self.origin) / self.cell;
        [0, 1, 2].map(|a| (rel[a].max(0.0) as usize).min(self.dims[a] - 1))
    }

    fn key(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// The indexed point nearest to `p` within `max_distance` (use `f32::INFINITY` for no bound):
    /// `(index into the original points, distance)`; `None` if none is that close. Exact.
    pub fn nearest(&self, p: Vec3, max_distance: f32) -> Option<(usize, f32)> {
        // Nothing can be nearer than the grid's bounding box.
        let hi_corner = self.origin + Vec3::from_array(self.dims.map(|d| d as f32)) * self.cell;
        let outside = (self.origin - p).max(p - hi_corner).max(Vec3::ZERO).length();
        if outside > max_distance {
            return None;
        }
        let centre = self.cell_of(p);
        let mut best = (usize::MAX, max_distance * max_distance);
        let mut found = false;
        let max_ring = self.dims.iter().copied().max().unwrap_or(1);
        let visit = |x: usize, y: usize, z: usize, best: &mut (usize, f32), found: &mut bool| {
            let k = self.key([x, y, z]);
            for s in self.cell_start[k] as usize..self.cell_start[k + 1] as usize {
                let d2 = self.sorted[s].distance_squared(p);
                if d2 < best.1 || (d2 == best.1 && !*found) {
                    *best = (s, d2);
                    *found = true;
                }
            }
        };
        for ring in 0..=max_ring {
            let lo = centre.map(|c| c.saturating_sub(ring));
            let hi = [0, 1, 2].map(|a| (centre[a] + ring).min(self.dims[a] - 1));
            // Only the shell at Chebyshev distance `ring` (inner cells were visited): whole slabs
            // where z is on the shell, else the rows where y is, else the two x ends.
            for z in lo[2]..=hi[2] {
                let z_on = z.abs_diff(centre[2]) == ring;
                for y in lo[1]..=hi[1] {
                    if z_on || y.abs_diff(centre[1]) == ring {
                        for x in lo[0]..=hi[0] {
                            visit(x, y, z, &mut best, &mut found);
                        }
                    } else {
                        if centre[0] >= ring {
                            visit(centre[0] - ring, y, z, &mut best, &mut found);
                        }
                        if ring > 0 && centre[0] + ring < self.dims[0] {
                            visit(centre[0] + ring, y, z, &mut best, &mut found);
                        }
                    }
                }
            }
            // Any point not yet visited lies beyond one of the visited box's open faces.
            let mut bound = f32::INFINITY;
            for a in 0..3 {
                if lo[a] > 0 {
                    bound = bound.min((p[a] - (self.origin[a] + lo[a] as f32 * self.cell)).max(0.0));
                }
                if hi[a] + 1 < self.dims[a] {
                    bound = bound.min((self.origin[a] + (hi[a] + 1) as f32 * self.cell - p[a]).max(0.0));
                }
            }
            if bound.is_infinite() || bound * bound >= best.1 {
                break;
            }
        }
        found.then(|| (self.order[best.0] as usize, best.1.sqrt()))
    }
}

impl PointGrid {
    /// Appends to `out` the indices (into the original points) of every point within `radius`
    /// of `p` (inclusive), in no particular order.
    pub fn within(&self, p: Vec3, radius: f32, out: &mut Vec<u32>) {
        let r2 = radius * radius;
        let lo = self.cell_of(p - Vec3::splat(radius));
        let hi = self.cell_of(p + Vec3::splat(radius));
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                let row = self.key([0, y, z]);
                let (first, last) = (self.cell_start[row + lo[0]] as usize, self.cell_start[row + hi[0] + 1] as usize);
                for s in first..last {
                    if self.sorted[s].distance_squared(p) <= r2 {
                        out.push(self.order[s]);
                    }
                }
            }
        }
    }
}

/// Exact nearest-point queries within a fixed reach, answered from a voxel table of candidates:
/// the structure for many queries that wander through the same region (an optimiser moving a hand
/// near an object for thousands of iterations).
///
/// For a voxel with centre `c`, let `s*` be the point nearest to `c` and `U` the distance from
/// `s*` to the voxel's farthest corner. Every query `p` in the voxel has a point (`s*`) within
/// `U`, so its nearest point lies within `U` of the voxel box: those points are a complete
/// candidate list. If no point is within the reach plus the half-diagonal of `c`, no query in the
/// voxel has a point within reach and the list is empty. Lists are computed once, with a
/// [`PointGrid`], in parallel, then pruned of the points another candidate beats everywhere in
/// the voxel (`prune_dominated`): a query scans a handful of points, near the surface or a few
/// centimetres out, where a shell search visits hundreds of empty cells. The table spans the
/// points' bounding box grown by the reach; queries outside it have no point within reach.
///
/// Lists are stored as runs of 4 (padded with points at infinity) holding the candidates'
/// coordinates inline, structure-of-arrays: a query streams through its run four distances at a
/// time (one SSE/NEON register each), with no indirection to the point array.
#[derive(Clone, Debug)]
pub struct NearestField {
    reach: f32,
    /// SIMD vectors (`Vec3A`): the query's range check is two packed compares.
    origin: Vec3A,
    /// `1 / cell side`: queries multiply rather than divide.
    inv_cell: f32,
    dims: [usize; 3],
    /// `dims` as floats (exact), for the range check before the float-to-integer conversion.
    upper: Vec3A,
    /// `lanes[starts[v]..starts[v + 1]]` for voxel `v`, in units of 4 candidates.
    starts: Vec<u32>,
    /// Per group of 4 candidates: their x, y and z coordinates and their indices (−1 and
    /// infinite coordinates in the padding).
    lanes: Vec<CandidateLanes>,
}

/// How many of a voxel's candidates nearest its centre serve as competitors in
/// [`prune_dominated`].
const COMPETITORS: usize = 8;

/// Drops from `candidates` the points that cannot be the nearest point of any query in the cube of
/// half-side `half` around `centre`: `s` is dropped when one competitor `t` (of the
/// [`COMPETITORS`] candidates nearest the centre) is nearer than `s` everywhere in the cube.
///
/// Why it is exact: `s` is at least as near as `t` on the half-space `|p − s|² ≤ |p − t|²`, that
/// is (relative to the centre) `2 p·(t − s) ≤ |t|² − |s|²`, whose left side is smallest on the cube
/// at `−2 · half · ‖t − s‖₁`. If even that exceeds the right side, the half-space misses the cube;
/// a point that is the nearest somewhere in the cube beats every other point there. Far from the
/// points this shrinks a list from every point within the distance bound (a cap a centimetre or
/// two across on a surface) to the few whose Voronoi cells reach the voxel.
fn prune_dominated(
    points: &[Vec3],
    centre: Vec3,
    half: f32,
    candidates: &mut Vec<u32>,
    competitors: &mut Vec<(f64, DVec3)>,
) {
    let centre = centre.as_dvec3();
    let relative = |i: u32| points[i as usize].as_dvec3() - centre;
    competitors.clear();
    competitors.extend(candidates.iter().map(|&i| {
        let r = relative(i);
        (r.length_squared(), r)
    }));
    if competitors.len() <= 1 {
        return;
    }
    let count = COMPETITORS.min(competitors.len());
    competitors.select_nth_unstable_by(count - 1, |a, b| a.0.total_cmp(&b.0));
    competitors.truncate(count);
    let half = f64::from(half);
    candidates.retain(|&i| {
        let s = relative(i);
        let s2 = s.length_squared();
        // Margin: the queries compare f32 distances, so a point beaten by less than their
        // rounding is kept (it may tie).
        competitors.iter().all(|&(t2, t)| {
            let margin = 1e-6 * (s2 + t2) + 1e-12;
            s2 - t2 <= 2.0 * half * (t - s).abs().element_sum() + margin
        })
    });
}

/// Four candidates of a [`NearestField`] list, structure-of-arrays. The indices are floats (exact
/// below 2²⁴) so that the scan carries the best candidate's index in the same packed selects as
/// its distance: no second lookup, no branch.
#[derive(Clone, Copy, Debug)]
struct CandidateLanes {
    x: Vec4,
    y: Vec4,
    z: Vec4,
    index: Vec4,
}

/// A voxel of a [`NearestField`]'s table, as [`NearestField::voxels`] finds it (only a field makes
/// one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Voxel(u32);

/// Indices a [`NearestField`] can return exactly (they travel as `f32`).
const MAX_FIELD_INDEX: usize = 1 << 24;

impl NearestField {
    /// A field over `points` answering queries within `reach` metres, voxels of side about
    /// `cell` (enlarged when the table would pass 2²¹ voxels). Errors as [`PointGrid::new`], and
    /// a reach that is not positive and finite.
    pub fn new(points: &[Vec3], cell: f32, reach: f32) -> Result<NearestField> {
        use rayon::prelude::*;
        if !(reach.is_finite() && reach > 0.0) {
            return Err(Error::InvalidValue {
                what: "nearest-point reach".into(),
                problem: format!("{reach} is not positive"),
            });
        }
        if points.len() > MAX_FIELD_INDEX {
            return Err(Error::LimitExceeded {
                what: "a nearest-point field".into(),
                limit: "points exactly numbered in f32 (2^24)",
                requested: points.len() as u64,
                max: MAX_FIELD_INDEX as u64,
            });
        }
        let grid = PointGrid::new(points, cell)?;
        let (lo, hi) = points.iter().fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
        let origin = lo - Vec3::splat(reach);
        let extent = hi - lo + Vec3::splat(2.0 * reach);
        let mut cell = cell;
        let dims = loop {
            let dims = [0, 1, 2].map(|a| (extent[a] / cell).ceil().max(1.0) as usize);
            if dims.iter().product::<usize>() <= MAX_CELLS {
                break dims;
            }
            cell *= 1.5;
        };
        let half_diagonal = 0.5 * 3f32.sqrt() * cell;
        // One z-slab per task: each returns its voxels' list lengths and concatenated lists.
        let slabs: Vec<(Vec<u32>, Vec<u32>)> = (0..dims[2])
            .into_par_iter()
            .map(|z| {
                let (mut lengths, mut lists, mut found, mut competitors) =
                    (Vec::new(), Vec::new(), Vec::new(), Vec::new());
                for y in 0..dims[1] {
                    for x in 0..dims[0] {
                        let centre = origin + (Vec3::new(x as f32, y as f32, z as f32) + 0.5) * cell;
                        let before = lists.len();
                        if let Some((nearest, _)) = grid.nearest(centre, reach + half_diagonal) {
                            let (box_lo, box_hi) = (centre - 0.5 * cell, centre + 0.5 * cell);
                            let corner = (points[nearest] - box_lo).abs().max((points[nearest] - box_hi).abs());
                            // Rounding margin: a candidate missed by one ulp would make answers inexact.
                            let bound = corner.length().min(reach) * (1.0 + 1e-5) + 1e-7;
                            found.clear();
                            grid.within(centre, bound + half_diagonal * (1.0 + 1e-5), &mut found);
                            found.retain(|&s| {
                                let p = points[s as usize];
                                (box_lo - p).max(p - box_hi).max(Vec3::ZERO).length_squared() <= bound * bound
                            });
                            prune_dominated(points, centre, 0.5 * cell, &mut found, &mut competitors);
                            lists.extend_from_slice(&found);
                        }
                        lengths.push((lists.len() - before) as u32);
                    }
                }
                (lengths, lists)
            })
            .collect();
        let mut starts = Vec::with_capacity(dims[0] * dims[1] * dims[2] + 1);
        let mut lanes = Vec::with_capacity(slabs.iter().map(|s| s.1.len().div_ceil(4)).sum());
        starts.push(0u32);
        for (lengths, lists) in slabs {
            let mut first = 0;
            for length in lengths {
                let list = &lists[first..first + length as usize];
                first += length as usize;
                for group in list.chunks(4) {
                    let mut group_lanes = CandidateLanes {
                        x: Vec4::INFINITY,
                        y: Vec4::INFINITY,
                        z: Vec4::INFINITY,
                        index: Vec4::splat(-1.0),
                    };
                    for (lane, &i) in group.iter().enumerate() {
                        let p = points[i as usize];
                        (group_lanes.x[lane], group_lanes.y[lane], group_lanes.z[lane]) = (p.x, p.y, p.z);
                        group_lanes.index[lane] = i as f32;
                    }
                    lanes.push(group_lanes);
                }
                starts.push(lanes.len() as u32);
            }
        }
        let upper = Vec3A::from_array(dims.map(|d| d as f32));
        Ok(NearestField { reach, origin: origin.into(), inv_cell: 1.0 / cell, dims, upper, starts, lanes })
    }

    /// The field with its points renumbered, point `i` answering as `numbers[i]`: a field over a
    /// subset of a larger set can return the larger set's numbers. Errors: `numbers` shorter than
    /// a point index or a number of 2²⁴ or more.
    pub fn renumbered(mut self, numbers: &[u32]) -> Result<NearestField> {
        if let Some(&n) = numbers.iter().find(|&&n| n as usize >= MAX_FIELD_INDEX) {
            return Err(Error::LimitExceeded {
                what: "a nearest-point field's point numbers".into(),
                limit: "numbers exact in f32 (2^24)",
                requested: u64::from(n) + 1,
                max: MAX_FIELD_INDEX as u64,
            });
        }
        for group in &mut self.lanes {
            let mut index = group.index.to_array();
            for i in index.iter_mut().filter(|i| **i >= 0.0) {
                *i = *numbers.get(*i as usize).ok_or_else(|| Error::ShapeMismatch {
                    what: "nearest-point field numbers".into(),
                    expected: *i as usize + 1,
                    got: numbers.len(),
                })? as f32;
            }
            group.index = Vec4::from_array(index);
        }
        Ok(self)
    }

    /// The reach given at construction, metres.
    pub fn reach(&self) -> f32 {
        self.reach
    }

    /// The point nearest to `p` if one lies within the reach: `(index, squared distance)`. Exact
    /// (ties may resolve to another point at the same distance than [`PointGrid::nearest`]).
    #[inline]
    pub fn nearest(&self, p: Vec3) -> Option<(usize, f32)> {
        let rel = (Vec3A::from(p) - self.origin) * self.inv_cell;
        // Outside the table (NaN included): nothing within reach.
        if !(rel.cmpge(Vec3A::ZERO) & rel.cmplt(self.upper)).all() {
            return None;
        }
        // The saturating `as` casts cost a dozen instructions each, a fifth of a query; the check
        // above makes the plain truncation exact.
        // SAFETY: every coordinate is finite and in [0, dims), so it truncates to a valid u32.
        let c: [usize; 3] = unsafe {
            [rel.x.to_int_unchecked::<u32>(), rel.y.to_int_unchecked::<u32>(), rel.z.to_int_unchecked::<u32>()]
        }
        .map(|c| c as usize);
        let key = (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0];
        // SAFETY: `key` is a voxel of this table, each coordinate below its dimension.
        unsafe { self.nearest_in_voxel(Voxel(key as u32), p) }
    }

    /// The voxels of eight queries at once (their coordinates per axis), and a bit mask of the
    /// lanes that lie inside the table: [`NearestField::nearest`]'s first half with its
    /// arithmetic in packed lanes (one AVX2 register per axis where the caller is compiled for
    /// it). A lane outside the table (NaN included) has no point within reach; its voxel is a
    /// valid one but meaningless.
    #[inline(always)]
    pub fn voxels(&self, x: &[f32; 8], y: &[f32; 8], z: &[f32; 8]) -> ([Voxel; 8], u32) {
        let (mut keys, mut inside) = ([Voxel(0); 8], 0u32);
        let (dx, dy) = (self.dims[0] as i32, self.dims[1] as i32);
        for lane in 0..8 {
            let rel = [
                (x[lane] - self.origin.x) * self.inv_cell,
                (y[lane] - self.origin.y) * self.inv_cell,
                (z[lane] - self.origin.z) * self.inv_cell,
            ];
            let upper = [self.upper.x, self.upper.y, self.upper.z];
            let within = (rel[0] >= 0.0) & (rel[0] < upper[0]) & (rel[1] >= 0.0) & (rel[1] < upper[1]);
            let within = within & (rel[2] >= 0.0) & (rel[2] < upper[2]);
            inside |= u32::from(within) << lane;
            // Clamped into [0, dims − 1] (NaN to 0: the comparison fails), so that the
            // truncation is defined whatever the lane holds.
            let c = [0, 1, 2].map(|a| {
                let v = if rel[a] > 0.0 { rel[a] } else { 0.0 };
                let v = if v < upper[a] - 1.0 { v } else { upper[a] - 1.0 };
                // SAFETY: `v` is finite and in [0, dims − 1], below 2²¹.
                unsafe { v.to_int_unchecked::<i32>() }
            });
            keys[lane] = Voxel(((c[2] * dy + c[1]) * dx + c[0]) as u32);
        }
        (keys, inside)
    }

    /// Asks the processor to start loading the first run of `voxel`'s list (reading where it
    /// starts), so that a batch of queries waits on their loads together rather than one after
    /// the other. No effect on results; a voxel of another field only wastes the hint.
    #[inline(always)]
    pub fn prefetch(&self, voxel: Voxel) {
        #[cfg(target_arch = "x86_64")]
        if let Some(&first) = self.starts.get(voxel.0 as usize) {
            use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
            // SAFETY: prefetching never faults, whatever the address; SSE is baseline on x86-64.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(self.lanes.as_ptr().wrapping_add(first as usize).cast()) };
        }
    }

    /// [`NearestField::nearest`] for a query `p` in voxel `voxel`.
    ///
    /// # Safety
    ///
    /// `voxel` must come from this field's [`NearestField::voxels`].
    /// (A voxel of a larger table would read out of bounds; the check that would catch it costs
    /// a sixtieth of a ContactOpt evaluation.)
    #[inline(always)]
    pub unsafe fn nearest_in_voxel(&self, voxel: Voxel, p: Vec3) -> Option<(usize, f32)> {
        let key = voxel.0 as usize;
        // SAFETY: `key` is a voxel of this table (the caller's promise: `voxels` clamps every
        // coordinate below its dimension), and `starts` holds one entry per voxel and one more,
        // each at most `lanes.len()`, in order.
        let run = unsafe {
            let (first, last) =
                (*self.starts.get_unchecked(key) as usize, *self.starts.get_unchecked(key + 1) as usize);
            self.lanes.get_unchecked(first..last)
        };
        // Per lane, the best distance so far and its candidate's index; the padding's infinite
        // coordinates give infinite distances, never chosen.
        let (px, py, pz) = (Vec4::splat(p.x), Vec4::splat(p.y), Vec4::splat(p.z));
        let mut best_d2 = Vec4::splat(self.reach * self.reach);
        let mut best_index = Vec4::splat(-1.0);
        for group in run {
            let (dx, dy, dz) = (group.x - px, group.y - py, group.z - pz);
            let d2 = dx * dx + dy * dy + dz * dz;
            let closer = d2.cmple(best_d2);
            best_d2 = Vec4::select(closer, d2, best_d2);
            best_index = Vec4::select(closer, group.index, best_index);
        }
        let d2 = best_d2.min_element();
        // The lanes holding the minimum that came from a real candidate; of those, the smallest
        // index, found in registers: reading one lane back from memory after storing the vector
        // stalled on the store (its forwarding to a narrower load), about a tenth of a ContactOpt
        // evaluation.
        let winners = best_d2.cmpeq(Vec4::splat(d2)) & best_index.cmpge(Vec4::ZERO);
        winners.any().then(|| {
            let index = Vec4::select(winners, best_index, Vec4::splat(f32::INFINITY)).min_element();
            // SAFETY: a lane with a real candidate holds its index, a non-negative integer below
            // 2²⁴ stored exactly, and one such lane was selected.
            (unsafe { index.to_int_unchecked::<u32>() } as usize, d2)
        })
    }
}

/// Surface samples with normals, indexed for nearest-point and signed-distance queries.
#[derive(Clone, Debug)]
pub struct SurfaceIndex {
    /// The samples (positions and outward unit normals).
    pub points: Vec<SurfacePoint>,
    grid: PointGrid,
    /// Mean sample spacing, metres.
    spacing: f32,
}

impl SurfaceIndex {
    /// Indexes `points` (cells of about four times the mean spacing for a surface of `area` m²:
    /// a dozen samples per cell, few shells for queries a few centimetres out).
    pub fn new(points: Vec<SurfacePoint>, area: f32) -> Result<SurfaceIndex> {
        let positions: Vec<Vec3> = points.iter().map(|p| p.position).collect();
        let spacing = (area.max(1e-12) / points.len().max(1) as f32).sqrt();
        let grid = PointGrid::new(&positions, 4.0 * spacing)?;
        Ok(SurfaceIndex { points, grid, spacing })
    }

    /// Signed distance of `p` to the surface, metres, positive outside.
    ///
    /// Within two sample spacings of the surface: the offset from the nearest sample along its
    /// normal (exact for flat patches, second-order accurate on curved ones, and free of the
    /// sampling gap). Farther out: the distance to the nearest sample, negative only if `p` lies
    /// clearly behind that sample's tangent plane — a far point beside an edge (a cup's rim) must
    /// not be taken for inside. Samples should be denser than the features that matter. `None` if
    /// no sample is within `max_distance`.
    pub fn signed_distance(&self, p: Vec3, max_distance: f32) -> Option<f32> {
        self.grid.nearest(p, max_distance).map(|(i, distance)| {
            let along = (p - self.points[i].position).dot(self.points[i].normal);
            if distance <= 2.0 * self.spacing {
                along
            } else if along >= -0.5 * distance {
                distance
            } else {
                -distance
            }
        })
    }

    /// Mean sample spacing, metres (from the area given at construction).
    pub fn spacing(&self) -> f32 {
        self.spacing
    }

    /// The nearest sample within `max_distance`: `(index, distance)`.
    pub fn nearest(&self, p: Vec3, max_distance: f32) -> Option<(usize, f32)> {
        self.grid.nearest(p, max_distance)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::TriMesh;
    use crate::geom::sampling::sample_surface;
    use crate::rng::Rng;

    #[test]
    fn nearest_matches_brute_force_inside_and_far_outside() {
        let mut rng = Rng::new(11);
        let points = rng.points_in_box(3000, Vec3::new(0.1, -0.2, 0.05), 0.15);
        let grid = PointGrid::new(&points, 0.01).unwrap();
        let queries: Vec<Vec3> = (0..400)
            .map(|k| {
                if k % 4 == 0 {
                    rng.point_in_box(Vec3::ZERO, 1.0)
                } else {
                    rng.point_in_box(Vec3::new(0.1, -0.2, 0.05), 0.2)
                }
            })
            .collect();
        for q in queries {
            let (i, d) = grid.nearest(q, f32::INFINITY).unwrap();
            let brute = points.iter().map(|p| p.distance(q)).fold(f32::INFINITY, f32::min);
            assert!((d - brute).abs() < 1e-6 && (points[i].distance(q) - d).abs() < 1e-6, "{q}: {d} vs {brute}");
            match grid.nearest(q, 0.5 * brute) {
                None => {}
                Some(found) => panic!("{found:?} within half the true distance {brute}"),
            }
        }
        assert!(PointGrid::new(&[], 0.01).is_err());
        assert!(PointGrid::new(&[Vec3::NAN], 0.01).is_err());
    }

    #[test]
    fn signed_distance_of_a_sphere() {
        let sphere = TriMesh::sphere(0.05, 64);
        let samples = sample_surface(&sphere, 20_000, &mut Rng::new(2));
        let index = SurfaceIndex::new(samples, sphere.total_area()).unwrap();
        for (p, expected) in [
            (Vec3::new(0.06, 0.0, 0.0), 0.01),
            (Vec3::new(0.0, 0.0, -0.045), -0.005),
            (Vec3::new(0.02, 0.03, 0.03), -0.003096),
        ] {
            let d = index.signed_distance(p, 0.1).unwrap();
            assert!((d - expected).abs() < 7e-4, "{p}: {d} vs {expected}");
        }
        assert!(index.signed_distance(Vec3::new(1.0, 0.0, 0.0), 0.1).is_none());
    }

    /// Queries on and near the sphere's surface and far out, twice each (the second from a
    /// filled voxel), against brute force, for one cell size.
    fn check_nearest_field(points: &[Vec3], cell: f32, reach: f32, rng: &mut Rng) {
        let field = NearestField::new(points, cell, reach).unwrap();
        let (mut inside, mut outside) = (0, 0);
        for k in 0..4000 {
            let q = if k % 2 == 0 {
                rng.point_in_box(Vec3::ZERO, 0.09)
            } else {
                rng.point_in_box(Vec3::new(0.0, 0.0, 0.04), 0.01)
            };
            let brute = points.iter().map(|p| p.distance(q)).fold(f32::INFINITY, f32::min);
            for _ in 0..2 {
                match field.nearest(q) {
                    Some((i, d2)) => {
                        assert!(
                            (d2.sqrt() - brute).abs() < 1e-6 && (points[i].distance(q) - brute).abs() < 1e-6,
                            "cell {cell}, {q}: {} vs {brute}",
                            d2.sqrt()
                        );
                        inside += 1;
                    }
                    None => {
                        assert!(brute > reach - 1e-6, "cell {cell}, {q}: none within {reach} but {brute}");
                        outside += 1;
                    }
                }
            }
        }
        assert!(inside > 1000 && outside > 1000, "cell {cell}: {inside} within reach, {outside} not");
    }

    #[test]
    fn nearest_field_is_exact_within_its_reach() {
        let mut rng = Rng::new(5);
        let sphere = TriMesh::sphere(0.04, 32);
        let points: Vec<Vec3> = sample_surface(&sphere, 2000, &mut rng).iter().map(|s| s.position).collect();
        // ContactOpt's object cells (1.5 sample spacings, 2.3 mm here) and link cells (8 mm), and
        // one between: the field is exact at any cell size.
        for cell in [0.0025, 0.004, 0.008] {
            check_nearest_field(&points, cell, 0.03, &mut rng);
        }
        assert!(NearestField::new(&points, 0.004, 0.0).is_err());
        // Renumbered, the same queries answer with the new numbers of the same points.
        let field = NearestField::new(&points, 0.004, 0.03).unwrap();
        let numbers: Vec<u32> = (0..points.len() as u32).map(|i| 3 * i + 1).collect();
        let renumbered = field.clone().renumbered(&numbers).unwrap();
        for _ in 0..500 {
            let q = rng.point_in_box(Vec3::ZERO, 0.06);
            let expected = field.nearest(q).map(|(i, d2)| (numbers[i] as usize, d2));
            assert_eq!(renumbered.nearest(q), expected, "{q}");
        }
        // Eight queries at a time through `voxels` answer as `nearest`, lanes outside the table
        // (far, or NaN) masked off.
        let mut answered = 0;
        for _ in 0..100 {
            let mut lanes = [[0.0f32; 8]; 3];
            for lane in 0..8 {
                let q = match lane {
                    0 => Vec3::splat(f32::NAN),
                    1 => Vec3::new(0.5, -0.5, 0.0),
                    _ => rng.point_in_box(Vec3::ZERO, 0.08),
                };
                (lanes[0][lane], lanes[1][lane], lanes[2][lane]) = (q.x, q.y, q.z);
            }
            let (voxels, inside) = field.voxels(&lanes[0], &lanes[1], &lanes[2]);
            assert_eq!(inside & 3, 0, "NaN and far lanes are outside");
            for lane in 0..8 {
                let q = Vec3::new(lanes[0][lane], lanes[1][lane], lanes[2][lane]);
                // SAFETY: the voxels are this field's.
                let batched = (inside >> lane & 1 == 1).then(|| unsafe { field.nearest_in_voxel(voxels[lane], q) });
                assert_eq!(batched.flatten(), field.nearest(q), "{q}");
                answered += usize::from(batched.flatten().is_some());
            }
        }
        assert!(answered > 200, "only {answered} of 800 batched queries found a point");
        assert!(field.clone().renumbered(&numbers[..10]).is_err(), "numbers missing for most points");
        assert!(field.renumbered(&vec![1 << 24; points.len()]).is_err(), "numbers not exact in f32");
        let mut out = Vec::new();
        let grid = PointGrid::new(&points, 0.01).unwrap();
        grid.within(points[7], 0.01, &mut out);
        let brute = points.iter().filter(|p| p.distance(points[7]) <= 0.01).count();
        assert_eq!(out.len(), brute);
    }
}
