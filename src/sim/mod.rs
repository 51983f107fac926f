//! Batched grasp disturbance checks: a hand holds an object, forces push the object from several
//! directions, and the grasp succeeds if the object stays close (components.md §6).
//!
//! # The model
//!
//! * **Object**: one free rigid body, mass from its own data or the protocol's density, centre of
//!   mass and inertia from its closed mesh ([`crate::geom::shapes::mass_properties`]), collision
//!   through a signed distance grid of the mesh ([`SdfGrid`]; a convex decomposition such as YCB's
//!   `collision_vhacd.obj` is a union of closed parts and works as is).
//! * **Hand**: the wrist is fixed at the grasp pose, or held there by PD drives on its six
//!   virtual joints ([`Protocol::wrist_pd`], as DRO's validator does; no effort limit). Contacts
//!   are tested at surface points of the hand's collision geometry (each carrying its share of
//!   its link's area) against the object's grid. Joints are position-driven: stiffness `k`,
//!   damping `d`, torque `clamp(k·e − d·q̇, ±effort)`. The links are taken as massless (PhysX
//!   drives with damping 200 on 10 g links are heavily overdamped: their inertia matters for
//!   microseconds), so each joint moves at the rate where its drive torque balances the torque
//!   of the contacts below it, and a finger that loses its contacts runs at `k·e/d`.
//! * **Contacts**: compliant, per hand point inside the object: normal force `A·(k_c δ + c_c δ̇)`
//!   over the point's area `A`, push-only (a contact whose solved force would pull carries
//!   nothing that substep), and Coulomb friction through a tangential spring–damper anchored
//!   where the contact started, capped at `μ·F_n`. A capped contact slides with the full
//!   `μ·F_n` against the slip while that force opposes the slip; where it would carry the object
//!   past the hand point (a light object under high friction), it becomes an implicit damper on
//!   the slip instead, which can stop the slip but not reverse it. The default stiffness puts a
//!   1 cm² contact on a 0.3 kg object near 500 Hz, as stiff as the rapier cross-check's contacts
//!   (600 Hz); PhysX's are rigid.
//! * **Integration**: one linearly implicit Euler step per substep for the object's six
//!   velocities and the rates of every joint that a touching point hangs below, together: each
//!   contact's force depends on the slip between the object point and the hand point, and the
//!   slip on both bodies' new velocities, so the object's momentum balance and each massless
//!   joint's torque balance form one symmetric system (6 + joints unknowns, 10 to 22 on LEAP).
//!   Solving them together is what lets a finger push an object at the finger's own speed, and a
//!   PD-held wrist give with the drives' time constant `d/k`, as in a rigid engine; stepping the
//!   object and then the fingers (as this engine first did) let each see the other as standing
//!   still. Re-solving decides per contact sticking, sliding or separating, and per joint
//!   whether its drive saturates at its effort (then it holds the effort at whatever rate the
//!   contacts allow), until nothing changes (at most 12 times).
//!
//! # What a substep skips
//!
//! A substep costs the hand's kinematics, samples of the hand points that may touch, and the
//! solve. None of the shortcuts below changes a result, to the last bit (the hot-loop bench's
//! checksum checks it); they only skip work whose outcome is known:
//!
//! * a point is sampled again only once its link has moved, relative to the object, 0.95 of its
//!   distance when last sampled (only touching points act, and none is missed); a link with no
//!   point due is skipped whole;
//! * while no link is near the object and the motion since the last kinematics cannot have
//!   closed the least gap (the object's, plus the hand's bounded per joint by `reach_per_rate`),
//!   the kinematics and the link loop are skipped: the free flight of an object a failed grasp
//!   let go, about half the substeps of the bench's grasps;
//! * [`ForwardCache`](crate::robot::kinematics::ForwardCache) recomputes only the links below a
//!   joint that moved (never the held wrist);
//! * the solve assembles only the lower triangle the Cholesky factorisation reads, and an
//!   untouched object's solve runs as the 1 × 1 and 3 × 3 solves the dense one reduces to.
//!
//! # Where the code is
//!
//! The substep runs in named phases over one trial's state, in `step.rs` (points sampled,
//! contacts gathered, the system assembled and solved until contact and drive states settle, the
//! state integrated); [`simulate_with`] runs the protocol's squeeze and pushes around them.
//!
//! Trials are independent: [`simulate_batch`] runs them in parallel on the CPU, and on a GPU
//! steps them in lockstep around one dispatch of the `sdf_sample` kernel per substep.

pub mod chain;
pub mod eval;
pub mod generate;
pub mod grasps;
pub mod objects;
pub mod protocol;
mod step;
pub mod video;

use std::collections::BTreeMap;

use glam::{DAffine3, DMat3, DVec3, Vec3};

pub use protocol::{Criterion, Protocol, Push, START_TOLERANCE, Squeeze};

use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::geom::sdf::SdfGrid;
pub use crate::kernels::sdf::Sample;
use crate::progress::Progress;
use crate::robot::{JointKind, RobotModel, SurfaceOptions, SurfaceSource};

/// A hand point that can touch the object.
#[derive(Clone, Copy, Debug)]
struct ContactPoint {
    link: usize,
    local: DVec3,
    /// Share of its link's surface, m².
    area: f64,
}

/// A link's contact points (a range of [`SimHand::points`]) and bounding sphere.
#[derive(Clone, Copy, Debug)]
struct LinkPoints {
    link: usize,
    range: (usize, usize),
    centre: DVec3,
    radius: f64,
}

/// A hand prepared for simulation: model (with a floating wrist), contact points and the closing
/// direction of each squeezed joint. Build once per hand.
#[derive(Clone, Debug)]
pub struct SimHand<'a> {
    /// The hand model.
    pub model: &'a RobotModel,
    points: Vec<ContactPoint>,
    links: Vec<LinkPoints>,
    /// Per actuated joint: +1 or −1 if increasing it closes the hand, `None` if it is not squeezed.
    closing: Vec<Option<f64>>,
    /// Per actuated joint: the URDF effort.
    effort: Vec<Option<f64>>,
    wrist: [usize; 6],
    /// Per actuated joint: how far a unit change of it can move any link's point centre, metres
    /// (1 for a prismatic joint, the longest lever below a revolute one).
    reach_per_rate: Vec<f64>,
}

impl<'a> SimHand<'a> {
    /// `model` (loaded with a floating wrist) with `count` contact points on its collision
    /// geometry. `closing` maps joint names to closed-grasp targets (a hand description's
    /// `closing` table): a joint closes in the direction from its open value (0, clamped into its
    /// limits) towards the target; joints not listed are held, not squeezed.
    ///
    /// Errors: no floating wrist, a closing joint the model lacks or that is not actuated, no
    /// collision or visual geometry with area.
    pub fn new(model: &'a RobotModel, closing: &BTreeMap<String, f64>, count: usize) -> Result<SimHand<'a>> {
        let wrist = model.wrist_indices().ok_or_else(|| Error::InvalidValue {
            what: format!("robot {:?}", model.name),
            problem: "has no floating wrist (load it with floating_wrist)".into(),
        })?;
        let names = model.actuated_names();
        let limits = model.actuated_limits();
        let mut closing_sign = vec![None; names.len()];
        for (joint, target) in closing {
            let i = names.iter().position(|n| n == joint).ok_or_else(|| Error::InvalidValue {
                what: format!("closing joint {joint:?}"),
                problem: format!("robot {:?} has no actuated joint of that name", model.name),
            })?;
            let open = 0f64.clamp(limits[i].0, limits[i].1);
            closing_sign[i] = (target - open).abs().gt(&1e-9).then(|| (target - open).signum());
        }
        let mut effort = vec![None; names.len()];
        for joint in &model.joints {
            if let crate::robot::JointSource::Actuated(i) = joint.source {
                effort[i] = joint.effort;
            }
        }
        let (points, links) = sample_points(model, count)?;
        let reach_per_rate = reach_per_rate(model, &links);
        Ok(SimHand { model, points, links, closing: closing_sign, effort, wrist, reach_per_rate })
    }

    /// The squeeze of `grasp` under `protocol`: the starting configuration (squeezed joints moved
    /// towards opening) and the drive targets (towards closing), both within the limits.
    pub fn squeeze(&self, grasp: &[f64], protocol: &Protocol) -> (Vec<f64>, Vec<f64>) {
        let limits = self.model.actuated_limits();
        let (mut start, mut target) = (grasp.to_vec(), grasp.to_vec());
        for (i, sign) in self.closing.iter().enumerate() {
            let Some(sign) = *sign else { continue };
            let (lo, hi) = limits[i];
            let (open_limit, close_limit) = if sign > 0.0 { (lo, hi) } else { (hi, lo) };
            start[i] = (grasp[i] + protocol.squeeze.start_open_fraction * (open_limit - grasp[i])).clamp(lo, hi);
            target[i] = (grasp[i]
                + protocol.squeeze.target_close_fraction * (close_limit - grasp[i])
                + sign * protocol.squeeze.target_close_offset)
                .clamp(lo, hi);
        }
        (start, target)
    }

    /// The effort of actuated joint `i` under `protocol`: the protocol's, else the URDF's, else
    /// unlimited.
    pub fn effort(&self, i: usize, protocol: &Protocol) -> f64 {
        protocol.effort.or(self.effort[i]).unwrap_or(f64::INFINITY)
    }

    /// The same hand with `count` contact points (a denser sampling for placement checks).
    pub fn resampled(&self, count: usize) -> Result<SimHand<'a>> {
        let (points, links) = sample_points(self.model, count)?;
        let reach_per_rate = reach_per_rate(self.model, &links);
        Ok(SimHand { points, links, reach_per_rate, ..self.clone() })
    }

    /// Whether actuated joint `i` moves link `link` (the joint, or a mimic of it, lies on the
    /// chain from the root to the link).
    pub fn moves_link(&self, i: usize, link: usize) -> bool {
        let mut current = link;
        while let Some(j) = self.model.links[current].parent_joint {
            if self.model.joints[j].column().is_some_and(|(a, _)| a == i) {
                return true;
            }
            current = self.model.joints[j].parent;
        }
        false
    }

    /// Contact points in all.
    pub fn point_count(&self) -> usize {
        self.points.len()
    }
}

/// Contact points on the hand that `eval-grasps`, `grasps generate` and the bench use by default.
/// On LEAP (71 collision boxes) 1024 points lie about 8 mm apart, so a fingertip pad carries a few
/// points and a box edge touches late. Against rapier on 216 generated LEAP grasps (videomanip,
/// rapier at 8 steps per substep, issue 8's notes) verdicts on good and bad grasps agreed 87.9 %
/// at 1024 points, 92.4 % at 1536 and 90.9 % at 2048; at 1536 every object's success rate is
/// within 6 points of rapier's (at 2048 the mustard bottle's is 11 points off). Against rapier at
/// 16 steps per substep 1536 points still agree on 91.7 %, but rapier then holds the mustard bottle
/// in 30.6 % of grasps and ours in 16.7 %. Cost: about a third more time per trial than 1024.
pub const CONTACT_POINTS: usize = 1536;

/// Per actuated joint of `model`: a bound on how far the centre of any of `links` moves per unit
/// change of that joint, in any configuration, so that the bounds summed over joints bound the
/// motion of every link centre between two configurations.
///
/// A revolute joint turning by δ moves a point at distance r from its axis by at most r·δ, and r
/// is at most the length of the chain from the joint's frame to the centre: the offsets of the
/// joints in between, the full travel of any prismatic ones, and the centre's offset in its link.
/// A prismatic joint moves everything below it by δ. Mimic joints add their multiplier's share.
fn reach_per_rate(model: &RobotModel, links: &[LinkPoints]) -> Vec<f64> {
    let mut lever = vec![0.0f64; model.joints.len()];
    for link in links {
        let (mut current, mut chain) = (link.link, link.centre.length());
        while let Some(k) = model.links[current].parent_joint {
            let joint = &model.joints[k];
            lever[k] = lever[k].max(chain);
            let travel = match (joint.kind, joint.limits) {
                (JointKind::Prismatic, Some((lo, hi))) => lo.abs().max(hi.abs()),
                (JointKind::Prismatic, None) => f64::INFINITY,
                _ => 0.0,
            };
            chain += joint.origin.translation.length() + travel;
            current = joint.parent;
        }
    }
    let mut reach = vec![0.0; model.actuated_len()];
    for (joint, lever) in model.joints.iter().zip(lever) {
        if let Some((i, scale)) = joint.column() {
            let per_value = match joint.kind {
                JointKind::Prismatic => 1.0,
                JointKind::Revolute | JointKind::Continuous => lever,
                JointKind::Fixed => 0.0,
            };
            reach[i] += scale.abs() * per_value;
        }
    }
    reach
}

/// `count` contact points on `model`'s collision geometry (else its visual geometry), grouped
/// by link, each carrying its share of its link's area.
fn sample_points(model: &RobotModel, count: usize) -> Result<(Vec<ContactPoint>, Vec<LinkPoints>)> {
    let mut sampled =
        model.surface_points(&SurfaceOptions { count, source: SurfaceSource::Collision, seed: 0 })?.as_ref().clone();
    sampled.sort_by_key(|p| p.link);
    // Each link's area (collision geometry, else visual, as the sampler chose) shared by its points.
    let link_area = |l: usize| -> f64 {
        let link = &model.links[l];
        let shapes = if link.collisions.is_empty() { &link.visuals } else { &link.collisions };
        shapes.iter().map(|g| f64::from(g.shape.to_mesh().total_area())).sum()
    };
    let mut points = Vec::with_capacity(sampled.len());
    let mut links = Vec::new();
    let mut start = 0;
    while start < sampled.len() {
        let link = sampled[start].link as usize;
        let end = start + sampled[start..].iter().take_while(|p| p.link as usize == link).count();
        let area = link_area(link) / (end - start) as f64;
        let local: Vec<DVec3> = sampled[start..end].iter().map(|p| Vec3::from(p.position).as_dvec3()).collect();
        let centre = local.iter().sum::<DVec3>() / local.len() as f64;
        let radius = local.iter().map(|p| p.distance(centre)).fold(0.0, f64::max);
        links.push(LinkPoints { link, range: (points.len(), points.len() + local.len()), centre, radius });
        points.extend(local.into_iter().map(|local| ContactPoint { link, local, area }));
        start = end;
    }
    Ok((points, links))
}

/// An object prepared for simulation. Build once per object and share it across trials.
#[derive(Clone, Debug)]
pub struct SimObject {
    /// Name (in results and errors).
    pub name: String,
    sdf: SdfGrid,
    /// Mass, kg; `None`: the protocol's density times the volume.
    pub mass: Option<f64>,
    volume: f64,
    /// Centre of mass, mesh frame, m.
    pub centre: DVec3,
    inertia_per_density: DMat3,
    /// Radius of a sphere about the centre of mass holding the mesh, m.
    radius: f64,
}

/// Grid spacing of object distance fields, m.
const SDF_CELL: f32 = 0.002;
/// Distance fields are exact this far from the surface, m.
const SDF_BAND: f32 = 0.01;
/// The sizes (largest side of the bounding box, m) a simulated object may have: from a bead to
/// a box a person carries with both arms; outside, the mesh's unit or scale is wrong.
const OBJECT_SIZE: (f64, f64) = (1e-3, 2.0);

impl SimObject {
    /// `mesh` (closed, outward-oriented; its own frame) with mass `mass` (kg) or none (the
    /// protocol's density then gives it). Errors name `name`: a mesh that is not watertight or
    /// whose size is outside 1 mm to 2 m, a mass that is not positive.
    pub fn from_mesh(mesh: &TriMesh, mass: Option<f64>, name: &str) -> Result<SimObject> {
        if let Some(m) = mass
            && !(m.is_finite() && m > 0.0)
        {
            return Err(Error::InvalidValue {
                what: format!("object {name:?} mass"),
                problem: format!("{m} kg is not positive"),
            });
        }
        let (lo, hi) = mesh.bounds();
        let size = f64::from((hi - lo).max_element());
        if !(OBJECT_SIZE.0..=OBJECT_SIZE.1).contains(&size) {
            return Err(Error::InvalidValue {
                what: format!("object {name:?} mesh"),
                problem: format!(
                    "is {size:.3e} m across; a graspable object is {} to {} m (a mesh in millimetres, or of the wrong scale?)",
                    OBJECT_SIZE.0, OBJECT_SIZE.1
                ),
            });
        }
        let sdf = SdfGrid::from_mesh(mesh, SDF_CELL, SDF_BAND, &format!("object {name:?}"))?;
        let properties = crate::geom::shapes::mass_properties(mesh);
        let radius = mesh.vertices.iter().map(|v| v.as_dvec3().distance(properties.centre)).fold(0.0, f64::max);
        Ok(SimObject {
            name: name.into(),
            sdf,
            mass,
            volume: properties.volume,
            centre: properties.centre,
            inertia_per_density: properties.inertia_per_density,
            radius,
        })
    }

    /// Mass under `protocol`, kg.
    pub fn mass_under(&self, protocol: &Protocol) -> f64 {
        self.mass.unwrap_or(protocol.density * self.volume)
    }
}

/// One grasp to test: the hand's configuration (actuated joints, floating wrist included) and the
/// object's pose, both in the world frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Trial {
    /// Hand configuration.
    pub q: Vec<f64>,
    /// `world_T_object` (the mesh frame).
    pub world_T_object: DAffine3,
}

/// How a trial started: the hand at the squeeze's starting configuration against the object at
/// its given pose, before any force acts.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrialStart {
    /// Deepest hand point inside the object, m (0 when none is inside).
    pub max_penetration: f64,
    /// Hand points inside the object.
    pub contacts: usize,
}

/// What became of a trial.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The object stayed within the protocol's threshold.
    Held,
    /// The object moved past the threshold (pushed out, slipped, or never held).
    Dropped,
    /// The hand started deeper inside the object than [`Protocol::start_tolerance`]: not
    /// simulated, since its first substep would only eject the object (a failure of the grasp's
    /// placement, not of its hold).
    StartTooDeep,
}

impl Verdict {
    /// The word tables print.
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Held => "held",
            Verdict::Dropped => "dropped",
            Verdict::StartTooDeep => "start too deep",
        }
    }
}

/// JSON's `null` (how serde writes NaN) read back as NaN.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(deserializer: D) -> std::result::Result<f64, D::Error> {
    <Option<f64> as serde::Deserialize>::deserialize(deserializer).map(|v| v.unwrap_or(f64::NAN))
}

/// The outcome of one trial.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrialResult {
    /// Whether the object stayed within the threshold under the protocol's criterion (false for
    /// a trial that started too deep).
    pub success: bool,
    /// Held, dropped, or not simulated because it started too deep.
    pub verdict: Verdict,
    /// How the trial started.
    pub start: TrialStart,
    /// The displacement the criterion judged, m (NaN, `null` in JSON, for a trial that started
    /// too deep).
    #[serde(deserialize_with = "nan_if_null")]
    pub displacement: f64,
    /// Each push's own displacement (end − start), m.
    pub push_displacements: Vec<f64>,
    /// Hand points in contact after the squeeze.
    pub contacts_after_squeeze: usize,
    /// Deepest hand point after the squeeze, m.
    pub max_penetration: f64,
    /// Object centre-of-mass positions (world), one per control step, when recorded.
    pub curve: Option<Vec<[f32; 3]>>,
}

/// Runs `trial` under `protocol`; records the object's path if `record`.
///
/// Errors: a configuration of the wrong length or not finite, a protocol that does not validate.
pub fn simulate(
    hand: &SimHand,
    object: &SimObject,
    trial: &Trial,
    protocol: &Protocol,
    record: bool,
) -> Result<TrialResult> {
    simulate_with(hand, object, trial, protocol, record, &mut cpu_sampler(object))
}

/// Where a trial's contact samples come from: given hand points in the object's mesh frame,
/// append one [`Sample`] per point to `out` (the grid's [`SdfGrid::sample`] on the CPU, the
/// `sdf_sample` kernel on the GPU).
pub type Sampler<'s> = dyn FnMut(&[Vec3], &mut Vec<Sample>) -> Result<()> + 's;

/// The CPU's [`Sampler`]: `object`'s distance grid read at each point.
fn cpu_sampler(object: &SimObject) -> impl FnMut(&[Vec3], &mut Vec<Sample>) -> Result<()> + '_ {
    |points: &[Vec3], out: &mut Vec<Sample>| {
        out.extend(points.iter().map(|p| object.sdf.sample(*p)));
        Ok(())
    }
}

/// [`simulate`] with contact samples from `sampler`.
pub fn simulate_with(
    hand: &SimHand,
    object: &SimObject,
    trial: &Trial,
    protocol: &Protocol,
    record: bool,
    sampler: &mut Sampler<'_>,
) -> Result<TrialResult> {
    run_trial(hand, object, trial, protocol, record, sampler, None)
}

/// A trial's state at one control step, for pictures of what happened.
#[derive(Clone, Debug, PartialEq)]
pub struct TrialFrame {
    /// 0 during the squeeze, `k` during the protocol's `k`-th push.
    pub phase: usize,
    /// Control steps done since the trial began (0: the start).
    pub step: usize,
    /// The hand's actuated joints (its model's order), rad or m.
    pub q: Vec<f64>,
    /// `world_T_object` of the object's mesh.
    pub world_T_object: DAffine3,
}

/// [`simulate`] on the CPU, also returning the trial's state at the start, every `every` control
/// steps and at the end of each phase (the squeeze, each push): what `vm-engine view trial`
/// draws. The result is the one [`simulate`] gives.
pub fn simulate_frames(
    hand: &SimHand,
    object: &SimObject,
    trial: &Trial,
    protocol: &Protocol,
    every: usize,
) -> Result<(TrialResult, Vec<TrialFrame>)> {
    let mut frames = Vec::new();
    let result =
        run_trial(hand, object, trial, protocol, false, &mut cpu_sampler(object), Some((&mut frames, every.max(1))))?;
    Ok((result, frames))
}

/// The protocol loop: the squeeze, then each push; `frames` collects snapshots every so many
/// control steps.
fn run_trial(
    hand: &SimHand,
    object: &SimObject,
    trial: &Trial,
    protocol: &Protocol,
    record: bool,
    sampler: &mut Sampler<'_>,
    mut frames: Option<(&mut Vec<TrialFrame>, usize)>,
) -> Result<TrialResult> {
    use step::{SubstepWork, TrialSetup, TrialState};
    let (setup, q) = TrialSetup::new(hand, object, trial, protocol)?;
    let mut state = TrialState::new(&setup, trial, q);
    let mut work = SubstepWork::new(hand);
    let mut curve = record.then(Vec::new);
    let mut path_start = DVec3::ZERO;
    let (mut push_displacements, mut max_distance) = (Vec::new(), 0.0f64);
    let (mut contacts_after_squeeze, mut max_penetration) = (0, 0.0f64);
    // The state at the first substep's contacts (every point is sampled then).
    let mut start: Option<TrialStart> = None;
    let mut steps_done = 0;
    if let Some((frames, _)) = frames.as_mut() {
        frames.push(state.snapshot(0, 0));
    }
    // Phases: the squeeze (no force), then each push.
    let phases: Vec<(usize, DVec3)> = std::iter::once((protocol.squeeze.steps, DVec3::ZERO))
        .chain(
            protocol
                .pushes
                .iter()
                .map(|p| (p.steps, DVec3::from_array(p.direction) * protocol.force_per_mass * setup.mass)),
        )
        .collect();
    for (phase, &(steps, push)) in phases.iter().enumerate() {
        if phase == 1 {
            path_start = state.centre_of_mass(object);
        }
        let phase_start = state.centre_of_mass(object);
        for step in 0..steps {
            for _ in 0..protocol.substeps {
                step::sample_points(&setup, &mut state, &mut work, sampler)?;
                step::gather_contacts(&setup, &mut state, &mut work);
                // How the trial starts: every point is sampled at the first substep.
                if start.is_none() {
                    let first = TrialStart { max_penetration: work.deepest, contacts: work.contact_count() };
                    start = Some(first);
                    if work.deepest > protocol.start_tolerance {
                        return Ok(TrialResult {
                            success: false,
                            verdict: Verdict::StartTooDeep,
                            start: first,
                            displacement: f64::NAN,
                            push_displacements: Vec::new(),
                            contacts_after_squeeze: 0,
                            max_penetration: work.deepest,
                            curve,
                        });
                    }
                }
                step::solve_substep(&setup, &state, &mut work, push);
                step::integrate(&setup, &mut state, &work);
                if phase == 0 {
                    max_penetration = work.deepest;
                    contacts_after_squeeze = work.contact_count();
                }
            }
            let x = state.centre_of_mass(object);
            if phase >= 1 {
                max_distance = max_distance.max(x.distance(path_start));
            }
            if let Some(curve) = curve.as_mut() {
                curve.push(x.as_vec3().to_array());
            }
            steps_done += 1;
            if let Some((frames, every)) = frames.as_mut()
                && (steps_done % *every == 0 || step + 1 == steps)
            {
                frames.push(state.snapshot(phase, steps_done));
            }
        }
        if phase >= 1 {
            push_displacements.push(state.centre_of_mass(object).distance(phase_start));
        }
    }
    let final_distance = state.centre_of_mass(object).distance(path_start);
    let displacement = match protocol.criterion {
        Criterion::Final => final_distance,
        Criterion::EachPush => push_displacements.iter().copied().fold(0.0, f64::max),
        Criterion::Max => max_distance,
    };
    if !displacement.is_finite() {
        return Err(Error::InvalidValue {
            what: format!("trial on {:?}", object.name),
            problem: "the simulation diverged (non-finite object position)".into(),
        });
    }
    let success = displacement <= protocol.threshold;
    Ok(TrialResult {
        success,
        verdict: if success { Verdict::Held } else { Verdict::Dropped },
        start: start.unwrap_or(TrialStart { max_penetration: 0.0, contacts: 0 }),
        displacement,
        push_displacements,
        contacts_after_squeeze,
        max_penetration,
        curve,
    })
}

/// What the squeeze alone does to a grasp ([`squeeze_check`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct SqueezeOutcome {
    /// How the trial started.
    pub start: TrialStart,
    /// Whether it started deeper than the protocol tolerates (then nothing was simulated).
    pub start_too_deep: bool,
    /// How far the object's centre of mass moved during the squeeze, m.
    pub displacement: f64,
    /// Hand points in contact after the squeeze.
    pub contacts: usize,
}

impl SqueezeOutcome {
    /// Whether the squeeze settled the object in the hand: it stayed within `max_displacement`
    /// (m) and at least `min_contacts` hand points touch it after the squeeze.
    pub fn settled(&self, max_displacement: f64, min_contacts: usize) -> bool {
        !self.start_too_deep && self.displacement <= max_displacement && self.contacts >= min_contacts
    }
}

/// Runs only the squeeze of `protocol` on `trial` (no pushes): how far the closing fingers move
/// the object, and how many hand points touch it afterwards. A grasp whose squeeze throws the
/// object out, or leaves it touched by a point or two, will not survive the pushes; one that
/// the squeeze settles usually does. Errors as [`simulate`].
pub fn squeeze_check(hand: &SimHand, object: &SimObject, trial: &Trial, protocol: &Protocol) -> Result<SqueezeOutcome> {
    let squeeze_only = Protocol { pushes: vec![Push { direction: [1.0, 0.0, 0.0], steps: 0 }], ..protocol.clone() };
    let result = simulate(hand, object, trial, &squeeze_only, true)?;
    let (_, rotation, translation) = trial.world_T_object.to_scale_rotation_translation();
    let start_com = translation + rotation * object.centre;
    let displacement = result
        .curve
        .as_ref()
        .and_then(|c| c.last())
        .map_or(0.0, |p| DVec3::from_array(p.map(f64::from)).distance(start_com));
    Ok(SqueezeOutcome {
        start: result.start,
        start_too_deep: result.verdict == Verdict::StartTooDeep,
        displacement,
        contacts: result.contacts_after_squeeze,
    })
}

/// [`simulate`] for many trials on the CPU, in parallel; results in input order.
fn simulate_batch_cpu(
    hand: &SimHand,
    object: &SimObject,
    trials: &[Trial],
    protocol: &Protocol,
    record: bool,
    progress: &Progress,
) -> Vec<Result<TrialResult>> {
    use rayon::prelude::*;
    trials
        .par_iter()
        .map(|t| {
            let result = simulate(hand, object, t, protocol, record);
            progress.inc(1);
            result
        })
        .collect()
}

/// Most trials one GPU batch steps together (one thread each, in lockstep).
pub const GPU_BATCH: usize = 256;

/// [`simulate`] for many trials on `backend`; results in input order, each its own `Result`
/// (a failed dispatch fails the batch). On the CPU trials run in parallel (rayon). On the GPU, up to [`GPU_BATCH`] trials step in lockstep:
/// at every substep each trial hands its hand points (mesh frame) to a shared batch, and one
/// `sdf_sample` dispatch samples all of them against the object's grid, resident on the device.
/// Everything else (the 6 × 6 object step, the finger drives) stays on the CPU, per trial. The
/// verdicts match the CPU path's; the samples can differ from it in the last bits (the GPU may
/// fuse multiply-adds), so displacements agree to a tolerance (see `kernels-tests/sim.rs`).
pub fn simulate_batch(
    backend: &crate::Backend,
    hand: &SimHand,
    object: &SimObject,
    trials: &[Trial],
    protocol: &Protocol,
    record: bool,
) -> Result<Vec<Result<TrialResult>>> {
    simulate_batch_with(backend, hand, object, trials, protocol, record, &Progress::hidden())
}

/// [`simulate_batch`], advancing `progress` by one per finished trial.
pub fn simulate_batch_with(
    backend: &crate::Backend,
    hand: &SimHand,
    object: &SimObject,
    trials: &[Trial],
    protocol: &Protocol,
    record: bool,
    progress: &Progress,
) -> Result<Vec<Result<TrialResult>>> {
    let ctx = match backend {
        crate::Backend::Cpu => return Ok(simulate_batch_cpu(hand, object, trials, protocol, record, progress)),
        crate::Backend::Gpu(ctx) => ctx,
    };
    let grid = crate::kernels::sdf::GpuSdf::new(ctx, &object.sdf)?;
    let mut results = Vec::with_capacity(trials.len());
    for wave in trials.chunks(GPU_BATCH) {
        let batch = Batch::new(ctx, &grid, wave.len());
        let wave_results: Vec<Result<TrialResult>> = std::thread::scope(|scope| {
            let handles: Vec<_> = wave
                .iter()
                .enumerate()
                .map(|(slot, trial)| {
                    let batch = &batch;
                    scope.spawn(move || {
                        let mut sampler = |points: &[Vec3], out: &mut Vec<Sample>| batch.sample(slot, points, out);
                        let result = simulate_with(hand, object, trial, protocol, record, &mut sampler);
                        batch.leave();
                        progress.inc(1);
                        result
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().expect("a trial thread panicked")).collect()
        });
        results.extend(wave_results);
    }
    Ok(results)
}

/// Trials stepping in lockstep around one GPU dispatch per substep: each submits its points
/// and waits; the last to arrive runs the dispatch for all and wakes the others. A finished
/// trial leaves, and the rest no longer wait for it.
struct Batch<'a> {
    ctx: &'a crate::gpu::GpuContext,
    grid: &'a crate::kernels::sdf::GpuSdf,
    state: std::sync::Mutex<BatchState>,
    done: std::sync::Condvar,
}

struct BatchState {
    active: usize,
    waiting: usize,
    round: u64,
    requests: Vec<Option<Vec<Vec3>>>,
    results: Vec<Option<Result<Vec<Sample>>>>,
}

impl<'a> Batch<'a> {
    fn new(ctx: &'a crate::gpu::GpuContext, grid: &'a crate::kernels::sdf::GpuSdf, slots: usize) -> Self {
        Batch {
            ctx,
            grid,
            state: std::sync::Mutex::new(BatchState {
                active: slots,
                waiting: 0,
                round: 0,
                requests: vec![None; slots],
                results: (0..slots).map(|_| None).collect(),
            }),
            done: std::sync::Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BatchState> {
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn sample(&self, slot: usize, points: &[Vec3], out: &mut Vec<Sample>) -> Result<()> {
        let mut state = self.lock();
        state.requests[slot] = Some(points.to_vec());
        state.waiting += 1;
        let round = state.round;
        if state.waiting == state.active {
            self.run(&mut state);
        } else {
            while state.round == round {
                state = self.done.wait(state).unwrap_or_else(std::sync::PoisonError::into_inner);
            }
        }
        let samples = state.results[slot].take().expect("each waiting slot gets a result")?;
        out.extend(samples);
        Ok(())
    }

    fn leave(&self) {
        let mut state = self.lock();
        state.active -= 1;
        if state.waiting > 0 && state.waiting == state.active {
            self.run(&mut state);
        }
    }

    /// One dispatch for every waiting slot's points; wakes them.
    fn run(&self, state: &mut BatchState) {
        let slots: Vec<(usize, Vec<Vec3>)> =
            state.requests.iter_mut().enumerate().filter_map(|(i, r)| r.take().map(|r| (i, r))).collect();
        let all: Vec<Vec3> = slots.iter().flat_map(|(_, r)| r.iter().copied()).collect();
        match self.grid.sample(self.ctx, &all) {
            Ok(samples) => {
                let mut rest = &samples[..];
                for (slot, request) in &slots {
                    let (mine, tail) = rest.split_at(request.len());
                    state.results[*slot] = Some(Ok(mine.to_vec()));
                    rest = tail;
                }
            }
            Err(err) => {
                let message = err.to_string();
                for (slot, _) in &slots {
                    state.results[*slot] =
                        Some(Err(Error::Gpu { kernel: "sim::contact samples", message: message.clone() }));
                }
            }
        }
        state.waiting = 0;
        state.round += 1;
        self.done.notify_all();
    }
}

#[cfg(test)]
mod rapier_check;
#[cfg(test)]
mod tests;
