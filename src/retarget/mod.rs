//! Retargeting: human hand keypoints → a hand model's configuration (robot or human), per frame.
//!
//! Position retargeting (AnyTeleop / dex-retargeting's position mode) minimises, over the 6-DoF
//! floating wrist and the finger joints,
//!
//! `Σ_k w_k · huber_δ(‖p_k(q) − s · x_k‖) + λ ‖q − q_prev‖²`
//!
//! where `p_k` are the model's keypoint frames, `x_k` their human keypoints, `s` a scaling factor
//! and `q_prev` the previous frame's solution (a temporal regulariser). The solver is
//! Levenberg–Marquardt on the iteratively reweighted (Huber) least-squares problem, with analytic
//! Jacobians from one forward pass per iteration ([`RobotModel::points_jacobian`]) and box limits
//! by an active set: joints at a bound whose gradient pushes outward are frozen for the step, and
//! every step is clamped into the limits, so limits are never violated. Mimic joints are folded
//! into their sources by the Jacobian.

use glam::{DAffine3, DVec3};

use crate::error::{Error, Result};
use crate::human::HumanHand;
use crate::linalg::solve_spd;
use crate::robot::{Hand, RobotModel, WRIST_JOINTS};

/// Solver settings (dex-retargeting's names where they exist).
#[derive(Clone, Debug, PartialEq)]
pub struct RetargetOptions {
    /// Huber (smooth-L1) threshold, metres.
    pub huber_delta: f64,
    /// Human keypoints are scaled by this before matching (robot size / human size).
    pub scaling_factor: f64,
    /// Weight of `‖q − q_prev‖²` (radians², metres² for the wrist translation).
    pub temporal_weight: f64,
    /// Most Levenberg–Marquardt iterations per frame.
    pub max_iterations: usize,
    /// Stop when a step changes no joint by more than this.
    pub step_tolerance: f64,
}

impl Default for RetargetOptions {
    fn default() -> Self {
        RetargetOptions {
            huber_delta: 0.02,
            scaling_factor: 1.0,
            temporal_weight: 1e-5,
            max_iterations: 40,
            step_tolerance: 1e-7,
        }
    }
}

/// A solved frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Solution {
    /// Configuration (actuated joints, model order), within limits.
    pub q: Vec<f64>,
    /// Per matched keypoint, the distance `‖p_k(q) − s · x_k‖`, metres.
    pub errors: Vec<f64>,
    /// Iterations used.
    pub iterations: usize,
}

/// Position retargeting onto one model: which frames match which human keypoints.
#[derive(Clone, Debug)]
pub struct PositionRetargeter<'a> {
    model: &'a RobotModel,
    points: Vec<(usize, DVec3)>,
    human: Vec<usize>,
    weights: Vec<f64>,
    limits: Vec<(f64, f64)>,
    /// Settings.
    pub options: RetargetOptions,
}

fn huber(d: f64, delta: f64) -> f64 {
    if d <= delta { 0.5 * d * d } else { delta * (d - 0.5 * delta) }
}

impl<'a> PositionRetargeter<'a> {
    /// Frames `points` (`(link, offset)`) matched to human keypoints `human`, weights 1.
    /// Errors: mismatched lengths, no points, a link or keypoint index out of range.
    pub fn new(
        model: &'a RobotModel,
        points: Vec<(usize, DVec3)>,
        human: Vec<usize>,
        options: RetargetOptions,
    ) -> Result<Self> {
        if points.len() != human.len() {
            return Err(Error::ShapeMismatch {
                what: "human keypoint indices (one per robot frame)".into(),
                expected: points.len(),
                got: human.len(),
            });
        }
        if points.is_empty() {
            return Err(Error::Empty { what: "keypoint map for retargeting".into() });
        }
        if let Some(&(link, _)) = points.iter().find(|(l, _)| *l >= model.links.len()) {
            return Err(Error::InvalidValue {
                what: format!("robot frame link {link}"),
                problem: format!("robot {:?} has {} links", model.name, model.links.len()),
            });
        }
        if let Some(&k) = human.iter().find(|&&k| k >= 21) {
            return Err(Error::InvalidValue { what: format!("human keypoint {k}"), problem: "is not 0..21".into() });
        }
        let limits = model.actuated_limits();
        Ok(PositionRetargeter { model, weights: vec![1.0; points.len()], points, human, limits, options })
    }

    /// Every mapped keypoint of a robot hand (its `hand.toml`).
    pub fn for_hand(hand: &'a Hand, options: RetargetOptions) -> Result<Self> {
        let points = hand.keypoints.iter().map(|k| (k.link, k.offset)).collect();
        let human = hand.keypoints.iter().map(|k| k.index).collect();
        Self::new(&hand.model, points, human, options)
    }

    /// All 21 keypoints of the human hand model (fitting it to observed joints).
    pub fn for_human(hand: &'a HumanHand, options: RetargetOptions) -> Result<Self> {
        let points = hand.keypoint_links.iter().map(|&l| (l, DVec3::ZERO)).collect();
        Self::new(&hand.model, points, (0..21).collect(), options)
    }

    /// The model being solved for.
    pub fn model(&self) -> &RobotModel {
        self.model
    }

    /// A configuration with the wrist placed by a rigid fit of the model's palm frames (wrist and
    /// finger bases that the map has) at `q_rest` to their targets: the first frame's start.
    pub fn initial(&self, targets: &[DVec3; 21], q_rest: &[f64]) -> Vec<f64> {
        let palm = [0usize, 1, 5, 9, 13, 17];
        let (positions, _) = self.model.points_jacobian(q_rest, &self.points);
        let pairs: Vec<(DVec3, DVec3)> = self
            .human
            .iter()
            .zip(&positions)
            .filter(|(h, _)| palm.contains(h))
            .map(|(&h, &p)| (p, targets[h] * self.options.scaling_factor))
            .collect();
        let mut q = q_rest.to_vec();
        if pairs.len() >= 3 {
            let (a, b): (Vec<DVec3>, Vec<DVec3>) = pairs.into_iter().unzip();
            let current = self.wrist_pose(q_rest);
            let motion = crate::recon::rigid_fit(&a, &b);
            self.set_wrist(&mut q, &(motion * current));
        }
        q
    }

    /// Configuration indices of the wrist's three rotation joints, if the model has a floating
    /// wrist.
    fn wrist_rotation(&self) -> Option<[usize; 3]> {
        Some([self.wrist_index("wrist_rx")?, self.wrist_index("wrist_ry")?, self.wrist_index("wrist_rz")?])
    }

    fn wrist_index(&self, name: &str) -> Option<usize> {
        self.model.actuated_names().iter().position(|n| *n == name)
    }

    fn wrist_pose(&self, q: &[f64]) -> DAffine3 {
        let v: Vec<f64> = WRIST_JOINTS.iter().map(|n| self.wrist_index(n).map_or(0.0, |i| q[i])).collect();
        DAffine3::from_translation(DVec3::new(v[0], v[1], v[2]))
            * DAffine3::from_quat(glam::DQuat::from_euler(glam::EulerRot::XYZ, v[3], v[4], v[5]))
    }

    fn set_wrist(&self, q: &mut [f64], pose: &DAffine3) {
        let (_, rotation, t) = pose.to_scale_rotation_translation();
        let (rx, ry, rz) = rotation.to_euler(glam::EulerRot::XYZ);
        for (name, value) in WRIST_JOINTS.iter().zip([t.x, t.y, t.z, rx, ry, rz]) {
            if let Some(i) = self.wrist_index(name) {
                q[i] = value;
            }
        }
    }

    fn cost(&self, positions: &[DVec3], targets: &[DVec3; 21], q: &[f64], previous: Option<&[f64]>) -> f64 {
        let s = self.options.scaling_factor;
        let mut cost: f64 = positions
            .iter()
            .zip(&self.human)
            .zip(&self.weights)
            .map(|((p, &h), w)| w * huber((*p - targets[h] * s).length(), self.options.huber_delta))
            .sum();
        if let Some(prev) = previous {
            let rotation = self.wrist_rotation().unwrap_or([usize::MAX; 3]);
            cost += self.options.temporal_weight
                * q.iter()
                    .zip(prev)
                    .enumerate()
                    .filter(|(i, _)| !rotation.contains(i))
                    .map(|(_, (a, b))| (a - b).powi(2))
                    .sum::<f64>();
        }
        cost
    }

    /// Solves one frame from `start` (the previous frame's solution, or [`Self::initial`]), with the
    /// temporal regulariser towards `previous` if given. Errors: a non-finite target or start.
    pub fn solve(&self, targets: &[DVec3; 21], start: &[f64], previous: Option<&[f64]>) -> Result<Solution> {
        let n = self.model.actuated_len();
        if start.len() != n {
            return Err(Error::ShapeMismatch { what: "start configuration".into(), expected: n, got: start.len() });
        }
        for &h in &self.human {
            if !targets[h].is_finite() {
                return Err(Error::InvalidValue {
                    what: format!("human keypoint {h}"),
                    problem: format!("{} is not finite", targets[h]),
                });
            }
        }
        if start.iter().any(|v| !v.is_finite()) || previous.is_some_and(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(Error::InvalidValue { what: "start configuration".into(), problem: "is not finite".into() });
        }
        let s = self.options.scaling_factor;
        let delta = self.options.huber_delta;
        let mut q: Vec<f64> = start.iter().zip(&self.limits).map(|(v, (lo, hi))| v.clamp(*lo, *hi)).collect();
        let (mut positions, mut jacobian) = self.model.points_jacobian(&q, &self.points);
        let mut cost = self.cost(&positions, targets, &q, previous);
        let mut mu = 1e-3;
        let mut iterations = 0;
        let mut a = vec![0.0; n * n];
        let mut g = vec![0.0; n];
        let rotation = self.wrist_rotation();
        let origin = |q: &[f64]| match (
            self.wrist_index("wrist_tx"),
            self.wrist_index("wrist_ty"),
            self.wrist_index("wrist_tz"),
        ) {
            (Some(x), Some(y), Some(z)) => DVec3::new(q[x], q[y], q[z]),
            _ => DVec3::ZERO,
        };
        while iterations < self.options.max_iterations {
            iterations += 1;
            // The wrist's Euler joints are singular at gimbal lock; their three columns are
            // replaced by a world-frame rotation vector at the wrist, applied on the left.
            if let Some(columns) = rotation {
                let o = origin(&q);
                for (k, p) in positions.iter().enumerate() {
                    for (c, &i) in columns.iter().enumerate() {
                        let column = DVec3::AXES[c].cross(*p - o);
                        for r in 0..3 {
                            jacobian[(3 * k + r) * n + i] = column[r];
                        }
                    }
                }
            }
            a.iter_mut().for_each(|v| *v = 0.0);
            g.iter_mut().for_each(|v| *v = 0.0);
            for (k, (p, &h)) in positions.iter().zip(&self.human).enumerate() {
                let e = *p - targets[h] * s;
                let d = e.length();
                // IRLS weight of the Huber loss.
                let w = self.weights[k] * if d <= delta { 1.0 } else { delta / d };
                let rows = &jacobian[3 * k * n..3 * (k + 1) * n];
                for r in 0..3 {
                    let row = &rows[r * n..(r + 1) * n];
                    for i in 0..n {
                        if row[i] == 0.0 {
                            continue;
                        }
                        g[i] += w * row[i] * e[r];
                        for j in 0..n {
                            a[i * n + j] += w * row[i] * row[j];
                        }
                    }
                }
            }
            if let Some(prev) = previous {
                for i in 0..n {
                    if rotation.is_some_and(|r| r.contains(&i)) {
                        continue;
                    }
                    a[i * n + i] += self.options.temporal_weight;
                    g[i] += self.options.temporal_weight * (q[i] - prev[i]);
                }
            }
            // Active set: joints at a bound whose descent direction leaves the box.
            let free: Vec<usize> = (0..n)
                .filter(|&i| {
                    let (lo, hi) = self.limits[i];
                    !((q[i] <= lo && g[i] > 0.0) || (q[i] >= hi && g[i] < 0.0))
                })
                .collect();
            let m = free.len();
            if m == 0 {
                break;
            }
            let mut accepted = false;
            for _attempt in 0..8 {
                let mut reduced = vec![0.0; m * m];
                let mut rhs = vec![0.0; m];
                for (r, &i) in free.iter().enumerate() {
                    rhs[r] = -g[i];
                    for (c, &j) in free.iter().enumerate() {
                        reduced[r * m + c] = a[i * n + j];
                    }
                    reduced[r * m + r] += mu * (a[i * n + i] + 1e-9);
                }
                let Some(step) = solve_spd(&reduced, &rhs, 1e-12) else {
                    mu *= 10.0;
                    continue;
                };
                let mut candidate = q.clone();
                let mut omega = DVec3::ZERO;
                for (r, &i) in free.iter().enumerate() {
                    match rotation.and_then(|c| c.iter().position(|&x| x == i)) {
                        Some(axis) => omega[axis] = step[r],
                        None => {
                            let (lo, hi) = self.limits[i];
                            candidate[i] = (q[i] + step[r]).clamp(lo, hi);
                        }
                    }
                }
                if let (Some(columns), true) = (rotation, omega.length() > 0.0) {
                    let [rx, ry, rz] = columns;
                    let current = glam::DQuat::from_euler(glam::EulerRot::XYZ, q[rx], q[ry], q[rz]);
                    let turned = glam::DQuat::from_scaled_axis(omega) * current;
                    let (x, y, z) = turned.normalize().to_euler(glam::EulerRot::XYZ);
                    (candidate[rx], candidate[ry], candidate[rz]) = (x, y, z);
                }
                let (p_new, j_new) = self.model.points_jacobian(&candidate, &self.points);
                let c_new = self.cost(&p_new, targets, &candidate, previous);
                if c_new <= cost {
                    let moved = candidate.iter().zip(&q).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                    let improvement = cost - c_new;
                    (q, positions, jacobian, cost) = (candidate, p_new, j_new, c_new);
                    mu = (mu / 3.0).max(1e-9);
                    accepted = true;
                    if moved < self.options.step_tolerance || improvement < 1e-14 {
                        return Ok(self.finish(q, &positions, targets, iterations));
                    }
                    break;
                }
                mu *= 4.0;
            }
            if !accepted {
                break;
            }
        }
        Ok(self.finish(q, &positions, targets, iterations))
    }

    fn finish(&self, q: Vec<f64>, positions: &[DVec3], targets: &[DVec3; 21], iterations: usize) -> Solution {
        let s = self.options.scaling_factor;
        let errors = positions.iter().zip(&self.human).map(|(p, &h)| (*p - targets[h] * s).length()).collect();
        Solution { q, errors, iterations }
    }

    /// Solves a frame with no previous solution: from [`Self::initial`] at `q_rest` and from seven
    /// more starts with the fingers spread over their ranges and the wrist turned by up to 30°
    /// (fixed seeds), keeping the lowest cost: finger chains have local minima that warm starts
    /// avoid but a cold start can fall in.
    pub fn solve_first(&self, targets: &[DVec3; 21], q_rest: &[f64]) -> Result<Solution> {
        let base = self.initial(targets, q_rest);
        let wrist: Vec<usize> = WRIST_JOINTS.iter().filter_map(|n| self.wrist_index(n)).collect();
        let mut best: Option<(f64, Solution)> = None;
        for start_index in 0..8u64 {
            let mut start = base.clone();
            if start_index > 0 {
                let mut rng = crate::rng::Rng::new(start_index);
                let axis = DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize_or(DVec3::X);
                let turn = glam::DQuat::from_axis_angle(axis, 30f64.to_radians() * rng.next_f64());
                let wrist_pose = self.wrist_pose(&start);
                let turned = DAffine3::from_rotation_translation(
                    turn * wrist_pose.to_scale_rotation_translation().1,
                    wrist_pose.translation,
                );
                self.set_wrist(&mut start, &turned);
                for (i, v) in start.iter_mut().enumerate() {
                    let (lo, hi) = self.limits[i];
                    if !wrist.contains(&i) && lo.is_finite() && hi.is_finite() {
                        *v = lo + (hi - lo) * rng.next_f64();
                    }
                }
            }
            let solution = self.solve(targets, &start, None)?;
            let (positions, _) = self.model.points_jacobian(&solution.q, &self.points);
            let cost = self.cost(&positions, targets, &solution.q, None);
            if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                best = Some((cost, solution));
            }
        }
        Ok(best.expect("eight starts").1)
    }

    /// Solves a sequence, each frame warm-started from the previous one (the first by
    /// [`Self::solve_first`] from `q_rest`); frames without targets (`None`) keep the last
    /// solution and give `None`.
    pub fn solve_sequence(&self, frames: &[Option<[DVec3; 21]>], q_rest: &[f64]) -> Result<Vec<Option<Solution>>> {
        let mut previous: Option<Vec<f64>> = None;
        frames
            .iter()
            .map(|targets| {
                let Some(targets) = targets else { return Ok(None) };
                let solution = match &previous {
                    Some(q) => self.solve(targets, q, Some(q))?,
                    None => self.solve_first(targets, q_rest)?,
                };
                previous = Some(solution.q.clone());
                Ok(Some(solution))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests;
