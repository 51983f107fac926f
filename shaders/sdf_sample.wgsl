// Signed distance samples of many points against one grid: the simulator's contact test, for
// every hand point of every trial in a batch, in one dispatch.
//
// CPU twin: src/geom/sdf.rs `SdfGrid::sample` (called per point by src/kernels/sdf.rs); the
// indexing, the trilinear weights and the analytic gradient below follow it line by line, so
// the two agree to a few ulps (a GPU may fuse multiply-adds).
//
// One invocation per point. The grid is x-fastest: node (x, y, z) at z·dx·dy + y·dx + x.
// A point outside the grid (farther than the band from the mesh's box) gets OUTSIDE in x.

const WORKGROUP_SIZE: u32 = 64u;
const OUTSIDE: f32 = 1.0e30;

struct Params {
    // Grid corner (node 0), mesh frame, metres.
    origin: vec3<f32>,
    // Node spacing, metres.
    cell: f32,
    // Nodes along x, y, z.
    dims: vec3<u32>,
    // Points to sample.
    count: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> values: array<f32>;
// Points in the grid's (mesh) frame, [x, y, z, unused].
@group(0) @binding(2) var<storage, read> points: array<vec4<f32>>;
// Per point: [distance, gradient x, gradient y, gradient z].
@group(0) @binding(3) var<storage, read_write> samples: array<vec4<f32>>;

fn lerp(a: f32, b: f32, t: f32) -> f32 {
    return a + (b - a) * t;
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn sample(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let index = (workgroup.x + workgroup.y * grid.x) * WORKGROUP_SIZE + lane;
    if index >= params.count {
        return;
    }
    let rel = (points[index].xyz - params.origin) / params.cell;
    if !(rel.x >= 0.0 && rel.y >= 0.0 && rel.z >= 0.0) {
        samples[index] = vec4<f32>(OUTSIDE, 0.0, 0.0, 0.0);
        return;
    }
    let base = vec3<u32>(rel);
    if base.x + 1u >= params.dims.x || base.y + 1u >= params.dims.y || base.z + 1u >= params.dims.z {
        samples[index] = vec4<f32>(OUTSIDE, 0.0, 0.0, 0.0);
        return;
    }
    let f = rel - vec3<f32>(base);
    let sx = 1u;
    let sy = params.dims.x;
    let sz = params.dims.x * params.dims.y;
    let i = base.z * sz + base.y * sy + base.x;
    let c000 = values[i];
    let c100 = values[i + sx];
    let c010 = values[i + sy];
    let c110 = values[i + sx + sy];
    let c001 = values[i + sz];
    let c101 = values[i + sx + sz];
    let c011 = values[i + sy + sz];
    let c111 = values[i + sx + sy + sz];
    let c00 = c000 + (c100 - c000) * f.x;
    let c10 = c010 + (c110 - c010) * f.x;
    let c01 = c001 + (c101 - c001) * f.x;
    let c11 = c011 + (c111 - c011) * f.x;
    let c0 = c00 + (c10 - c00) * f.y;
    let c1 = c01 + (c11 - c01) * f.y;
    let value = c0 + (c1 - c0) * f.z;
    let dx = lerp(lerp(c100 - c000, c110 - c010, f.y), lerp(c101 - c001, c111 - c011, f.y), f.z);
    let dy = lerp(c10 - c00, c11 - c01, f.z);
    let dz = c1 - c0;
    samples[index] = vec4<f32>(value, vec3<f32>(dx, dy, dz) / params.cell);
}
