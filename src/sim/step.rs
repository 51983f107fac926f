//! The simulator's core: one trial's state and the phases of its substep, each a function, in the
//! order they run (the model they implement is described in [`super`]).
//!
//! A trial is three things: its [`TrialSetup`] (the validated inputs and what follows from them,
//! fixed for the trial), its [`TrialState`] (what one substep hands the next: the joints, the
//! object's pose and velocities, the friction springs, and the bookkeeping that lets a substep
//! skip points that cannot touch), and [`SubstepWork`] (per-substep working memory, kept only to
//! reuse its allocations). A substep runs these phases:
//!
//! 1. [`sample_points`]: the hand's kinematics, and the hand points that may touch the object,
//!    sampled against its distance grid (the one phase that leaves the trial: the `sampler` is
//!    the CPU grid or a shared GPU dispatch);
//! 2. [`gather_contacts`]: the touching points as contacts, with how each moves per unit rate of
//!    the joints above it (which makes those joints unknowns of the solve);
//! 3. [`solve_substep`]: the linearly implicit step of the object and the touching fingers
//!    together, re-solved while contacts and drives change state: [`assemble`] the system,
//!    [`factor_and_solve`] it, then [`update_contact_states`] and [`update_drive_states`];
//! 4. [`integrate`]: the friction springs, the object's pose and the joints move on.
//!
//! The protocol (the squeeze, then each push, and the displacement it judges) runs the substeps
//! in [`super::simulate_with`]. A GPU port follows the same phases with the same state.

use glam::{DAffine3, DMat3, DQuat, DVec3, Vec3};

use super::{Protocol, Sample, SimHand, SimObject, Trial};
use crate::error::{Error, Result};
use crate::robot::kinematics::ForwardCache;

/// Solves per substep that may change contact and drive states; one more follows if they still
/// change (see [`solve_substep`]).
const MAX_SOLVES: usize = 12;

/// What stays fixed through one trial: its inputs, validated, and what follows from them.
pub(super) struct TrialSetup<'a> {
    pub hand: &'a SimHand<'a>,
    pub object: &'a SimObject,
    pub protocol: &'a Protocol,
    /// Per actuated joint: its limits, rad or m.
    limits: Vec<(f64, f64)>,
    /// The object's mass under the protocol, kg.
    pub mass: f64,
    /// The object's inertia about its centre of mass, mesh frame, kg·m².
    inertia_body: DMat3,
    /// Per actuated joint: the drive's target (the squeezed grasp).
    target: Vec<f64>,
    /// Per actuated joint: its drive's effort (the wrist's is unlimited).
    effort: Vec<f64>,
    /// Per actuated joint: held fixed (the wrist, unless the protocol drives it).
    held: Vec<bool>,
    /// The substep, s.
    h: f64,
    /// Contact stiffness (N/m per m²), damping (N·s/m per m²), friction coefficient.
    k_c: f64,
    c_c: f64,
    mu: f64,
}

impl<'a> TrialSetup<'a> {
    /// Validates `trial` and `protocol` and prepares the trial; also returns the configuration
    /// the trial starts at (the grasp, before the squeeze moves it).
    ///
    /// Errors: a protocol that does not validate, a configuration of the wrong length or not
    /// finite, an object pose that is not finite.
    pub fn new(
        hand: &'a SimHand<'a>,
        object: &'a SimObject,
        trial: &Trial,
        protocol: &'a Protocol,
    ) -> Result<(TrialSetup<'a>, Vec<f64>)> {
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
        let mass = object.mass_under(protocol);
        let (q, target) = hand.squeeze(&trial.q, protocol);
        let setup = TrialSetup {
            hand,
            object,
            protocol,
            limits: model.actuated_limits(),
            mass,
            inertia_body: object.inertia_per_density * (mass / object.volume),
            target,
            effort: (0..n)
                .map(|i| if hand.wrist.contains(&i) { f64::INFINITY } else { hand.effort(i, protocol) })
                .collect(),
            held: (0..n).map(|i| hand.wrist.contains(&i) && !protocol.wrist_pd).collect(),
            h: protocol.dt / protocol.substeps as f64,
            k_c: protocol.contact_stiffness,
            c_c: protocol.contact_damping,
            mu: protocol.friction,
        };
        Ok((setup, q))
    }
}

/// Where the hand and object were at a substep's kinematics, for skipping the next ones.
struct FreeFlight {
    q: Vec<f64>,
    x: DVec3,
    gap: f64,
}

/// What one substep hands the next.
pub(super) struct TrialState {
    /// The actuated joints, rad or m.
    q: Vec<f64>,
    /// The object's mesh frame in the world.
    rotation: DQuat,
    translation: DVec3,
    /// The object's centre-of-mass velocity (m/s) and spin (rad/s), world.
    velocity: DVec3,
    spin: DVec3,
    /// Link poses (world frame); only those below a moving joint are recomputed.
    forward: ForwardCache,
    /// Per hand point: its tangential friction spring's stretch, world, m.
    bristle: Vec<DVec3>,
    /// Per point: its link's accumulated motion up to which it cannot touch the object (a lower
    /// bound on its distance when last sampled, plus the link's motion then); a point is sampled
    /// again only once its link has moved that far.
    free_until: Vec<f64>,
    /// Per link: its accumulated motion relative to the object, m.
    link_motion: Vec<f64>,
    /// Per link: its centre and orientation when last placed.
    link_last: Vec<Option<(DVec3, DQuat)>>,
    /// Per link: the least `free_until` of its points (−∞ until first sampled), so that a link
    /// none of whose points can touch is skipped without visiting them.
    link_slack: Vec<f64>,
    /// Per link: whether any of its points holds a bristle.
    link_bristles: Vec<bool>,
    /// The configuration and object centre at the last kinematics, and the least gap then between
    /// a link's sphere and the object's (−∞: some link was near).
    free_flight: FreeFlight,
}

impl TrialState {
    /// At rest at `trial`'s object pose, the joints at `q`.
    pub fn new(setup: &TrialSetup, trial: &Trial, q: Vec<f64>) -> TrialState {
        let (points, links) = (setup.hand.points.len(), setup.hand.links.len());
        let (_, rotation, translation) = trial.world_T_object.to_scale_rotation_translation();
        TrialState {
            q,
            rotation,
            translation,
            velocity: DVec3::ZERO,
            spin: DVec3::ZERO,
            forward: ForwardCache::default(),
            bristle: vec![DVec3::ZERO; points],
            free_until: vec![0.0; points],
            link_motion: vec![0.0; links],
            link_last: vec![None; links],
            link_slack: vec![f64::NEG_INFINITY; links],
            link_bristles: vec![false; links],
            free_flight: FreeFlight { q: Vec::new(), x: DVec3::ZERO, gap: f64::NEG_INFINITY },
        }
    }

    /// The object's centre of mass, world, m.
    pub fn centre_of_mass(&self, object: &SimObject) -> DVec3 {
        self.translation + self.rotation * object.centre
    }

    /// The joints and the object's pose now, as a picture needs them.
    pub fn snapshot(&self, phase: usize, step: usize) -> super::TrialFrame {
        super::TrialFrame {
            phase,
            step,
            q: self.q.clone(),
            world_T_object: DAffine3::from_rotation_translation(self.rotation, self.translation),
        }
    }
}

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

/// One substep's working memory; nothing in it survives the substep but its allocations.
pub(super) struct SubstepWork {
    /// This substep's contacts.
    contacts: Vec<Contact>,
    /// The solve's joints: actuated index per system column, and back.
    system_joints: Vec<usize>,
    column_of: Vec<Option<usize>>,
    /// Each contact's hand-motion terms (system column, point motion per unit rate).
    chain_terms: Vec<(usize, DVec3)>,
    /// Per system joint: 0 in the drive's linear range, ±1 saturated at ±effort.
    saturation: Vec<f64>,
    /// Per system joint: whether a contact bears on it.
    bearing: Vec<bool>,
    /// Per system joint: how often its drive switched this substep.
    flips: Vec<u8>,
    /// The solve's matrix (row-major, lower triangle), right-hand side and solution.
    matrix: Vec<f64>,
    rhs: Vec<f64>,
    solution: Vec<f64>,
    /// The Cholesky factor, in a copy: the matrix itself serves the fallback solve.
    factor: Vec<f64>,
    /// One link's points due for sampling (offsets in the link's range), room for the largest.
    due: Vec<u32>,
    /// The points to sample (point index, link, world position), their mesh-frame positions,
    /// then the samples.
    queries: Vec<(usize, usize, DVec3)>,
    query_positions: Vec<Vec3>,
    samples: Vec<Sample>,
    /// The deepest hand point this substep, m.
    pub deepest: f64,
}

impl SubstepWork {
    pub fn new(hand: &SimHand) -> SubstepWork {
        SubstepWork {
            contacts: Vec::new(),
            system_joints: Vec::new(),
            column_of: vec![None; hand.model.actuated_len()],
            chain_terms: Vec::new(),
            saturation: Vec::new(),
            bearing: Vec::new(),
            flips: Vec::new(),
            matrix: Vec::new(),
            rhs: Vec::new(),
            solution: Vec::new(),
            factor: Vec::new(),
            due: vec![0; hand.links.iter().map(|l| l.range.1 - l.range.0).max().unwrap_or(0)],
            queries: Vec::new(),
            query_positions: Vec::new(),
            samples: Vec::new(),
            deepest: 0.0,
        }
    }

    /// Hand points touching the object this substep.
    pub fn contact_count(&self) -> usize {
        self.contacts.len()
    }
}

/// Phase 1: the hand points that may touch the object, placed and sampled through `sampler`.
///
/// Free flight: when no link was near the object at the last kinematics and the hand's and the
/// object's motion since cannot have closed the least gap, no link is near now either. Then the
/// kinematics and the link loop are skipped; each link's motion budget still grows by the
/// object's share, with its centre anywhere within the hand's motion of where it was. (A joint
/// that did not move adds nothing, even where its reach is unbounded.) Otherwise each link near
/// the object offers its points whose `free_until` its motion has reached.
///
/// The sampler is called every substep, with no points in free flight (a GPU batch steps its
/// trials in lockstep around it). Errors: the sampler's, or a sample count that does not match.
pub(super) fn sample_points(
    setup: &TrialSetup,
    state: &mut TrialState,
    work: &mut SubstepWork,
    sampler: &mut super::Sampler<'_>,
) -> Result<()> {
    let (hand, object, h) = (setup.hand, setup.object, setup.h);
    let x = state.centre_of_mass(object);
    let mesh_T_world = DAffine3::from_rotation_translation(state.rotation, state.translation).inverse();
    work.contacts.clear();
    work.queries.clear();
    work.query_positions.clear();
    let (velocity, spin) = (state.velocity, state.spin);
    let hand_motion: f64 = state
        .q
        .iter()
        .zip(&state.free_flight.q)
        .zip(&hand.reach_per_rate)
        .map(|((q, q0), r)| if q == q0 { 0.0 } else { (q - q0).abs() * r })
        .sum();
    let skip_links = state.free_flight.gap - hand_motion - x.distance(state.free_flight.x) > 1e-9;
    if skip_links {
        for (l, link) in hand.links.iter().enumerate() {
            if let Some((last_centre, _)) = state.link_last[l] {
                state.link_motion[l] +=
                    h * (velocity.length() + spin.length() * (last_centre.distance(x) + hand_motion + link.radius));
            }
        }
    } else {
        state.forward.update(hand.model, &state.q);
        state.free_flight.q.clone_from(&state.q);
        state.free_flight.x = x;
        state.free_flight.gap = f64::INFINITY;
    }
    let poses = state.forward.poses();
    let (link_motion, link_last, link_slack) =
        (&mut state.link_motion[..], &mut state.link_last[..], &mut state.link_slack[..]);
    let (link_bristles, bristle, free_until) =
        (&mut state.link_bristles[..], &mut state.bristle[..], &state.free_until[..]);
    for (l, link) in hand.links.iter().enumerate().filter(|_| !skip_links) {
        let pose = poses[link.link];
        // How far any point of this link can have moved relative to the object since the last
        // substep: the link's own motion plus the object's.
        let centre = match link_last[l] {
            // The link did not move: its own share is exactly zero.
            Some((last_centre, _)) if !state.forward.changed(link.link) => {
                link_motion[l] += h * (velocity.length() + spin.length() * (last_centre.distance(x) + link.radius));
                last_centre
            }
            last => {
                let centre = pose.transform_point3(link.centre);
                let orientation = DQuat::from_mat3(&pose.matrix3);
                if let Some((last_centre, last_rotation)) = last {
                    // The angle between unit quaternions at chord c is 4·asin(c/2) ≤ (π/√2)·c.
                    let chord = (orientation - last_rotation).length().min((orientation + last_rotation).length());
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
        state.free_flight.gap =
            if near { f64::NEG_INFINITY } else { state.free_flight.gap.min(distance - near_within) };
        // The per-point test below for all of the link's points at once (the margin is far
        // above rounding, so it skips only links whose every point it would).
        if !near || link_slack[l] > link_motion[l] + 1e-9 {
            if std::mem::take(&mut link_bristles[l]) {
                bristle[link.range.0..link.range.1].fill(DVec3::ZERO);
            }
            continue;
        }
        // A point whose last distance exceeds all motion since cannot touch yet. Its bristle is
        // already zero: only penetrating samples set one, and those leave no clearance, so the
        // point is sampled every substep. The skipped points' least `free_until` is the link's
        // slack; the sampled ones join it in `gather_contacts`.
        let (count, slack) = due_points(&free_until[link.range.0..link.range.1], link_motion[l], &mut work.due);
        link_slack[l] = slack;
        for &offset in &work.due[..count] {
            let i = link.range.0 + offset as usize;
            let p = pose.transform_point3(hand.points[i].local);
            work.queries.push((i, l, p));
            work.query_positions.push(mesh_T_world.transform_point3(p).as_vec3());
        }
    }
    work.samples.clear();
    sampler(&work.query_positions, &mut work.samples)?;
    if work.samples.len() != work.queries.len() {
        return Err(Error::ShapeMismatch {
            what: "contact samples".into(),
            expected: work.queries.len(),
            got: work.samples.len(),
        });
    }
    Ok(())
}

/// Phase 2: the sampled points' clearances, and the touching ones as contacts, with the joints
/// they hang below as the solve's unknowns (`column_of`: the object's 6 velocities, then the
/// rate of every driven joint that some touching point hangs below). Sets `work.deepest`.
pub(super) fn gather_contacts(setup: &TrialSetup, state: &mut TrialState, work: &mut SubstepWork) {
    let (hand, object, model) = (setup.hand, setup.object, setup.hand.model);
    let (k_c, c_c, h) = (setup.k_c, setup.c_c, setup.h);
    let x = state.centre_of_mass(object);
    for &s in &work.system_joints {
        work.column_of[s] = None;
    }
    work.system_joints.clear();
    work.chain_terms.clear();
    let poses = state.forward.poses();
    let (free_until, link_slack, link_motion) =
        (&mut state.free_until[..], &mut state.link_slack[..], &state.link_motion[..]);
    let (bristle, link_bristles) = (&mut state.bristle[..], &mut state.link_bristles[..]);
    let mut deepest = 0.0f64;
    for ((&(i, l, p), &sample), &mesh_p) in work.queries.iter().zip(&work.samples).zip(&work.query_positions) {
        let point = &hand.points[i];
        // Outside the grid the distance is at least the band plus the way to the grid (a safe
        // budget).
        let d_here = sample.map_or_else(|| object.sdf.distance_bound_outside(mesh_p), |(d, _)| d);
        free_until[i] = 0.95 * f64::from(d_here.max(0.0)) + link_motion[l];
        link_slack[l] = link_slack[l].min(free_until[i]);
        let Some((d, g)) = sample.filter(|(d, _)| *d < 0.0) else {
            bristle[i] = DVec3::ZERO;
            continue;
        };
        let depth = -f64::from(d);
        deepest = deepest.max(depth);
        let normal = (state.rotation * g.as_dvec3()).normalize_or_zero();
        if normal == DVec3::ZERO {
            continue;
        }
        // How the hand point moves per unit rate of each driven joint above it.
        let first_term = work.chain_terms.len();
        let mut current = point.link;
        while let Some(j) = model.links[current].parent_joint {
            let joint = &model.joints[j];
            current = joint.parent;
            let Some((a, scale)) = joint.column() else { continue };
            if setup.held[a] {
                continue;
            }
            let system_joints = &mut work.system_joints;
            let column = *work.column_of[a].get_or_insert_with(|| {
                system_joints.push(a);
                system_joints.len() - 1
            });
            let motion = scale * joint.point_motion(poses, p);
            match work.chain_terms[first_term..].iter_mut().find(|(c, _)| *c == column) {
                // A mimic joint moves the point through its leader's column too.
                Some(term) => term.1 += motion,
                None => work.chain_terms.push((column, motion)),
            }
        }
        let a = point.area;
        let tangential = |v: DVec3| v - normal * normal.dot(v);
        let anchored = tangential(bristle[i]);
        work.contacts.push(Contact {
            point: i,
            lever: p - x,
            normal,
            normal0: -a * k_c * depth,
            tangent0: a * k_c * anchored,
            coefficient: a * k_c * h + a * c_c,
            terms: (first_term, work.chain_terms.len()),
            sliding: false,
            separating: false,
            slide_direction: DVec3::ZERO,
            slide_normal: 0.0,
            slide_coefficient: 0.0,
        });
        bristle[i] = anchored;
        link_bristles[l] = true;
    }
    work.deepest = deepest;
}

/// Phase 3: one linearly implicit step of the object and the touching fingers together, under
/// the external force `push` (N, world) and gravity, re-solved while sticking contacts leave
/// their friction cones, contacts would pull, or drives pass their effort (at most
/// [`MAX_SOLVES`] times, then once more with every sliding contact damped). Leaves the object's
/// new velocities and the system joints' rates in `work.solution`.
pub(super) fn solve_substep(setup: &TrialSetup, state: &TrialState, work: &mut SubstepWork, push: DVec3) {
    let protocol = setup.protocol;
    let (mass, h) = (setup.mass, setup.h);
    let m = work.system_joints.len();
    let size = 6 + m;
    let rotation_matrix = DMat3::from_quat(state.rotation);
    let inertia = rotation_matrix * setup.inertia_body * rotation_matrix.transpose();
    let gravity = DVec3::from_array(protocol.gravity) * mass;
    work.saturation.clear();
    work.saturation.resize(m, 0.0);
    work.solution.clear();
    work.solution.resize(size, 0.0);
    work.matrix.resize(size * size, 0.0);
    work.rhs.resize(size, 0.0);
    work.flips.clear();
    work.flips.resize(m, 0u8);
    let free_object = (work.contacts.is_empty() && m == 0)
        .then(|| {
            free_object_solve(
                mass * (1.0 + h * protocol.object_linear_damping),
                inertia * (1.0 + h * protocol.object_angular_damping),
                mass * state.velocity + h * (push + gravity),
                inertia * state.spin,
            )
        })
        .flatten();
    if let Some(free) = free_object {
        work.solution.copy_from_slice(&free);
        return;
    }
    for iteration in 0..=MAX_SOLVES {
        assemble(setup, state, work, inertia, push + gravity);
        factor_and_solve(work);
        if iteration == MAX_SOLVES {
            break;
        }
        // Both updates run every time: each records its own changes.
        let contacts_changed = update_contact_states(setup, work);
        let drives_changed = update_drive_states(setup, state, work);
        if !(contacts_changed || drives_changed) {
            break;
        }
        if iteration + 1 == MAX_SOLVES {
            // Still changing: the last solve takes every explicitly sliding contact as its
            // implicit damper, which dissipates whatever the states were.
            let (contacts, solution, chain_terms) = (&mut work.contacts, &work.solution, &work.chain_terms);
            for contact in contacts.iter_mut().filter(|c| !c.separating && c.sliding) {
                if contact.slide_coefficient == 0.0 {
                    let slip = contact.slip(solution, chain_terms);
                    contact.damp_slip(slip, setup.mu);
                }
            }
        }
    }
}

/// The substep's system at the current contact and drive states (lower triangle and right-hand
/// side): the object's momentum balance under `external` (N, world) and each massless system
/// joint's torque balance, with every non-separating contact's share. `inertia` is the object's,
/// world frame.
fn assemble(setup: &TrialSetup, state: &TrialState, work: &mut SubstepWork, inertia: DMat3, external: DVec3) {
    let protocol = setup.protocol;
    let (mass, h, mu) = (setup.mass, setup.h, setup.mu);
    let (k_drive, d_drive) = (protocol.stiffness, protocol.damping);
    let size = 6 + work.system_joints.len();
    // Slices, not the vectors: their (pointer, length) stay in registers through the loops' stores.
    let (contacts, system_joints, chain_terms) = (&work.contacts[..], &work.system_joints[..], &work.chain_terms[..]);
    let (saturation, matrix, rhs) = (&work.saturation[..], &mut work.matrix[..], &mut work.rhs[..]);
    matrix.fill(0.0);
    for r in 0..3 {
        matrix[r * size + r] = mass * (1.0 + h * protocol.object_linear_damping);
        for c in 0..3 {
            matrix[(3 + r) * size + 3 + c] = inertia.col(c)[r] * (1.0 + h * protocol.object_angular_damping);
        }
    }
    let momentum = inertia * state.spin;
    for r in 0..3 {
        rhs[r] = mass * state.velocity[r] + h * external[r];
        rhs[3 + r] = momentum[r];
    }
    for (s, &a) in system_joints.iter().enumerate() {
        if saturation[s] == 0.0 {
            matrix[(6 + s) * size + 6 + s] = h * d_drive;
            rhs[6 + s] = h * k_drive * (setup.target[a] - state.q[a]);
        } else {
            // A saturated drive gives its effort whatever the rate; a thousandth of its damping
            // keeps the system definite where the contacts barely constrain the joint.
            matrix[(6 + s) * size + 6 + s] = 1e-3 * h * d_drive;
            rhs[6 + s] = h * saturation[s] * setup.effort[a];
        }
    }
    // The object's rows (lower triangle) and right-hand side gather every contact's share
    // locally, in contact order as the matrix would, and are stored after.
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
            // Friction as an implicit damper on the slip: it can slow the slip to zero but never
            // reverse it.
            let b_t = contact.slide_coefficient;
            (contact.normal0 * n, normal_block * contact.coefficient + (DMat3::IDENTITY - normal_block) * b_t)
        } else if contact.sliding {
            // Sliding: the full cone against the trial direction, no tangential stiffness.
            (
                contact.normal0 * n + mu * contact.slide_normal * contact.slide_direction,
                normal_block * contact.coefficient,
            )
        } else {
            (contact.normal0 * n + contact.tangent0, DMat3::from_diagonal(DVec3::splat(contact.coefficient)))
        };
        // The slip (object point relative to hand point) is A·x, with
        // A = [I | −[r]× | −(hand point motion per joint rate)]; the force on the object is
        // force0 − B·A·x. Every row gets h·Aᵀ(force0 − B·A·x): the object's momentum, and each
        // massless joint's torque balance (the hand feels the opposite force through its own
        // column, −motionᵀ).
        //
        // Only the lower triangle: the Cholesky factorisation reads no more (the fallback
        // mirrors it). The first three columns of A are the unit axes, whose products are the
        // entries themselves.
        let lever_block = -cross_matrix(contact.lever);
        let object_columns = [DVec3::X, DVec3::Y, DVec3::Z, lever_block.x_axis, lever_block.y_axis, lever_block.z_axis];
        // Column j of A against B·a: the entry itself for a unit axis.
        let object_products = |b_a: DVec3, j: usize| if j < 3 { b_a[j] } else { object_columns[j].dot(b_a) };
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
}

/// The assembled system solved into `work.solution`: by Cholesky on a copy of its lower
/// triangle, else (a saturated drive on contacts that barely constrain it leaves the matrix only
/// semi-definite) by elimination with pivoting on the symmetric matrix; zero if both fail.
fn factor_and_solve(work: &mut SubstepWork) {
    let size = 6 + work.system_joints.len();
    let SubstepWork { matrix, rhs, solution, factor, .. } = work;
    factor.clear();
    factor.extend_from_slice(matrix);
    solution.clear();
    solution.extend_from_slice(rhs);
    if !crate::linalg::solve_spd_in_place(factor, solution, 0.0) {
        for r in 0..size {
            for c in 0..r {
                matrix[c * size + r] = matrix[r * size + c];
            }
        }
        *solution = solve_general(matrix, rhs, size).unwrap_or_else(|| vec![0.0; size]);
    }
}

/// Each non-separating contact's state at the solved velocities: one that would pull separates;
/// a sticking one whose force leaves the friction cone slides; a sliding one that overshot
/// becomes a damper, or takes the new normal force where it changed by more than 5 %. Returns
/// whether any changed.
fn update_contact_states(setup: &TrialSetup, work: &mut SubstepWork) -> bool {
    let mu = setup.mu;
    let (contacts, solution, chain_terms) = (&mut work.contacts[..], &work.solution[..], &work.chain_terms[..]);
    let mut changed = false;
    for contact in contacts.iter_mut().filter(|c| !c.separating) {
        let slip = contact.slip(solution, chain_terms);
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
                // Overshoot: the explicit force carried the object past the hand point.
                contact.damp_slip(slip, mu);
                changed = true;
            } else if (normal_force - contact.slide_normal).abs() > 0.05 * contact.slide_normal {
                contact.slide_normal = normal_force;
                changed = true;
            }
        }
    }
    changed
}

/// Each system joint's drive at the solved rates: the torque `k·e − d·q̇` stays within ±effort;
/// a saturated drive holds its effort while the linear one would exceed it, and only against a
/// contact that bears on it (with none, a massless link would fly). A drive may switch twice per
/// substep: more would be the iteration cycling, not the physics. Returns whether any changed.
fn update_drive_states(setup: &TrialSetup, state: &TrialState, work: &mut SubstepWork) -> bool {
    let (k_drive, d_drive) = (setup.protocol.stiffness, setup.protocol.damping);
    let m = work.system_joints.len();
    work.bearing.clear();
    work.bearing.resize(m, false);
    let (contacts, system_joints, chain_terms) = (&work.contacts[..], &work.system_joints[..], &work.chain_terms[..]);
    let (saturation, bearing, flips) = (&mut work.saturation[..], &mut work.bearing[..], &mut work.flips[..]);
    let solution = &work.solution[..];
    for contact in contacts.iter().filter(|c| !c.separating) {
        for &(column, _) in &chain_terms[contact.terms.0..contact.terms.1] {
            bearing[column] = true;
        }
    }
    let mut changed = false;
    for (s, &a) in system_joints.iter().enumerate() {
        let e = setup.effort[a];
        let torque = k_drive * (setup.target[a] - state.q[a]) - d_drive * solution[6 + s];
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
        if next != saturation[s] && flips[s] < 2 {
            saturation[s] = next;
            flips[s] += 1;
            changed = true;
        }
    }
    changed
}

/// Phase 4: the state moves on by the solved velocities. The tangential springs stretch by the
/// slip over the step (a sliding contact's anchor is dragged along so that the spring holds no
/// more than the cone allows); the object's pose integrates its velocity and spin; the joints
/// move at their solved rates, or, where no touching point hangs below them (no contact torque),
/// at their massless drives' `k·e/d`, within their limits.
pub(super) fn integrate(setup: &TrialSetup, state: &mut TrialState, work: &SubstepWork) {
    let (h, k_c, mu) = (setup.h, setup.k_c, setup.mu);
    let (k_drive, d_drive) = (setup.protocol.stiffness, setup.protocol.damping);
    let (solution, chain_terms) = (&work.solution[..], &work.chain_terms[..]);
    let x = state.centre_of_mass(setup.object);
    let (v_new, w_new) =
        (DVec3::new(solution[0], solution[1], solution[2]), DVec3::new(solution[3], solution[4], solution[5]));
    let bristle = &mut state.bristle[..];
    for contact in work.contacts.iter().filter(|c| !c.separating) {
        let slip = contact.slip(solution, chain_terms);
        let cap = -mu * contact.normal_force(slip).min(0.0);
        let a = setup.hand.points[contact.point].area;
        let mut stretch = bristle[contact.point] - h * contact.tangential(slip);
        if stretch.length() * a * k_c > cap {
            stretch = stretch.normalize_or_zero() * (cap / (a * k_c));
        }
        bristle[contact.point] = stretch;
    }
    state.velocity = v_new;
    state.spin = w_new;
    let x_new = x + h * state.velocity;
    state.rotation = (DQuat::from_scaled_axis(state.spin * h) * state.rotation).normalize();
    state.translation = x_new - state.rotation * setup.object.centre;
    let (q, held, target, limits) = (&mut state.q[..], &setup.held[..], &setup.target[..], &setup.limits[..]);
    for i in 0..q.len() {
        if held[i] {
            continue;
        }
        let rate = match work.column_of[i] {
            Some(s) => solution[6 + s],
            None => k_drive * (target[i] - q[i]) / d_drive,
        };
        q[i] = (q[i] + h * rate).clamp(limits[i].0, limits[i].1);
    }
}

/// `[r]×`.
fn cross_matrix(r: DVec3) -> DMat3 {
    DMat3::from_cols(DVec3::new(0.0, r.z, -r.y), DVec3::new(-r.z, 0.0, r.x), DVec3::new(r.y, -r.x, 0.0))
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
pub(super) fn due_points(free_until: &[f64], motion: f64, due: &mut [u32]) -> (usize, f64) {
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
pub(super) fn due_points_body(free_until: &[f64], motion: f64, due: &mut [u32]) -> (usize, f64) {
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
