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
//! * [`ForwardCache`] recomputes only the links below a joint that moved (never the held wrist);
//! * the solve assembles only the lower triangle the Cholesky factorisation reads, and an
//!   untouched object's solve runs as the 1 × 1 and 3 × 3 solves the dense one reduces to.
//!
//! Trials are independent: [`simulate_batch`] runs them in parallel on the CPU, and on a GPU
//! steps them in lockstep around one dispatch of the `sdf_sample` kernel per substep.

pub mod chain;
pub mod eval;
pub mod generate;
pub mod grasps;
pub mod objects;
pub mod protocol;
pub mod video;

use std::collections::BTreeMap;

use glam::{DAffine3, DMat3, DQuat, DVec3, Vec3};

pub use protocol::{Criterion, Protocol, Push, START_TOLERANCE, Squeeze};

use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::geom::sdf::SdfGrid;
pub use crate::kernels::sdf::Sample;
use crate::robot::kinematics::ForwardCache;
use crate::robot::{JointKind, RobotModel, SurfaceOptions, SurfaceSource};

/// A hand point that can touch the object.
#[derive(Clone, Copy, Debug)]
struct ContactPoint {
    link: usize,
    local: DVec3,
    /// Share of its link's surface, m².
    area: f64,
}

/// Where the hand and object were at a substep's kinematics, for skipping the next ones.
struct FreeFlight {
    q: Vec<f64>,
    x: DVec3,
    gap: f64,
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
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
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

/// The outcome of one trial.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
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

/// Solves per substep that may change contact and drive states; one more follows if they still
/// change (see [`simulate_with`]).
const MAX_SOLVES: usize = 12;

/// Per contact, what the implicit solve needs.
struct Contact {
    point: usize,
    /// Lever from the centre of mass, world.
    lever: DVec3,
    normal: DVec3,
    /// Normal force on the object (along `normal`) at zero slip: the spring at its depth.
    normal0: f64,
    /// Tangential force on the object at zero slip: the anchored spring.
    tangent0: DVec3,
    /// Force on the object per unit slip (object point's velocity relative to the hand point's),
    /// `A·(k·h + c)`: the same normally and tangentially, so a sticking contact's force is
    /// `normal0·n + tangent0 − coefficient·slip`.
    coefficient: f64,
    /// This contact's range of the substep's hand-motion terms: (system joint, how the hand
    /// point moves per unit rate of it).
    terms: (usize, usize),
    sliding: bool,
    /// The contact pulls at the solved velocity (the object leaves the hand point faster than
    /// the spring relaxes): it carries no force this substep. A compliant contact's implicit
    /// damper would otherwise glue the object to a finger that slows down.
    separating: bool,
    /// A sliding contact's friction force on the object, unit direction (explicit, `μ·F_n`).
    slide_direction: DVec3,
    /// The normal force magnitude the explicit friction uses (the latest iterate's).
    slide_normal: f64,
    /// Where explicit friction overshot (it would drive the object past the hand point, which
    /// friction cannot do): friction instead as an implicit tangential damper on the slip, N·s/m
    /// (force on the object per unit slip velocity).
    slide_coefficient: f64,
}

impl Contact {
    /// `v` without its component along the normal.
    fn tangential(&self, v: DVec3) -> DVec3 {
        v - self.normal * self.normal.dot(v)
    }

    /// The object point's velocity relative to the hand point at the solve's unknowns `x`
    /// (object velocity, spin, then the system joints' rates).
    fn slip(&self, x: &[f64], terms: &[(usize, DVec3)]) -> DVec3 {
        let (v, w) = (DVec3::new(x[0], x[1], x[2]), DVec3::new(x[3], x[4], x[5]));
        let hand = terms[self.terms.0..self.terms.1].iter().map(|&(c, motion)| motion * x[6 + c]).sum::<DVec3>();
        v + w.cross(self.lever) - hand
    }

    /// The normal force on the object (signed along `normal`) at slip `v`.
    fn normal_force(&self, v: DVec3) -> f64 {
        self.normal0 - self.coefficient * self.normal.dot(v)
    }

    /// Turns this sliding contact's friction into an implicit damper on the slip, as firm as
    /// sticking would be at slip `v` but scaled to the cone of friction `mu`: it can stop the
    /// slip but not reverse it.
    fn damp_slip(&mut self, v: DVec3, mu: f64) {
        let sticking = self.tangential_force(v).length().max(1e-12);
        self.slide_coefficient = self.coefficient * (mu * self.slide_normal / sticking).min(1.0);
    }

    /// The sticking tangential force on the object at slip `v`.
    fn tangential_force(&self, v: DVec3) -> DVec3 {
        self.tangent0 - self.coefficient * self.tangential(v)
    }
}

/// `[r]×`.
fn cross_matrix(r: DVec3) -> DMat3 {
    DMat3::from_cols(DVec3::new(0.0, r.z, -r.y), DVec3::new(-r.z, 0.0, r.x), DVec3::new(r.y, -r.x, 0.0))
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
    let mut on_cpu = |points: &[Vec3], out: &mut Vec<Sample>| {
        out.extend(points.iter().map(|p| object.sdf.sample(*p)));
        Ok(())
    };
    simulate_with(hand, object, trial, protocol, record, &mut on_cpu)
}

/// Where a trial's contact samples come from: given hand points in the object's mesh frame,
/// append one [`Sample`] per point to `out` (the grid's [`SdfGrid::sample`] on the CPU, the
/// `sdf_sample` kernel on the GPU).
pub type Sampler<'s> = dyn FnMut(&[Vec3], &mut Vec<Sample>) -> Result<()> + 's;

/// [`simulate`] with contact samples from `sampler`.
pub fn simulate_with(
    hand: &SimHand,
    object: &SimObject,
    trial: &Trial,
    protocol: &Protocol,
    record: bool,
    sampler: &mut Sampler<'_>,
) -> Result<TrialResult> {
    protocol
        .validate()
        .map_err(|problem| Error::InvalidValue { what: format!("protocol {:?}", protocol.name), problem })?;
    let model = hand.model;
    let n = model.actuated_len();
    if trial.q.len() != n {
        return Err(Error::ShapeMismatch { what: "grasp configuration".into(), expected: n, got: trial.q.len() });
    }
    if let Some(i) = trial.q.iter().position(|v| !v.is_finite()) {
        return Err(Error::InvalidValue {
            what: format!("grasp configuration entry {i} ({})", model.actuated_names()[i]),
            problem: "is not finite".into(),
        });
    }
    if !trial.world_T_object.is_finite() {
        return Err(Error::InvalidValue { what: "object pose".into(), problem: "is not finite".into() });
    }
    let limits = model.actuated_limits();
    let mass = object.mass_under(protocol);
    let inertia_body = object.inertia_per_density * (mass / object.volume);
    let (mut q, target) = hand.squeeze(&trial.q, protocol);
    // Per actuated joint: its drive's effort (the wrist's is unlimited), and whether it is held
    // fixed (the wrist, unless the protocol drives it).
    let effort: Vec<f64> =
        (0..n).map(|i| if hand.wrist.contains(&i) { f64::INFINITY } else { hand.effort(i, protocol) }).collect();
    let held: Vec<bool> = (0..n).map(|i| hand.wrist.contains(&i) && !protocol.wrist_pd).collect();
    // Object state: pose of the mesh frame and velocities of the centre of mass.
    let (_, mut rotation, mut translation) = trial.world_T_object.to_scale_rotation_translation();
    let (mut velocity, mut spin) = (DVec3::ZERO, DVec3::ZERO);
    let com = |rotation: DQuat, translation: DVec3| translation + rotation * object.centre;
    let h = protocol.dt / protocol.substeps as f64;
    let (k_c, c_c, mu) = (protocol.contact_stiffness, protocol.contact_damping, protocol.friction);
    // The substep solve's joints (actuated index per system column, and back), each contact's
    // hand-motion terms, the drives' saturation and which drives bear on a contact.
    let (mut system_joints, mut column_of) = (Vec::<usize>::new(), vec![None::<usize>; n]);
    let (mut chain_terms, mut saturation) = (Vec::<(usize, DVec3)>::new(), Vec::<f64>::new());
    let mut bearing = Vec::<bool>::new();
    let mut flips: Vec<u8> = Vec::new();
    // The solve's matrix (row-major), right-hand side and solution, sized per substep.
    let (mut matrix, mut rhs, mut solution) = (Vec::<f64>::new(), Vec::<f64>::new(), Vec::<f64>::new());
    // The Cholesky factor, in a copy: the matrix itself serves the fallback solve.
    let mut factor = Vec::<f64>::new();
    // Link poses (world frame), per substep; only those below a moving joint are recomputed.
    let mut forward = ForwardCache::default();
    let mut bristle = vec![DVec3::ZERO; hand.points.len()];
    // Per point: its link's accumulated motion up to which it cannot touch the object (a lower
    // bound on its distance when last sampled, plus the link's motion then); a point is sampled
    // again only once its link has moved that far.
    let mut free_until = vec![0.0f64; hand.points.len()];
    let mut link_motion = vec![0.0f64; hand.links.len()];
    let mut link_last: Vec<Option<(DVec3, DQuat)>> = vec![None; hand.links.len()];
    // Per link: the least `free_until` of its points (−∞ until first sampled), so that a link
    // none of whose points can touch is skipped without visiting them; and whether any of its
    // points holds a bristle.
    let mut link_slack = vec![f64::NEG_INFINITY; hand.links.len()];
    let mut link_bristles = vec![false; hand.links.len()];
    // The configuration and object centre at the last kinematics, and the least gap then between
    // a link's sphere and the object's (−∞: some link was near).
    let mut free_flight = FreeFlight { q: Vec::new(), x: DVec3::ZERO, gap: f64::NEG_INFINITY };
    let mut contacts: Vec<Contact> = Vec::new();
    // One link's points due for sampling (offsets in the link's range), room for the largest.
    let mut due = vec![0u32; hand.links.iter().map(|l| l.range.1 - l.range.0).max().unwrap_or(0)];
    // Per substep: the points to sample (point index, world position) and their mesh-frame
    // positions, then the samples.
    let (mut queries, mut query_positions, mut samples) = (Vec::new(), Vec::new(), Vec::new());
    let mut curve = record.then(Vec::new);
    let mut path_start = DVec3::ZERO;
    let (mut push_displacements, mut max_distance) = (Vec::new(), 0.0f64);
    let (mut contacts_after_squeeze, mut max_penetration) = (0, 0.0f64);
    // The state at the first substep's contacts (every point is sampled then).
    let mut start: Option<TrialStart> = None;
    // Phases: the squeeze (no force), then each push.
    let phases: Vec<(usize, DVec3)> = std::iter::once((protocol.squeeze.steps, DVec3::ZERO))
        .chain(
            protocol.pushes.iter().map(|p| (p.steps, DVec3::from_array(p.direction) * protocol.force_per_mass * mass)),
        )
        .collect();
    for (phase, &(steps, push)) in phases.iter().enumerate() {
        if phase == 1 {
            path_start = com(rotation, translation);
        }
        let phase_start = com(rotation, translation);
        for _ in 0..steps {
            for _ in 0..protocol.substeps {
                let x = com(rotation, translation);
                let mesh_T_world = DAffine3::from_rotation_translation(rotation, translation).inverse();
                contacts.clear();
                queries.clear();
                query_positions.clear();
                let mut deepest = 0.0f64;
                // Free flight: when no link was near the object at the last kinematics and the
                // hand's and the object's motion since cannot have closed the least gap, no link
                // is near now either. Then the kinematics and the link loop are skipped; each
                // link's motion budget still grows by the object's share, with its centre
                // anywhere within the hand's motion of where it was.
                // (A joint that did not move adds nothing, even where its reach is unbounded.)
                let hand_motion: f64 = q
                    .iter()
                    .zip(&free_flight.q)
                    .zip(&hand.reach_per_rate)
                    .map(|((q, q0), r)| if q == q0 { 0.0 } else { (q - q0).abs() * r })
                    .sum();
                let skip_links = free_flight.gap - hand_motion - x.distance(free_flight.x) > 1e-9;
                if skip_links {
                    for (l, link) in hand.links.iter().enumerate() {
                        if let Some((last_centre, _)) = link_last[l] {
                            link_motion[l] += h
                                * (velocity.length()
                                    + spin.length() * (last_centre.distance(x) + hand_motion + link.radius));
                        }
                    }
                } else {
                    forward.update(model, &q);
                    free_flight.q.clone_from(&q);
                    free_flight.x = x;
                    free_flight.gap = f64::INFINITY;
                }
                let poses = forward.poses();
                for (l, link) in hand.links.iter().enumerate().filter(|_| !skip_links) {
                    let pose = poses[link.link];
                    // How far any point of this link can have moved relative to the object since
                    // the last substep: the link's own motion plus the object's.
                    let centre = match link_last[l] {
                        // The link did not move: its own share is exactly zero.
                        Some((last_centre, _)) if !forward.changed(link.link) => {
                            link_motion[l] +=
                                h * (velocity.length() + spin.length() * (last_centre.distance(x) + link.radius));
                            last_centre
                        }
                        last => {
                            let centre = pose.transform_point3(link.centre);
                            let orientation = DQuat::from_mat3(&pose.matrix3.into());
                            if let Some((last_centre, last_rotation)) = last {
                                // The angle between unit quaternions at chord c is 4·asin(c/2) ≤ (π/√2)·c.
                                let chord =
                                    (orientation - last_rotation).length().min((orientation + last_rotation).length());
                                let turn = std::f64::consts::FRAC_PI_2 * std::f64::consts::SQRT_2 * chord;
                                link_motion[l] += centre.distance(last_centre)
                                    + turn * link.radius
                                    + h * (velocity.length() + spin.length() * (centre.distance(x) + link.radius));
                            }
                            link_last[l] = Some((centre, orientation));
                            centre
                        }
                    };
                    let (distance, near_within) = (centre.distance(x), link.radius + object.radius + 0.005);
                    let near = distance <= near_within;
                    free_flight.gap =
                        if near { f64::NEG_INFINITY } else { free_flight.gap.min(distance - near_within) };
                    // The per-point test below for all of the link's points at once (the margin
                    // is far above rounding, so it skips only links whose every point it would).
                    if !near || link_slack[l] > link_motion[l] + 1e-9 {
                        if std::mem::take(&mut link_bristles[l]) {
                            bristle[link.range.0..link.range.1].fill(DVec3::ZERO);
                        }
                        continue;
                    }
                    // A point whose last distance exceeds all motion since cannot touch yet. Its
                    // bristle is already zero: only penetrating samples set one, and those leave
                    // no clearance, so the point is sampled every substep. The skipped points'
                    // least `free_until` is the link's slack; the sampled ones join it below.
                    let (count, slack) = due_points(&free_until[link.range.0..link.range.1], link_motion[l], &mut due);
                    link_slack[l] = slack;
                    for &offset in &due[..count] {
                        let i = link.range.0 + offset as usize;
                        let p = pose.transform_point3(hand.points[i].local);
                        queries.push((i, l, p));
                        query_positions.push(mesh_T_world.transform_point3(p).as_vec3());
                    }
                }
                samples.clear();
                sampler(&query_positions, &mut samples)?;
                if samples.len() != queries.len() {
                    return Err(Error::ShapeMismatch {
                        what: "contact samples".into(),
                        expected: queries.len(),
                        got: samples.len(),
                    });
                }
                // The unknowns of this substep's solve: the object's 6 velocities, then the rate of
                // every driven joint that some touching point hangs below (`column_of`).
                for &s in &system_joints {
                    column_of[s] = None;
                }
                system_joints.clear();
                chain_terms.clear();
                for ((&(i, l, p), &sample), &mesh_p) in queries.iter().zip(&samples).zip(&query_positions) {
                    let point = &hand.points[i];
                    // Outside the grid the distance is at least the band plus the way to the
                    // grid (a safe budget).
                    let d_here = sample.map_or_else(|| object.sdf.distance_bound_outside(mesh_p), |(d, _)| d);
                    free_until[i] = 0.95 * f64::from(d_here.max(0.0)) + link_motion[l];
                    link_slack[l] = link_slack[l].min(free_until[i]);
                    let Some((d, g)) = sample.filter(|(d, _)| *d < 0.0) else {
                        bristle[i] = DVec3::ZERO;
                        continue;
                    };
                    let depth = -f64::from(d);
                    deepest = deepest.max(depth);
                    let normal = (rotation * g.as_dvec3()).normalize_or_zero();
                    if normal == DVec3::ZERO {
                        continue;
                    }
                    // How the hand point moves per unit rate of each driven joint above it.
                    let first_term = chain_terms.len();
                    let mut current = point.link;
                    while let Some(j) = model.links[current].parent_joint {
                        let joint = &model.joints[j];
                        current = joint.parent;
                        let Some((a, scale)) = joint.column() else { continue };
                        if held[a] {
                            continue;
                        }
                        let column = *column_of[a].get_or_insert_with(|| {
                            system_joints.push(a);
                            system_joints.len() - 1
                        });
                        let motion = scale * joint.point_motion(&poses, p);
                        match chain_terms[first_term..].iter_mut().find(|(c, _)| *c == column) {
                            // A mimic joint moves the point through its leader's column too.
                            Some(term) => term.1 += motion,
                            None => chain_terms.push((column, motion)),
                        }
                    }
                    let a = point.area;
                    let tangential = |v: DVec3| v - normal * normal.dot(v);
                    let anchored = tangential(bristle[i]);
                    contacts.push(Contact {
                        point: i,
                        lever: p - x,
                        normal,
                        normal0: -a * k_c * depth,
                        tangent0: a * k_c * anchored,
                        coefficient: a * k_c * h + a * c_c,
                        terms: (first_term, chain_terms.len()),
                        sliding: false,
                        separating: false,
                        slide_direction: DVec3::ZERO,
                        slide_normal: 0.0,
                        slide_coefficient: 0.0,
                    });
                    bristle[i] = anchored;
                    link_bristles[l] = true;
                }
                // How the trial starts: every point is sampled at the first substep.
                if start.is_none() {
                    let first = TrialStart { max_penetration: deepest, contacts: contacts.len() };
                    start = Some(first);
                    if deepest > protocol.start_tolerance {
                        return Ok(TrialResult {
                            success: false,
                            verdict: Verdict::StartTooDeep,
                            start: first,
                            displacement: f64::NAN,
                            push_displacements: Vec::new(),
                            contacts_after_squeeze: 0,
                            max_penetration: deepest,
                            curve,
                        });
                    }
                }
                // One linearly implicit step of the object and the touching fingers together,
                // re-solved while sticking contacts leave their friction cones, contacts would
                // pull, or drives pass their effort.
                let m = system_joints.len();
                let size = 6 + m;
                let rotation_matrix = DMat3::from_quat(rotation);
                let inertia = rotation_matrix * inertia_body * rotation_matrix.transpose();
                let gravity = DVec3::from_array(protocol.gravity) * mass;
                let (k_drive, d_drive) = (protocol.stiffness, protocol.damping);
                // Per system joint: 0 in the drive's linear range, ±1 saturated at ±effort.
                saturation.clear();
                saturation.resize(m, 0.0);
                solution.clear();
                solution.resize(size, 0.0);
                matrix.resize(size * size, 0.0);
                rhs.resize(size, 0.0);
                flips.clear();
                flips.resize(m, 0u8);
                let free_object = (contacts.is_empty() && m == 0)
                    .then(|| {
                        free_object_solve(
                            mass * (1.0 + h * protocol.object_linear_damping),
                            inertia * (1.0 + h * protocol.object_angular_damping),
                            mass * velocity + h * (push + gravity),
                            inertia * spin,
                        )
                    })
                    .flatten();
                if let Some(free) = free_object {
                    solution.copy_from_slice(&free);
                }
                for iteration in (0..=MAX_SOLVES).filter(|_| free_object.is_none()) {
                    matrix.fill(0.0);
                    for r in 0..3 {
                        matrix[r * size + r] = mass * (1.0 + h * protocol.object_linear_damping);
                        for c in 0..3 {
                            matrix[(3 + r) * size + 3 + c] =
                                inertia.col(c)[r] * (1.0 + h * protocol.object_angular_damping);
                        }
                    }
                    let momentum = inertia * spin;
                    let external = push + gravity;
                    for r in 0..3 {
                        rhs[r] = mass * velocity[r] + h * external[r];
                        rhs[3 + r] = momentum[r];
                    }
                    for (s, &a) in system_joints.iter().enumerate() {
                        if saturation[s] == 0.0 {
                            matrix[(6 + s) * size + 6 + s] = h * d_drive;
                            rhs[6 + s] = h * k_drive * (target[a] - q[a]);
                        } else {
                            // A saturated drive gives its effort whatever the rate; a thousandth
                            // of its damping keeps the system definite where the contacts barely
                            // constrain the joint.
                            matrix[(6 + s) * size + 6 + s] = 1e-3 * h * d_drive;
                            rhs[6 + s] = h * saturation[s] * effort[a];
                        }
                    }
                    // The object's rows (lower triangle) and right-hand side gather every contact's
                    // share locally, in contact order as the matrix would, and are stored after.
                    let mut object_block = [[0.0f64; 6]; 6];
                    let mut object_rhs = [0.0f64; 6];
                    for r in 0..6 {
                        object_rhs[r] = rhs[r];
                        for c in 0..=r {
                            object_block[r][c] = matrix[r * size + c];
                        }
                    }
                    for contact in contacts.iter().filter(|c| !c.separating) {
                        let n = contact.normal;
                        let normal_block = DMat3::from_cols(n * n.x, n * n.y, n * n.z);
                        let (force0, b) = if contact.sliding && contact.slide_coefficient > 0.0 {
                            // Friction as an implicit damper on the slip: it can slow the slip to
                            // zero but never reverse it.
                            let b_t = contact.slide_coefficient;
                            (
                                contact.normal0 * n,
                                normal_block * contact.coefficient + (DMat3::IDENTITY - normal_block) * b_t,
                            )
                        } else if contact.sliding {
                            // Sliding: the full cone against the trial direction, no tangential stiffness.
                            (
                                contact.normal0 * n + mu * contact.slide_normal * contact.slide_direction,
                                normal_block * contact.coefficient,
                            )
                        } else {
                            (
                                contact.normal0 * n + contact.tangent0,
                                DMat3::from_diagonal(DVec3::splat(contact.coefficient)),
                            )
                        };
                        // The slip (object point relative to hand point) is A·x, with
                        // A = [I | −[r]× | −(hand point motion per joint rate)]; the force on the
                        // object is force0 − B·A·x. Every row gets h·Aᵀ(force0 − B·A·x): the
                        // object's momentum, and each massless joint's torque balance (the hand
                        // feels the opposite force through its own column, −motionᵀ).
                        //
                        // Only the lower triangle: the Cholesky factorisation reads no more (the
                        // fallback mirrors it). The first three columns of A are the unit axes,
                        // whose products are the entries themselves.
                        let lever_block = -cross_matrix(contact.lever);
                        let object_columns =
                            [DVec3::X, DVec3::Y, DVec3::Z, lever_block.x_axis, lever_block.y_axis, lever_block.z_axis];
                        // Column j of A against B·a: the entry itself for a unit axis.
                        let object_products =
                            |b_a: DVec3, j: usize| if j < 3 { b_a[j] } else { object_columns[j].dot(b_a) };
                        for (ci, &a_i) in object_columns.iter().enumerate() {
                            let b_a = if ci < 3 { b.col(ci) } else { b * a_i };
                            object_rhs[ci] += h * if ci < 3 { force0[ci] } else { a_i.dot(force0) };
                            for (cj, entry) in object_block[ci][..=ci].iter_mut().enumerate() {
                                *entry += h * object_products(b_a, cj);
                            }
                        }
                        let terms = &chain_terms[contact.terms.0..contact.terms.1];
                        for (ti, &(c_i, motion_i)) in terms.iter().enumerate() {
                            let (col_i, a_i) = (6 + c_i, -motion_i);
                            let b_a = b * a_i;
                            rhs[col_i] += h * a_i.dot(force0);
                            let row_i = &mut matrix[col_i * size..col_i * size + col_i + 1];
                            for (cj, entry) in row_i[..6].iter_mut().enumerate() {
                                *entry += h * object_products(b_a, cj);
                            }
                            for &(c_j, motion_j) in &terms[..=ti] {
                                let (col_j, a_j) = (6 + c_j, -motion_j);
                                matrix[col_i.max(col_j) * size + col_i.min(col_j)] += h * a_j.dot(b_a);
                            }
                        }
                    }
                    for r in 0..6 {
                        rhs[r] = object_rhs[r];
                        matrix[r * size..r * size + r + 1].copy_from_slice(&object_block[r][..=r]);
                    }
                    factor.clear();
                    factor.extend_from_slice(&matrix);
                    solution.clear();
                    solution.extend_from_slice(&rhs);
                    if !crate::linalg::solve_spd_in_place(&mut factor, &mut solution, 0.0) {
                        for r in 0..size {
                            for c in 0..r {
                                matrix[c * size + r] = matrix[r * size + c];
                            }
                        }
                        solution = solve_general(&matrix, &rhs, size).unwrap_or_else(|| vec![0.0; size]);
                    }
                    if iteration == MAX_SOLVES {
                        break;
                    }
                    let mut changed = false;
                    for contact in contacts.iter_mut().filter(|c| !c.separating) {
                        let slip = contact.slip(&solution, &chain_terms);
                        if contact.normal_force(slip) > 0.0 {
                            contact.separating = true;
                            changed = true;
                            continue;
                        }
                        let normal_force = -contact.normal_force(slip).min(0.0);
                        if !contact.sliding {
                            let tangential = contact.tangential_force(slip);
                            if tangential.length() > mu * normal_force + 1e-12 {
                                // Slides, with friction along the force sticking would have needed.
                                contact.sliding = true;
                                contact.slide_direction = tangential.normalize_or_zero();
                                contact.slide_normal = normal_force;
                                changed = true;
                            }
                        } else if contact.slide_coefficient == 0.0 {
                            if contact.tangential(slip).dot(contact.slide_direction) > 0.0 {
                                // Overshoot: the explicit force carried the object past the hand
                                // point.
                                contact.damp_slip(slip, mu);
                                changed = true;
                            } else if (normal_force - contact.slide_normal).abs() > 0.05 * contact.slide_normal {
                                contact.slide_normal = normal_force;
                                changed = true;
                            }
                        }
                    }
                    // Drives: the torque k·e − d·q̇ stays within ±effort; a saturated drive
                    // holds its effort while the linear one would exceed it, and only against a
                    // contact that bears on it (with none, a massless link would fly).
                    bearing.clear();
                    bearing.resize(m, false);
                    for contact in contacts.iter().filter(|c| !c.separating) {
                        for &(column, _) in &chain_terms[contact.terms.0..contact.terms.1] {
                            bearing[column] = true;
                        }
                    }
                    for (s, &a) in system_joints.iter().enumerate() {
                        let e = effort[a];
                        let torque = k_drive * (target[a] - q[a]) - d_drive * solution[6 + s];
                        let next = if !bearing[s] {
                            0.0
                        } else if saturation[s] == 0.0 {
                            if torque > e {
                                1.0
                            } else if torque < -e {
                                -1.0
                            } else {
                                0.0
                            }
                        } else if saturation[s] * torque < e {
                            0.0
                        } else {
                            saturation[s]
                        };
                        // A drive may switch twice per substep: more would be the iteration
                        // cycling, not the physics.
                        if next != saturation[s] && flips[s] < 2 {
                            saturation[s] = next;
                            flips[s] += 1;
                            changed = true;
                        }
                    }
                    if !changed {
                        break;
                    }
                    if iteration + 1 == MAX_SOLVES {
                        // Still changing: the last solve takes every explicitly sliding contact
                        // as its implicit damper, which dissipates whatever the states were.
                        for contact in contacts.iter_mut().filter(|c| !c.separating && c.sliding) {
                            if contact.slide_coefficient == 0.0 {
                                let slip = contact.slip(&solution, &chain_terms);
                                contact.damp_slip(slip, mu);
                            }
                        }
                    }
                }
                let (v_new, w_new) = (
                    DVec3::new(solution[0], solution[1], solution[2]),
                    DVec3::new(solution[3], solution[4], solution[5]),
                );
                // The tangential springs stretch by the slip over the step; a sliding contact's
                // anchor is dragged along so that the spring holds no more than the cone allows.
                for contact in contacts.iter().filter(|c| !c.separating) {
                    let slip = contact.slip(&solution, &chain_terms);
                    let cap = -mu * contact.normal_force(slip).min(0.0);
                    let a = hand.points[contact.point].area;
                    let mut stretch = bristle[contact.point] - h * contact.tangential(slip);
                    if stretch.length() * a * k_c > cap {
                        stretch = stretch.normalize_or_zero() * (cap / (a * k_c));
                    }
                    bristle[contact.point] = stretch;
                }
                velocity = v_new;
                spin = w_new;
                let x_new = x + h * velocity;
                rotation = (DQuat::from_scaled_axis(spin * h) * rotation).normalize();
                translation = x_new - rotation * object.centre;
                // Joints that no touching point hangs below feel no contact torque: their
                // massless drives run at k·e/d.
                for i in 0..n {
                    if held[i] {
                        continue;
                    }
                    let rate = match column_of[i] {
                        Some(s) => solution[6 + s],
                        None => k_drive * (target[i] - q[i]) / d_drive,
                    };
                    q[i] = (q[i] + h * rate).clamp(limits[i].0, limits[i].1);
                }
                if phase == 0 {
                    max_penetration = deepest;
                    contacts_after_squeeze = contacts.len();
                }
            }
            let x = com(rotation, translation);
            if phase >= 1 {
                max_distance = max_distance.max(x.distance(path_start));
            }
            if let Some(curve) = curve.as_mut() {
                curve.push(x.as_vec3().to_array());
            }
        }
        if phase >= 1 {
            push_displacements.push(com(rotation, translation).distance(phase_start));
        }
    }
    let final_distance = com(rotation, translation).distance(path_start);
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

/// Writes to the front of `due` the offsets of the points whose `free_until` is not above
/// `motion` (in order), and returns their count and the least `free_until` of the others (∞ if
/// none). `due` must be at least as long as `free_until`.
///
/// Every substep scans each visited link's points (about 1,200 per contact substep on the bench
/// grasps, most of them skipped), so the test runs on four points at a time and only the due ones
/// leave the lanes. The lane minima are combined at the end, exactly the minimum a sequential
/// scan gives. `due` is a slice, not a growing vector: a possible reallocation in the loop would
/// keep the lanes on the stack.
fn due_points(free_until: &[f64], motion: f64, due: &mut [u32]) -> (usize, f64) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor supports AVX2, checked just above.
        return unsafe { due_points_avx2(free_until, motion, due) };
    }
    due_points_body(free_until, motion, due)
}

/// [`due_points_body`] in AVX2 lanes: one compare, blend and minimum per four points, and a
/// movemask that is zero (nothing due) for most of them. The same results: compares and minima
/// are exact.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn due_points_avx2(free_until: &[f64], motion: f64, due: &mut [u32]) -> (usize, f64) {
    use std::arch::x86_64::*;
    let due = &mut due[..free_until.len()];
    let chunks = free_until.chunks_exact(4);
    let tail = chunks.remainder();
    let (motion_lanes, infinity) = (_mm256_set1_pd(motion), _mm256_set1_pd(f64::INFINITY));
    let (mut count, mut least) = (0, infinity);
    for (c, chunk) in chunks.enumerate() {
        // SAFETY: `chunk` holds four f64; the load has no alignment requirement.
        let free = unsafe { _mm256_loadu_pd(chunk.as_ptr()) };
        let skipped = _mm256_cmp_pd::<_CMP_GT_OQ>(free, motion_lanes);
        least = _mm256_min_pd(least, _mm256_blendv_pd(infinity, free, skipped));
        let mut mask = !(_mm256_movemask_pd(skipped) as u32) & 0xf;
        while mask != 0 {
            due[count] = 4 * c as u32 + mask.trailing_zeros();
            count += 1;
            mask &= mask - 1;
        }
    }
    let mut lanes = [0.0; 4];
    // SAFETY: `lanes` holds four f64; the store has no alignment requirement.
    unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), least) };
    let mut slack = lanes.into_iter().fold(f64::INFINITY, f64::min);
    let first_tail = free_until.len() - tail.len();
    for (k, &free) in tail.iter().enumerate() {
        if free > motion {
            slack = slack.min(free);
        } else {
            due[count] = (first_tail + k) as u32;
            count += 1;
        }
    }
    (count, slack)
}

#[inline(always)]
fn due_points_body(free_until: &[f64], motion: f64, due: &mut [u32]) -> (usize, f64) {
    let due = &mut due[..free_until.len()];
    let (mut count, mut slack) = (0, [f64::INFINITY; 4]);
    let chunks = free_until.chunks_exact(4);
    let tail = chunks.remainder();
    for (c, chunk) in chunks.enumerate() {
        let mut mask = 0u32;
        for (lane, (&free, least)) in chunk.iter().zip(&mut slack).enumerate() {
            let skipped = free > motion;
            mask |= u32::from(!skipped) << lane;
            *least = if skipped && free < *least { free } else { *least };
        }
        while mask != 0 {
            due[count] = 4 * c as u32 + mask.trailing_zeros();
            count += 1;
            mask &= mask - 1;
        }
    }
    let first_tail = free_until.len() - tail.len();
    for (k, &free) in tail.iter().enumerate() {
        if free > motion {
            slack[0] = slack[0].min(free);
        } else {
            due[count] = (first_tail + k) as u32;
            count += 1;
        }
    }
    (count, slack.into_iter().fold(f64::INFINITY, f64::min))
}

/// The substep solve of an object that nothing touches, `[velocity, spin]`: the system is block
/// diagonal (`linear` times the identity, then `angular`), and the dense Cholesky solve of it
/// reduces, operation for operation, to these 1 × 1 solves and one 3 × 3 solve (its other
/// products are exact zeros). `None` where that solve would fail, for the general path to handle.
fn free_object_solve(linear: f64, angular: DMat3, momentum: DVec3, angular_momentum: DVec3) -> Option<[f64; 6]> {
    if !(linear > 0.0) || !linear.is_finite() {
        return None;
    }
    let root = linear.sqrt();
    let mut block = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            block[r * 3 + c] = angular.col(c)[r];
        }
    }
    let mut spin = angular_momentum.to_array();
    if !crate::linalg::solve_spd_in_place(&mut block, &mut spin, 0.0) {
        return None;
    }
    let velocity = momentum.to_array().map(|b| b / root / root);
    velocity.iter().all(|v| v.is_finite()).then_some([velocity[0], velocity[1], velocity[2], spin[0], spin[1], spin[2]])
}

/// Gaussian elimination with partial pivoting for an `n × n` system (row-major `a`) that the
/// Cholesky solve refuses (a drive saturated on contacts that barely constrain it leaves the
/// matrix only semi-definite).
fn solve_general(a: &[f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    let (mut m, mut x) = (a.to_vec(), b.to_vec());
    for col in 0..n {
        let pivot = (col..n).max_by(|&i, &j| m[i * n + col].abs().total_cmp(&m[j * n + col].abs()))?;
        if m[pivot * n + col].abs() < 1e-300 {
            return None;
        }
        for k in 0..n {
            m.swap(col * n + k, pivot * n + k);
        }
        x.swap(col, pivot);
        for row in col + 1..n {
            let f = m[row * n + col] / m[col * n + col];
            for k in col..n {
                m[row * n + k] -= f * m[col * n + k];
            }
            x[row] -= f * x[col];
        }
    }
    for col in (0..n).rev() {
        let mut s = x[col];
        for k in col + 1..n {
            s -= m[col * n + k] * x[k];
        }
        x[col] = s / m[col * n + col];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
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
) -> Vec<Result<TrialResult>> {
    use rayon::prelude::*;
    trials.par_iter().map(|t| simulate(hand, object, t, protocol, record)).collect()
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
    let ctx = match backend {
        crate::Backend::Cpu => return Ok(simulate_batch_cpu(hand, object, trials, protocol, record)),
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
