//! Multilateration: points placed from their distances to known anchors, many at once. DRO's
//! step from a predicted robot–object distance matrix back to a robot point cloud: every row of
//! the matrix (one robot point's distances to the object's points) gives that point's position.
//!
//! # Mechanism
//!
//! For anchors `p_j` (`j < M`) and ranges `r_j`, each anchor says `|x|² − 2 p_j·x + |p_j|² = r_j²`,
//! linear in `X = (|x|², x)`. Norrdine's over-determined solution is the least-squares `X`; with
//! `|x|²` a free unknown, least squares is the same as removing the mean equation, which gives a
//! 3 × 3 system in the centred anchors `q_j = p_j − c` (`c` the centroid):
//!
//! ```text
//! x = c + solve · Σ_j q_j (r_j² − |q_j|²),        solve = −½ (Σ_j q_j q_jᵀ)⁻¹
//! ```
//!
//! (exact ranges: `Σ q_j (r_j² − |q_j|²) = −2 (Σ q_j q_jᵀ)(x − c)`). This is also what DRO's and
//! TAX-Pose's closed form computes. [`AnchorSet::new`] takes `c`, `solve` and `(q_j, |q_j|²)`
//! once per object cloud (in `f64`, stored as `f32`); per robot point only the range-weighted
//! moment is summed, `3 M` multiply-adds, on the GPU in `shaders/multilateration.wgsl` and in its
//! CPU twin [`multilaterate_cpu`] (the same items, the same loop and order, in `f32`).
//!
//! # Accuracy and limits
//!
//! From exact ranges the error is rounding (a few µm on a 10 cm scene). Range noise `σ` spreads
//! over the anchors: about `σ / √M` times the cloud's shape factor, ≈ 0.5 mm for 2 mm noise on a
//! 5 cm object with 512 anchors. The shape factor grows as the cloud flattens: the position off a
//! plane is only known from the curvature of the ranges, and exactly planar anchors leave it
//! undetermined (mirror images). [`AnchorSet::new`] refuses clouds whose thinnest principal
//! spread is under [`MIN_FLATNESS`] of the widest, and clouds of under 4 points.
//!
//! Ranges must be finite and non-negative. On the GPU the ranges of one chunk of items must fit
//! one storage binding (128 MiB on lavapipe: 64 grasps of 512 × 512); larger batches run in
//! chunks, one after another. Both backends sum in `f32` in the same order; a GPU may fuse
//! multiply-adds, so they agree to rounding, not bit for bit.

use glam::{DMat3, DVec3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::buffers::{self, bind_buffers, storage_from_slice, storage_output, uniform};
use crate::gpu::chunks::split_by_budget;
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::{Backend, GpuContext, ShaderSource};

/// `shaders/multilateration.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource =
    ShaderSource { name: "multilateration.wgsl", wgsl: include_str!("../../shaders/multilateration.wgsl") };

/// Rows (robot points) per item and invocations per workgroup. Mirrors `WORKGROUP_SIZE` in the
/// shader.
pub const WORKGROUP_SIZE: u32 = 64;

/// Smallest accepted ratio of an anchor cloud's thinnest principal standard deviation to its
/// widest. Below it the position off the cloud's plane is ill-conditioned: 2 mm range noise on a
/// 1 mm-thick, 5 cm plate (ratio ≈ 0.02) already gives ≈ 4 mm errors.
pub const MIN_FLATNESS: f64 = 0.01;

const KERNEL: &str = "multilateration::multilaterate";

/// Mirrors WGSL `Params` (public for the layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    item_count: u32,
    _pad: [u32; 3],
}

/// Mirrors WGSL `AnchorFrame`: an anchor cloud's centroid and the columns of its `solve`
/// (public for the layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AnchorFrame {
    centroid: [f32; 4],
    solve: [[f32; 4]; 3],
}

/// Mirrors WGSL `Item`: `rows` consecutive rows of one problem (public for the layout test).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Item {
    anchor_start: u32,
    anchor_count: u32,
    frame: u32,
    rows: u32,
    ranges_start: u32,
    out_start: u32,
    _pad: [u32; 2],
}

/// One object cloud prepared as anchors: its centroid, its solve matrix and its centred points.
/// Build once per cloud and share across every robot point and grasp that measures to it.
#[derive(Clone, Debug)]
pub struct AnchorSet {
    frame: AnchorFrame,
    /// `(q_j, |q_j|²)`, metres and square metres, in the order of the input points.
    anchors: Vec<[f32; 4]>,
}

impl AnchorSet {
    /// Prepares `points` (metres, any frame; positions come out in the same frame) as anchors.
    /// `what` names the cloud in errors.
    ///
    /// Errors: fewer than 4 points ([`Error::Empty`] for none, else [`Error::InvalidValue`]); a
    /// non-finite coordinate; a cloud flatter than [`MIN_FLATNESS`] (all [`Error::InvalidValue`],
    /// naming `what`).
    pub fn new(points: &[Vec3], what: &str) -> Result<AnchorSet> {
        if points.is_empty() {
            return Err(Error::Empty { what: what.to_string() });
        }
        if points.len() < 4 {
            return Err(Error::InvalidValue {
                what: what.to_string(),
                problem: format!("{} points; multilateration needs at least 4 not in one plane", points.len()),
            });
        }
        if let Some(i) = points.iter().position(|p| !p.is_finite()) {
            return Err(Error::InvalidValue { what: format!("{what}, point {i}"), problem: "not finite".into() });
        }
        let n = points.len() as f64;
        let centroid = points.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / n;
        let mut moment = DMat3::ZERO;
        for p in points {
            let q = p.as_dvec3() - centroid;
            moment += DMat3::from_cols(q * q.x, q * q.y, q * q.z);
        }
        let (spreads, _) = crate::linalg::symmetric_eigen(&moment.transpose().to_cols_array(), 3);
        let (widest, thinnest) = ((spreads[0] / n).max(0.0).sqrt(), (spreads[2] / n).max(0.0).sqrt());
        if !(thinnest >= MIN_FLATNESS * widest) || widest == 0.0 {
            return Err(Error::InvalidValue {
                what: what.to_string(),
                problem: format!(
                    "too flat to multilaterate: principal spreads {:.2} mm (widest) and {:.3} mm (thinnest); \
                     the thinnest must be at least {MIN_FLATNESS} of the widest",
                    1e3 * widest,
                    1e3 * thinnest
                ),
            });
        }
        let solve = moment.inverse() * -0.5;
        let column = |v: DVec3| [v.x as f32, v.y as f32, v.z as f32, 0.0];
        let anchors = points
            .iter()
            .map(|p| {
                let q = (p.as_dvec3() - centroid).as_vec3();
                [q.x, q.y, q.z, q.length_squared()]
            })
            .collect();
        Ok(AnchorSet {
            frame: AnchorFrame {
                centroid: column(centroid),
                solve: [column(solve.x_axis), column(solve.y_axis), column(solve.z_axis)],
            },
            anchors,
        })
    }

    /// Number of anchors `M`: the length of every range row measured to this set.
    pub fn len(&self) -> usize {
        self.anchors.len()
    }

    /// The anchors' centroid `c`, metres.
    pub fn centroid(&self) -> [f32; 3] {
        let c = self.frame.centroid;
        [c[0], c[1], c[2]]
    }

    /// `solve = −½ (Σ q qᵀ)⁻¹`, row-major (it is symmetric).
    pub fn solve(&self) -> [[f32; 3]; 3] {
        let [x, y, z] = self.frame.solve;
        [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
    }

    /// Every anchor's `(q, |q|²)`: its offset from the centroid and that offset's squared length.
    pub fn centred(&self) -> &[[f32; 4]] {
        &self.anchors
    }

    /// Whether the set has no anchors (never, for a set [`AnchorSet::new`] built).
    pub fn is_empty(&self) -> bool {
        self.anchors.is_empty()
    }
}

/// One problem of a batch: robot points whose ranges to anchor set `anchors` (an index into the
/// batch's sets) are `ranges`, row-major `rows × M` (row `i`: point `i`'s range to every anchor,
/// metres, in the anchors' order).
#[derive(Clone, Copy, Debug)]
pub struct RangeRows<'a> {
    /// Index of the problem's [`AnchorSet`] in the batch's sets.
    pub anchors: usize,
    /// `rows × M` ranges, metres.
    pub ranges: &'a [f32],
}

/// A validated batch: the items (absolute offsets) and where each problem's positions start.
struct Plan {
    items: Vec<Item>,
    /// Per item: its ranges' first index (absolute, as `usize`: may exceed `u32` before chunking).
    range_starts: Vec<usize>,
    /// Per problem: its first position and its row count.
    outputs: Vec<(usize, usize)>,
    /// Where each set's anchors start in the concatenated anchors.
    anchor_starts: Vec<usize>,
}

fn plan(sets: &[AnchorSet], problems: &[RangeRows]) -> Result<Plan> {
    let mut anchor_starts = Vec::with_capacity(sets.len());
    let mut total_anchors = 0usize;
    for set in sets {
        anchor_starts.push(total_anchors);
        total_anchors += set.len();
    }
    let to_u32 = |value: usize, what: &str| {
        u32::try_from(value).map_err(|_| Error::LimitExceeded {
            what: what.to_string(),
            limit: "u32 index",
            requested: value as u64,
            max: u64::from(u32::MAX),
        })
    };
    to_u32(total_anchors, "multilateration anchors")?;
    let (mut items, mut range_starts, mut outputs) = (Vec::new(), Vec::new(), Vec::with_capacity(problems.len()));
    let (mut ranges_start, mut out_start) = (0usize, 0usize);
    for (p, problem) in problems.iter().enumerate() {
        let set = sets.get(problem.anchors).ok_or_else(|| Error::InvalidValue {
            what: format!("multilateration problem {p}, anchor set"),
            problem: format!("{} is not one of the {} sets", problem.anchors, sets.len()),
        })?;
        let m = set.len();
        if problem.ranges.len() % m != 0 {
            return Err(Error::ShapeMismatch {
                what: format!("multilateration problem {p}: ranges (a multiple of the {m} anchors)"),
                expected: problem.ranges.len().div_ceil(m) * m,
                got: problem.ranges.len(),
            });
        }
        if let Some(k) = problem.ranges.iter().position(|r| !(r.is_finite() && *r >= 0.0)) {
            return Err(Error::InvalidValue {
                what: format!("multilateration problem {p}, row {}, range {}", k / m, k % m),
                problem: format!("{} is not a finite non-negative distance", problem.ranges[k]),
            });
        }
        let rows = problem.ranges.len() / m;
        outputs.push((out_start, rows));
        for first in (0..rows).step_by(WORKGROUP_SIZE as usize) {
            let count = (rows - first).min(WORKGROUP_SIZE as usize);
            items.push(Item {
                anchor_start: anchor_starts[problem.anchors] as u32,
                anchor_count: m as u32,
                frame: problem.anchors as u32,
                rows: count as u32,
                ranges_start: 0, // set per chunk
                out_start: to_u32(out_start + first, "multilateration positions")?,
                _pad: [0; 2],
            });
            range_starts.push(ranges_start + first * m);
        }
        ranges_start += problem.ranges.len();
        out_start += rows;
    }
    Ok(Plan { items, range_starts, outputs, anchor_starts })
}

/// Positions of every robot point of every problem (metres, in its anchor set's frame):
/// `result[p][i]` from row `i` of `problems[p].ranges`. On the GPU, one dispatch per chunk of
/// items (see the module's limits); on the CPU, [`multilaterate_cpu`].
///
/// Errors: an anchor index out of range, ranges not a whole number of rows, a range NaN,
/// infinite or negative (naming problem, row and anchor); on the GPU, one row block over a
/// storage binding.
pub fn multilaterate(backend: &Backend, sets: &[AnchorSet], problems: &[RangeRows]) -> Result<Vec<Vec<Vec3>>> {
    let plan = plan(sets, problems)?;
    let total: usize = plan.outputs.iter().map(|(_, rows)| rows).sum();
    let mut positions = vec![[0.0f32; 4]; total];
    match backend {
        Backend::Cpu => run_cpu(sets, problems, &plan, &mut positions),
        Backend::Gpu(ctx) => run_gpu(ctx, sets, problems, &plan, &mut positions)?,
    }
    Ok(plan
        .outputs
        .iter()
        .map(|&(start, rows)| positions[start..start + rows].iter().map(|p| Vec3::new(p[0], p[1], p[2])).collect())
        .collect())
}

/// The CPU twin of [`multilaterate`]: the shader's items as rayon tasks, each row summed in the
/// shader's order.
pub fn multilaterate_cpu(sets: &[AnchorSet], problems: &[RangeRows]) -> Result<Vec<Vec<Vec3>>> {
    multilaterate(&Backend::Cpu, sets, problems)
}

/// Row `lane` of an item: the shader's loop, in `f32`.
#[inline]
fn solve_row(frame: &AnchorFrame, anchors: &[[f32; 4]], ranges: &[f32]) -> [f32; 4] {
    let (mut mx, mut my, mut mz) = (0.0f32, 0.0f32, 0.0f32);
    for (anchor, &range) in anchors.iter().zip(ranges) {
        let weight = range * range - anchor[3];
        mx += anchor[0] * weight;
        my += anchor[1] * weight;
        mz += anchor[2] * weight;
    }
    let [sx, sy, sz] = frame.solve;
    let c = frame.centroid;
    [
        c[0] + (sx[0] * mx + sy[0] * my + sz[0] * mz),
        c[1] + (sx[1] * mx + sy[1] * my + sz[1] * mz),
        c[2] + (sx[2] * mx + sy[2] * my + sz[2] * mz),
        0.0,
    ]
}

fn run_cpu(sets: &[AnchorSet], problems: &[RangeRows], plan: &Plan, positions: &mut [[f32; 4]]) {
    // Items in order cover the positions in order: split the output by item and fill in parallel.
    let mut slices = Vec::with_capacity(plan.items.len());
    let mut rest = positions;
    for item in &plan.items {
        let (head, tail) = rest.split_at_mut(item.rows as usize);
        slices.push(head);
        rest = tail;
    }
    // Which problem each item belongs to, for its ranges.
    let mut item_problem = Vec::with_capacity(plan.items.len());
    for (p, &(_, rows)) in plan.outputs.iter().enumerate() {
        item_problem.extend(std::iter::repeat_n(p, rows.div_ceil(WORKGROUP_SIZE as usize)));
    }
    let problem_range_starts: Vec<usize> = problems
        .iter()
        .scan(0usize, |start, p| {
            let s = *start;
            *start += p.ranges.len();
            Some(s)
        })
        .collect();
    slices.into_par_iter().enumerate().for_each(|(index, out)| {
        let item = &plan.items[index];
        let p = item_problem[index];
        let set = &sets[item.frame as usize];
        let m = item.anchor_count as usize;
        let local = plan.range_starts[index] - problem_range_starts[p];
        for (lane, position) in out.iter_mut().enumerate() {
            let row = &problems[p].ranges[local + lane * m..local + (lane + 1) * m];
            *position = solve_row(&set.frame, &set.anchors, row);
        }
    });
}

fn run_gpu(
    ctx: &GpuContext,
    sets: &[AnchorSet],
    problems: &[RangeRows],
    plan: &Plan,
    positions: &mut [[f32; 4]],
) -> Result<()> {
    let anchors: Vec<[f32; 4]> = sets.iter().flat_map(|s| s.anchors.iter().copied()).collect();
    let frames: Vec<AnchorFrame> = sets.iter().map(|s| s.frame).collect();
    debug_assert_eq!(plan.anchor_starts.len(), sets.len());
    let ranges: Vec<f32> = problems.iter().flat_map(|p| p.ranges.iter().copied()).collect();
    let budget = ctx.max_binding_bytes();
    // An item's cost: its ranges and its positions (whichever binding is larger bounds the chunk).
    let range_end = |i: usize| plan.range_starts[i] + plan.items[i].rows as usize * plan.items[i].anchor_count as usize;
    let chunks = split_by_budget(plan.items.len(), budget, "multilateration ranges", |r| {
        let ranges_bytes = 4 * (range_end(r.end - 1) - plan.range_starts[r.start]) as u64;
        let out_bytes: u64 = 16 * plan.items[r.clone()].iter().map(|i| u64::from(i.rows)).sum::<u64>();
        ranges_bytes.max(out_bytes)
    })?;
    let pipeline = ctx.pipeline(SHADER, "multilaterate")?;
    let anchors_buffer = storage_from_slice(ctx, "multilateration anchors", &anchors)?;
    let frames_buffer = storage_from_slice(ctx, "multilateration frames", &frames)?;
    for chunk in chunks {
        let first_range = plan.range_starts[chunk.start];
        let first_out = plan.items[chunk.start].out_start;
        let items: Vec<Item> = plan.items[chunk.clone()]
            .iter()
            .zip(&plan.range_starts[chunk.clone()])
            .map(|(item, &start)| Item {
                ranges_start: (start - first_range) as u32,
                out_start: item.out_start - first_out,
                ..*item
            })
            .collect();
        let rows: usize = items.iter().map(|i| i.rows as usize).sum();
        let chunk_ranges = &ranges[first_range..range_end(chunk.end - 1)];
        let params = uniform(ctx, "multilateration params", &Params { item_count: items.len() as u32, _pad: [0; 3] });
        let items_buffer = storage_from_slice(ctx, "multilateration items", &items)?;
        let ranges_buffer = storage_from_slice(ctx, "multilateration ranges", chunk_ranges)?;
        let output = storage_output(ctx, "multilateration positions", rows as u64 * 16)?;
        let bind_group = ctx.scoped(KERNEL, || {
            Ok(bind_buffers(
                ctx,
                &pipeline,
                "multilaterate",
                &[
                    (0, &params),
                    (1, &anchors_buffer),
                    (2, &frames_buffer),
                    (3, &items_buffer),
                    (4, &ranges_buffer),
                    (5, &output),
                ],
            ))
        })?;
        let job = Dispatch {
            label: "multilaterate",
            pipeline: pipeline.clone(),
            bind_group,
            grid: buffers::workgroup_grid(items.len() as u32),
        };
        let _ = dispatch::run(ctx, KERNEL, &[&job], None)?;
        let start = first_out as usize;
        buffers::read_back_into(ctx, KERNEL, &output, &mut positions[start..start + rows])?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// `count` points on an ellipsoid's surface with semi-axes `axes` (metres), seeded.
    fn ellipsoid(count: usize, axes: Vec3, rng: &mut Rng) -> Vec<Vec3> {
        (0..count)
            .map(|_| {
                let v = Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32).normalize();
                v * axes
            })
            .collect()
    }

    fn ranges_to(robot: &[Vec3], anchors: &[Vec3], noise: f64, rng: &mut Rng) -> Vec<f32> {
        robot
            .iter()
            .flat_map(|r| anchors.iter().map(|a| r.distance(*a)).collect::<Vec<_>>())
            .map(|d| (d as f64 + noise * rng.normal()).max(0.0) as f32)
            .collect()
    }

    #[test]
    fn exact_ranges_give_the_points_back() {
        let mut rng = Rng::new(3);
        let anchors = ellipsoid(512, Vec3::new(0.04, 0.03, 0.05), &mut rng);
        let robot: Vec<Vec3> =
            (0..200).map(|_| Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32) * 0.06).collect();
        let set = AnchorSet::new(&anchors, "object").unwrap();
        let ranges = ranges_to(&robot, &anchors, 0.0, &mut rng);
        let placed = multilaterate_cpu(&[set], &[RangeRows { anchors: 0, ranges: &ranges }]).unwrap();
        let worst = placed[0].iter().zip(&robot).map(|(a, b)| a.distance(*b)).fold(0.0, f32::max);
        assert!(worst <= 1e-4, "worst error {worst} m");
    }

    #[test]
    fn range_noise_averages_out_over_the_anchors() {
        let mut rng = Rng::new(4);
        // A 5 cm object (2.5 cm radius), 2 mm range noise.
        let anchors = ellipsoid(512, Vec3::splat(0.025), &mut rng);
        let robot: Vec<Vec3> =
            (0..300).map(|_| Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32) * 0.04).collect();
        let set = AnchorSet::new(&anchors, "object").unwrap();
        let ranges = ranges_to(&robot, &anchors, 0.002, &mut rng);
        let placed = multilaterate_cpu(&[set], &[RangeRows { anchors: 0, ranges: &ranges }]).unwrap();
        let errors: Vec<f64> = placed[0].iter().zip(&robot).map(|(a, b)| f64::from(a.distance(*b))).collect();
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(mean <= 1e-3, "mean error {mean} m");
    }

    #[test]
    fn several_problems_and_sets_in_one_batch_keep_their_order() {
        let mut rng = Rng::new(5);
        let a = ellipsoid(100, Vec3::new(0.05, 0.02, 0.03), &mut rng);
        let b: Vec<Vec3> = ellipsoid(70, Vec3::splat(0.03), &mut rng).iter().map(|p| *p + Vec3::X * 0.2).collect();
        let sets = [AnchorSet::new(&a, "a").unwrap(), AnchorSet::new(&b, "b").unwrap()];
        let robots: Vec<Vec<Vec3>> = [130usize, 1, 64, 65]
            .iter()
            .map(|&n| (0..n).map(|_| Vec3::new(rng.normal() as f32, rng.normal() as f32, 0.0) * 0.05).collect())
            .collect();
        let which = [1usize, 0, 0, 1];
        let ranges: Vec<Vec<f32>> =
            robots.iter().zip(which).map(|(r, s)| ranges_to(r, if s == 0 { &a } else { &b }, 0.0, &mut rng)).collect();
        let problems: Vec<RangeRows> =
            ranges.iter().zip(which).map(|(r, s)| RangeRows { anchors: s, ranges: r }).collect();
        let placed = multilaterate_cpu(&sets, &problems).unwrap();
        for (got, want) in placed.iter().zip(&robots) {
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(want) {
                assert!(g.distance(*w) < 1e-4, "{g} vs {w}");
            }
        }
    }

    #[test]
    fn flat_small_and_broken_inputs_are_refused_with_their_names() {
        let mut rng = Rng::new(6);
        let plate: Vec<Vec3> = ellipsoid(200, Vec3::new(0.05, 0.05, 0.0002), &mut rng);
        let e = AnchorSet::new(&plate, "plate").unwrap_err().to_string();
        assert!(e.contains("plate") && e.contains("too flat"), "{e}");
        let e = AnchorSet::new(&plate[..3], "three").unwrap_err().to_string();
        assert!(e.contains("three") && e.contains("at least 4"), "{e}");
        assert!(AnchorSet::new(&[], "none").unwrap_err().to_string().contains("none is empty"));
        let mut broken = ellipsoid(10, Vec3::splat(0.03), &mut rng);
        broken[7].y = f32::NAN;
        assert!(AnchorSet::new(&broken, "cloud").unwrap_err().to_string().contains("cloud, point 7"));
        let set = AnchorSet::new(&ellipsoid(10, Vec3::splat(0.03), &mut rng), "cloud").unwrap();
        let mut ranges = vec![0.05f32; 30];
        ranges[13] = f32::NAN;
        let e = multilaterate_cpu(std::slice::from_ref(&set), &[RangeRows { anchors: 0, ranges: &ranges }])
            .unwrap_err()
            .to_string();
        assert!(e.contains("row 1, range 3"), "{e}");
        let e = multilaterate_cpu(std::slice::from_ref(&set), &[RangeRows { anchors: 0, ranges: &ranges[..25] }])
            .unwrap_err()
            .to_string();
        assert!(e.contains("multiple of the 10 anchors"), "{e}");
        let e = multilaterate_cpu(&[set], &[RangeRows { anchors: 2, ranges: &ranges[..10] }]).unwrap_err().to_string();
        assert!(e.contains("not one of the 1 sets"), "{e}");
    }
}
