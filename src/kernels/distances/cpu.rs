//! CPU twin of `shaders/distances.wgsl`.
//!
//! Same items, same loops, same tie-breaking as the shader; one rayon task per item where the
//! shader has one workgroup per item. Two things differ on purpose, for speed, without changing
//! any result:
//!
//! * the chunk's points are transposed once into structure-of-arrays form (`xs`, `ys`, `zs`,
//!   indexed exactly like the shader's `points`), so the inner loop over columns or targets
//!   compiles to packed SIMD;
//! * the nearest-neighbour scan runs [`LANES`] queries side by side, one per SIMD lane, as the
//!   shader's invocations do, and decides per group of lanes which tiles to scan.
//!
//! On x86-64 the item loops are compiled twice, for baseline SSE2 and for AVX2, and the AVX2 copy
//! is chosen at run time where the processor has it. Rust never contracts `a * b + c` into a fused
//! multiply-add on its own, so both copies give bit-identical results.

#![allow(clippy::needless_range_loop)] // Keeps loops comparable with the shader's.

use rayon::prelude::*;

use super::{Chunk, MatrixItem, Nearest, NearestItem, NearestPlan, PointPairs, TILE_LEN};

/// Chunk budget of the CPU twin. Nothing on the CPU needs chunking for memory, but the items use
/// `u32` offsets like the shader's, and a 4 GiB chunk keeps every offset of 4-byte elements in
/// range.
pub const CHUNK_BYTES: u64 = 1 << 32;

/// Queries scanned side by side in the nearest-neighbour twin (one AVX register of `f32`).
pub const LANES: usize = 8;

/// A chunk's points as structure of arrays, indexed like the shader's `points`.
struct Columns {
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
}

impl Columns {
    fn new(points: &[[f32; 4]]) -> Self {
        Columns {
            xs: points.iter().map(|p| p[0]).collect(),
            ys: points.iter().map(|p| p[1]).collect(),
            zs: points.iter().map(|p| p[2]).collect(),
        }
    }
}

/// Splits `out` into one mutable slice per item, of the given lengths, in order.
fn split_per_item<T>(mut out: &mut [T], lens: impl Iterator<Item = usize>) -> Vec<&mut [T]> {
    let mut slices = Vec::new();
    for len in lens {
        let (head, tail) = std::mem::take(&mut out).split_at_mut(len);
        slices.push(head);
        out = tail;
    }
    slices
}

/// Fills `out` (`pairs.matrix_len()` values) with every pair's distance matrix, per `plan`.
pub fn distance_matrix(pairs: &PointPairs, plan: &[Chunk<MatrixItem>], out: &mut [f32]) {
    for chunk in plan {
        let columns = Columns::new(&pairs.points()[chunk.points.clone()]);
        let item_out = split_per_item(
            &mut out[chunk.output.clone()],
            chunk.items.iter().map(|item| (item.rows * item.cols) as usize),
        );
        chunk.items.par_iter().zip(item_out).for_each(|(item, block)| matrix_item(&columns, item, block));
    }
}

/// Fills `out` (indexed like `plan.points`) with nearest neighbours in sorted order.
pub fn nearest_neighbors(plan: &NearestPlan, out: &mut [Nearest]) {
    for chunk in &plan.chunks {
        let columns = Columns::new(&plan.points[chunk.points.clone()]);
        let tiles = &plan.tile_bounds[2 * chunk.tiles.start..2 * chunk.tiles.end];
        // Items' query blocks tile the chunk's points in order (robot blocks, then object blocks,
        // pair after pair), so the output splits into one slice per item.
        debug_assert!(chunk.items.windows(2).all(|w| w[0].query_start + w[0].query_count == w[1].query_start));
        let item_out =
            split_per_item(&mut out[chunk.output.clone()], chunk.items.iter().map(|item| item.query_count as usize));
        chunk.items.par_iter().zip(item_out).for_each(|(item, block)| nearest_item(&columns, tiles, item, block));
    }
}

fn matrix_item(columns: &Columns, item: &MatrixItem, block: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor supports AVX2, checked just above.
        return unsafe { matrix_item_avx2(columns, item, block) };
    }
    matrix_item_body(columns, item, block)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn matrix_item_avx2(columns: &Columns, item: &MatrixItem, block: &mut [f32]) {
    matrix_item_body(columns, item, block)
}

/// One workgroup of `distance_matrix` in the shader: `rows` rows of `cols` distances.
#[inline(always)]
fn matrix_item_body(columns: &Columns, item: &MatrixItem, block: &mut [f32]) {
    let cols = item.cols as usize;
    let object = item.object_start as usize..item.object_start as usize + cols;
    let (xs, ys, zs) = (&columns.xs[object.clone()], &columns.ys[object.clone()], &columns.zs[object]);
    for row in 0..item.rows as usize {
        let robot = item.robot_start as usize + row;
        let (rx, ry, rz) = (columns.xs[robot], columns.ys[robot], columns.zs[robot]);
        let out_row = &mut block[row * cols..(row + 1) * cols];
        for col in 0..cols {
            let (dx, dy, dz) = (rx - xs[col], ry - ys[col], rz - zs[col]);
            out_row[col] = (dx * dx + dy * dy + dz * dz).sqrt();
        }
    }
}

fn nearest_item(columns: &Columns, tiles: &[[f32; 4]], item: &NearestItem, block: &mut [Nearest]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor supports AVX2, checked just above.
        return unsafe { nearest_item_avx2(columns, tiles, item, block) };
    }
    nearest_item_body(columns, tiles, item, block)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn nearest_item_avx2(columns: &Columns, tiles: &[[f32; 4]], item: &NearestItem, block: &mut [Nearest]) {
    nearest_item_body(columns, tiles, item, block)
}

/// Squared distance between two boxes (zero if they overlap): a lower bound for the distance of
/// any point in one to any point in the other.
#[inline(always)]
fn box_box_squared_distance(low_a: [f32; 3], high_a: [f32; 3], low_b: &[f32; 4], high_b: &[f32; 4]) -> f32 {
    let gap: [f32; 3] = std::array::from_fn(|a| max_plain(max_plain(low_b[a] - high_a[a], low_a[a] - high_b[a]), 0.0));
    gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2]
}

/// One workgroup of `nearest_neighbors` in the shader. [`LANES`] queries run side by side, one
/// per SIMD lane, the way the shader's invocations do, visiting tiles in the same cyclic order
/// from `first_tile`. The shader skips a tile per invocation when the tile's box is no nearer than
/// that invocation's best; here a tile is skipped when every lane could skip it (after a cheaper
/// first test of the box around all lanes' queries). Scanning a tile that one lane could have
/// skipped cannot change that lane's strict minimum, so the results are the same.
#[inline(always)]
fn nearest_item_body(columns: &Columns, tiles: &[[f32; 4]], item: &NearestItem, block: &mut [Nearest]) {
    let tile_len = TILE_LEN as usize;
    let target_start = item.target_start as usize;
    let target_count = item.target_count as usize;
    let tile_count = target_count.div_ceil(tile_len);
    let query_count = item.query_count as usize;
    for lane_base in (0..query_count).step_by(LANES) {
        // Lanes past the last query repeat it; their results are dropped.
        let mut qx = [0f32; LANES];
        let mut qy = [0f32; LANES];
        let mut qz = [0f32; LANES];
        for lane in 0..LANES {
            let query = item.query_start as usize + (lane_base + lane).min(query_count - 1);
            (qx[lane], qy[lane], qz[lane]) = (columns.xs[query], columns.ys[query], columns.zs[query]);
        }
        let lanes_low = [min_of(&qx), min_of(&qy), min_of(&qz)];
        let lanes_high = [max_of(&qx), max_of(&qy), max_of(&qz)];
        let mut best_squared = [3.0e38f32; LANES];
        let mut best_index = [0u32; LANES];
        for step in 0..tile_count {
            let tile = (item.first_tile as usize + step) % tile_count;
            let bounds = 2 * (item.tile_start as usize + tile);
            let (low, high) = (&tiles[bounds], &tiles[bounds + 1]);
            // One test for all lanes first: most far tiles end here.
            if box_box_squared_distance(lanes_low, lanes_high, low, high) >= max_of(&best_squared) {
                continue;
            }
            // Then the shader's own test, per lane.
            let mut needed = [false; LANES];
            for lane in 0..LANES {
                let gx = max_plain(max_plain(low[0] - qx[lane], qx[lane] - high[0]), 0.0);
                let gy = max_plain(max_plain(low[1] - qy[lane], qy[lane] - high[1]), 0.0);
                let gz = max_plain(max_plain(low[2] - qz[lane], qz[lane] - high[2]), 0.0);
                needed[lane] = gx * gx + gy * gy + gz * gz < best_squared[lane];
            }
            if !needed.iter().any(|&n| n) {
                continue;
            }
            let begin = tile * tile_len;
            let end = (begin + tile_len).min(target_count);
            let (xs, ys, zs) = (
                &columns.xs[target_start + begin..target_start + end],
                &columns.ys[target_start + begin..target_start + end],
                &columns.zs[target_start + begin..target_start + end],
            );
            for k in 0..xs.len() {
                let (tx, ty, tz) = (xs[k], ys[k], zs[k]);
                for lane in 0..LANES {
                    let (dx, dy, dz) = (qx[lane] - tx, qy[lane] - ty, qz[lane] - tz);
                    let squared = dx * dx + dy * dy + dz * dz;
                    let closer = squared < best_squared[lane];
                    best_squared[lane] = if closer { squared } else { best_squared[lane] };
                    best_index[lane] = if closer { (begin + k) as u32 } else { best_index[lane] };
                }
            }
        }
        for lane in 0..LANES.min(query_count - lane_base) {
            block[lane_base + lane] = Nearest { distance: best_squared[lane].sqrt(), index: best_index[lane] };
        }
    }
}

#[inline(always)]
fn min_of(values: &[f32; LANES]) -> f32 {
    values.iter().fold(f32::INFINITY, |m, &v| if v < m { v } else { m })
}

#[inline(always)]
fn max_of(values: &[f32; LANES]) -> f32 {
    values.iter().fold(f32::NEG_INFINITY, |m, &v| max_plain(m, v))
}

/// `max` without NaN handling (inputs are finite): compiles to one `maxps`, like WGSL's `max`.
#[inline(always)]
fn max_plain(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}
