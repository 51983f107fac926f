//! Levenberg–Marquardt inverse kinematics of hand models onto keypoint targets: retargeting
//! ([`crate::retarget`]) solves robot hands with it, reconstruction ([`crate::recon`]) fits the
//! human hand model with it.
//!
//! The three objectives of dex-retargeting (components.md §2) share one form,
//!
//! `Σ_k w_k · huber_δ(‖(p_task,k(q) − p_origin,k(q)) − t_k‖) + λ ‖q − q_prev‖²`
//!
//! over the 6-DoF floating wrist and the finger joints, with `q_prev` the previous frame's
//! solution (a temporal regulariser, `normal_delta` in dex-retargeting):
//!
//! * [`Mode::Position`] (what VideoManip uses): no origin; `t_k = s · x_k`, the human keypoint.
//! * [`Mode::Vector`]: robot vectors between link pairs against `s ·` the human vectors.
//! * [`Mode::DexPilot`]: fingertip pairs (thumb pairs first) and wrist→tip vectors; pairs whose
//!   human distance falls under `project_dist` become "projected" (released above `escape_dist`):
//!   their targets shrink to a tiny length along the human direction with a large weight, which
//!   makes robot pinches close when human pinches do.
//!
//! `crate::retarget::config` reads dex-retargeting's YAML configs into these modes. The solver is
//! Levenberg–Marquardt on the iteratively reweighted (Huber) least-squares problem, with analytic
//! Jacobians from one forward pass per iteration ([`RobotModel::points_jacobian`]) and box limits
//! by an active set: joints at a bound whose gradient pushes outward are frozen for the step, and
//! every step is clamped into the limits, so limits are never violated. Mimic joints are folded
//! into their sources by the Jacobian.

use glam::{DAffine3, DVec3};
use rayon::prelude::*;

use super::{Hand, RobotModel};
use crate::error::{Error, Result};
use crate::linalg::solve_spd;

/// Solver settings (dex-retargeting's names where they exist).
#[derive(Clone, Debug, PartialEq)]
pub struct RetargetOptions {
    /// Huber (smooth-L1) threshold, metres.
    pub huber_delta: f64,
    /// Human keypoints are scaled by this before matching (robot size / human size): vectors in
    /// vector and DexPilot modes, offsets from the human wrist in position mode.
    pub scaling_factor: f64,
    /// Weight of `‖q − q_prev‖²` (radians², metres² for the wrist translation).
    pub temporal_weight: f64,
    /// Most Levenberg–Marquardt iterations per frame.
    pub max_iterations: usize,
    /// Stop when a step changes no joint by more than this.
    pub step_tolerance: f64,
    /// Output low-pass filter per joint, `y ← y + α (x − y)` (1 = off).
    pub low_pass_alpha: f64,
    /// DexPilot: a pair is projected below this human distance, metres.
    pub project_dist: f64,
    /// DexPilot: … and released above this one, metres.
    pub escape_dist: f64,
    /// Whether the temporal term counts in the cost a step must lower (`true`), or only shapes
    /// the steps (`false`: dex-retargeting's behaviour, whose temporal term is in the gradient
    /// but not in the objective value, so that a frame follows the hand until the keypoint
    /// loss stops falling instead of settling where the regulariser balances it).
    pub temporal_in_cost: bool,
}

impl Default for RetargetOptions {
    fn default() -> Self {
        RetargetOptions {
            huber_delta: 0.02,
            scaling_factor: 1.0,
            temporal_weight: 1e-3,
            max_iterations: 40,
            step_tolerance: 1e-7,
            low_pass_alpha: 1.0,
            project_dist: 0.03,
            escape_dist: 0.05,
            temporal_in_cost: true,
        }
    }
}

/// The objective.
#[derive(Clone, Debug, PartialEq)]
pub enum Mode {
    /// Frame `k` to human keypoint `human[k]`.
    Position {
        /// Human keypoint index per frame.
        human: Vec<usize>,
    },
    /// Robot vectors `frame task − frame origin` to human vectors.
    Vector {
        /// `(origin frame, task frame, human origin, human task)` per vector.
        pairs: Vec<(usize, usize, usize, usize)>,
    },
    /// DexPilot: frame 0 is the wrist, then the fingertips, thumb first.
    DexPilot {
        /// Human keypoint of the wrist and of each fingertip, in the same order.
        human: Vec<usize>,
    },
}

/// One residual of a frame: `(p[task] − p[origin]) − target`, weighted.
#[derive(Clone, Copy, Debug)]
struct Term {
    task: usize,
    origin: Option<usize>,
    target: DVec3,
    weight: f64,
}

/// A solved frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Solution {
    /// Configuration (actuated joints, model order), within limits.
    pub q: Vec<f64>,
    /// Per residual term, its length `‖(p_task − p_origin) − t‖`, metres: in position mode one
    /// per robot frame, in the order of [`Retargeter::human_indices`].
    pub errors: Vec<f64>,
    /// Iterations used.
    pub iterations: usize,
}

/// Retargeting onto one model: its frames, the objective and the settings.
#[derive(Clone, Debug)]
pub struct Retargeter<'a> {
    pub(crate) model: &'a RobotModel,
    pub(crate) points: Vec<(usize, DVec3)>,
    /// Human keypoint per frame in position mode (the keypoint error report); empty otherwise.
    pub(crate) human: Vec<usize>,
    mode: Mode,
    limits: Vec<(f64, f64)>,
    /// Joints held at their start value (not optimised).
    frozen: Vec<bool>,
    /// Configuration indices of the floating wrist's joints (`None` without one).
    wrist: Option<[usize; 6]>,
    /// Settings.
    pub options: RetargetOptions,
}

/// DexPilot's per-pair projection state, carried from frame to frame (hysteresis).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PilotState {
    projected: Vec<bool>,
}

/// [`Retargeter::solve_sequence`] re-solves a frame from cold starts when its objective, as an
/// RMS residual, rises by more than this from the previous frame's, metres.
const JUMP_RMS: f64 = 1.5e-3;
/// … and every this many frames.
const RESTART_PERIOD: usize = 8;

/// What [`Retargeter::solve_sequence`] carries between frames besides the configuration: the
/// previous frame's objective and the frames since the last cold re-solve.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct SequenceMemory {
    cost: Option<f64>,
    since_restart: usize,
    restarts: u64,
}

fn huber(d: f64, delta: f64) -> f64 {
    if d <= delta { 0.5 * d * d } else { delta * (d - 0.5 * delta) }
}

impl<'a> Retargeter<'a> {
    /// Position retargeting: frames `points` (`(link, offset)`) matched to human keypoints
    /// `human`. Errors: mismatched lengths, no points, a link or keypoint index out of range.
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
        Self::with_mode(model, points, Mode::Position { human }, options)
    }

    /// Any objective over frames `points`. Errors: no points, a link, frame or keypoint index out
    /// of range, DexPilot without the wrist and two fingertips.
    pub fn with_mode(
        model: &'a RobotModel,
        points: Vec<(usize, DVec3)>,
        mode: Mode,
        options: RetargetOptions,
    ) -> Result<Self> {
        if points.is_empty() {
            return Err(Error::Empty { what: "keypoint map for retargeting".into() });
        }
        if let Some(&(link, _)) = points.iter().find(|(l, _)| *l >= model.links.len()) {
            return Err(Error::InvalidValue {
                what: format!("robot frame link {link}"),
                problem: format!("robot {:?} has {} links", model.name, model.links.len()),
            });
        }
        let (frames_used, humans): (Vec<usize>, Vec<usize>) = match &mode {
            Mode::Position { human } => ((0..human.len()).collect(), human.clone()),
            Mode::Vector { pairs } => {
                (pairs.iter().flat_map(|p| [p.0, p.1]).collect(), pairs.iter().flat_map(|p| [p.2, p.3]).collect())
            }
            Mode::DexPilot { human } => {
                if human.len() < 3 || human.len() != points.len() {
                    return Err(Error::InvalidValue {
                        what: "DexPilot frames".into(),
                        problem: format!(
                            "need the wrist and at least two fingertips, one human keypoint each; got {} frames and {} keypoints",
                            points.len(),
                            human.len()
                        ),
                    });
                }
                ((0..human.len()).collect(), human.clone())
            }
        };
        if frames_used.is_empty() {
            return Err(Error::Empty { what: "retargeting objective".into() });
        }
        if let Some(&f) = frames_used.iter().find(|&&f| f >= points.len()) {
            return Err(Error::InvalidValue {
                what: format!("robot frame {f}"),
                problem: format!("only {} frames", points.len()),
            });
        }
        if let Some(&k) = humans.iter().find(|&&k| k >= 21) {
            return Err(Error::InvalidValue { what: format!("human keypoint {k}"), problem: "is not 0..21".into() });
        }
        let limits = model.actuated_limits();
        let human = match &mode {
            Mode::Position { human } => human.clone(),
            _ => Vec::new(),
        };
        let frozen = vec![false; model.actuated_len()];
        let wrist = model.wrist_indices();
        Ok(Retargeter { model, points, human, mode, limits, frozen, wrist, options })
    }

    /// Every mapped keypoint of a robot hand (its `hand.toml`), position mode.
    pub fn for_hand(hand: &'a Hand, options: RetargetOptions) -> Result<Self> {
        let points = hand.keypoints.iter().map(|k| (k.link, k.offset)).collect();
        let human = hand.keypoints.iter().map(|k| k.index).collect();
        Self::new(&hand.model, points, human, options)
    }

    /// Optimise only the joints named in `names` (dex-retargeting's `target_joint_names`) and the
    /// floating wrist; the others keep their start values. Errors: a name the model lacks.
    pub fn restrict_to(&mut self, names: &[String]) -> Result<()> {
        let actuated = self.model.actuated_names();
        for name in names {
            if !actuated.contains(&name.as_str()) {
                return Err(Error::InvalidValue {
                    what: format!("target joint {name:?}"),
                    problem: format!(
                        "robot {:?} has no such actuated joint ({})",
                        self.model.name,
                        actuated.join(", ")
                    ),
                });
            }
        }
        self.frozen = actuated.iter().map(|n| !names.iter().any(|m| m == n) && !n.starts_with("wrist_")).collect();
        Ok(())
    }

    /// Drop the joint limits (dex-retargeting's `has_joint_limits: false`).
    pub fn without_limits(&mut self) {
        self.limits = vec![(f64::NEG_INFINITY, f64::INFINITY); self.limits.len()];
    }

    /// The objective.
    pub fn mode(&self) -> &Mode {
        &self.mode
    }

    /// The model being solved for.
    pub fn model(&self) -> &RobotModel {
        self.model
    }

    /// Human keypoint of each robot frame in position mode (empty in the other modes).
    pub fn human_indices(&self) -> &[usize] {
        &self.human
    }

    /// The residual terms of one frame for `targets`, updating DexPilot's projection `state`.
    fn terms(&self, targets: &[DVec3; 21], state: &mut PilotState) -> Vec<Term> {
        let s = self.options.scaling_factor;
        match &self.mode {
            // Scaled about the human wrist, so that s resizes the hand and does not move it.
            Mode::Position { human } => human
                .iter()
                .enumerate()
                .map(|(k, &h)| Term {
                    task: k,
                    origin: None,
                    target: targets[0] + (targets[h] - targets[0]) * s,
                    weight: 1.0,
                })
                .collect(),
            Mode::Vector { pairs } => pairs
                .iter()
                .map(|&(o, t, ho, ht)| Term {
                    task: t,
                    origin: Some(o),
                    target: (targets[ht] - targets[ho]) * s,
                    weight: 1.0,
                })
                .collect(),
            Mode::DexPilot { human } => {
                let tips = human.len() - 1;
                // Pairs of fingertip frames (frame 0 is the wrist, frame 1 the thumb): thumb
                // pairs come first.
                let mut pairs = Vec::new();
                for i in 1..=tips {
                    for j in i + 1..=tips {
                        pairs.push((i, j));
                    }
                }
                if state.projected.len() != pairs.len() {
                    state.projected = vec![false; pairs.len()];
                }
                let distance = |(i, j): (usize, usize)| (targets[human[j]] - targets[human[i]]).length();
                for k in 0..pairs.len() {
                    let (pair, d) = (pairs[k], distance(pairs[k]));
                    let mut projected =
                        if state.projected[k] { d < self.options.escape_dist } else { d < self.options.project_dist };
                    if pair.0 != 1 {
                        // Finger pairs only while both fingers pinch the thumb too.
                        let with_thumb =
                            |f: usize| pairs.iter().position(|&p| p == (1, f)).is_some_and(|q| state.projected[q]);
                        projected &= with_thumb(pair.0) && with_thumb(pair.1) && d <= self.options.project_dist;
                    }
                    state.projected[k] = projected;
                }
                let mut terms: Vec<Term> = pairs
                    .iter()
                    .zip(&state.projected)
                    .map(|(&(i, j), &projected)| {
                        let human_vector = targets[human[j]] - targets[human[i]];
                        let thumb = i == 1;
                        let (target, weight) = if projected {
                            let eta = if thumb { 1e-4 } else { 3e-2 };
                            (human_vector.normalize_or_zero() * eta, if thumb { 200.0 } else { 400.0 })
                        } else {
                            (human_vector * s, 1.0)
                        };
                        Term { task: j, origin: Some(i), target, weight }
                    })
                    .collect();
                let wrist_weight = (pairs.len() + tips) as f64;
                terms.extend((1..=tips).map(|f| Term {
                    task: f,
                    origin: Some(0),
                    target: (targets[human[f]] - targets[human[0]]) * s,
                    weight: wrist_weight,
                }));
                terms
            }
        }
    }

    fn residual(positions: &[DVec3], term: &Term) -> DVec3 {
        positions[term.task] - term.origin.map_or(DVec3::ZERO, |o| positions[o]) - term.target
    }

    fn cost(&self, positions: &[DVec3], terms: &[Term], q: &[f64], previous: Option<&[f64]>) -> f64 {
        let lengths = terms.iter().map(|t| Self::residual(positions, t).length());
        self.cost_of_lengths(lengths, terms, q, previous)
    }

    /// [`Self::cost`] of a solved frame from its residual lengths (`Solution::errors`, in
    /// `terms` order): no kinematics needed.
    fn solution_cost(&self, solution: &Solution, terms: &[Term], previous: Option<&[f64]>) -> f64 {
        self.cost_of_lengths(solution.errors.iter().copied(), terms, &solution.q, previous)
    }

    fn cost_of_lengths(
        &self,
        lengths: impl Iterator<Item = f64>,
        terms: &[Term],
        q: &[f64],
        previous: Option<&[f64]>,
    ) -> f64 {
        let mut cost: f64 = terms.iter().zip(lengths).map(|(t, d)| t.weight * huber(d, self.options.huber_delta)).sum();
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

    /// A configuration with the wrist placed by a rigid fit at `q_rest`: the first frame's start.
    ///
    /// In position mode the model's palm frames (wrist and finger bases the map has) are fitted
    /// to their targets, or every mapped frame where fewer than three are palm frames
    /// (dex-retargeting's configs map fingertips and DIPs only); the fingers' rest pose then
    /// biases the fit, but it turns and places the wrist near the hand, where a start at the
    /// rest pose can lie half a metre and a half turn away. In vector and DexPilot modes, which
    /// see no translation, the wrist is turned by the rotation that best takes the robot's
    /// vectors at rest onto the target vectors.
    pub fn initial(&self, targets: &[DVec3; 21], q_rest: &[f64]) -> Vec<f64> {
        let mut q = q_rest.to_vec();
        if self.wrist.is_none() {
            return q;
        }
        let palm = [0usize, 1, 5, 9, 13, 17];
        let (positions, _) = self.model.points_jacobian(q_rest, &self.points);
        let current = self.wrist_pose(q_rest);
        if !self.human.is_empty() {
            let s = self.options.scaling_factor;
            let all: Vec<(DVec3, DVec3)> = self
                .human
                .iter()
                .zip(&positions)
                .map(|(&h, &p)| (p, targets[0] + (targets[h] - targets[0]) * s))
                .collect();
            let in_palm: Vec<(DVec3, DVec3)> =
                self.human.iter().zip(&all).filter(|(h, _)| palm.contains(h)).map(|(_, pair)| *pair).collect();
            let pairs = if in_palm.len() >= 3 { in_palm } else { all };
            if pairs.len() >= 3 {
                let (a, b): (Vec<DVec3>, Vec<DVec3>) = pairs.into_iter().unzip();
                let motion = crate::geom::rigid_fit(&a, &b);
                self.set_wrist(&mut q, &(motion * current));
            }
            return q;
        }
        // Vector-like objectives: each term's robot vector at rest and its target, both with
        // their negatives so that the fit's centroids are zero and it is a pure rotation.
        let mut a = Vec::new();
        let mut b = Vec::new();
        for term in &self.terms(targets, &mut PilotState::default()) {
            let robot = positions[term.task] - term.origin.map_or(DVec3::ZERO, |o| positions[o]);
            if robot.length() > 1e-6 && term.target.length() > 1e-6 {
                a.extend([robot, -robot]);
                b.extend([term.target, -term.target]);
            }
        }
        if a.len() >= 4 {
            let turn = crate::geom::rigid_fit(&a, &b).matrix3;
            let origin = current.translation;
            let turned = DAffine3 { matrix3: turn * current.matrix3, translation: origin };
            self.set_wrist(&mut q, &turned);
        }
        q
    }

    /// Configuration indices of the wrist's three rotation joints, if the model has a floating
    /// wrist.
    fn wrist_rotation(&self) -> Option<[usize; 3]> {
        self.wrist.map(|w| [w[3], w[4], w[5]])
    }

    /// `world_T_root` of the floating wrist in `q` (identity without one).
    fn wrist_pose(&self, q: &[f64]) -> DAffine3 {
        self.wrist.map_or(DAffine3::IDENTITY, |w| crate::robot::wrist_pose(w.map(|i| q[i])))
    }

    fn set_wrist(&self, q: &mut [f64], pose: &DAffine3) {
        if let Some(w) = self.wrist {
            for (i, value) in w.into_iter().zip(crate::robot::wrist_values(pose)) {
                q[i] = value;
            }
        }
    }

    /// Solves one frame from `start` (the previous frame's solution, or [`Self::initial`]), with the
    /// temporal regulariser towards `previous` if given. Errors: a non-finite target or start.
    pub fn solve(&self, targets: &[DVec3; 21], start: &[f64], previous: Option<&[f64]>) -> Result<Solution> {
        self.solve_with_state(targets, start, previous, &mut PilotState::default())
    }

    /// [`Self::solve`] carrying DexPilot's projection state from the previous frame.
    pub fn solve_with_state(
        &self,
        targets: &[DVec3; 21],
        start: &[f64],
        previous: Option<&[f64]>,
        state: &mut PilotState,
    ) -> Result<Solution> {
        let n = self.model.actuated_len();
        if start.len() != n {
            return Err(Error::ShapeMismatch { what: "start configuration".into(), expected: n, got: start.len() });
        }
        let wrist_needed = matches!(self.mode, Mode::Position { .. }) && self.options.scaling_factor != 1.0;
        if let Some(h) =
            (0..21).find(|&h| !targets[h].is_finite() && (self.uses_keypoint(h) || (h == 0 && wrist_needed)))
        {
            return Err(Error::InvalidValue {
                what: format!("human keypoint {h}"),
                problem: format!("{} is not finite", targets[h]),
            });
        }
        if start.iter().any(|v| !v.is_finite()) || previous.is_some_and(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(Error::InvalidValue { what: "start configuration".into(), problem: "is not finite".into() });
        }
        let terms = self.terms(targets, state);
        let delta = self.options.huber_delta;
        let mut q: Vec<f64> = start.iter().zip(&self.limits).map(|(v, (lo, hi))| v.clamp(*lo, *hi)).collect();
        let (mut positions, mut jacobian) = self.model.points_jacobian(&q, &self.points);
        // The cost steps must lower: with or without the temporal term (see `temporal_in_cost`).
        let counted = if self.options.temporal_in_cost { previous } else { None };
        let mut cost = self.cost(&positions, &terms, &q, counted);
        let mut mu = 1e-3;
        let mut iterations = 0;
        let mut a = vec![0.0; n * n];
        let mut g = vec![0.0; n];
        let mut row = vec![0.0; n];
        let rotation = self.wrist_rotation();
        let origin = |q: &[f64]| self.wrist.map_or(DVec3::ZERO, |w| DVec3::new(q[w[0]], q[w[1]], q[w[2]]));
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
            for term in &terms {
                let e = Self::residual(&positions, term);
                let d = e.length();
                // IRLS weight of the Huber loss.
                let w = term.weight * if d <= delta { 1.0 } else { delta / d };
                for r in 0..3 {
                    let task = &jacobian[(3 * term.task + r) * n..(3 * term.task + r + 1) * n];
                    row.copy_from_slice(task);
                    if let Some(o) = term.origin {
                        for (x, y) in row.iter_mut().zip(&jacobian[(3 * o + r) * n..(3 * o + r + 1) * n]) {
                            *x -= y;
                        }
                    }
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
            // Active set: frozen joints, and joints at a bound whose descent leaves the box.
            let free: Vec<usize> = (0..n)
                .filter(|&i| {
                    let (lo, hi) = self.limits[i];
                    !self.frozen[i] && !((q[i] <= lo && g[i] > 0.0) || (q[i] >= hi && g[i] < 0.0))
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
                if let (Some([rx, ry, rz]), true) = (rotation, omega.length() > 0.0) {
                    let current = glam::DQuat::from_euler(glam::EulerRot::XYZ, q[rx], q[ry], q[rz]);
                    let turned = (glam::DQuat::from_scaled_axis(omega) * current).normalize();
                    (candidate[rx], candidate[ry], candidate[rz]) = turned.to_euler(glam::EulerRot::XYZ);
                }
                let (p_new, j_new) = self.model.points_jacobian(&candidate, &self.points);
                let c_new = self.cost(&p_new, &terms, &candidate, counted);
                if c_new <= cost {
                    let moved = candidate.iter().zip(&q).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                    let improvement = cost - c_new;
                    (q, positions, jacobian, cost) = (candidate, p_new, j_new, c_new);
                    mu = (mu / 3.0).max(1e-9);
                    accepted = true;
                    if moved < self.options.step_tolerance || improvement < 1e-14 {
                        return Ok(self.finish(q, &positions, &terms, iterations));
                    }
                    break;
                }
                mu *= 4.0;
            }
            if !accepted {
                break;
            }
        }
        Ok(self.finish(q, &positions, &terms, iterations))
    }

    fn uses_keypoint(&self, h: usize) -> bool {
        match &self.mode {
            Mode::Position { human } | Mode::DexPilot { human } => human.contains(&h),
            Mode::Vector { pairs } => pairs.iter().any(|p| p.2 == h || p.3 == h),
        }
    }

    fn finish(&self, q: Vec<f64>, positions: &[DVec3], terms: &[Term], iterations: usize) -> Solution {
        let errors = terms.iter().map(|t| Self::residual(positions, t).length()).collect();
        Solution { q, errors, iterations }
    }

    /// Solves a frame with no previous solution: from [`Self::initial`] at `q_rest` and from seven
    /// more starts with the fingers spread over their ranges and the wrist turned by up to 30°
    /// (fixed seeds), keeping the lowest cost: finger chains have local minima that warm starts
    /// avoid but a cold start can fall in.
    pub fn solve_first(&self, targets: &[DVec3; 21], q_rest: &[f64]) -> Result<Solution> {
        self.solve_first_with_state(targets, q_rest, &mut PilotState::default())
    }

    fn solve_first_with_state(
        &self,
        targets: &[DVec3; 21],
        q_rest: &[f64],
        state: &mut PilotState,
    ) -> Result<Solution> {
        self.solve_from_starts(targets, q_rest, 8, state)
    }

    /// [`Self::solve_first`] with `starts` starts (the first from [`Self::initial`]), the lowest
    /// objective kept.
    pub(crate) fn solve_from_starts(
        &self,
        targets: &[DVec3; 21],
        q_rest: &[f64],
        starts: u64,
        state: &mut PilotState,
    ) -> Result<Solution> {
        let indices: Vec<u64> = (0..starts.max(1)).collect();
        self.solve_from_start_indices(targets, q_rest, &indices, state)
    }

    /// [`Self::solve_from_starts`] over the starts `indices`: 0 is [`Self::initial`] at
    /// `q_rest`, `k > 0` the same with the fingers spread at random and the wrist turned by up
    /// to 30° (seed `k`).
    fn solve_from_start_indices(
        &self,
        targets: &[DVec3; 21],
        q_rest: &[f64],
        indices: &[u64],
        state: &mut PilotState,
    ) -> Result<Solution> {
        let base = self.initial(targets, q_rest);
        let wrist: Vec<usize> = self.wrist.map_or(Vec::new(), |w| w.to_vec());
        let mut best: Option<(f64, Solution, PilotState)> = None;
        for &start_index in indices {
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
                    if !wrist.contains(&i) && !self.frozen[i] && lo.is_finite() && hi.is_finite() {
                        *v = lo + (hi - lo) * rng.next_f64();
                    }
                }
            }
            let mut trial_state = state.clone();
            let solution = self.solve_with_state(targets, &start, None, &mut trial_state)?;
            let (positions, _) = self.model.points_jacobian(&solution.q, &self.points);
            let terms = self.terms(targets, &mut trial_state.clone());
            let cost = self.cost(&positions, &terms, &solution.q, None);
            if best.as_ref().is_none_or(|(c, _, _)| cost < *c) {
                best = Some((cost, solution, trial_state));
            }
        }
        let (_, solution, final_state) = best.expect("at least one start");
        *state = final_state;
        Ok(solution)
    }

    /// Solves a sequence, each frame warm-started from the previous one (the first by
    /// [`Self::solve_first`] from `q_rest`), the low-pass filter applied to the output; frames
    /// without targets (`None`) give `None` and the next frame goes on from the last solution.
    pub fn solve_sequence(&self, frames: &[Option<[DVec3; 21]>], q_rest: &[f64]) -> Result<Vec<Option<Solution>>> {
        let mut previous: Option<Vec<f64>> = None;
        let mut filtered: Option<Vec<f64>> = None;
        let mut state = PilotState::default();
        let alpha = self.options.low_pass_alpha;
        let mut memory = SequenceMemory::default();
        frames
            .iter()
            .map(|targets| {
                let Some(targets) = targets else { return Ok(None) };
                let mut solution = self.sequence_step(targets, previous.as_deref(), q_rest, &mut state, &mut memory)?;
                previous = Some(solution.q.clone());
                if alpha < 1.0 {
                    let y = match filtered.take() {
                        Some(y) => y.iter().zip(&solution.q).map(|(y, x)| y + alpha * (x - y)).collect(),
                        None => solution.q.clone(),
                    };
                    solution.q = y.clone();
                    filtered = Some(y);
                }
                Ok(Some(solution))
            })
            .collect()
    }

    /// One frame of [`Self::solve_sequence`]: warm-started from `previous` with the temporal
    /// regulariser (cold, [`Self::solve_first`], on the first frame).
    ///
    /// A warm start follows the hand into whatever basin the motion leads it; a fast motion can
    /// leave it in a worse one (a finger folded the wrong way, the thumb on the far side of a
    /// fingertip) where it stays as long as the hand holds still — measured on the real LEAP,
    /// 45 mm worse than a cold solve for 20 frames. So when the warm objective, as an RMS
    /// residual, rises by more than [`JUMP_RMS`] from the previous frame's, the frame is also
    /// solved from two cold starts (the previous frame's fingers with the wrist fitted again,
    /// and fingers spread at random) and the better kept:
    /// by the cost steps lower ([`RetargetOptions::temporal_in_cost`]: with the temporal term,
    /// or without it as dex-retargeting). A basin can also be left slowly, by a millimetre a
    /// frame, so one spread start is also tried every [`RESTART_PERIOD`] frames. `memory`
    /// carries the objective and the frames since the last re-solve.
    pub(crate) fn sequence_step(
        &self,
        targets: &[DVec3; 21],
        previous: Option<&[f64]>,
        q_rest: &[f64],
        state: &mut PilotState,
        memory: &mut SequenceMemory,
    ) -> Result<Solution> {
        // The frame's terms, as every solve below sees them (DexPilot's state before the frame).
        let before = state.clone();
        let terms = self.terms(targets, &mut before.clone());
        let Some(q_previous) = previous else {
            let solution = self.solve_first_with_state(targets, q_rest, state)?;
            *memory =
                SequenceMemory { cost: Some(self.solution_cost(&solution, &terms, None)), ..SequenceMemory::default() };
            return Ok(solution);
        };
        let warm = self.solve_with_state(targets, q_previous, Some(q_previous), state)?;
        let warm_cost = self.solution_cost(&warm, &terms, None);
        // The objective as an RMS residual (the Huber loss is d² / 2 below its threshold).
        let weights: f64 = terms.iter().map(|t| t.weight).sum();
        let rms = |cost: f64| (2.0 * cost / weights.max(f64::MIN_POSITIVE)).sqrt();
        let jumped = memory.cost.is_some_and(|c| rms(warm_cost) > rms(c) + JUMP_RMS);
        memory.cost = Some(warm_cost);
        memory.since_restart += 1;
        // A basin can also be left slowly, a millimetre a frame: look again every few frames.
        if !jumped && memory.since_restart < RESTART_PERIOD {
            return Ok(warm);
        }
        memory.since_restart = 0;
        let mut cold_state = before;
        // A jump: the wrist fitted again and one spread start; a periodic look: one spread start,
        // a different one each time (seeds 1–7 in turn).
        memory.restarts += 1;
        let spread = 1 + memory.restarts % 7;
        let indices: &[u64] = if jumped { &[0, spread] } else { &[spread] };
        let cold = self.solve_from_start_indices(targets, q_previous, indices, &mut cold_state)?;
        let counted = if self.options.temporal_in_cost { Some(q_previous) } else { None };
        if self.solution_cost(&cold, &terms, counted) < self.solution_cost(&warm, &terms, counted) {
            *state = cold_state;
            memory.cost = Some(self.solution_cost(&cold, &terms, None));
            return Ok(cold);
        }
        Ok(warm)
    }

    /// The objective (no temporal term) of `solution` on `targets` with DexPilot state `state`,
    /// and the terms' total weight.
    pub(crate) fn objective(&self, solution: &Solution, targets: &[DVec3; 21], state: &PilotState) -> (f64, f64) {
        let terms = self.terms(targets, &mut state.clone());
        (self.solution_cost(solution, &terms, None), terms.iter().map(|t| t.weight).sum())
    }

    /// Many independent sequences at once, one thread per sequence (rayon): the per-frame solve
    /// is a small dense problem, so sequences are the parallel grain.
    pub fn solve_batch(
        &self,
        sequences: &[Vec<Option<[DVec3; 21]>>],
        q_rest: &[f64],
    ) -> Result<Vec<Vec<Option<Solution>>>> {
        sequences.par_iter().map(|frames| self.solve_sequence(frames, q_rest)).collect()
    }
}
