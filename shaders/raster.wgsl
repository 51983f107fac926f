// Batched triangle rasterisation: meshes under per-instance poses, seen by pinhole cameras, into a
// depth image (camera-frame z, metres) and an instance-id image per view.
//
// CPU twin: src/kernels/raster.rs (same per-triangle loop, same arithmetic).
//
// One invocation rasterises one triangle of one instance: it projects the triangle, walks the
// pixels of its clipped bounding box, and keeps the nearest depth per pixel with atomicMin on the
// depth's bit pattern (non-negative floats order like their bits). A second pass writes, for the
// pixels whose stored depth a triangle reaches exactly, the smallest instance id (atomicMin), so
// ties resolve the same way on every run. Camera frame: x right, y down, z forward (OpenCV).
// Pixel (i, j) is sampled at its centre (i + 0.5, j + 0.5). Triangles with a vertex nearer than
// `near` are skipped, not clipped.

const WORKGROUP_SIZE: u32 = 64u;

struct Params {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: u32,
    height: u32,
    near: f32,
    triangles: u32,      // (instance, triangle) work items in this dispatch
    instances: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

struct Instance {
    // cam_T_mesh as three rows of a 3x4 matrix.
    row0: vec4<f32>,
    row1: vec4<f32>,
    row2: vec4<f32>,
    view: u32,
    id: u32,
    first_triangle: u32,   // into `triangles`
    triangle_count: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> vertices: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> triangles: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> instances: array<Instance>;
// Work item w belongs to the instance k with item_starts[k] <= w < item_starts[k + 1].
@group(0) @binding(4) var<storage, read> item_starts: array<u32>;
@group(0) @binding(5) var<storage, read_write> depth_bits: array<atomic<u32>>;
@group(0) @binding(6) var<storage, read_write> ids: array<atomic<u32>>;

fn edge_raw(a: vec2<f32>, b: vec2<f32>, p: vec2<f32>) -> f32 {
    return (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x);
}

// The edge function evaluated with the endpoints in a canonical order, so that two triangles
// sharing an edge get exactly opposite values: no pixel centre on a shared edge falls through
// the crack between them.
fn edge(a: vec2<f32>, b: vec2<f32>, p: vec2<f32>) -> f32 {
    if a.x < b.x || (a.x == b.x && a.y < b.y) {
        return edge_raw(a, b, p);
    }
    return -edge_raw(b, a, p);
}

fn project(instance: Instance, corner: vec4<f32>) -> vec3<f32> {
    let p = vec4<f32>(corner.xyz, 1.0);
    let x = dot(instance.row0, p);
    let y = dot(instance.row1, p);
    let z = dot(instance.row2, p);
    return vec3<f32>(params.fx * (x / z) + params.cx, params.fy * (y / z) + params.cy, z);
}

fn find_instance(item: u32) -> u32 {
    var low = 0u;
    var high = params.instances;
    // Largest k with item_starts[k] <= item.
    while high - low > 1u {
        let middle = (low + high) / 2u;
        if item_starts[middle] <= item {
            low = middle;
        } else {
            high = middle;
        }
    }
    return low;
}

fn rasterize(item: u32, write_ids: bool) {
    let k = find_instance(item);
    let instance = instances[k];
    let triangle = triangles[instance.first_triangle + item - item_starts[k]];
    let a = project(instance, vertices[triangle.x]);
    let b = project(instance, vertices[triangle.y]);
    let c = project(instance, vertices[triangle.z]);
    if a.z < params.near || b.z < params.near || c.z < params.near {
        return;
    }
    let area = edge(a.xy, b.xy, c.xy);
    if abs(area) < 1e-12 {
        return;
    }
    let low = max(floor(min(min(a.xy, b.xy), c.xy)), vec2<f32>(0.0));
    let high = min(ceil(max(max(a.xy, b.xy), c.xy)), vec2<f32>(f32(params.width), f32(params.height)));
    if low.x >= high.x || low.y >= high.y {
        return;
    }
    let view_base = instance.view * params.width * params.height;
    for (var j = u32(low.y); j < u32(high.y); j++) {
        for (var i = u32(low.x); i < u32(high.x); i++) {
            let p = vec2<f32>(f32(i) + 0.5, f32(j) + 0.5);
            let l0 = edge(b.xy, c.xy, p) / area;
            let l1 = edge(c.xy, a.xy, p) / area;
            let l2 = edge(a.xy, b.xy, p) / area;
            if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                continue;
            }
            // Perspective-correct: 1/z is linear in screen space.
            let z = 1.0 / (l0 / a.z + l1 / b.z + l2 / c.z);
            let pixel = view_base + j * params.width + i;
            if write_ids {
                if atomicLoad(&depth_bits[pixel]) == bitcast<u32>(z) {
                    atomicMin(&ids[pixel], instance.id);
                }
            } else {
                atomicMin(&depth_bits[pixel], bitcast<u32>(z));
            }
        }
    }
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn rasterize_depth(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let item = (workgroup.x + workgroup.y * grid.x) * WORKGROUP_SIZE + lane;
    if item < params.triangles {
        rasterize(item, false);
    }
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn rasterize_ids(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let item = (workgroup.x + workgroup.y * grid.x) * WORKGROUP_SIZE + lane;
    if item < params.triangles {
        rasterize(item, true);
    }
}
