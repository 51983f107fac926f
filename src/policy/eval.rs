//! A trained policy in closed loop on its task: episodes from new placements rolled out
//! together ([`super::rollout`]), each action chunk one batched DDIM prediction, and the task's
//! success tests on each episode.

use serde::Serialize;

use super::diffusion::Ddim;
use super::model::Policy;
use super::rollout::{Episode, Observations, Scene};
use crate::Backend;
use crate::demogen::task::Task;
use crate::demogen::{ActionForm, Placement, Planner, Source, action_width, state_width};
use crate::error::{Error, Result};
use crate::kernels::dp3::{ChunkInputs, Dp3Predictor, Schedule};
use crate::rng::Rng;

/// One evaluated episode.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct EvalRow {
    /// The placement's translation of the grasped object and of the target (world, m).
    pub object_shift: [f64; 3],
    /// The target's.
    pub target_shift: [f64; 3],
    /// Whether the task was done.
    pub done: bool,
    /// What the tests measured.
    pub measured: Vec<String>,
}

/// What [`evaluate`] found.
#[derive(Clone, Debug)]
pub struct Evaluation {
    /// One row per placement.
    pub rows: Vec<EvalRow>,
    /// The episodes.
    pub episodes: Vec<Episode>,
    /// The source frame they started at.
    pub start: usize,
    /// Frames rolled out.
    pub frames: usize,
    /// Seconds of the whole evaluation and of the policy's predictions in it.
    pub seconds: [f64; 2],
}

impl Evaluation {
    /// Episodes that did the task.
    pub fn successes(&self) -> usize {
        self.rows.iter().filter(|r| r.done).count()
    }
}

/// Checks that `policy` can act in `source`'s scene with `form` actions: the same state and
/// action widths and points per cloud. Errors say which differs (a policy for another hand, or
/// trained on another action form or cloud size).
pub fn check_fits(policy: &Policy, source: &Source, form: ActionForm, points: usize) -> Result<()> {
    let config = &policy.info.config;
    let (state, action) = (state_width(source), action_width(source, form));
    if config.state_dim != state || config.action_dim != action || policy.info.points != points {
        return Err(Error::InvalidValue {
            what: format!("policy trained on {:?}", policy.info.dataset),
            problem: format!(
                "takes state {} / actions {} / {} points; the scene ({} hand, {form:?} actions) has {state} / {action} / {points}: a policy for another hand or action space",
                config.state_dim, config.action_dim, policy.info.points, source.model.name
            ),
        });
    }
    Ok(())
}

/// The policy as a rollout closure: observations normalised with its training limits, one
/// batched DDIM chunk on `predictor` (the policy's network on the engine's kernels; noise from
/// `rng`, drawn as `crate::policy::train::predict` draws it), actions back in world units.
pub fn act(
    policy: &Policy,
    predictor: &Dp3Predictor,
    schedule: &Schedule,
    rng: &mut Rng,
    observations: &Observations,
) -> Result<Vec<f32>> {
    let info = &policy.info;
    let Observations { batch, points, .. } = *observations;
    let mut clouds = observations.clouds.clone();
    let mut states = observations.states.clone();
    info.normalizers.points.apply(&mut clouds);
    info.normalizers.state.apply(&mut states);
    let horizon = info.steps.horizon;
    let noise: Vec<f32> = (0..batch * horizon * info.config.action_dim).map(|_| rng.normal() as f32).collect();
    let inputs = ChunkInputs { batch, points, horizon, clouds: &clouds, states: &states, noise: &noise };
    let mut actions = predictor.predict(schedule, &inputs)?;
    info.normalizers.action.invert(&mut actions);
    Ok(actions)
}

/// Where a policy's chunks run: on a hardware GPU the engine's shaders, elsewhere (a software
/// adapter included, slower than the CPU twin) the CPU twin.
pub fn predictor(policy: &Policy, backend: &Backend) -> Result<Dp3Predictor> {
    Dp3Predictor::new(&predictor_backend(backend), &policy.net.weights()?)
}

/// [`predictor`]'s choice of backend for `backend`.
pub fn predictor_backend(backend: &Backend) -> Backend {
    match backend {
        Backend::Gpu(ctx) if !ctx.is_software() => backend.clone(),
        _ => Backend::Cpu,
    }
}

/// Rolls `policy` out from every placement of `placements` (starts as [`Scene::starts`] with
/// `planner`) for the source's remaining frames, all episodes together, and checks `task` on
/// each; the chunks run on [`predictor`]'s choice for `backend`. Errors: a policy that does not
/// fit the scene ([`check_fits`]), no placements, a source without a target for the task, what
/// the rollout returns.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    policy: &Policy,
    source: &Source,
    form: ActionForm,
    planner: Planner,
    task: &Task,
    placements: &[Placement],
    seed: u64,
    backend: &Backend,
) -> Result<Evaluation> {
    let started = std::time::Instant::now();
    if placements.is_empty() {
        return Err(Error::Empty { what: "evaluation placements".into() });
    }
    if source.world_T_target.is_none() {
        return Err(Error::InvalidValue {
            what: format!("task {:?}", task.name),
            problem: "the source has no target object to check it against".into(),
        });
    }
    let scene = Scene::new(source, form, policy.info.steps)?;
    check_fits(policy, source, form, scene.points())?;
    let mut episodes = scene.starts(placements, planner)?;
    let start = episodes[0].first_frame + episodes[0].start;
    let frames = source.frames() - 1 - start;
    let predictor = predictor(policy, backend)?;
    let schedule = Ddim::dp3().schedule();
    let mut rng = Rng::stream(seed, 0xE7A1);
    let mut predicting = 0.0;
    scene.roll_out(&mut episodes, frames, |observations| {
        let began = std::time::Instant::now();
        let actions = act(policy, &predictor, &schedule, &mut rng, observations);
        predicting += began.elapsed().as_secs_f64();
        actions
    })?;
    let rows = episodes
        .iter()
        .zip(placements)
        .map(|(episode, placement)| {
            let target = episode.world_T_target.expect("checked: the source has a target");
            let (done, verdicts) = task.check(&episode.world_T_object, &target)?;
            Ok(EvalRow {
                object_shift: placement.object.translation.to_array(),
                target_shift: placement.target.translation.to_array(),
                done,
                measured: verdicts.into_iter().map(|v| v.measured).collect(),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Evaluation { rows, episodes, start, frames, seconds: [started.elapsed().as_secs_f64(), predicting] })
}

/// `count` evaluation placements of `source` within `object_range` and `target_range` (the
/// dataset's own ranges unless overridden), drawn from another random stream than DemoGen's
/// placements of the same `seed`, so they are not the training demos'.
pub fn evaluation_placements(
    source: &Source,
    object_range: &crate::demogen::PlacementRange,
    target_range: &crate::demogen::PlacementRange,
    count: usize,
    seed: u64,
) -> Result<Vec<Placement>> {
    let sampling = crate::demogen::Sampling::Random { seed: seed ^ 0x5EED_E7A1_0000_0000 };
    crate::demogen::placements(source, object_range, target_range, count, sampling, &crate::demogen::Table::default())
}

/// A Markdown table of an evaluation, with the success count.
pub fn table(evaluation: &Evaluation) -> String {
    let mut table =
        crate::table::Table::new(["#", "object shift mm (x, y)", "target shift mm (x, y)", "done", "measured"]);
    let mm = |v: [f64; 3]| format!("{:+.0}, {:+.0}", 1e3 * v[0], 1e3 * v[1]);
    for (i, row) in evaluation.rows.iter().enumerate() {
        table.row([
            i.to_string(),
            mm(row.object_shift),
            mm(row.target_shift),
            (if row.done { "yes" } else { "no" }).to_string(),
            row.measured.join("; "),
        ]);
    }
    format!(
        "{table}\ndone in {} of {} placements ({} frames from source frame {}, {:.1} s, {:.1} s of it predicting)\n",
        evaluation.successes(),
        evaluation.rows.len(),
        evaluation.frames,
        evaluation.start,
        evaluation.seconds[0],
        evaluation.seconds[1]
    )
}
