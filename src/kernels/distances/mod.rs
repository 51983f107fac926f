//! Distances between batches of point-set pairs: full matrices and nearest neighbours.
//!
//! Contact maps, ContactOpt, the DRO model and the simulator all start from distances between a
//! robot (or hand) point set and an object point set. This kernel family serves them for a batch
//! of `B` pairs at once, sizes free per pair:
//!
//! * [`distance_matrix`]: `D_b[i][j] = |r_i − o_j|` for every pair `b` (row-major `N_b × M_b`).
//! * [`nearest_neighbors`]: for every robot point the distance to and index of its nearest object
//!   point, and for every object point the same over the robot points, *without* materialising
//!   `D` (the matrix of a 1024 × 2048 pair is 8 MiB; its nearest neighbours are 24 KiB).
//!
//! # Mechanism
//!
//! [`PointPairs`] packs every pair's robot points followed by its object points into one array of
//! `[x, y, z, 0]` (WGSL `vec4<f32>`; a `vec3` array would have the same 16-byte stride). The host
//! then cuts the work into *items*: a block of [`ROWS_PER_ITEM`] rows of one pair's matrix, or a
//! block of up to [`WORKGROUP_SIZE`] query points against one whole target set. One GPU workgroup
//! runs one item; the CPU twin runs the same items in parallel with rayon, with the same loops, so
//! the two can be read side by side (`shaders/distances.wgsl` ↔ [`cpu`]). Work larger than one
//! storage binding (128 MiB on lavapipe) is split into chunks of whole items
//! ([`crate::gpu::chunks`]); chunks run one after another and their outputs are concatenated.
//!
//! # Precision
//!
//! Both backends compute `sqrt(dx² + dy² + dz²)` in `f32`. They can differ by a few ulps (a GPU
//! may fuse multiply-adds); tests allow `1e-5` relative plus `1e-6` m absolute.
//!
//! Nearest neighbours are exact (the minimum over all targets, not an approximation): tiles are
//! skipped only when their bounding box is no nearer than the best candidate already found. Both
//! backends visit tiles in the same order and keep the first strict minimum, so they pick the same
//! target except where two targets are equidistant within rounding; then the distances agree.
//!
//! # Limits
//!
//! Coordinates must be finite with magnitude at most [`MAX_COORDINATE`] metres (so squared
//! distances cannot overflow `f32`); every point set must be non-empty; the batch holds at most
//! `u32::MAX` points in all. One row block of a matrix must fit one storage binding.

pub mod cpu;
pub mod gpu;
pub mod reference;

use std::ops::Range;

use glam::Vec3;

use crate::error::{Error, Result};
use crate::gpu::{Backend, chunks};

/// Invocations per workgroup, and query points per nearest-neighbour item. Mirrors
/// `WORKGROUP_SIZE` in `shaders/distances.wgsl` (a test checks they agree).
pub const WORKGROUP_SIZE: u32 = 64;

/// Points per tile of a sorted target set in the nearest-neighbour kernel. Mirrors `TILE_LEN` in
/// the shader.
pub const TILE_LEN: u32 = 16;

/// Matrix rows per item: one workgroup (or one rayon task) computes this many rows of one pair.
pub const ROWS_PER_ITEM: u32 = 8;

/// Largest accepted coordinate magnitude, in metres.
pub const MAX_COORDINATE: f32 = 1.0e9;

/// Where one pair's points live in [`PointPairs::points`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PairSpan {
    /// Index of the pair's first robot point.
    pub robot_start: usize,
    /// Number of robot points `N_b`.
    pub robot_len: usize,
    /// Index of the pair's first object point (`robot_start + robot_len`).
    pub object_start: usize,
    /// Number of object points `M_b`.
    pub object_len: usize,
}

impl PairSpan {
    /// All of this pair's points, robot then object.
    pub fn points(&self) -> Range<usize> {
        self.robot_start..self.object_start + self.object_len
    }
    /// The pair's robot points.
    pub fn robot(&self) -> Range<usize> {
        self.robot_start..self.robot_start + self.robot_len
    }
    /// The pair's object points.
    pub fn object(&self) -> Range<usize> {
        self.object_start..self.object_start + self.object_len
    }
}

/// A validated batch of `B ≥ 1` pairs (robot point set, object point set), packed for the kernels.
///
/// Points are in metres, any common frame per pair. Build with [`PointPairs::new`].
#[derive(Clone, Debug)]
pub struct PointPairs {
    points: Vec<[f32; 4]>,
    spans: Vec<PairSpan>,
}

impl PointPairs {
    /// Packs `robot[b]` and `object[b]` for every pair `b`.
    ///
    /// Errors: the two slices differ in length ([`Error::ShapeMismatch`]); the batch or any point
    /// set is empty ([`Error::Empty`]); a coordinate is NaN, infinite or beyond
    /// [`MAX_COORDINATE`] ([`Error::InvalidValue`], naming the set, point and axis); more than
    /// `u32::MAX` points in all ([`Error::LimitExceeded`]).
    pub fn new<R: AsRef<[Vec3]>, O: AsRef<[Vec3]>>(robot: &[R], object: &[O]) -> Result<Self> {
        if robot.len() != object.len() {
            return Err(Error::ShapeMismatch {
                what: "object point sets (one per robot point set)".into(),
                expected: robot.len(),
                got: object.len(),
            });
        }
        if robot.is_empty() {
            return Err(Error::Empty { what: "batch of point-set pairs".into() });
        }
        let total: usize = robot.iter().map(|r| r.as_ref().len()).sum::<usize>()
            + object.iter().map(|o| o.as_ref().len()).sum::<usize>();
        if total > u32::MAX as usize {
            return Err(Error::LimitExceeded {
                what: "points in one batch".into(),
                limit: "u32 point index",
                requested: total as u64,
                max: u64::from(u32::MAX),
            });
        }
        let mut points = Vec::with_capacity(total);
        let mut spans = Vec::with_capacity(robot.len());
        for (pair, (r, o)) in robot.iter().zip(object).enumerate() {
            let (r, o) = (r.as_ref(), o.as_ref());
            let robot_start = points.len();
            push_checked(&mut points, r, "robot", pair)?;
            let object_start = points.len();
            push_checked(&mut points, o, "object", pair)?;
            spans.push(PairSpan { robot_start, robot_len: r.len(), object_start, object_len: o.len() });
        }
        Ok(PointPairs { points, spans })
    }

    /// Number of pairs `B`.
    pub fn len(&self) -> usize {
        self.spans.len()
    }

    /// Always false: a batch holds at least one pair.
    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    /// Where pair `b`'s points are.
    pub fn span(&self, pair: usize) -> PairSpan {
        self.spans[pair]
    }

    /// All spans, in pair order.
    pub fn spans(&self) -> &[PairSpan] {
        &self.spans
    }

    /// All points, packed as `[x, y, z, 0]`: pair 0's robot points, pair 0's object points, pair 1…
    pub fn points(&self) -> &[[f32; 4]] {
        &self.points
    }

    /// Number of matrix entries over all pairs, `Σ N_b·M_b`.
    pub fn matrix_len(&self) -> usize {
        self.spans.iter().map(|s| s.robot_len * s.object_len).sum()
    }
}

fn push_checked(points: &mut Vec<[f32; 4]>, set: &[Vec3], role: &str, pair: usize) -> Result<()> {
    if set.is_empty() {
        return Err(Error::Empty { what: format!("{role} point set {pair}") });
    }
    for (index, p) in set.iter().enumerate() {
        for (axis, value) in ["x", "y", "z"].iter().zip(p.to_array()) {
            if !value.is_finite() || value.abs() > MAX_COORDINATE {
                return Err(Error::InvalidValue {
                    what: format!("{role} point set {pair}, point {index}, {axis}"),
                    problem: format!("{value} is not a finite coordinate within ±{MAX_COORDINATE:e} m"),
                });
            }
        }
        points.push([p.x, p.y, p.z, 0.0]);
    }
    Ok(())
}

/// Distance matrices of a batch: pair `b`'s matrix is row-major `N_b × M_b`, metres.
#[derive(Clone, Debug, PartialEq)]
pub struct DistanceMatrices {
    values: Vec<f32>,
    offsets: Vec<usize>,
    shapes: Vec<(usize, usize)>,
}

impl DistanceMatrices {
    fn zeroed(pairs: &PointPairs) -> Self {
        let mut offsets = Vec::with_capacity(pairs.len() + 1);
        let mut total = 0;
        offsets.push(0);
        for span in pairs.spans() {
            total += span.robot_len * span.object_len;
            offsets.push(total);
        }
        DistanceMatrices {
            values: vec![0.0; total],
            offsets,
            shapes: pairs.spans().iter().map(|s| (s.robot_len, s.object_len)).collect(),
        }
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.shapes.len()
    }

    /// Always false (a batch has at least one pair).
    pub fn is_empty(&self) -> bool {
        self.shapes.is_empty()
    }

    /// `(N_b, M_b)` of pair `b`.
    pub fn shape(&self, pair: usize) -> (usize, usize) {
        self.shapes[pair]
    }

    /// Pair `b`'s matrix, row-major: entry `i * M_b + j` is `|r_i − o_j|`.
    pub fn matrix(&self, pair: usize) -> &[f32] {
        &self.values[self.offsets[pair]..self.offsets[pair + 1]]
    }

    /// `|r_i − o_j|` of pair `b`.
    pub fn get(&self, pair: usize, i: usize, j: usize) -> f32 {
        self.matrix(pair)[i * self.shapes[pair].1 + j]
    }

    /// All matrices concatenated in pair order.
    pub fn values(&self) -> &[f32] {
        &self.values
    }
}

/// Distance to, and index of, the nearest point of the other set.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Nearest {
    /// Distance in metres.
    pub distance: f32,
    /// Index within the other set of the same pair (0-based). Of exactly equidistant targets, any
    /// one may be reported.
    pub index: u32,
}

/// Nearest neighbours of a batch in both directions.
#[derive(Clone, Debug, PartialEq)]
pub struct NearestNeighbors {
    /// Indexed like [`PointPairs::points`].
    nearest: Vec<Nearest>,
    spans: Vec<PairSpan>,
}

impl NearestNeighbors {
    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.spans.len()
    }

    /// Always false (a batch has at least one pair).
    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    /// For each robot point of pair `b` (`N_b` entries), its nearest object point.
    pub fn robot_to_object(&self, pair: usize) -> &[Nearest] {
        &self.nearest[self.spans[pair].robot()]
    }

    /// For each object point of pair `b` (`M_b` entries), its nearest robot point.
    pub fn object_to_robot(&self, pair: usize) -> &[Nearest] {
        &self.nearest[self.spans[pair].object()]
    }

    /// All results, indexed like [`PointPairs::points`].
    pub fn all(&self) -> &[Nearest] {
        &self.nearest
    }
}

/// Full distance matrices `D_b[i][j] = |r_i − o_j|` for every pair, on `backend`.
///
/// Output: `Σ N_b·M_b` `f32`s (4 bytes each; B = 64 pairs of 512 × 512 points is 64 MiB).
pub fn distance_matrix(backend: &Backend, pairs: &PointPairs) -> Result<DistanceMatrices> {
    let mut out = DistanceMatrices::zeroed(pairs);
    match backend {
        Backend::Cpu => {
            let plan = plan_matrix(pairs, cpu::CHUNK_BYTES)?;
            cpu::distance_matrix(pairs, &plan, &mut out.values);
        }
        Backend::Gpu(ctx) => {
            let plan = plan_matrix(pairs, ctx.max_binding_bytes())?;
            gpu::distance_matrix(ctx, pairs, &plan, &mut out.values)?;
        }
    }
    Ok(out)
}

/// Nearest neighbours in both directions for every pair, on `backend`, without building `D`.
pub fn nearest_neighbors(backend: &Backend, pairs: &PointPairs) -> Result<NearestNeighbors> {
    let mut sorted = vec![Nearest::default(); pairs.points().len()];
    let plan = match backend {
        Backend::Cpu => {
            let plan = plan_nearest(pairs, cpu::CHUNK_BYTES)?;
            cpu::nearest_neighbors(&plan, &mut sorted);
            plan
        }
        Backend::Gpu(ctx) => {
            let plan = plan_nearest(pairs, ctx.max_binding_bytes())?;
            gpu::nearest_neighbors(ctx, &plan, &mut sorted)?;
            plan
        }
    };
    Ok(NearestNeighbors { nearest: plan.unsort(pairs, &sorted), spans: pairs.spans().to_vec() })
}

// ---- work items, shared by the shader and the CPU twin ----------------------------------------

/// Mirrors WGSL `Params`: padded to 16 bytes for a uniform buffer.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    /// Number of items in the chunk.
    pub item_count: u32,
    _pad: [u32; 3],
}

impl Params {
    /// Parameters for a chunk of `item_count` items.
    pub fn new(item_count: u32) -> Self {
        Params { item_count, _pad: [0; 3] }
    }
}

/// Mirrors WGSL `MatrixItem`. Indices are relative to the chunk's first point and output element.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MatrixItem {
    /// First robot point of the row block.
    pub robot_start: u32,
    /// Rows in the block (≤ [`ROWS_PER_ITEM`]).
    pub rows: u32,
    /// First object point of the pair.
    pub object_start: u32,
    /// Columns: the pair's object point count.
    pub cols: u32,
    /// First output element of the block.
    pub out_offset: u32,
    _pad: [u32; 3],
}

/// Mirrors WGSL `NearestItem`. Indices are relative to the chunk's first point and first tile.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NearestItem {
    /// First query point; its result goes to the same index of the output.
    pub query_start: u32,
    /// Query points in the item (≤ [`WORKGROUP_SIZE`]).
    pub query_count: u32,
    /// First point of the target set.
    pub target_start: u32,
    /// Points in the target set.
    pub target_count: u32,
    /// The target set's first tile, as an index into the chunk's tile boxes.
    pub tile_start: u32,
    /// The tile (within the target set) visited first: the one nearest the query block.
    pub first_tile: u32,
    _pad: [u32; 2],
}

/// A chunk of work that fits one storage binding per buffer.
#[derive(Clone, Debug)]
pub struct Chunk<Item> {
    /// The points the chunk reads (a range of [`PointPairs::points`]); item indices are relative to
    /// its start.
    pub points: Range<usize>,
    /// The items, one per workgroup.
    pub items: Vec<Item>,
    /// The output elements the chunk writes, as a range of the whole result.
    pub output: Range<usize>,
    /// Nearest-neighbour chunks: the tile boxes they read, a range of [`NearestPlan::tile_bounds`]
    /// (empty for matrix chunks).
    pub tiles: Range<usize>,
}

/// Splits the matrix work into row-block items and chunks whose output and points each fit in
/// `budget_bytes`.
pub fn plan_matrix(pairs: &PointPairs, budget_bytes: u64) -> Result<Vec<Chunk<MatrixItem>>> {
    // Units: (pair, first row, rows); cost: their output bytes.
    let mut units = Vec::new();
    let mut costs = Vec::new();
    for (pair, span) in pairs.spans().iter().enumerate() {
        let mut row = 0;
        while row < span.robot_len {
            let rows = (span.robot_len - row).min(ROWS_PER_ITEM as usize);
            units.push((pair, row, rows));
            costs.push((rows * span.object_len * 4) as u64);
            row += rows;
        }
    }
    let mut output_prefix = vec![0u64];
    for &c in &costs {
        output_prefix.push(output_prefix[output_prefix.len() - 1] + c);
    }
    // The points a range of units reads: from its first pair's first point to its last pair's last.
    let points_of = |range: &Range<usize>| {
        pairs.span(units[range.start].0).robot_start..pairs.span(units[range.end - 1].0).points().end
    };
    // Each chunk binds its output and its points: both must fit.
    let chunk_bytes = |range: Range<usize>| {
        let output = output_prefix[range.end] - output_prefix[range.start];
        output.max((points_of(&range).len() * 16) as u64)
    };
    let mut chunks = Vec::new();
    let mut output_start = 0usize;
    for range in chunks::split_by_budget(units.len(), budget_bytes, "one row block of a distance matrix", chunk_bytes)?
    {
        let points = points_of(&range);
        let base = points.start;
        let mut out_offset = 0usize;
        let items = units[range]
            .iter()
            .map(|&(pair, row, rows)| {
                let span = pairs.span(pair);
                let item = MatrixItem {
                    robot_start: (span.robot_start + row - base) as u32,
                    rows: rows as u32,
                    object_start: (span.object_start - base) as u32,
                    cols: span.object_len as u32,
                    out_offset: out_offset as u32,
                    _pad: [0; 3],
                };
                out_offset += rows * span.object_len;
                item
            })
            .collect();
        chunks.push(Chunk { points, items, output: output_start..output_start + out_offset, tiles: 0..0 });
        output_start += out_offset;
    }
    Ok(chunks)
}

/// The nearest-neighbour work: every point set sorted along a Morton curve and cut into tiles with
/// bounding boxes, and the items in chunks.
///
/// Sorting makes each tile of [`TILE_LEN`] consecutive points spatially compact, so the
/// kernels can skip whole tiles whose box is farther than the best candidate so far. Results are
/// computed in sorted order and put back into the caller's order by [`NearestPlan::unsort`].
#[derive(Clone, Debug)]
pub struct NearestPlan {
    /// The points, each set sorted, laid out like [`PointPairs::points`] (same spans).
    pub points: Vec<[f32; 4]>,
    /// `original[k]`: the index in [`PointPairs::points`] of sorted point `k`.
    pub original: Vec<u32>,
    /// Two boxes' corners per tile (minimum, then maximum), tiles of all sets in order.
    pub tile_bounds: Vec<[f32; 4]>,
    /// The chunks, each a range of whole pairs.
    pub chunks: Vec<Chunk<NearestItem>>,
}

/// Sorts each set, bounds its tiles, and splits the work into query-block items (robot → object,
/// then object → robot, per pair) and chunks of whole pairs whose points fit in `budget_bytes`.
pub fn plan_nearest(pairs: &PointPairs, budget_bytes: u64) -> Result<NearestPlan> {
    let tile = TILE_LEN as usize;
    let block_len = WORKGROUP_SIZE as usize;
    let mut points = Vec::with_capacity(pairs.points().len());
    let mut original = Vec::with_capacity(pairs.points().len());
    let mut tile_bounds = Vec::new();
    // Per pair: index (in boxes) of the first tile of its robot set and of its object set.
    let mut first_tiles = Vec::with_capacity(pairs.len());
    for span in pairs.spans() {
        let mut set_tiles = [0usize; 2];
        for (slot, set) in [span.robot(), span.object()].into_iter().enumerate() {
            set_tiles[slot] = tile_bounds.len() / 2;
            for index in morton_order(&pairs.points()[set.clone()]) {
                points.push(pairs.points()[set.start + index]);
                original.push((set.start + index) as u32);
            }
            for tile_points in points[set].chunks(tile) {
                let (low, high) = bounding_box(tile_points);
                tile_bounds.extend([low, high]);
            }
        }
        first_tiles.push(set_tiles);
    }

    let costs: Vec<u64> = pairs.spans().iter().map(|s| (s.points().len() * 16) as u64).collect();
    let mut chunks = Vec::new();
    for range in chunks::split_additive(&costs, budget_bytes, "the points of one pair")? {
        let points_range = pairs.span(range.start).robot_start..pairs.span(range.end - 1).points().end;
        let tiles_range = first_tiles[range.start][0]
            ..(first_tiles[range.end - 1][1] + pairs.span(range.end - 1).object_len.div_ceil(tile));
        let base = points_range.start;
        let mut items = Vec::new();
        for pair in range {
            let span = pairs.span(pair);
            let [robot_tiles, object_tiles] = first_tiles[pair];
            for (queries, targets, target_tiles) in
                [(span.robot(), span.object(), object_tiles), (span.object(), span.robot(), robot_tiles)]
            {
                for block_start in queries.clone().step_by(block_len) {
                    let block = block_start..queries.end.min(block_start + block_len);
                    let boxes = &tile_bounds[2 * target_tiles..2 * (target_tiles + targets.len().div_ceil(tile))];
                    items.push(NearestItem {
                        query_start: (block.start - base) as u32,
                        query_count: block.len() as u32,
                        target_start: (targets.start - base) as u32,
                        target_count: targets.len() as u32,
                        tile_start: (target_tiles - tiles_range.start) as u32,
                        first_tile: nearest_box(&points[block], boxes) as u32,
                        _pad: [0; 2],
                    });
                }
            }
        }
        chunks.push(Chunk { output: points_range.clone(), points: points_range, items, tiles: tiles_range });
    }
    Ok(NearestPlan { points, original, tile_bounds, chunks })
}

impl NearestPlan {
    /// Puts results computed in sorted order (indexed like [`NearestPlan::points`], target
    /// indices within the sorted target set) back into the caller's order and indices.
    pub fn unsort(&self, pairs: &PointPairs, sorted: &[Nearest]) -> Vec<Nearest> {
        let mut out = vec![Nearest::default(); sorted.len()];
        for span in pairs.spans() {
            for (queries, targets) in [(span.robot(), span.object()), (span.object(), span.robot())] {
                for k in queries {
                    let found = sorted[k];
                    let target = self.original[targets.start + found.index as usize] as usize;
                    out[self.original[k] as usize] =
                        Nearest { distance: found.distance, index: (target - targets.start) as u32 };
                }
            }
        }
        out
    }
}

/// The order of `points` along a 30-bit Morton (Z-order) curve over their bounding box; ties
/// keep input order, so the result is deterministic.
fn morton_order(points: &[[f32; 4]]) -> Vec<usize> {
    let (low, high) = bounding_box(points);
    let scale: [f32; 3] = std::array::from_fn(|a| {
        let extent = high[a] - low[a];
        if extent > 0.0 { 1023.0 / extent } else { 0.0 }
    });
    // Spreads the 10 bits of v to every third bit (the classic magic-number interleave).
    let spread = |mut v: u32| {
        v = (v | (v << 16)) & 0x0300_00FF;
        v = (v | (v << 8)) & 0x0300_F00F;
        v = (v | (v << 4)) & 0x030C_30C3;
        (v | (v << 2)) & 0x0924_9249
    };
    let code = |p: &[f32; 4]| -> u32 {
        let cell = |axis: usize| (((p[axis] - low[axis]) * scale[axis]) as u32).min(1023);
        spread(cell(0)) | (spread(cell(1)) << 1) | (spread(cell(2)) << 2)
    };
    // Codes computed once (not per comparison); the index breaks ties, so the order is total.
    let mut keyed: Vec<(u32, u32)> = points.iter().enumerate().map(|(i, p)| (code(p), i as u32)).collect();
    keyed.sort_unstable();
    keyed.into_iter().map(|(_, i)| i as usize).collect()
}

fn bounding_box(points: &[[f32; 4]]) -> ([f32; 4], [f32; 4]) {
    let mut low = [f32::INFINITY, f32::INFINITY, f32::INFINITY, 0.0];
    let mut high = [f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY, 0.0];
    for p in points {
        for axis in 0..3 {
            low[axis] = low[axis].min(p[axis]);
            high[axis] = high[axis].max(p[axis]);
        }
    }
    (low, high)
}

/// The box (of `boxes`, corner pairs) nearest to the centre of `queries`' bounding box.
fn nearest_box(queries: &[[f32; 4]], boxes: &[[f32; 4]]) -> usize {
    let (low, high) = bounding_box(queries);
    let centre: [f32; 3] = std::array::from_fn(|a| 0.5 * (low[a] + high[a]));
    let mut best = (f32::INFINITY, 0);
    for (index, corners) in boxes.chunks_exact(2).enumerate() {
        let squared: f32 = (0..3)
            .map(|a| {
                let gap = (corners[0][a] - centre[a]).max(centre[a] - corners[1][a]).max(0.0);
                gap * gap
            })
            .sum();
        if squared < best.0 {
            best = (squared, index);
        }
    }
    best.1
}
