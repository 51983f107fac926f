//! Closed-loop rollouts on a DemoGen source's scene: the policy's actions move the hand, the
//! grasped object moves with it, and the clouds it sees are made as DemoGen made its demos'.
//!
//! # The mechanism
//!
//! As in the paper, a rollout starts from the grasp: the frame of the source just before the
//! grasped object has moved 1 cm ([`start_frame`]), transported to the episode's placement the way
//! DemoGen transports it (that frame lies in a skill, so the wrist moves with its anchor). From
//! there the grasp is taken as rigid: the object keeps the pose in the wrist's frame it had at
//! the start. At every step the policy gets the last `n_obs_steps` observations (the first one
//! repeated before there are enough, as in training) and returns `horizon` actions, of which
//! `n_action_steps` from index `n_obs_steps − 1` are executed, one per frame:
//!
//! * delta actions move the wrist by `Δp` (world, m) and turn it by the world-frame rotation
//!   vector `Δr` (`R ← exp(Δr) · R`), the inverse of how [`crate::demogen::Demo::actions`]
//!   writes them; with fingers, the finger joints take the action's values;
//! * absolute actions give the next state itself (position, 6-D rotation, fingers).
//!
//! Finger joints are clamped into their limits. An observation is the state row (wrist
//! position, 6-D rotation, fingers) and the cloud: every point of the source on its body, the
//! object's with the object, the target's with the target, the hand's with its link placed by
//! forward kinematics of the current joints ([`crate::kernels::posed_points`], CPU twin).
//!
//! Every episode of a batch steps together, so one policy call denoises all of them at once.
//! The policy is a closure, so the same loop runs the trained network, a replay of a demo's
//! own actions (which must give the demo back: the test of this module) or anything else.

use glam::{DAffine3, DMat3, DQuat, DVec3};

use super::windows::Steps;
use crate::demogen::{ActionForm, Placement, Planner, Source, action_width, push_state, state_width, synthesize};
use crate::error::{Error, Result};
use crate::kernels::posed_points::{self, BodyPoints};

/// How far the grasped object must move from its first pose (m, or the same in radians of
/// turn) for the grasp to count as made: beyond a reconstruction's frame-to-frame jitter (a few
/// mm), within the first frames of a lift or a push.
const MOVED: f64 = 0.01;

/// The source frame rollouts start from: the last frame before the grasped object has moved by
/// more than 1 cm (or turned by more than 10 mrad) from its pose at frame 0 — the grasp, as the
/// lift (or the push) begins. Errors: an object that never moves (nothing to roll out), or
/// moves at frame 1 already (no grasp to start from).
pub fn start_frame(source: &Source) -> Result<usize> {
    let first = source.world_T_object[0];
    let moved = source.world_T_object.iter().position(|pose| {
        let turn = DQuat::from_mat3(&(pose.matrix3 * first.matrix3.transpose())).normalize().to_axis_angle().1;
        pose.translation.distance(first.translation) > MOVED || turn.abs() > MOVED
    });
    match moved {
        Some(t) if t >= 1 => Ok(t - 1),
        Some(_) => Err(Error::InvalidValue {
            what: "rollout start".into(),
            problem: "the grasped object moves from the first frame on: the source shows no grasp to start from".into(),
        }),
        None => Err(Error::InvalidValue {
            what: "rollout start".into(),
            problem: "the grasped object never moves in the source: nothing to roll out".into(),
        }),
    }
}

/// One rolled-out episode: the frames before the start that the first observation looks back
/// on, the start, and every executed step.
#[derive(Clone, Debug)]
pub struct Episode {
    /// The source frame of entry 0.
    pub first_frame: usize,
    /// The entry of the start (the grasp): the ones before it are the demo's.
    pub start: usize,
    /// Per frame `world_T_wrist`.
    pub world_T_wrist: Vec<DAffine3>,
    /// Per frame the actuated configuration (wrist values included).
    pub q: Vec<Vec<f64>>,
    /// Per frame the grasped object's `world_T_object`.
    pub world_T_object: Vec<DAffine3>,
    /// The target's pose (static).
    pub world_T_target: Option<DAffine3>,
    /// The grasp: the object's pose in the wrist's frame, held from the start.
    pub wrist_T_object: DAffine3,
}

/// The observations of a batch of episodes, world units: `clouds` is `B × n_obs × N × 3` (m),
/// `states` `B × n_obs × D`.
#[derive(Clone, Debug)]
pub struct Observations {
    /// Episodes `B`.
    pub batch: usize,
    /// Observation steps.
    pub n_obs: usize,
    /// Points per cloud `N`.
    pub points: usize,
    /// State width `D`.
    pub state_dim: usize,
    /// Clouds, episode-major.
    pub clouds: Vec<f32>,
    /// States, episode-major.
    pub states: Vec<f32>,
}

/// The scene of a source for rollouts: its cloud's points on their bodies, the action form and
/// the step counts.
pub struct Scene<'a> {
    /// The source.
    pub source: &'a Source,
    /// How actions are read (the form the demos were written in).
    pub form: ActionForm,
    /// Horizon and step counts of the policy.
    pub steps: Steps,
    points: BodyPoints,
    fingers: Vec<usize>,
    wrist: [usize; 6],
    limits: Vec<(f64, f64)>,
}

impl<'a> Scene<'a> {
    /// The scene of `source` for a policy taking `form` actions with `steps`. Errors: invalid
    /// steps, a source whose cloud cannot be built.
    pub fn new(source: &'a Source, form: ActionForm, steps: Steps) -> Result<Scene<'a>> {
        steps.validate()?;
        let wrist = source.model.wrist_indices().ok_or_else(|| Error::InvalidValue {
            what: "rollout scene".into(),
            problem: "the source's hand has no floating wrist".into(),
        })?;
        Ok(Scene {
            points: source.body_points()?,
            fingers: source.finger_indices(),
            limits: source.model.actuated_limits(),
            wrist,
            source,
            form,
            steps,
        })
    }

    /// Points per cloud.
    pub fn points(&self) -> usize {
        self.points.len()
    }

    /// The episodes' starts: for each placement, the demo DemoGen makes of it (motions
    /// re-planned with `planner`) at [`start_frame`], with the frames before it that the first
    /// observation looks back on (`n_obs_steps − 1`, fewer at the source's beginning), as a
    /// policy trained on such demos saw them. Errors as [`start_frame`].
    pub fn starts(&self, placements: &[Placement], planner: Planner) -> Result<Vec<Episode>> {
        let start = start_frame(self.source)?;
        let first = start.saturating_sub(self.steps.n_obs_steps - 1);
        Ok(placements
            .iter()
            .map(|placement| {
                let demo = synthesize(self.source, placement, planner);
                Episode {
                    first_frame: first,
                    start: start - first,
                    world_T_wrist: demo.world_T_wrist[first..=start].to_vec(),
                    q: demo.q[first..=start].to_vec(),
                    world_T_object: demo.world_T_object[first..=start].to_vec(),
                    world_T_target: demo.world_T_target,
                    wrist_T_object: demo.world_T_wrist[start].inverse() * demo.world_T_object[start],
                }
            })
            .collect())
    }

    /// The state row of frame `t` of `episode`: wrist position, 6-D rotation, fingers.
    fn state(&self, episode: &Episode, t: usize, out: &mut Vec<f32>) {
        push_state(&episode.world_T_wrist[t], &episode.q[t], &self.fingers, out);
    }

    /// The body poses of frame `t` of `episode` in the cloud's order (object, target, links).
    fn body_poses(&self, episode: &Episode, t: usize, out: &mut Vec<[[f32; 4]; 3]>) {
        out.push(posed_points::pose_rows(&episode.world_T_object[t]));
        if let Some(target) = &episode.world_T_target {
            out.push(posed_points::pose_rows(target));
        }
        out.extend(self.source.model.forward(&episode.q[t]).iter().map(posed_points::pose_rows));
    }

    /// The observations of every episode at its last frame: the last `n_obs_steps` frames, the
    /// first repeated where there are fewer.
    pub fn observe(&self, episodes: &[Episode]) -> Result<Observations> {
        let n_obs = self.steps.n_obs_steps;
        let (mut states, mut poses) = (Vec::new(), Vec::new());
        for episode in episodes {
            let now = episode.world_T_wrist.len() - 1;
            for k in 0..n_obs {
                let t = (now + k + 1).saturating_sub(n_obs);
                self.state(episode, t, &mut states);
                self.body_poses(episode, t, &mut poses);
            }
        }
        let clouds = posed_points::place(&crate::Backend::Cpu, &self.points, &poses)?;
        Ok(Observations {
            batch: episodes.len(),
            n_obs,
            points: self.points.len(),
            state_dim: state_width(self.source),
            clouds,
            states,
        })
    }

    /// Executes one action (`action_width` values) on `episode`: its next frame. Errors: a
    /// non-finite value.
    pub fn apply(&self, episode: &mut Episode, action: &[f32]) -> Result<()> {
        if let Some(i) = action.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidValue {
                what: format!("policy action at frame {}", episode.world_T_wrist.len()),
                problem: format!("value {i} is {}", action[i]),
            });
        }
        let a = |i: usize| f64::from(action[i]);
        let now = episode.world_T_wrist.len() - 1;
        let wrist = episode.world_T_wrist[now];
        let mut q = episode.q[now].clone();
        let (next, finger_values) = match self.form {
            ActionForm::Delta { fingers } => {
                let step = DQuat::from_scaled_axis(DVec3::new(a(3), a(4), a(5)));
                let rotation = (step * DQuat::from_mat3(&wrist.matrix3)).normalize();
                let position = wrist.translation + DVec3::new(a(0), a(1), a(2));
                (DAffine3::from_rotation_translation(rotation, position), fingers.then_some(6))
            }
            ActionForm::Absolute => {
                let x = DVec3::new(a(3), a(4), a(5));
                let y = DVec3::new(a(6), a(7), a(8));
                (DAffine3 { matrix3: gram_schmidt(x, y), translation: DVec3::new(a(0), a(1), a(2)) }, Some(9))
            }
        };
        if let Some(first) = finger_values {
            for (k, &i) in self.fingers.iter().enumerate() {
                let (lo, hi) = self.limits[i];
                q[i] = a(first + k).clamp(lo, hi);
            }
        }
        for (i, v) in self.wrist.into_iter().zip(crate::robot::wrist_values(&next)) {
            q[i] = v;
        }
        episode.world_T_object.push(next * episode.wrist_T_object);
        episode.world_T_wrist.push(next);
        episode.q.push(q);
        Ok(())
    }

    /// Rolls `episodes` out together for `frames` more frames: observe, ask `policy` for every
    /// episode's `horizon × A` actions (episode-major, world units), execute `n_action_steps`
    /// of them from index `n_obs_steps − 1`, again; the last prediction's actions are executed
    /// to the end when they reach it (up to the horizon's end). Errors: a policy answer of the wrong length,
    /// what `policy` or [`Scene::apply`] return.
    pub fn roll_out(
        &self,
        episodes: &mut [Episode],
        frames: usize,
        mut policy: impl FnMut(&Observations) -> Result<Vec<f32>>,
    ) -> Result<()> {
        let Steps { horizon, n_obs_steps, n_action_steps } = self.steps;
        let width = action_width(self.source, self.form);
        let mut done = 0;
        while done < frames && !episodes.is_empty() {
            let observations = self.observe(episodes)?;
            let actions = policy(&observations)?;
            if actions.len() != episodes.len() * horizon * width {
                return Err(Error::ShapeMismatch {
                    what: format!("policy actions ({} episodes × {horizon} steps × {width})", episodes.len()),
                    expected: episodes.len() * horizon * width,
                    got: actions.len(),
                });
            }
            // The last prediction's actions are used up to the horizon's end rather than
            // predicting once more from an observation later than any training window shows
            // (DP3's sampler stops its windows where the executed actions reach the end).
            let left = frames - done;
            let chunk = if left <= horizon + 1 - n_obs_steps { left } else { n_action_steps };
            for (episode, sequence) in episodes.iter_mut().zip(actions.chunks_exact(horizon * width)) {
                for k in n_obs_steps - 1..n_obs_steps - 1 + chunk {
                    self.apply(episode, &sequence[k * width..(k + 1) * width])?;
                }
            }
            done += chunk;
        }
        Ok(())
    }
}

/// The rotation whose first two columns are `x` and `y` made orthonormal (the 6-D rotation
/// form read back).
fn gram_schmidt(x: DVec3, y: DVec3) -> DMat3 {
    let x = x.try_normalize().unwrap_or(DVec3::X);
    let y = (y - x * x.dot(y)).try_normalize().unwrap_or_else(|| x.any_orthonormal_vector());
    DMat3::from_cols(x, y, x.cross(y))
}

/// Pixels of [`rollout_png`]'s picture.
const PICTURE: usize = 640;

/// A PNG of rolled-out episodes seen from above (world x to the right, y up): per episode the
/// target's cloud (blue) with its centre crossed, the grasped object's cloud at the end (orange)
/// and the wrist's path (cross and path green where the episode did the task, red where not),
/// the start marked by a dot. Errors:
/// no episodes, `done` of another length, an unwritable file.
pub fn rollout_png(source: &Source, episodes: &[Episode], done: &[bool], path: &std::path::Path) -> Result<()> {
    if episodes.is_empty() || done.len() != episodes.len() {
        return Err(Error::InvalidValue {
            what: format!("rollout picture {}", path.display()),
            problem: format!("{} episodes and {} verdicts", episodes.len(), done.len()),
        });
    }
    let mut points: Vec<([f64; 2], [u8; 3])> = Vec::new();
    let mut paths: Vec<(Vec<[f64; 2]>, [u8; 3])> = Vec::new();
    let mut centres: Vec<([f64; 2], [u8; 3])> = Vec::new();
    for (episode, &ok) in episodes.iter().zip(done) {
        let colour = if ok { [30, 160, 60] } else { [210, 40, 40] };
        if let Some(target) = &episode.world_T_target {
            for p in &source.target_cloud {
                let w = target.transform_point3(p.as_dvec3());
                points.push(([w.x, w.y], [90, 130, 225]));
            }
            centres.push(([target.translation.x, target.translation.y], colour));
        }
        let last = episode.world_T_object.last().expect("an episode has its start");
        for p in &source.object_cloud {
            let w = last.transform_point3(p.as_dvec3());
            points.push(([w.x, w.y], [235, 140, 40]));
        }
        paths.push((episode.world_T_wrist.iter().map(|w| [w.translation.x, w.translation.y]).collect(), colour));
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points.iter().map(|p| p.0).chain(paths.iter().flat_map(|p| p.0.iter().copied())) {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let margin = 16.0;
    let scale = (PICTURE as f64 - 2.0 * margin) / (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-3);
    let pixel = |p: [f64; 2]| -> (f64, f64) {
        (margin + (p[0] - lo[0]) * scale, PICTURE as f64 - margin - (p[1] - lo[1]) * scale)
    };
    let mut image = vec![255u8; PICTURE * PICTURE * 3];
    let mut put = |x: f64, y: f64, colour: [u8; 3]| {
        let (x, y) = (x.round(), y.round());
        if (0.0..PICTURE as f64).contains(&x) && (0.0..PICTURE as f64).contains(&y) {
            let i = (y as usize * PICTURE + x as usize) * 3;
            image[i..i + 3].copy_from_slice(&colour);
        }
    };
    for (p, colour) in &points {
        let (x, y) = pixel(*p);
        for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
            put(x + dx, y + dy, *colour);
        }
    }
    // Each episode's target centre: a cross in its verdict's colour.
    for (p, colour) in &centres {
        let (x, y) = pixel(*p);
        for d in -4..=4 {
            put(x + f64::from(d), y, *colour);
            put(x, y + f64::from(d), *colour);
        }
    }
    for (path, colour) in &paths {
        for pair in path.windows(2) {
            let ((x0, y0), (x1, y1)) = (pixel(pair[0]), pixel(pair[1]));
            let n = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as usize;
            for s in 0..=n {
                let f = s as f64 / n as f64;
                put(x0 + (x1 - x0) * f, y0 + (y1 - y0) * f, *colour);
            }
        }
        let (x, y) = pixel(path[0]);
        for (dx, dy) in [
            (-1.0, -1.0),
            (0.0, -1.0),
            (1.0, -1.0),
            (-1.0, 0.0),
            (0.0, 0.0),
            (1.0, 0.0),
            (-1.0, 1.0),
            (0.0, 1.0),
            (1.0, 1.0),
        ] {
            put(x + dx, y + dy, [20, 20, 20]);
        }
    }
    crate::io::write_png(path, PICTURE as u32, PICTURE as u32, 3, &image)
}
