// DP3's inference: the observation encoder and the DDIM denoising of an action chunk, batched.
//
// CPU twin: src/kernels/dp3/cpu.rs (the same program: the same layers in the same order, the same
// layouts; its matrix products are blocked differently, so the two agree to rounding).
//
// The host (src/kernels/dp3/gpu.rs) packs every weight into `weights` and plans one `arena` for a
// chunk: the step counter at arena[0], the DDIM coefficients, the step part of every FiLM, the
// observations, the global condition, the sample and every activation, each at its own offset.
// Every dispatch reads its sizes and offsets from its own `Op`. A chunk is one submission: the
// encoder, the global part of FiLM, then per DDIM step the U-Net's dispatches, `ddim_step` and
// `advance` (which moves the step counter the FiLM and DDIM dispatches index by).
//
// Activations of the U-Net are channel-major over the batch: channel c, row b, time t at
// c * (batch * t_len) + b * t_len + t, so one convolution output element is one invocation's
// `idx` and joining a skip is reading channels past `in_split` from a second offset.

// Points per tile of the encoder; mirrored by POINT_TILE in the Rust module.
const POINT_TILE: u32 = 4u;
// Widest per-point layer the encoder's workgroup memory holds.
const MAX_WIDTH: u32 = 256u;
const WORKGROUP_SIZE: u32 = 64u;

struct Op {
    batch: u32,
    c_in: u32,
    c_out: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
    t_in: u32,
    t_out: u32,
    in_offset: u32,
    in_split: u32,
    in_offset_b: u32,
    out_offset: u32,
    weight_offset: u32,
    bias_offset: u32,
    aux_offset: u32,
    mode: u32,
    aux2_offset: u32,
    groups: u32,
    count: u32,
    points: u32,
}

@group(0) @binding(0) var<uniform> op: Op;
@group(0) @binding(1) var<storage, read> weights: array<f32>;
@group(0) @binding(2) var<storage, read_write> arena: array<f32>;

fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    let e = exp(x);
    let n = e * (e + 2.0);
    return x * n / (n + 2.0);
}

fn linear_index(workgroup: vec3<u32>, grid: vec3<u32>, lane: u32) -> u32 {
    return (workgroup.x + workgroup.y * grid.x) * WORKGROUP_SIZE + lane;
}

// ---- observation encoder: one workgroup per cloud ----

// Two halves of per-point features (layer input, layer output), point p channel k at
// half * POINT_TILE * MAX_WIDTH + p * MAX_WIDTH + k.
var<workgroup> act: array<f32, 2048>;
var<workgroup> stats: array<vec2<f32>, 4>;
var<workgroup> pooled: array<f32, 256>;

// The encoder's table (u32s stored as f32 bits at op.weight_offset): [ε, then per point layer
// (in, out, weight, bias, gamma, beta), the projection (same six), state_in (in, out, weight,
// bias), state_out (the same four)]. op.c_in is the number of point layers (a loop bound with
// barriers inside, so it comes from the uniform block).
fn table(i: u32) -> u32 {
    return bitcast<u32>(weights[op.weight_offset + i]);
}

// LayerNorm statistics of the first `rows` rows (width `width`) of half `half`.
fn row_stats(lane: u32, half: u32, width: u32, epsilon: f32) {
    if lane < POINT_TILE {
        let base = half * POINT_TILE * MAX_WIDTH + lane * MAX_WIDTH;
        var sum = 0.0;
        for (var k = 0u; k < width; k++) {
            sum += act[base + k];
        }
        let mean = sum / f32(width);
        var squares = 0.0;
        for (var k = 0u; k < width; k++) {
            let d = act[base + k] - mean;
            squares += d * d;
        }
        stats[lane] = vec2<f32>(mean, 1.0 / sqrt(squares / f32(width) + epsilon));
    }
}

@compute @workgroup_size(256)
fn encode(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let cloud = workgroup.x + workgroup.y * grid.x;
    if cloud >= op.count {
        return;
    }
    let epsilon = bitcast<f32>(table(0u));
    let layers = op.c_in;
    let widest = table(1u + 6u * (layers - 1u) + 1u);
    let cloud_start = op.in_offset + cloud * op.points * 3u;
    let half_size = POINT_TILE * MAX_WIDTH;
    var running_max = -3.0e38;
    for (var first = 0u; first < op.points; first += POINT_TILE) {
        let count = min(POINT_TILE, op.points - first);
        if lane < POINT_TILE * 3u {
            let p = lane / 3u;
            let k = lane % 3u;
            var value = 0.0;
            if p < count {
                value = arena[cloud_start + (first + p) * 3u + k];
            }
            act[p * MAX_WIDTH + k] = value;
        }
        workgroupBarrier();
        var source = 0u;
        for (var l = 0u; l < layers; l++) {
            let entry = 1u + 6u * l;
            let width_in = table(entry);
            let width_out = table(entry + 1u);
            let w = table(entry + 2u);
            let written = 1u - source;
            let src = source * half_size;
            let dst = written * half_size;
            if lane < width_out {
                var acc = vec4<f32>(weights[table(entry + 3u) + lane]);
                for (var i = 0u; i < width_in; i++) {
                    let x = vec4<f32>(act[src + i], act[src + MAX_WIDTH + i], act[src + 2u * MAX_WIDTH + i], act[src + 3u * MAX_WIDTH + i]);
                    acc += weights[w + i * width_out + lane] * x;
                }
                for (var p = 0u; p < POINT_TILE; p++) {
                    act[dst + p * MAX_WIDTH + lane] = acc[p];
                }
            }
            workgroupBarrier();
            row_stats(lane, written, width_out, epsilon);
            workgroupBarrier();
            if lane < width_out {
                let gamma = weights[table(entry + 4u) + lane];
                let beta = weights[table(entry + 5u) + lane];
                for (var p = 0u; p < POINT_TILE; p++) {
                    let s = stats[p];
                    act[dst + p * MAX_WIDTH + lane] = max((act[dst + p * MAX_WIDTH + lane] - s.x) * s.y * gamma + beta, 0.0);
                }
            }
            workgroupBarrier();
            source = written;
        }
        if lane < widest {
            for (var p = 0u; p < count; p++) {
                running_max = max(running_max, act[source * half_size + p * MAX_WIDTH + lane]);
            }
        }
        workgroupBarrier();
    }
    if lane < widest {
        pooled[lane] = running_max;
    }
    workgroupBarrier();
    // Projection and its LayerNorm, into row 0 of half 0.
    let projection = 1u + 6u * layers;
    let feature = table(projection + 1u);
    let step_feature = feature + table(projection + 11u);
    let out_start = op.out_offset + cloud * step_feature;
    if lane < feature {
        var acc = weights[table(projection + 3u) + lane];
        let w = table(projection + 2u);
        for (var i = 0u; i < widest; i++) {
            acc += pooled[i] * weights[w + i * feature + lane];
        }
        act[lane] = acc;
    }
    workgroupBarrier();
    row_stats(lane, 0u, feature, epsilon);
    workgroupBarrier();
    if lane < feature {
        let s = stats[0];
        arena[out_start + lane] = (act[lane] - s.x) * s.y * weights[table(projection + 4u) + lane] + weights[table(projection + 5u) + lane];
    }
    // The state MLP: linear, ReLU (into half 1), linear.
    let state_in = projection + 6u;
    let state_width = table(state_in);
    let hidden = table(state_in + 1u);
    let state_start = op.in_offset_b + cloud * state_width;
    if lane < hidden {
        var acc = weights[table(state_in + 3u) + lane];
        let w = table(state_in + 2u);
        for (var d = 0u; d < state_width; d++) {
            acc += arena[state_start + d] * weights[w + d * hidden + lane];
        }
        act[half_size + lane] = max(acc, 0.0);
    }
    workgroupBarrier();
    let state_out = state_in + 4u;
    let out_width = table(state_out + 1u);
    if lane < out_width {
        var acc = weights[table(state_out + 3u) + lane];
        let w = table(state_out + 2u);
        for (var j = 0u; j < hidden; j++) {
            acc += act[half_size + j] * weights[w + j * out_width + lane];
        }
        arena[out_start + feature + lane] = acc;
    }
}

// ---- FiLM's global part: every block's [scale; bias] columns at once ----
// out[b][col] = bias[col] + sum_i Mish(global[b][i]) * w[i][col]; op.c_in = global width,
// op.c_out = columns.
@compute @workgroup_size(64)
fn film_global(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = linear_index(workgroup, grid, lane);
    if idx >= op.batch * op.c_out {
        return;
    }
    let b = idx / op.c_out;
    let col = idx % op.c_out;
    var acc = weights[op.bias_offset + col];
    for (var i = 0u; i < op.c_in; i++) {
        acc += mish(arena[op.in_offset + b * op.c_in + i]) * weights[op.weight_offset + i * op.c_out + col];
    }
    arena[op.out_offset + idx] = acc;
}

// Input channel `ci` at row b, time `s` (already known to be inside the sequence).
fn conv_input(ci: u32, b: u32, s: u32) -> f32 {
    let n_in = op.batch * op.t_in;
    if ci < op.in_split {
        return arena[op.in_offset + ci * n_in + b * op.t_in + s];
    }
    return arena[op.in_offset_b + (ci - op.in_split) * n_in + b * op.t_in + s];
}

// ---- convolution (op.mode 0) or transposed convolution (op.mode 1): one output element per
// invocation. A convolution's output t reads input t * stride - padding + j through tap j; a
// transposed convolution's output t' gets input t through tap j where t' = t * stride - padding + j.
// Weights: [c_out][c_in][kernel] and [c_in][c_out][kernel].
@compute @workgroup_size(64)
fn conv(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = linear_index(workgroup, grid, lane);
    let n_out = op.batch * op.t_out;
    if idx >= op.c_out * n_out {
        return;
    }
    let co = idx / n_out;
    let b = (idx % n_out) / op.t_out;
    let t = idx % op.t_out;
    var acc = weights[op.bias_offset + co];
    for (var ci = 0u; ci < op.c_in; ci++) {
        var w = op.weight_offset + (co * op.c_in + ci) * op.kernel;
        if op.mode == 1u {
            w = op.weight_offset + (ci * op.c_out + co) * op.kernel;
        }
        for (var j = 0u; j < op.kernel; j++) {
            var source = i32(t * op.stride + j) - i32(op.padding);
            if op.mode == 1u {
                let shifted = i32(t + op.padding) - i32(j);
                source = -1;
                if shifted >= 0 && shifted % i32(op.stride) == 0 {
                    source = shifted / i32(op.stride);
                }
            }
            if source >= 0 && source < i32(op.t_in) {
                acc += weights[w + j] * conv_input(ci, b, u32(source));
            }
        }
    }
    arena[op.out_offset + idx] = acc;
}

// ---- GroupNorm → Mish → epilogue, in place: one (row, group) per invocation ----
// op.mode 0: nothing more; 1: FiLM, scale and bias = the global part (aux, row stride op.count)
// plus the current step's part (aux2, step stride op.count); 2: plus the skip at aux.
@compute @workgroup_size(64)
fn group_norm(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = linear_index(workgroup, grid, lane);
    if idx >= op.batch * op.groups {
        return;
    }
    let b = idx / op.groups;
    let g = idx % op.groups;
    let channels = op.c_out;
    let per_group = channels / op.groups;
    let t_len = op.t_in;
    let n = op.batch * t_len;
    let count = f32(per_group * t_len);
    var sum = 0.0;
    for (var c = g * per_group; c < (g + 1u) * per_group; c++) {
        for (var t = 0u; t < t_len; t++) {
            sum += arena[op.in_offset + c * n + b * t_len + t];
        }
    }
    let mean = sum / count;
    var squares = 0.0;
    for (var c = g * per_group; c < (g + 1u) * per_group; c++) {
        for (var t = 0u; t < t_len; t++) {
            let d = arena[op.in_offset + c * n + b * t_len + t] - mean;
            squares += d * d;
        }
    }
    let inverse = 1.0 / sqrt(squares / count + bitcast<f32>(op.points));
    let step_index = u32(arena[0]);
    for (var c = g * per_group; c < (g + 1u) * per_group; c++) {
        let gamma = weights[op.weight_offset + c];
        let beta = weights[op.bias_offset + c];
        var scale = 1.0;
        var shift = 0.0;
        if op.mode == 1u {
            scale = arena[op.aux_offset + b * op.count + c] + arena[op.aux2_offset + step_index * op.count + c];
            shift = arena[op.aux_offset + b * op.count + channels + c] + arena[op.aux2_offset + step_index * op.count + channels + c];
        }
        for (var t = 0u; t < t_len; t++) {
            let at = c * n + b * t_len + t;
            var y = mish((arena[op.in_offset + at] - mean) * inverse * gamma + beta) * scale + shift;
            if op.mode == 2u {
                y += arena[op.aux_offset + at];
            }
            arena[op.in_offset + at] = y;
        }
    }
}

// ---- the DDIM update of the sample (out_offset) from the prediction (in_offset) ----
// Coefficients per step at aux_offset: (sqrt ᾱ_t, sqrt(1 - ᾱ_t), sqrt ᾱ_prev, sqrt(1 - ᾱ_prev));
// op.mode 1 clips the predicted clean sample to [-1, 1] (after taking its noise, as diffusers).
@compute @workgroup_size(64)
fn ddim_step(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let idx = linear_index(workgroup, grid, lane);
    if idx >= op.count {
        return;
    }
    let step_index = u32(arena[0]);
    let c = op.aux_offset + 4u * step_index;
    var clean = arena[op.in_offset + idx];
    let x = arena[op.out_offset + idx];
    let epsilon = (x - arena[c] * clean) / arena[c + 1u];
    if op.mode == 1u {
        clean = clamp(clean, -1.0, 1.0);
    }
    arena[op.out_offset + idx] = arena[c + 2u] * clean + arena[c + 3u] * epsilon;
}

// ---- the step counter, after every step's dispatches ----
@compute @workgroup_size(1)
fn advance() {
    arena[0] = arena[0] + 1.0;
}
