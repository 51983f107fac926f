// Multilateration: every robot point placed from its ranges to an object's anchor points (DRO's
// step from a predicted distance matrix back to a point cloud).
//
// CPU twin: src/kernels/multilateration.rs (same items, same loop, same order of the sums).
//
// Mechanism (see the Rust module for the derivation). For anchors p_j with centroid c, centred
// anchors q_j = p_j - c and ranges r_j, the least-squares position is
//
//     x = c + solve * sum_j q_j (r_j^2 - |q_j|^2),     solve = -(1/2) (sum_j q_j q_j^T)^-1,
//
// the same estimator as Norrdine's over-determined solution with X0 = |x|^2 left free. The host
// computes c, solve and the anchors (q_j, |q_j|^2) once per object cloud; per robot point only the
// range-weighted moment is summed here. Subtracting |q_j|^2 per anchor, rather than its sum at the
// end, avoids cancelling two large sums in f32.
//
// Work comes as items built on the host: up to WORKGROUP_SIZE consecutive rows (robot points) of
// one problem. One workgroup runs one item, invocation `lane` row `lane` of it; the item id is
// linearised over a 2-D grid because a dispatch allows at most 65 535 workgroups per dimension.

// Rows per item; mirrored by WORKGROUP_SIZE in the Rust twin.
const WORKGROUP_SIZE: u32 = 64u;

struct Params {
    item_count: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// One object cloud's solve: centroid (xyz, w unused) and the three columns of `solve`.
struct AnchorFrame {
    centroid: vec4<f32>,
    solve_x: vec4<f32>,
    solve_y: vec4<f32>,
    solve_z: vec4<f32>,
}

// `rows` consecutive rows of one problem: row k's ranges start at ranges_start + k * anchor_count
// and its position goes to out_start + k.
struct Item {
    anchor_start: u32,
    anchor_count: u32,
    frame: u32,
    rows: u32,
    ranges_start: u32,
    out_start: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// Centred anchors of every object cloud: (q.xyz, |q|^2).
@group(0) @binding(1) var<storage, read> anchors: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> frames: array<AnchorFrame>;
@group(0) @binding(3) var<storage, read> items: array<Item>;
@group(0) @binding(4) var<storage, read> ranges: array<f32>;
// Positions (xyz, w unused), in the anchors' frame.
@group(0) @binding(5) var<storage, read_write> positions: array<vec4<f32>>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn multilaterate(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let item_index = workgroup.x + workgroup.y * grid.x;
    if item_index >= params.item_count {
        return;
    }
    let item = items[item_index];
    if lane >= item.rows {
        return;
    }
    let row_start = item.ranges_start + lane * item.anchor_count;
    var moment = vec3<f32>(0.0, 0.0, 0.0);
    for (var j = 0u; j < item.anchor_count; j++) {
        let anchor = anchors[item.anchor_start + j];
        let range = ranges[row_start + j];
        moment += anchor.xyz * (range * range - anchor.w);
    }
    let frame = frames[item.frame];
    let offset = frame.solve_x.xyz * moment.x + frame.solve_y.xyz * moment.y + frame.solve_z.xyz * moment.z;
    positions[item.out_start + lane] = vec4<f32>(frame.centroid.xyz + offset, 0.0);
}
