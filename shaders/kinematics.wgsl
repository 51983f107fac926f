// Batched forward kinematics of a kinematic tree, and robot point clouds placed by it.
//
// CPU twin: src/kernels/kinematics.rs (same loops, same quaternion formulas in the same order).
//
// Poses are unit quaternions (x, y, z, w) plus translations: `a_T_b` maps b-coordinates to a.
// Joints come in topological order, so a joint's parent link pose is always computed before it.

const WORKGROUP_SIZE: u32 = 64u;
// Points one invocation of place_points handles (strided by WORKGROUP_SIZE).
const POINTS_PER_INVOCATION: u32 = 4u;

const KIND_FIXED: u32 = 0u;
const KIND_REVOLUTE: u32 = 1u;
const KIND_PRISMATIC: u32 = 2u;

struct Params {
    configs: u32,        // configurations in this dispatch
    links: u32,          // links per configuration
    joints: u32,         // joints in the table
    actuated: u32,       // values per configuration
    points: u32,         // points per configuration (place_points)
    root: u32,           // root link index
    _pad0: u32,
    _pad1: u32,
}

struct KinematicJoint {
    origin_rotation: vec4<f32>,     // parent_T_joint rotation (quaternion)
    origin_translation: vec3<f32>,  // parent_T_joint translation, metres
    offset: f32,                    // value = multiplier * q[source] + offset
    axis: vec3<f32>,                // unit axis in the joint frame
    multiplier: f32,
    parent: u32,
    child: u32,
    kind: u32,
    source: u32,                    // configuration index of the value's source
}

struct LinkPose {
    rotation: vec4<f32>,            // root_T_link rotation (quaternion)
    translation: vec4<f32>,         // root_T_link translation (w unused)
}

struct PointOnLink {
    position: vec3<f32>,            // in the link frame, metres
    link: u32,
    normal: vec3<f32>,              // unit, in the link frame
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> joints: array<KinematicJoint>;
@group(0) @binding(2) var<storage, read> configurations: array<f32>;
@group(0) @binding(3) var<storage, read_write> poses: array<LinkPose>;
@group(0) @binding(4) var<storage, read> link_points: array<PointOnLink>;
@group(0) @binding(5) var<storage, read_write> positions: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> normals: array<vec4<f32>>;

fn quat_mul(a: vec4<f32>, b: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(
        a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
        a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
        a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
        a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,
    );
}

// v rotated by unit quaternion q: v + 2 q.xyz × (q.xyz × v + q.w v).
fn quat_rotate(q: vec4<f32>, v: vec3<f32>) -> vec3<f32> {
    let t = cross(q.xyz, v) + q.w * v;
    return v + 2.0 * cross(q.xyz, t);
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn forward_kinematics(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let config = (workgroup.x + workgroup.y * grid.x) * WORKGROUP_SIZE + lane;
    if config >= params.configs {
        return;
    }
    let base = config * params.links;
    poses[base + params.root] = LinkPose(vec4<f32>(0.0, 0.0, 0.0, 1.0), vec4<f32>(0.0));
    for (var j = 0u; j < params.joints; j++) {
        let joint = joints[j];
        let parent = poses[base + joint.parent];
        var rotation = quat_mul(parent.rotation, joint.origin_rotation);
        var translation = parent.translation.xyz + quat_rotate(parent.rotation, joint.origin_translation);
        if joint.kind != KIND_FIXED {
            let value = joint.multiplier * configurations[config * params.actuated + joint.source] + joint.offset;
            if joint.kind == KIND_REVOLUTE {
                let half = 0.5 * value;
                rotation = quat_mul(rotation, vec4<f32>(joint.axis * sin(half), cos(half)));
            } else {
                translation = translation + quat_rotate(rotation, joint.axis * value);
            }
        }
        poses[base + joint.child] = LinkPose(rotation, vec4<f32>(translation, 0.0));
    }
}

// One workgroup covers WORKGROUP_SIZE * POINTS_PER_INVOCATION points of one configuration.
@compute @workgroup_size(WORKGROUP_SIZE)
fn place_points(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let block = workgroup.x + workgroup.y * grid.x;
    let block_points = WORKGROUP_SIZE * POINTS_PER_INVOCATION;
    let blocks_per_config = (params.points + block_points - 1u) / block_points;
    let config = block / blocks_per_config;
    if config >= params.configs {
        return;
    }
    let first = (block % blocks_per_config) * block_points + lane;
    for (var k = 0u; k < POINTS_PER_INVOCATION; k++) {
        let i = first + k * WORKGROUP_SIZE;
        if i < params.points {
            let point = link_points[i];
            let pose = poses[config * params.links + point.link];
            let out = config * params.points + i;
            positions[out] = vec4<f32>(pose.translation.xyz + quat_rotate(pose.rotation, point.position), 0.0);
            normals[out] = vec4<f32>(quat_rotate(pose.rotation, point.normal), 0.0);
        }
    }
}
