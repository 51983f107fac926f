//! ContactOpt for many grasps at once around the contact kernel: every restart of every grasp
//! steps in lockstep, and each iteration's nearest-point searches (every hand point's nearest
//! object sample, every sample's nearest hand point, for all runs) are one dispatch of
//! `shaders/contact.wgsl` ([`crate::kernels::contact::contact_maps`], brute force over each pair).
//!
//! The kernel only picks the nearest points. The loss and its gradient are then computed on the
//! CPU from those pairs, in `f64`, with the same terms and the same 3 cm reaches as the CPU path
//! ([`super::ContactProblem`]'s fields): where the two searches pick the same points (everywhere
//! but between equidistant points) the losses are the same, and so are the refinements. What a
//! GPU buys is the search, which is all but a few percent of the work once it is brute force.

use glam::{DVec3, Vec3};

use super::loss::configuration_gradient;
use super::terms::{PairTerms, TermWeights, no_contact_total};
use super::{Adam, ContactOptOptions, ContactOptResult, ContactProblem, check_finite, restart_start};
use crate::Backend;
use crate::error::{Error, Result};
use crate::kernels::contact::{ContactMaps, ContactSet, contact_maps};
use crate::rng::Rng;

/// Loss and gradient of `problems[r]` at `qs[r]` for every `r`: on a GPU, the nearest-point
/// searches of all of them in one dispatch of the contact kernel; on [`Backend::Cpu`], the
/// nearest-point fields of [`super::optimize`], in parallel. Shapes as [`super::optimize`]; a
/// problem that fails validation fails the whole batch.
pub fn evaluate_batch(
    backend: &Backend,
    problems: &[ContactProblem],
    qs: &[Vec<f64>],
    options: &ContactOptOptions,
) -> Result<Vec<(f64, Vec<f64>)>> {
    if problems.len() != qs.len() {
        return Err(Error::ShapeMismatch { what: "configurations".into(), expected: problems.len(), got: qs.len() });
    }
    for (problem, q) in problems.iter().zip(qs) {
        problem.prepare(q)?;
    }
    evaluate_prepared(backend, problems, qs, options)
}

/// [`evaluate_batch`] on problems already validated (the optimiser's runs, every iteration).
fn evaluate_prepared(
    backend: &Backend,
    problems: &[ContactProblem],
    qs: &[Vec<f64>],
    options: &ContactOptOptions,
) -> Result<Vec<(f64, Vec<f64>)>> {
    use rayon::prelude::*;
    if matches!(backend, Backend::Cpu) {
        return Ok(problems
            .par_iter()
            .zip(qs)
            .map(|(problem, q)| {
                let mut gradient = vec![0.0; q.len()];
                let measures = problem.evaluate(q, options, Some(&mut gradient), false, &mut Default::default());
                (measures.loss, gradient)
            })
            .collect());
    }
    let placed: Vec<Placed> = problems.par_iter().zip(qs).map(|(p, q)| Placed::new(p, q)).collect();
    let mut set = ContactSet::new();
    for (problem, placed) in problems.iter().zip(&placed) {
        let hand: Vec<Vec3> = placed.positions.iter().map(|p| p.as_vec3()).collect();
        let samples = &problem.object.surface.points;
        let positions: Vec<Vec3> = samples.iter().map(|s| s.position).collect();
        let normals: Vec<Vec3> = samples.iter().map(|s| s.normal).collect();
        set.push(&hand, &positions, &normals)?;
    }
    let maps = contact_maps(backend, &set, &options.model)?;
    Ok(problems
        .par_iter()
        .zip(&placed)
        .enumerate()
        .map(|(pair, (problem, placed))| problem.loss_from_maps(options, placed, &set, &maps, pair))
        .collect())
}

/// A configuration's link poses and hand points, in the object frame.
struct Placed {
    poses: Vec<glam::DAffine3>,
    positions: Vec<DVec3>,
}

impl Placed {
    fn new(problem: &ContactProblem, q: &[f64]) -> Placed {
        let object_T_world = problem.world_T_object.inverse();
        let poses: Vec<_> = problem.hand.model.forward(q).into_iter().map(|p| object_T_world * p).collect();
        let positions = problem
            .hand
            .points
            .iter()
            .map(|p| poses[p.link as usize].transform_point3(Vec3::from(p.position).as_dvec3()))
            .collect();
        Placed { poses, positions }
    }
}

impl ContactProblem<'_> {
    /// The loss and configuration gradient of pair `pair` of `set`, from the kernel's nearest
    /// points in `maps`, cut at the CPU path's reaches.
    fn loss_from_maps(
        &self,
        options: &ContactOptOptions,
        placed: &Placed,
        set: &ContactSet,
        maps: &ContactMaps,
        pair: usize,
    ) -> (f64, Vec<f64>) {
        let span = set.span(pair);
        let hand = &maps.hand[span.hand_first as usize..(span.hand_first + span.hand_count) as usize];
        let object = &maps.object[span.object_first as usize..(span.object_first + span.object_count) as usize];
        let weights = TermWeights::new(self, options);
        let mut grad_points = vec![DVec3::ZERO; placed.positions.len()];
        let mut terms = PairTerms::default();
        let mut loss = no_contact_total(self, options, &weights);
        for (k, result) in hand.iter().enumerate() {
            if result.distance <= super::loss::REACH_HAND {
                terms.push_hand(k, result.nearest as usize, self.hand_targets[k]);
            }
        }
        for (i, result) in object.iter().enumerate() {
            if result.distance <= super::loss::REACH_OBJECT {
                terms.push_object(i, result.nearest as usize, self.object_targets[i]);
            }
        }
        loss += terms.evaluate(self, options, &weights, &placed.positions, &mut grad_points);
        let mut gradient = vec![0.0; self.hand.model.actuated_len()];
        configuration_gradient(self.hand, &placed.poses, &placed.positions, &grad_points, None, &mut gradient);
        (loss, gradient)
    }
}

/// [`super::optimize`] for many grasps on `backend`. On a GPU every restart of every grasp
/// steps in lockstep, one [`evaluate_batch`] per iteration: on a GPU, one dispatch of the contact kernel per
/// iteration for the whole batch. Restart starts, Adam and the choice of restart are those of
/// [`super::optimize`] (grasp `g` seeded `seed + g`); before and after are measured on the CPU.
/// On [`Backend::Cpu`] each grasp runs [`super::optimize`] as its own rayon task: what a batched
/// run over a grasp dataset calls.
///
/// Results are in input order, each its own `Result` (a grasp that fails validation, or whose
/// loss turns non-finite, does not stop the others); a failed dispatch fails the batch.
pub fn optimize_batch(
    backend: &Backend,
    problems: &[ContactProblem],
    q0: &[Vec<f64>],
    options: &ContactOptOptions,
    seed: u64,
) -> Result<Vec<Result<ContactOptResult>>> {
    if matches!(backend, Backend::Cpu) {
        return super::optimize_batch_cpu(problems, q0, options, seed);
    }
    if problems.len() != q0.len() {
        return Err(Error::ShapeMismatch {
            what: "grasp configurations".into(),
            expected: problems.len(),
            got: q0.len(),
        });
    }
    /// One restart of one grasp.
    struct Run {
        grasp: usize,
        restart: usize,
        q: Vec<f64>,
        adam: Adam,
    }
    let mut failed: Vec<Option<Error>> = (0..problems.len()).map(|_| None).collect();
    let mut runs = Vec::new();
    let mut wrists = vec![[0usize; 6]; problems.len()];
    for (g, (problem, q)) in problems.iter().zip(q0).enumerate() {
        match problem.prepare(q) {
            Err(e) => failed[g] = Some(e),
            Ok(wrist) => {
                wrists[g] = wrist;
                let mut rng = Rng::new(seed + g as u64);
                for restart in 0..options.restarts.max(1) {
                    let start = restart_start(q, wrist, restart, options, &mut rng);
                    runs.push(Run { grasp: g, restart, adam: Adam::new(start.len()), q: start });
                }
            }
        }
    }
    let limits: Vec<Vec<(f64, f64)>> = problems.iter().map(|p| p.hand.model.actuated_limits()).collect();
    for step in 1..=options.iterations {
        runs.retain(|run| failed[run.grasp].is_none());
        if runs.is_empty() {
            break;
        }
        let batch: Vec<ContactProblem> = runs.iter().map(|run| problems[run.grasp]).collect();
        let qs: Vec<Vec<f64>> = runs.iter().map(|run| run.q.clone()).collect();
        let evaluated = evaluate_prepared(backend, &batch, &qs, options)?;
        for (run, (loss, gradient)) in runs.iter_mut().zip(evaluated) {
            if failed[run.grasp].is_some() {
                continue;
            }
            match check_finite(loss, &gradient, run.restart, step) {
                Err(e) => failed[run.grasp] = Some(e),
                Ok(()) => run.adam.step(&mut run.q, &gradient, options, wrists[run.grasp], &limits[run.grasp]),
            }
        }
    }
    let mut finals: Vec<Vec<Vec<f64>>> = vec![Vec::new(); problems.len()];
    for run in runs {
        finals[run.grasp].push(run.q);
    }
    use rayon::prelude::*;
    Ok(problems
        .par_iter()
        .zip(q0)
        .zip(finals)
        .zip(failed)
        .map(|(((problem, q0), finals), failed)| {
            if let Some(e) = failed {
                return Err(e);
            }
            let mut ws = super::loss::Workspace::default();
            let before = problem.evaluate(q0, options, None, true, &mut ws);
            Ok(problem.best_of(finals, before, options, &mut ws))
        })
        .collect())
}
