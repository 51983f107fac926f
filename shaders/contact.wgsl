// Contact maps of hand–object pairs, with gradients for ContactOpt.
//
// Work items: every hand point and every object point of every pair (hand items first). Each item
// finds the nearest point of the other set in its pair (brute force; ties to the lower index) and
// evaluates the contact value against that pair of points:
//
//   linear (VideoManip):  c = max(0, 1 - d / radius), d = |h - o|
//   capsule (ContactOpt): a capsule on the object point o along its normal n, axis from
//                         o + top n to o + bottom n, radius r; s = dist(h, axis) / r;
//                         c = clamp(1 / (s + 1e-4), 0, 1)
//
// and its gradient with respect to the hand point h of the pair. Hand items also give the signed
// penetration (h - o) . n along the nearest object point's normal (negative inside).

const WORKGROUP_SIZE: u32 = 64u;
const MODE_LINEAR: u32 = 0u;
const MODE_CAPSULE: u32 = 1u;

struct Params {
    items: u32,
    hand_items: u32,
    mode: u32,
    _pad: u32,
    radius: f32,
    capsule_top: f32,
    capsule_bottom: f32,
    capsule_radius: f32,
}

struct Span {
    hand_first: u32,
    hand_count: u32,
    object_first: u32,
    object_count: u32,
}

struct Contact {
    gradient: vec3<f32>,
    contact: f32,
    nearest: u32,
    distance: f32,
    penetration: f32,
    _pad: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> hand: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> object: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> normals: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> spans: array<Span>;
// Per item: x = pair, y = point index within its set.
@group(0) @binding(5) var<storage, read> items: array<vec2<u32>>;
@group(0) @binding(6) var<storage, read_write> out: array<Contact>;

// Contact value and d(contact)/d(h) for hand point h against object point o with normal n.
fn contact_of(h: vec3<f32>, o: vec3<f32>, n: vec3<f32>) -> vec4<f32> {
    let d = h - o;
    if (params.mode == MODE_LINEAR) {
        let distance = length(d);
        if (distance >= params.radius || distance <= 0.0) {
            return vec4<f32>(0.0, 0.0, 0.0, select(0.0, 1.0, distance <= 0.0));
        }
        return vec4<f32>(-d / (distance * params.radius), 1.0 - distance / params.radius);
    }
    // The closest axis point is o + s·n, the axial coordinate s clamped into the axis (n is unit).
    let lo = min(params.capsule_top, params.capsule_bottom);
    let hi = max(params.capsule_top, params.capsule_bottom);
    let inv_radius = 1.0 / params.capsule_radius;
    let s = clamp(dot(d, n), lo, hi);
    let offset = d - s * n;
    let distance = length(offset);
    let value = 1.0 / (distance * inv_radius + 1e-4);
    if (value >= 1.0 || distance <= 0.0) {
        return vec4<f32>(0.0, 0.0, 0.0, 1.0);
    }
    return vec4<f32>((-value * value * inv_radius / distance) * offset, value);
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn contact_maps(
    @builtin(workgroup_id) workgroup: vec3<u32>,
    @builtin(num_workgroups) grid: vec3<u32>,
    @builtin(local_invocation_index) lane: u32,
) {
    let item = (workgroup.x + workgroup.y * grid.x) * WORKGROUP_SIZE + lane;
    if (item >= params.items) {
        return;
    }
    let which = items[item];
    let span = spans[which.x];
    var result: Contact;
    if (item < params.hand_items) {
        let h = hand[span.hand_first + which.y].xyz;
        var best = 0u;
        var best_d2 = 3.4e38;
        for (var k = 0u; k < span.object_count; k = k + 1u) {
            let d = object[span.object_first + k].xyz - h;
            let d2 = dot(d, d);
            if (d2 < best_d2) {
                best_d2 = d2;
                best = k;
            }
        }
        let o = object[span.object_first + best].xyz;
        let n = normals[span.object_first + best].xyz;
        let c = contact_of(h, o, n);
        result.gradient = c.xyz;
        result.contact = c.w;
        result.nearest = best;
        result.distance = sqrt(best_d2);
        result.penetration = dot(h - o, n);
    } else {
        let o = object[span.object_first + which.y].xyz;
        let n = normals[span.object_first + which.y].xyz;
        var best = 0u;
        var best_d2 = 3.4e38;
        for (var k = 0u; k < span.hand_count; k = k + 1u) {
            let d = hand[span.hand_first + k].xyz - o;
            let d2 = dot(d, d);
            if (d2 < best_d2) {
                best_d2 = d2;
                best = k;
            }
        }
        let h = hand[span.hand_first + best].xyz;
        let c = contact_of(h, o, n);
        result.gradient = c.xyz;
        result.contact = c.w;
        result.nearest = best;
        result.distance = sqrt(best_d2);
        result.penetration = 0.0;
    }
    result._pad = 0.0;
    out[item] = result;
}
