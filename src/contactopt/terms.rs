//! The contact and penetration terms of one evaluation, computed for all its nearest pairs at
//! once.
//!
//! The searches (the fields of `loss.rs`, or the contact kernel in `lockstep.rs`) only pick pairs:
//! a hand point and its nearest object sample, an object sample and its nearest hand point. Each
//! pair's term is then the same short formula in `f64` (a projection onto the sample's capsule
//! axis, a square root, two divides, the asymmetric L1 cost and, for hand points, the
//! penetration). Evaluated pair by pair with its gathers and scatters interleaved, that formula
//! was a large share of an evaluation. Here the pairs' coordinates are first gathered into columns
//! (structure of arrays), the formula then runs down the columns in one branch-free loop the
//! compiler vectorises (eight pairs per instruction where the processor has AVX2, chosen at run
//! time; four with SSE2), and the gradients are scattered back to the hand points last.
//!
//! Every term depends on the hand point `h` and the sample `o` only through their offset
//! `d = h − o` (and the sample's normal), so the gather forms `d` in `f64` and the columns hold it
//! in `f32`: rounded relative to its own size (millimetres), not to the coordinates' (a tenth of a
//! metre), it keeps the loss smooth to about 1e-7 of a term, while eight pairs fit one AVX2
//! register. The costs are summed in `f64`.
//!
//! A point without a pair (nothing within reach) has no contact: its cost is a constant of its
//! target and it has no gradient. So the loss is counted from the cost every point would have
//! without contact ([`no_contact_total`], one sum over the targets), and each pair adds the
//! difference its contact makes: the searches never visit the points that have no pair.

use glam::DVec3;

use super::{ContactOptOptions, ContactProblem};
use crate::geom::sampling::SurfacePoint;
use crate::kernels::contact::{ContactModel, capsule_contact, linear_contact};

/// `|Δ + asym · ReLU(Δ)|` with `Δ = target − value`, and its derivative with respect to `value`
/// (branch-free: `copysign` for the sign, selects for the slope).
#[inline(always)]
fn asymmetric_l1(asymmetry: f32, target: f32, value: f32) -> (f32, f32) {
    let delta = target - value;
    let weighted = delta + asymmetry * delta.max(0.0);
    let slope = 1.0 + if delta > 0.0 { asymmetry } else { 0.0 };
    (weighted.abs(), -1f32.copysign(weighted) * slope)
}

/// The cost of a point with target `target` and no contact (nothing within reach), unweighted:
/// [`asymmetric_l1`] at value 0, in `f64`.
#[inline(always)]
fn no_contact_cost(asymmetry: f64, target: f32) -> f64 {
    let delta = f64::from(target);
    (delta + asymmetry * delta.max(0.0)).abs()
}

/// The loss of `problem` under `options` if no point had contact: every hand point's and object
/// sample's [`no_contact_cost`], weighted (the base the pairs' terms are differences from).
pub(super) fn no_contact_total(problem: &ContactProblem, options: &ContactOptOptions, weights: &TermWeights) -> f64 {
    let cost = |t: f32| no_contact_cost(options.asymmetry, t);
    weights.hand * sum_by_lanes(problem.hand_targets, cost)
        + weights.object * sum_by_lanes(problem.object_targets, cost)
}

/// `Σ f(v)` over `values` in `f64`, four running sums at a time (the compiler keeps them in one
/// register), so that the adds do not wait on each other.
#[inline(always)]
fn sum_by_lanes(values: &[f32], f: impl Fn(f32) -> f64) -> f64 {
    let mut lanes = [0.0f64; 4];
    let mut chunks = values.chunks_exact(4);
    for chunk in &mut chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += f(v);
        }
    }
    let rest: f64 = chunks.remainder().iter().map(|&v| f(v)).sum();
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + rest
}

/// The loss weights per hand point and per object sample (the terms are means).
pub(super) struct TermWeights {
    pub(super) hand: f64,
    pub(super) object: f64,
    pub(super) penetration: f64,
}

impl TermWeights {
    pub(super) fn new(problem: &ContactProblem, options: &ContactOptOptions) -> TermWeights {
        let (n_hand, n_object) = (problem.hand.points.len() as f64, problem.object.surface.points.len() as f64);
        TermWeights {
            hand: options.w_hand / n_hand,
            object: options.w_object / n_object,
            penetration: options.w_penetration / n_hand,
        }
    }
}

/// The columns of the gathered pairs: the offset `d = h − o` of hand point `h` from object sample
/// `o`, the sample's unit normal `n` (object frame, metres), the target; out, the weighted cost
/// less the point's weighted [`no_contact_cost`], its gradient with respect to `h` and the signed
/// depth `d·n`.
#[derive(Default)]
struct Columns {
    d: [Vec<f32>; 3],
    n: [Vec<f32>; 3],
    target: Vec<f32>,
    cost: Vec<f32>,
    gradient: [Vec<f32>; 3],
    depth: Vec<f32>,
}

impl Columns {
    /// The columns of `pairs`, each `(hand point, object sample, target)`.
    fn gather(&mut self, pairs: &[(u32, u32, f32)], positions: &[DVec3], samples: &[SurfacePoint]) {
        let columns = self.d.iter_mut().chain(&mut self.n).chain(&mut self.gradient);
        for column in columns.chain([&mut self.target, &mut self.cost, &mut self.depth]) {
            column.resize(pairs.len(), 0.0);
        }
        // Slices of the pairs' length: the writes need no bounds checks.
        let count = pairs.len();
        let [dx, dy, dz] = &mut self.d;
        let (dx, dy, dz) = (&mut dx[..count], &mut dy[..count], &mut dz[..count]);
        let [nx, ny, nz] = &mut self.n;
        let (nx, ny, nz) = (&mut nx[..count], &mut ny[..count], &mut nz[..count]);
        let targets = &mut self.target[..count];
        for (j, &(k, i, target)) in pairs.iter().enumerate() {
            let (h, sample) = (positions[k as usize], &samples[i as usize]);
            let d = (h - sample.position.as_dvec3()).as_vec3();
            (dx[j], dy[j], dz[j]) = (d.x, d.y, d.z);
            let n = sample.normal;
            (nx[j], ny[j], nz[j]) = (n.x, n.y, n.z);
            targets[j] = target;
        }
    }
}

/// The terms of one term kind over a range of pairs.
#[derive(Clone, Copy)]
struct Kind {
    model: ContactModel,
    asymmetry: f32,
    weight: f32,
    /// Penetration weight (0 for object samples, which have no penetration term) and allowance.
    penetration: f32,
    allowance: f32,
}

/// The nearest pairs of one evaluation: hand points with their nearest object sample, then object
/// samples with their nearest hand point. Reused across evaluations (its columns keep their
/// capacity).
#[derive(Default)]
pub(super) struct PairTerms {
    /// `(hand point, object sample, target)` per pair: the hand pairs first.
    pairs: Vec<(u32, u32, f32)>,
    /// How many of `pairs` are hand pairs.
    hand_pairs: usize,
    columns: Columns,
}

impl PairTerms {
    /// Forgets the previous evaluation's pairs.
    pub(super) fn clear(&mut self) {
        self.pairs.clear();
        self.hand_pairs = 0;
    }

    /// Hand point `k`, of target `target`, has object sample `i` as its nearest. Every hand pair
    /// comes before the object pairs.
    #[inline]
    pub(super) fn push_hand(&mut self, k: usize, i: usize, target: f32) {
        debug_assert_eq!(self.pairs.len(), self.hand_pairs, "a hand pair after object pairs");
        self.pairs.push((k as u32, i as u32, target));
        self.hand_pairs += 1;
    }

    /// Object sample `i`, of target `target`, has hand point `k` as its nearest.
    #[inline]
    pub(super) fn push_object(&mut self, i: usize, k: usize, target: f32) {
        self.pairs.push((k as u32, i as u32, target));
    }

    /// Object samples `samples`, each with its nearest hand point from `nearest` (`u32::MAX`:
    /// none within reach, no pair) and its target from `targets` (in the same order).
    #[inline(always)]
    pub(super) fn push_objects(&mut self, samples: &[u32], nearest: &[u32], targets: &[f32]) {
        // Written into a vector taken out of `self`: a local one keeps its length in a register.
        // Pushed in place, the length went back to memory and was read again for every pair,
        // since the pair's stores might have changed it: a store-to-load chain through every push.
        // Every sample is written to the next free slot, which only a pair keeps: no branch on
        // whether a sample has one (about half do, in no pattern a predictor learns).
        let mut pairs = std::mem::take(&mut self.pairs);
        pairs.reserve(samples.len());
        let free = pairs.spare_capacity_mut();
        let mut kept = 0;
        for ((&i, &k), &target) in samples.iter().zip(nearest).zip(targets) {
            free[kept].write((k, i, target));
            kept += usize::from(k != u32::MAX);
        }
        // SAFETY: the first `kept` free slots were written just above (within the capacity
        // reserved for `samples.len()` more pairs).
        unsafe { pairs.set_len(pairs.len() + kept) };
        self.pairs = pairs;
    }

    /// What the pairs add to [`no_contact_total`] (hand contact and penetration, object contact,
    /// each less the point's cost without contact; `weights` those of `problem` under `options`);
    /// their gradients with respect to the hand points added into `grad_points`. `positions`: the
    /// hand points in the object frame.
    pub(super) fn evaluate(
        &mut self,
        problem: &ContactProblem,
        options: &ContactOptOptions,
        weights: &TermWeights,
        positions: &[DVec3],
        grad_points: &mut [DVec3],
    ) -> f64 {
        let columns = &mut self.columns;
        columns.gather(&self.pairs, positions, &problem.object.surface.points);
        let base = Kind {
            model: options.model,
            asymmetry: options.asymmetry as f32,
            weight: weights.hand as f32,
            penetration: weights.penetration as f32,
            allowance: options.allowance as f32,
        };
        run_terms(columns, 0..self.hand_pairs, base);
        run_terms(
            columns,
            self.hand_pairs..self.pairs.len(),
            Kind { weight: weights.object as f32, penetration: 0.0, ..base },
        );
        let count = self.pairs.len();
        let [gx, gy, gz] = &columns.gradient;
        let (gx, gy, gz) = (&gx[..count], &gy[..count], &gz[..count]);
        for (j, &(k, _, _)) in self.pairs.iter().enumerate() {
            grad_points[k as usize] += DVec3::new(f64::from(gx[j]), f64::from(gy[j]), f64::from(gz[j]));
        }
        sum_by_lanes(&columns.cost[..count], f64::from)
    }

    /// The hand pairs of the last [`PairTerms::evaluate`]: hand point and its signed depth along
    /// its nearest sample's normal (metres, negative inside).
    pub(super) fn hand_depths(&self) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.pairs[..self.hand_pairs].iter().zip(&self.columns.depth).map(|(p, d)| (p.0 as usize, f64::from(*d)))
    }
}

/// The terms of pairs `range` of `columns`, of one kind.
fn run_terms(columns: &mut Columns, range: std::ops::Range<usize>, kind: Kind) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor supports AVX2, checked just above.
        return unsafe { run_terms_avx2(columns, range, kind) };
    }
    run_terms_body(columns, range, kind)
}

/// [`run_terms_body`] compiled for AVX2 (no FMA: the results are the same bits as without).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_terms_avx2(columns: &mut Columns, range: std::ops::Range<usize>, kind: Kind) {
    run_terms_body(columns, range, kind)
}

/// One loop per contact model, so that the loop body has no branch left: the contact value and its
/// gradient (the kernels' f32 formula, [`capsule_contact`] or [`linear_contact`], inlined), the
/// asymmetric cost less the cost without contact, and the penetration `ReLU(−depth − allowance)`
/// with gradient `−n`.
#[inline(always)]
fn run_terms_body(columns: &mut Columns, range: std::ops::Range<usize>, kind: Kind) {
    match kind.model {
        ContactModel::Capsule { top, bottom, radius } => {
            let (lo, hi) = (top.min(bottom), top.max(bottom));
            let inv_radius = 1.0 / radius;
            terms_loop(columns, range, kind, |d, n| capsule_contact(lo, hi, inv_radius, d, n))
        }
        ContactModel::Linear { radius } => terms_loop(columns, range, kind, |d, _| linear_contact(radius, d)),
    }
}

/// Runs `contact(d, n) → (value, ∂value/∂h)` and the costs down pairs `range` of `columns`.
#[inline(always)]
fn terms_loop(
    columns: &mut Columns,
    range: std::ops::Range<usize>,
    kind: Kind,
    contact: impl Fn([f32; 3], [f32; 3]) -> (f32, [f32; 3]),
) {
    let Columns { d, n, target, cost, gradient, depth } = columns;
    let (start, end) = (range.start, range.end);
    // Slices of one length: the loop runs without bounds checks, so it vectorises.
    let (dx, dy, dz) = (&d[0][start..end], &d[1][start..end], &d[2][start..end]);
    let (nx, ny, nz) = (&n[0][start..end], &n[1][start..end], &n[2][start..end]);
    let target = &target[start..end];
    let cost = &mut cost[start..end];
    let depth = &mut depth[start..end];
    let [gx, gy, gz] = gradient;
    let (gx, gy, gz) = (&mut gx[start..end], &mut gy[start..end], &mut gz[start..end]);
    for j in 0..end - start {
        let (d, normal) = ([dx[j], dy[j], dz[j]], [nx[j], ny[j], nz[j]]);
        let (value, dvalue_dh) = contact(d, normal);
        let (contact_cost, dcost_dvalue) = asymmetric_l1(kind.asymmetry, target[j], value);
        // The cost without contact (value 0), which `no_contact_total` has counted already.
        let (no_contact, _) = asymmetric_l1(kind.asymmetry, target[j], 0.0);
        let scale = kind.weight * dcost_dvalue;
        let signed_depth = d[0] * normal[0] + d[1] * normal[1] + d[2] * normal[2];
        let excess = -signed_depth - kind.allowance;
        let pushed = if excess > 0.0 { kind.penetration } else { 0.0 };
        cost[j] = kind.weight * (contact_cost - no_contact) + pushed * excess;
        gx[j] = scale * dvalue_dh[0] - pushed * normal[0];
        gy[j] = scale * dvalue_dh[1] - pushed * normal[1];
        gz[j] = scale * dvalue_dh[2] - pushed * normal[2];
        depth[j] = signed_depth;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::contact::contact_value;
    use crate::rng::Rng;

    /// The column loop reproduces the scalar contact formula of the kernels' CPU twin (f64) for
    /// both models, saturated, zero-distance and out-of-range pairs included, to single precision.
    #[test]
    fn column_terms_match_the_scalar_contact_value() {
        let mut rng = Rng::new(3);
        for model in [ContactModel::CONTACTOPT, ContactModel::Linear { radius: 0.01 }] {
            let mut cases = Vec::new();
            for j in 0..203 {
                let o = (DVec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.05).as_vec3();
                let n = DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize().as_vec3();
                // Mostly within a few millimetres; one exactly on the sample.
                let h = if j == 7 {
                    o
                } else {
                    o + (DVec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.004).as_vec3()
                };
                cases.push((h, o, n, (j % 3) as f32 * 0.5));
            }
            // One hand point and one sample per pair.
            let positions: Vec<DVec3> = cases.iter().map(|c| c.0.as_dvec3()).collect();
            let samples: Vec<SurfacePoint> =
                cases.iter().map(|c| SurfacePoint { position: c.1, normal: c.2 }).collect();
            let pairs: Vec<(u32, u32, f32)> = (0..cases.len() as u32).map(|j| (j, j, cases[j as usize].3)).collect();
            let mut columns = Columns::default();
            columns.gather(&pairs, &positions, &samples);
            let pairs = cases.len();
            let kind = Kind { model, asymmetry: 2.0, weight: 0.7, penetration: 3.0, allowance: 0.002 };
            run_terms(&mut columns, 0..pairs, kind);
            let mut gradient_scale = 0.0f64;
            for (j, &(h, o, n, target)) in cases.iter().enumerate() {
                let (h, o, n, target) = (h.as_dvec3(), o.as_dvec3(), n.as_dvec3(), f64::from(target));
                let (value, dc_dh) = contact_value(&model, h, o, n);
                let delta = target - value;
                let weighted = delta + 2.0 * delta.max(0.0);
                let dcost = -weighted.signum() * if delta > 0.0 { 3.0 } else { 1.0 };
                let depth = (h - o).dot(n);
                let excess = (-depth - 0.002).max(0.0);
                // Less the cost without contact, 3 · target.
                let expected_cost = 0.7 * (weighted.abs() - 3.0 * target) + 3.0 * excess;
                let expected_gradient = 0.7 * dcost * dc_dh - if excess > 0.0 { 3.0 * n } else { DVec3::ZERO };
                let [gx, gy, gz] = &columns.gradient;
                let gradient = DVec3::new(f64::from(gx[j]), f64::from(gy[j]), f64::from(gz[j]));
                let cost = f64::from(columns.cost[j]);
                assert!(
                    (cost - expected_cost).abs() <= 1e-5 * expected_cost.abs().max(1.0),
                    "{model:?} {j}: {cost} vs {expected_cost}"
                );
                assert!(
                    (gradient - expected_gradient).length() <= 2e-4 * expected_gradient.length().max(1.0),
                    "{model:?} {j}: {gradient} vs {expected_gradient}"
                );
                assert!((f64::from(columns.depth[j]) - depth).abs() <= 1e-8, "{model:?} {j}");
                gradient_scale = gradient_scale.max(expected_gradient.length());
            }
            // The gradients are not all negligible: the comparison above can fail.
            assert!(gradient_scale > 10.0, "{model:?}: largest gradient {gradient_scale}");
        }
    }
}
