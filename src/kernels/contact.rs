//! Contact maps of hand–object pairs, with the gradients ContactOpt needs.
//!
//! For a batch of pairs (hand points; object points with outward unit normals), every object
//! point gets the contact value of its nearest hand point and every hand point that of its nearest
//! object point, in one of two models (components.md §3):
//!
//! * [`ContactModel::Linear`] — VideoManip's `max(0, 1 − d / c_rad)`;
//! * [`ContactModel::Capsule`] — ContactOpt's DiffContact: a capsule on each object point along its
//!   normal (axis from `top` to `bottom` metres along the normal, radius `radius`), contact
//!   `clamp(1 / (s + 1e-4), 0, 1)` with `s` the hand point's distance to the axis over the radius:
//!   1 inside, decaying like `radius / distance` outside.
//!
//! Each value comes with its gradient with respect to the hand point it was computed from (for an
//! object point, its nearest hand point: ContactOpt scatters those onto the hand), the nearest
//! index and distance, and for hand points the signed penetration along the nearest object point's
//! normal (negative inside the object). Gradients are exact where the nearest point does not
//! change (the nearest-point map is piecewise constant).
//!
//! Shader: `shaders/contact.wgsl`, one invocation per hand or object point, brute force over the
//! other set of its pair. The CPU twin runs the same items and loops, one rayon task per item
//! range.

use bytemuck::{Pod, Zeroable};
use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, storage_output, uniform};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::{Backend, ShaderSource};

/// `shaders/contact.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource =
    ShaderSource { name: "contact.wgsl", wgsl: include_str!("../../shaders/contact.wgsl") };

/// Mirrors `WORKGROUP_SIZE` in the shader.
pub const WORKGROUP_SIZE: u32 = 64;

const KERNEL: &str = "contact";

/// How contact falls off with distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ContactModel {
    /// `max(0, 1 − d / radius)`, metres.
    Linear {
        /// `c_rad`, metres.
        radius: f32,
    },
    /// ContactOpt's capsule on each object point.
    Capsule {
        /// Axis start along the normal, metres (ContactOpt: +0.5 mm).
        top: f32,
        /// Axis end along the normal, metres (ContactOpt: −1 mm).
        bottom: f32,
        /// Radius, metres (ContactOpt: 1 mm).
        radius: f32,
    },
}

impl ContactModel {
    /// ContactOpt's defaults: axis +0.5 mm … −1 mm, radius 1 mm.
    pub const CONTACTOPT: ContactModel = ContactModel::Capsule { top: 0.0005, bottom: -0.001, radius: 0.001 };
}

/// Mirrors WGSL `Params`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct Params {
    items: u32,
    hand_items: u32,
    mode: u32,
    _pad: u32,
    radius: f32,
    capsule_top: f32,
    capsule_bottom: f32,
    capsule_radius: f32,
}

/// Mirrors WGSL `Span`: where one pair's points are.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq, Eq)]
pub struct Span {
    /// First hand point.
    pub hand_first: u32,
    /// Hand points.
    pub hand_count: u32,
    /// First object point.
    pub object_first: u32,
    /// Object points.
    pub object_count: u32,
}

/// Mirrors WGSL `Contact`: one point's result.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq)]
pub struct PointContact {
    /// d(contact)/d(hand point), per metre.
    pub gradient: [f32; 3],
    /// Contact value, 0…1.
    pub contact: f32,
    /// Index of the nearest point of the other set, within the pair.
    pub nearest: u32,
    /// Distance to it, metres.
    pub distance: f32,
    /// Hand points: signed distance along the nearest object normal (negative inside); 0 for
    /// object points.
    pub penetration: f32,
    _pad: f32,
}

/// Hand and object points of many pairs, packed.
#[derive(Clone, Debug, Default)]
pub struct ContactSet {
    hand: Vec<[f32; 4]>,
    object: Vec<[f32; 4]>,
    normals: Vec<[f32; 4]>,
    spans: Vec<Span>,
}

impl ContactSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a pair: `hand` points, `object` points and their outward unit `normals` (metres).
    /// Errors: empty sets, mismatched normals, non-finite values, normals not of unit length,
    /// coordinates beyond 1 km.
    pub fn push(&mut self, hand: &[Vec3], object: &[Vec3], normals: &[Vec3]) -> Result<usize> {
        let pair = self.spans.len();
        if hand.is_empty() || object.is_empty() {
            return Err(Error::Empty { what: format!("contact pair {pair}: hand or object points") });
        }
        if normals.len() != object.len() {
            return Err(Error::ShapeMismatch {
                what: format!("contact pair {pair}: object normals"),
                expected: object.len(),
                got: normals.len(),
            });
        }
        for (what, set) in [("hand point", hand), ("object point", object)] {
            if let Some(i) = set.iter().position(|p| !p.is_finite() || p.abs().max_element() > 1e3) {
                return Err(Error::InvalidValue {
                    what: format!("contact pair {pair}, {what} {i}"),
                    problem: format!("{} is not finite or beyond 1 km", set[i]),
                });
            }
        }
        if let Some(i) = normals.iter().position(|n| !n.is_finite() || (n.length() - 1.0).abs() > 1e-3) {
            return Err(Error::InvalidValue {
                what: format!("contact pair {pair}, object normal {i}"),
                problem: format!("{} is not a unit vector", normals[i]),
            });
        }
        let total = (self.hand.len() + hand.len()) as u64 + (self.object.len() + object.len()) as u64;
        if total > u64::from(u32::MAX) {
            return Err(Error::LimitExceeded {
                what: "points in one contact batch".into(),
                limit: "u32 work items",
                requested: total,
                max: u64::from(u32::MAX),
            });
        }
        self.spans.push(Span {
            hand_first: self.hand.len() as u32,
            hand_count: hand.len() as u32,
            object_first: self.object.len() as u32,
            object_count: object.len() as u32,
        });
        self.hand.extend(hand.iter().map(|p| [p.x, p.y, p.z, 0.0]));
        self.object.extend(object.iter().map(|p| [p.x, p.y, p.z, 0.0]));
        self.normals.extend(normals.iter().map(|p| [p.x, p.y, p.z, 0.0]));
        Ok(pair)
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.spans.len()
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    /// Where pair `k`'s points are.
    pub fn span(&self, pair: usize) -> Span {
        self.spans[pair]
    }

    /// Work items: every hand point, then every object point, as (pair, point).
    fn items(&self) -> Vec<[u32; 2]> {
        let hand = self.spans.iter().enumerate().flat_map(|(p, s)| (0..s.hand_count).map(move |i| [p as u32, i]));
        let object = self.spans.iter().enumerate().flat_map(|(p, s)| (0..s.object_count).map(move |i| [p as u32, i]));
        hand.chain(object).collect()
    }
}

/// Contact results: per hand point and per object point, in the set's packed order.
#[derive(Clone, Debug, PartialEq)]
pub struct ContactMaps {
    /// One per hand point (pair by pair).
    pub hand: Vec<PointContact>,
    /// One per object point (pair by pair).
    pub object: Vec<PointContact>,
}

fn params(set: &ContactSet, model: &ContactModel) -> Params {
    let (mode, radius, capsule_top, capsule_bottom, capsule_radius) = match *model {
        ContactModel::Linear { radius } => (0, radius, 0.0, 0.0, 1.0),
        ContactModel::Capsule { top, bottom, radius } => (1, 1.0, top, bottom, radius),
    };
    Params {
        items: (set.hand.len() + set.object.len()) as u32,
        hand_items: set.hand.len() as u32,
        mode,
        _pad: 0,
        radius,
        capsule_top,
        capsule_bottom,
        capsule_radius,
    }
}

/// ContactOpt's capsule contact, the one f32 formula the shader (`contact_of`), this twin and
/// ContactOpt's CPU loss (`contactopt/terms.rs`) all evaluate: for a hand point at offset
/// `d = h − o` from an object point with unit normal `n`, the closest axis point is `o + s·n` with
/// the axial coordinate `s = d·n` clamped into `[lo, hi]` (the axis ends, metres along the
/// normal); `value = 1 / (distance / radius + 1e-4)`, saturated at 1 (inside the capsule, or on
/// the axis). Returns the value and d(value)/d(h), per metre (zero where saturated).
#[inline(always)]
pub fn capsule_contact(lo: f32, hi: f32, inv_radius: f32, d: [f32; 3], n: [f32; 3]) -> (f32, [f32; 3]) {
    let s = (d[0] * n[0] + d[1] * n[1] + d[2] * n[2]).max(lo).min(hi);
    let offset = [0, 1, 2].map(|a| d[a] - s * n[a]);
    let distance = (offset[0] * offset[0] + offset[1] * offset[1] + offset[2] * offset[2]).sqrt();
    let value = 1.0 / (distance * inv_radius + 1e-4);
    // Selects, not an early return: the CPU loss runs this down columns and must vectorise.
    let saturated = value >= 1.0 || distance <= 0.0;
    let slope = if saturated { 0.0 } else { -value * value * inv_radius / distance };
    (if saturated { 1.0 } else { value }, offset.map(|c| slope * c))
}

/// VideoManip's linear contact `max(0, 1 − |d| / radius)` of a hand point at offset `d = h − o`
/// (1 at `d = 0`), and d(value)/d(h), per metre; the f32 formula the shader, this twin and
/// ContactOpt's CPU loss share.
#[inline(always)]
pub fn linear_contact(radius: f32, d: [f32; 3]) -> (f32, [f32; 3]) {
    let distance = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let inside = distance < radius && distance > 0.0;
    let value = if distance <= 0.0 {
        1.0
    } else if inside {
        1.0 - distance / radius
    } else {
        0.0
    };
    let scale = distance * radius;
    (value, d.map(|c| if inside { -c / scale } else { 0.0 }))
}

/// Mirrors WGSL `contact_of`: d(contact)/d(h) and the contact value.
fn contact_of(p: &Params, h: Vec3, o: Vec3, n: Vec3) -> (Vec3, f32) {
    let d = (h - o).to_array();
    let (value, gradient) = if p.mode == 0 {
        linear_contact(p.radius, d)
    } else {
        let (lo, hi) = (p.capsule_top.min(p.capsule_bottom), p.capsule_top.max(p.capsule_bottom));
        capsule_contact(lo, hi, 1.0 / p.capsule_radius, d, n.to_array())
    };
    (Vec3::from_array(gradient), value)
}

/// The contact value of hand point `h` against object point `o` with unit normal `n` under
/// `model`, and its gradient with respect to `h`, in `f64`: [`capsule_contact`] and
/// [`linear_contact`] in double precision, one pair at a time, the reference the tests of the
/// shader, the twin and ContactOpt's loss compare against (not used by the engine itself).
#[inline(always)]
pub fn contact_value(model: &ContactModel, h: DVec3, o: DVec3, n: DVec3) -> (f64, DVec3) {
    match *model {
        ContactModel::Linear { radius } => {
            let radius = f64::from(radius);
            let offset = h - o;
            let d = offset.length();
            if d >= radius || d <= 0.0 {
                return (if d <= 0.0 { 1.0 } else { 0.0 }, DVec3::ZERO);
            }
            (1.0 - d / radius, -offset / (d * radius))
        }
        ContactModel::Capsule { top, bottom, radius } => {
            // The closest axis point is `o + s·n` with the axial coordinate `s` clamped into the
            // axis (`n` is unit, so this is the shader's segment projection without its divide).
            let (lo, hi) = (f64::from(top.min(bottom)), f64::from(top.max(bottom)));
            let inv_radius = 1.0 / f64::from(radius);
            let offset = h - (o + (h - o).dot(n).clamp(lo, hi) * n);
            let distance = offset.length();
            let value = 1.0 / (distance * inv_radius + 1e-4);
            if value >= 1.0 || distance <= 0.0 {
                return (1.0, DVec3::ZERO);
            }
            (value, (-value * value * inv_radius / distance) * offset)
        }
    }
}

fn xyz(p: [f32; 4]) -> Vec3 {
    Vec3::new(p[0], p[1], p[2])
}

/// Mirrors WGSL `contact_maps` for one item.
fn contact_item(set: &ContactSet, p: &Params, item: usize, which: [u32; 2]) -> PointContact {
    let span = set.spans[which[0] as usize];
    let nearest = |from: Vec3, points: &[[f32; 4]]| {
        let (mut best, mut best_d2) = (0u32, 3.4e38f32);
        for (k, q) in points.iter().enumerate() {
            let d = xyz(*q) - from;
            let d2 = d.dot(d);
            if d2 < best_d2 {
                best_d2 = d2;
                best = k as u32;
            }
        }
        (best, best_d2)
    };
    let objects = &set.object[span.object_first as usize..(span.object_first + span.object_count) as usize];
    let hands = &set.hand[span.hand_first as usize..(span.hand_first + span.hand_count) as usize];
    if item < p.hand_items as usize {
        let h = xyz(set.hand[(span.hand_first + which[1]) as usize]);
        let (best, d2) = nearest(h, objects);
        let (o, n) = (xyz(objects[best as usize]), xyz(set.normals[(span.object_first + best) as usize]));
        let (gradient, contact) = contact_of(p, h, o, n);
        PointContact {
            gradient: gradient.to_array(),
            contact,
            nearest: best,
            distance: d2.sqrt(),
            penetration: (h - o).dot(n),
            _pad: 0.0,
        }
    } else {
        let o = xyz(set.object[(span.object_first + which[1]) as usize]);
        let n = xyz(set.normals[(span.object_first + which[1]) as usize]);
        let (best, d2) = nearest(o, hands);
        let h = xyz(hands[best as usize]);
        let (gradient, contact) = contact_of(p, h, o, n);
        PointContact {
            gradient: gradient.to_array(),
            contact,
            nearest: best,
            distance: d2.sqrt(),
            penetration: 0.0,
            _pad: 0.0,
        }
    }
}

/// Contact maps of every pair of `set` under `model` on `backend`.
///
/// Errors: an empty set, a model with a non-positive radius or an empty capsule axis, one
/// buffer larger than a storage binding (GPU).
pub fn contact_maps(backend: &Backend, set: &ContactSet, model: &ContactModel) -> Result<ContactMaps> {
    if set.is_empty() {
        return Err(Error::Empty { what: "contact set".into() });
    }
    let valid = match *model {
        ContactModel::Linear { radius } => radius.is_finite() && radius > 0.0,
        ContactModel::Capsule { top, bottom, radius } => {
            radius.is_finite() && radius > 0.0 && top.is_finite() && bottom.is_finite() && top != bottom
        }
    };
    if !valid {
        return Err(Error::InvalidValue {
            what: "contact model".into(),
            problem: format!("{model:?} needs a positive radius and top ≠ bottom"),
        });
    }
    let p = params(set, model);
    let items = set.items();
    let results: Vec<PointContact> = match backend {
        Backend::Cpu => items.par_iter().enumerate().map(|(item, &which)| contact_item(set, &p, item, which)).collect(),
        Backend::Gpu(ctx) => {
            let pipeline = ctx.pipeline(SHADER, "contact_maps")?;
            let params_buffer = uniform(ctx, "contact params", &p);
            let hand = storage_from_slice(ctx, "contact hand points", &set.hand)?;
            let object = storage_from_slice(ctx, "contact object points", &set.object)?;
            let normals = storage_from_slice(ctx, "contact object normals", &set.normals)?;
            let spans = storage_from_slice(ctx, "contact spans", &set.spans)?;
            let item_buffer = storage_from_slice(ctx, "contact items", &items)?;
            let out_bytes = (items.len() * std::mem::size_of::<PointContact>()) as u64;
            let out = storage_output(ctx, "contact results", out_bytes)?;
            let bindings = [
                (0, &params_buffer),
                (1, &hand),
                (2, &object),
                (3, &normals),
                (4, &spans),
                (5, &item_buffer),
                (6, &out),
            ];
            let bind_group = ctx.scoped(KERNEL, || Ok(bind_buffers(ctx, &pipeline, "contact_maps", &bindings)))?;
            let grid = buffers::workgroup_grid((items.len() as u32).div_ceil(WORKGROUP_SIZE));
            let pass = Dispatch { label: "contact_maps", pipeline, bind_group, grid };
            let mut results = vec![bytemuck::Zeroable::zeroed(); items.len()];
            dispatch::run_and_read_back(ctx, KERNEL, &[&pass], &out, &mut results)?;
            results
        }
    };
    let (hand, object) = results.split_at(set.hand.len());
    Ok(ContactMaps { hand: hand.to_vec(), object: object.to_vec() })
}
