// Points fixed on rigid bodies, placed by one pose per (slot, body): DemoGen's edited clouds,
// where a slot is one frame of one synthesised demo and the bodies are the grasped object, the
// target object and the hand's links.
//
// CPU twin: src/kernels/posed_points.rs (the same work item per (slot, point), the same f32
// arithmetic: each output coordinate is one pose row dotted with (x, y, z, 1)).
//
// Invocation `index` = slot * points + point, so one workgroup writes 256 consecutive points of
// a slot: the output (slots × points × 3 f32, the zarr chunk's layout) is written in one
// contiguous stretch per workgroup.

const WORKGROUP_SIZE: u32 = 256u;

struct Params {
    // Points per slot.
    points: u32,
    // Bodies per slot.
    bodies: u32,
    // Slots in this dispatch.
    slots: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// Per point: xyz in its body's frame, w = the body index (a small integer, exact in f32).
@group(0) @binding(1) var<storage, read> locals: array<vec4<f32>>;
// Per (slot, body): the three rows of world_T_body, row-major (rotation | translation).
@group(0) @binding(2) var<storage, read> poses: array<vec4<f32>>;
// Per (slot, point): x, y, z in the world frame.
@group(0) @binding(3) var<storage, read_write> placed: array<f32>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn place(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let index = (workgroup.x + workgroup.y * grid.x) * WORKGROUP_SIZE + lane;
    if index >= params.points * params.slots {
        return;
    }
    let slot = index / params.points;
    let point = index % params.points;
    let local = locals[point];
    let body = u32(local.w);
    let row = (slot * params.bodies + body) * 3u;
    let x = vec4<f32>(local.xyz, 1.0);
    let out = index * 3u;
    placed[out] = dot(poses[row], x);
    placed[out + 1u] = dot(poses[row + 1u], x);
    placed[out + 2u] = dot(poses[row + 2u], x);
}
