// Distances between batches of point-set pairs: the full matrix, and nearest neighbours.
//
// CPU twin: src/kernels/distances/cpu.rs (same items, same loops, same tie-breaking).
//
// Layout (see src/kernels/distances/mod.rs): every point of a chunk lives in `points`
// (xyz, w unused: vec4 because array<vec3<f32>> has a 16-byte stride anyway). Work comes as a
// list of items built on the host; one workgroup runs one item, its id linearised over a 2-D grid
// because a dispatch allows at most 65 535 workgroups per dimension.

// Invocations per workgroup of both entry points; mirrored by WORKGROUP_SIZE in the Rust twin.
const WORKGROUP_SIZE: u32 = 64u;
// Points per tile of a sorted target set (nearest_neighbors); mirrored by TILE_LEN.
const TILE_LEN: u32 = 16u;

struct Params {
    item_count: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// ---- distance matrix --------------------------------------------------------------------------

// A block of `rows` consecutive robot points of one pair against all `cols` object points of that
// pair; its output is rows x cols distances, row-major, starting at `out_offset`.
struct MatrixItem {
    robot_start: u32,
    rows: u32,
    object_start: u32,
    cols: u32,
    out_offset: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> matrix_items: array<MatrixItem>;
@group(0) @binding(3) var<storage, read_write> distances: array<f32>;

// Each invocation walks the columns lane, lane + 64, ...: neighbouring invocations write
// neighbouring addresses (coalesced on a GPU), and each invocation produces many outputs, which is
// what keeps the per-invocation overhead of software adapters low.
@compute @workgroup_size(WORKGROUP_SIZE)
fn distance_matrix(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let item_index = workgroup.x + workgroup.y * grid.x;
    if item_index >= params.item_count {
        return;
    }
    let item = matrix_items[item_index];
    for (var row = 0u; row < item.rows; row++) {
        let robot = points[item.robot_start + row].xyz;
        let row_base = item.out_offset + row * item.cols;
        for (var col = lane; col < item.cols; col += WORKGROUP_SIZE) {
            let delta = robot - points[item.object_start + col].xyz;
            distances[row_base + col] = sqrt(delta.x * delta.x + delta.y * delta.y + delta.z * delta.z);
        }
    }
}

// ---- nearest neighbours -----------------------------------------------------------------------

// Up to WORKGROUP_SIZE query points (one per invocation) against all `target_count` points of the
// other set of the same pair. The host has sorted every point set along a Morton curve and cut it
// into tiles of TILE_LEN points with their bounding boxes, so that a query can skip every
// tile whose box is farther than the best distance found so far. Tiles are visited cyclically
// from `first_tile`, the tile nearest to the query block, so a close candidate is found first and
// most other tiles are skipped. The result for query q goes to nearest[q]: the output array is
// indexed like `points`.
struct NearestItem {
    query_start: u32,
    query_count: u32,
    target_start: u32,
    target_count: u32,
    // Index in `tile_bounds` (in boxes) of the target set's first tile.
    tile_start: u32,
    // Tile (0-based within the target set) to visit first.
    first_tile: u32,
    _pad0: u32,
    _pad1: u32,
}

// Distance (metres) and index of the nearest target, counted from the first point of the target
// set.
struct Nearest {
    distance: f32,
    index: u32,
}

// Bindings 0 (params) and 1 (points) are shared with distance_matrix; each pipeline's layout
// holds only the bindings its entry point uses.
@group(0) @binding(4) var<storage, read> nearest_items: array<NearestItem>;
@group(0) @binding(5) var<storage, read_write> nearest: array<Nearest>;
// Two entries per tile: the box's minimum corner, then its maximum corner (w unused).
@group(0) @binding(6) var<storage, read> tile_bounds: array<vec4<f32>>;

// Squared distance from `query` to the box [low, high]: a lower bound for any point inside.
// The same subtractions as the point distance, so in floating point too it never exceeds the
// squared distance of a point in the box.
fn box_squared_distance(query: vec3<f32>, low: vec3<f32>, high: vec3<f32>) -> f32 {
    let gap = max(max(low - query, query - high), vec3<f32>(0.0));
    return gap.x * gap.x + gap.y * gap.y + gap.z * gap.z;
}

// No workgroup memory and no barriers: with pruning, invocations scan different tiles, and the
// tiles they do scan are read through the cache.
@compute @workgroup_size(WORKGROUP_SIZE)
fn nearest_neighbors(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let item_index = workgroup.x + workgroup.y * grid.x;
    if item_index >= params.item_count {
        return;
    }
    let item = nearest_items[item_index];
    if lane >= item.query_count {
        return;
    }
    let query = points[item.query_start + lane].xyz;
    // Inputs are validated finite and bounded, so the first target always beats this.
    var best_squared = 3.0e38;
    var best_index = 0u;
    let tile_count = (item.target_count + TILE_LEN - 1u) / TILE_LEN;
    for (var step = 0u; step < tile_count; step++) {
        var tile = item.first_tile + step;
        if tile >= tile_count {
            tile -= tile_count;
        }
        let bounds = 2u * (item.tile_start + tile);
        if box_squared_distance(query, tile_bounds[bounds].xyz, tile_bounds[bounds + 1u].xyz) >= best_squared {
            continue;
        }
        let tile_begin = tile * TILE_LEN;
        let tile_end = min(tile_begin + TILE_LEN, item.target_count);
        for (var k = tile_begin; k < tile_end; k++) {
            let delta = query - points[item.target_start + k].xyz;
            let squared = delta.x * delta.x + delta.y * delta.y + delta.z * delta.z;
            if squared < best_squared {
                best_squared = squared;
                best_index = k;
            }
        }
    }
    nearest[item.query_start + lane] = Nearest(sqrt(best_squared), best_index);
}
