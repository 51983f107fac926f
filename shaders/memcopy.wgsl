// A plain buffer copy: the memory-bandwidth floor that `vm-engine bench` measures kernels against.
//
// CPU twin: src/kernels/memcopy.rs (same blocks: one workgroup here, one rayon task there).
//
// Each workgroup copies one block of WORKGROUP_SIZE * VECTORS_PER_INVOCATION vec4s; invocation
// `lane` copies elements lane, lane + WORKGROUP_SIZE, ... of the block, so each pass of the loop
// moves one contiguous, coalesced stretch of 4 KiB.

const WORKGROUP_SIZE: u32 = 256u;
const VECTORS_PER_INVOCATION: u32 = 16u;

struct Params {
    // Number of vec4<u32> elements to copy.
    len: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> source: array<vec4<u32>>;
@group(0) @binding(2) var<storage, read_write> destination: array<vec4<u32>>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn copy(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let block = workgroup.x + workgroup.y * grid.x;
    let block_start = block * WORKGROUP_SIZE * VECTORS_PER_INVOCATION;
    for (var k = 0u; k < VECTORS_PER_INVOCATION; k++) {
        let index = block_start + k * WORKGROUP_SIZE + lane;
        if index < params.len {
            destination[index] = source[index];
        }
    }
}
