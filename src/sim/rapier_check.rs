//! The same disturbance trials in rapier (a trusted rigid-body engine), to cross-check our
//! verdicts: the hand as rigid links on motorised multibody (reduced-coordinate) joints (position
//! targets, stiffness, damping, the URDF effort as the motor's force limit) under a fixed root at
//! the grasp's wrist pose; the object as one dynamic body made of convex parts (its mesh's closed
//! parts, or their VHACD decomposition where those are not convex: [`crate::geom::convex`]),
//! with the same mass; the protocol's time step, substeps, friction, pushes and criterion.
//!
//! The two engines model different things on purpose (rapier: rigid contacts, link masses,
//! constraint solver; ours: compliant contacts, massless overdamped fingers), so verdicts are
//! compared, not trajectories.

use glam::{DAffine3, DQuat, DVec3, Vec3};
use rapier3d::prelude::*;

use super::{Criterion, Protocol, SimHand, Trial};
use crate::geom::TriMesh;
use crate::robot::{JointKind, JointSource, Shape};

/// Rapier steps per protocol substep. At the protocols' own step (1/120 s) a light object between
/// motor-driven fingers is poorly converged in rapier: on the 66 g YCB banana a fingertip sank
/// 8.7 mm into it and shot it out at 1.7 m/s, and of 36 grasps rapier held 5 at 1 step, 10 at 4,
/// 13 at 8 and 14 at 16 (ours: 14). Eight steps of 1/960 s come close to converged at half the
/// cost of 16 (at 16 rapier holds a few more on the other objects: issue 8's notes).
pub const REFINE: usize = 8;

fn pose(a: &DAffine3) -> Pose {
    let (_, r, t) = a.to_scale_rotation_translation();
    Pose::from_parts(t.as_vec3(), r.as_quat())
}

/// What rapier collides the object as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectCollision {
    /// Convex parts ([`crate::geom::convex::convex_parts`]): what URDF simulators (PhysX,
    /// pybullet) take. Their hulls can stand out of a hollow or handled mesh by a centimetre
    /// (a mug's handle gap).
    ConvexParts,
    /// The mesh itself, as one triangle-mesh collider (exact surface, no interior: a finger
    /// pressed through a wall is not pushed back).
    Mesh,
}

/// A hand (and optionally an object) built in rapier: the world, each model link's body (`None`
/// for the virtual wrist links), and the object's body.
pub struct Scene {
    world: World,
    /// Per model link: its rapier body.
    pub links: Vec<Option<RigidBodyHandle>>,
    /// The object's body, if one was given.
    pub object: Option<RigidBodyHandle>,
}

impl Scene {
    /// Builds `hand` at configuration `start`, its finger motors aiming at `target`, and
    /// `object` (mesh in its own frame, mass kg, world_T_object; as convex parts) under
    /// `protocol`.
    pub fn new(
        hand: &SimHand,
        start: &[f64],
        target: &[f64],
        object: Option<(&TriMesh, f64, DAffine3)>,
        protocol: &Protocol,
    ) -> Scene {
        Scene::with_collision(hand, start, target, object, ObjectCollision::ConvexParts, protocol)
    }

    /// [`Scene::new`] with the object's collision shape chosen.
    pub fn with_collision(
        hand: &SimHand,
        start: &[f64],
        target: &[f64],
        object: Option<(&TriMesh, f64, DAffine3)>,
        collision: ObjectCollision,
        protocol: &Protocol,
    ) -> Scene {
        let model = hand.model;
        let h = (protocol.dt / protocol.substeps as f64) as f32;
        let poses = model.forward(start);
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let joints = ImpulseJointSet::new();
        let mut coordinates = Vec::new();
        let mut multibody = MultibodyJointSet::new();
        let hand_groups = InteractionGroups::new(Group::GROUP_1, Group::GROUP_2, InteractionTestMode::And);
        let object_groups = InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, InteractionTestMode::And);
        // Links below the floating wrist; the hand's root is fixed.
        let wrist_links: Vec<usize> = model
            .joints
            .iter()
            .filter(|j| crate::robot::WRIST_JOINTS.contains(&j.name.as_str()))
            .map(|j| j.parent)
            .collect();
        let mut handles = vec![None; model.links.len()];
        for (l, link) in model.links.iter().enumerate() {
            if wrist_links.contains(&l) {
                continue;
            }
            let is_root =
                link.parent_joint.is_none_or(|j| crate::robot::WRIST_JOINTS.contains(&model.joints[j].name.as_str()));
            let builder = if is_root { RigidBodyBuilder::fixed() } else { RigidBodyBuilder::dynamic() };
            let body = bodies.insert(builder.pose(pose(&poses[l])).build());
            handles[l] = Some(body);
            let shapes = if link.collisions.is_empty() { &link.visuals } else { &link.collisions };
            let share = (link.mass.max(0.01) / shapes.len().max(1) as f64) as f32;
            for geometry in shapes {
                let collider = match &geometry.shape {
                    Shape::Box { size } => {
                        ColliderBuilder::cuboid(0.5 * size.x as f32, 0.5 * size.y as f32, 0.5 * size.z as f32)
                    }
                    Shape::Sphere { radius } => ColliderBuilder::ball(*radius as f32),
                    _ => {
                        let mesh = geometry.shape.to_mesh();
                        match ColliderBuilder::convex_hull(&mesh.vertices) {
                            Some(c) => c,
                            None => continue,
                        }
                    }
                };
                let collider = collider
                    .position(pose(&geometry.origin))
                    .mass(share)
                    .friction(protocol.friction as f32)
                    .restitution(0.0)
                    .collision_groups(hand_groups)
                    .build();
                colliders.insert_with_parent(collider, body, &mut bodies);
            }
            if link.collisions.is_empty() && link.visuals.is_empty() && !is_root {
                // Massless virtual links still need mass for the solver.
                colliders.insert_with_parent(
                    ColliderBuilder::ball(0.001).mass(0.001).sensor(true).build(),
                    body,
                    &mut bodies,
                );
            }
        }
        for joint in &model.joints {
            let (Some(parent), Some(child)) = (handles[joint.parent], handles[joint.child]) else { continue };
            // Rapier's free axis is the joint frame's x: rotate x onto the URDF axis on both sides.
            let onto_axis = DQuat::from_rotation_arc(DVec3::X, joint.axis);
            let frame1 = joint.origin * DAffine3::from_quat(onto_axis);
            let frame2 = DAffine3::from_quat(onto_axis);
            let (mask, axis) = match joint.kind {
                JointKind::Revolute | JointKind::Continuous => (JointAxesMask::LOCKED_REVOLUTE_AXES, JointAxis::AngX),
                JointKind::Prismatic => (JointAxesMask::LOCKED_PRISMATIC_AXES, JointAxis::LinX),
                JointKind::Fixed => (JointAxesMask::LOCKED_FIXED_AXES, JointAxis::AngX),
            };
            let mut data = GenericJointBuilder::new(mask)
                .local_frame1(pose(&frame1))
                .local_frame2(pose(&frame2))
                .contacts_enabled(false)
                .build();
            if let JointSource::Actuated(i) = joint.source {
                data.set_motor_model(axis, MotorModel::ForceBased);
                data.set_motor_position(axis, target[i] as f32, protocol.stiffness as f32, protocol.damping as f32);
                let effort = hand.effort(i, protocol);
                if effort.is_finite() {
                    data.set_motor_max_force(axis, effort as f32);
                }
                if let Some((lo, hi)) = joint.limits {
                    data.set_limits(axis, [lo as f32, hi as f32]);
                }
            }
            // Reduced coordinates: impulse joints let LEAP's four-link thumb chain flail under
            // its motors (centimetres off target with no contact at all).
            let handle = multibody.insert(parent, child, data, true).expect("a URDF is a tree");
            if let JointSource::Actuated(i) = joint.source {
                coordinates.push((handle, start[i] as f32));
            }
        }
        // A new multibody starts at zero coordinates, whatever its bodies' poses: set them to
        // `start` and move the bodies there.
        for (handle, value) in coordinates {
            let (body, link) = multibody.get_mut(handle).expect("inserted");
            body.link_mut(link).expect("inserted").joint.apply_displacement(&[value]);
        }
        let mut trees = Vec::new();
        for tree in handles.iter().flatten().filter_map(|h| multibody.rigid_body_link(*h).map(|l| l.multibody)) {
            if !trees.contains(&tree) {
                trees.push(tree);
            }
        }
        for root in trees {
            let body = multibody.get_multibody_mut(root).expect("listed");
            body.forward_kinematics(&bodies, true);
            body.update_rigid_bodies(&mut bodies, true);
        }
        // The object: one body of convex parts (or its mesh), the given mass spread by volume.
        let object = object.map(|(object_mesh, mass, world_T_object)| {
            let shapes: Vec<ColliderBuilder> = match collision {
                ObjectCollision::ConvexParts => {
                    // Its own closed parts where they are convex enough, else parry's VHACD pieces.
                    let parts = crate::geom::convex::convex_parts(object_mesh)
                        .unwrap_or_else(|_| crate::geom::convex::closed_parts(object_mesh));
                    parts.iter().filter_map(|p| ColliderBuilder::convex_hull(p)).collect()
                }
                ObjectCollision::Mesh => {
                    // Internal-edge fixing keeps a finger sliding over an edge between two
                    // triangles from catching on it. Parry gives a closed mesh's solid mass.
                    let flags = TriMeshFlags::FIX_INTERNAL_EDGES | TriMeshFlags::ORIENTED;
                    ColliderBuilder::trimesh_with_flags(
                        object_mesh.vertices.clone(),
                        object_mesh.triangles.clone(),
                        flags,
                    )
                    .into_iter()
                    .collect()
                }
            };
            let total: f32 = shapes.iter().map(|c| c.shape.mass_properties(1.0).mass()).sum();
            // Damping as PhysX's (and ours): velocities scaled by 1 / (1 + h · damping) per substep.
            let object = bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(pose(&world_T_object))
                    .linear_damping(protocol.object_linear_damping as f32)
                    .angular_damping(protocol.object_angular_damping as f32)
                    .build(),
            );
            for shape in shapes {
                let collider = shape
                    .density(mass as f32 / total)
                    .friction(protocol.friction as f32)
                    .restitution(0.0)
                    .collision_groups(object_groups)
                    .build();
                colliders.insert_with_parent(collider, object, &mut bodies);
            }
            object
        });
        let refine = REFINE;
        let mut parameters = IntegrationParameters { dt: h / refine as f32, ..Default::default() };
        // Converged rather than fast: at rapier's 4 (or 8) iterations a squeezed object creeps
        // centimetres under a 0.5 m/s² push that friction 3 holds many times over.
        parameters.num_solver_iterations = 16;
        // PhysX's contacts in the published protocols are rigid; rapier's default softness (30 Hz, on
        // each pair's effective mass) lets 10 g finger links sink millimetres under their motors.
        parameters.contact_softness = SpringCoefficients { natural_frequency: 600.0, damping_ratio: 1.0 };
        parameters.static_contact_softness = parameters.contact_softness;
        parameters.normalized_allowed_linear_error = 2e-4;
        // Recycling keeps a slowly moving pair's contact points for up to 5 cm of drift: far too
        // stale for millimetre grasps.
        parameters.contact_recycling = false;
        let gravity = Vec3::from_array(protocol.gravity.map(|g| g as f32));
        let world = World {
            pipeline: PhysicsPipeline::new(),
            islands: IslandManager::new(),
            broad_phase: DefaultBroadPhase::default(),
            narrow_phase: NarrowPhase::new(),
            bodies,
            colliders,
            joints,
            multibody,
            soft: SoftBodySet::new(),
            ccd: CCDSolver::new(),
            parameters,
            gravity,
            refine,
        };
        Scene { world, links: handles, object }
    }

    /// Advances one protocol substep ([`REFINE`] rapier steps).
    pub fn step(&mut self) {
        self.world.step();
    }

    /// The world pose of model link `l`'s body.
    pub fn link_pose(&self, l: usize) -> Option<DAffine3> {
        self.links[l].map(|b| {
            let p = self.world.bodies[b].position();
            DAffine3::from_rotation_translation(p.rotation.as_dquat(), p.translation.as_dvec3())
        })
    }
}

/// Runs `trial` in rapier: `object_mesh` (closed parts) of `mass` kg. Returns (success,
/// displacement judged, how far the squeeze moved the object's centre of mass).
pub fn simulate_rapier(
    hand: &SimHand,
    object_mesh: &TriMesh,
    mass: f64,
    trial: &Trial,
    protocol: &Protocol,
) -> (bool, f64, f64) {
    simulate_rapier_as(hand, object_mesh, ObjectCollision::ConvexParts, mass, trial, protocol)
}

/// [`simulate_rapier`] with the object collided as `collision`.
pub fn simulate_rapier_as(
    hand: &SimHand,
    object_mesh: &TriMesh,
    collision: ObjectCollision,
    mass: f64,
    trial: &Trial,
    protocol: &Protocol,
) -> (bool, f64, f64) {
    assert!(!protocol.wrist_pd, "the rapier harness holds the wrist fixed; protocol {:?} drives it", protocol.name);
    let (start, target) = hand.squeeze(&trial.q, protocol);
    let mut scene = Scene::with_collision(
        hand,
        &start,
        &target,
        Some((object_mesh, mass, trial.world_T_object)),
        collision,
        protocol,
    );
    let object = scene.object.expect("object built");
    let placed = scene.world.bodies[object].center_of_mass().as_dvec3();
    for _ in 0..protocol.squeeze.steps * protocol.substeps {
        scene.step();
    }
    scene.push_and_judge(protocol, placed)
}

impl Scene {
    /// The protocol's pushes on the object from where the squeeze left it, judged by its
    /// criterion; `placed` is the object's centre of mass before the squeeze. Returns (success,
    /// displacement judged, how far the squeeze moved the centre of mass). Panics without an
    /// object.
    pub fn push_and_judge(&mut self, protocol: &Protocol, placed: DVec3) -> (bool, f64, f64) {
        let object = self.object.expect("pushes need the object the scene was built with");
        let world = &mut self.world;
        let mass_f = world.bodies[object].mass();
        let com = |bodies: &RigidBodySet| bodies[object].center_of_mass().as_dvec3();
        let path_start = com(&world.bodies);
        let (mut max_distance, mut each) = (0.0f64, 0.0f64);
        for push in &protocol.pushes {
            let push_start = com(&world.bodies);
            let force = Vec3::from_array(push.direction.map(|d| d as f32)) * (protocol.force_per_mass as f32 * mass_f);
            for _ in 0..push.steps {
                for _ in 0..protocol.substeps {
                    world.bodies[object].reset_forces(true);
                    world.bodies[object].add_force(force, true);
                    world.step();
                }
                max_distance = max_distance.max(com(&world.bodies).distance(path_start));
            }
            each = each.max(com(&world.bodies).distance(push_start));
        }
        let displacement = match protocol.criterion {
            Criterion::Final => com(&world.bodies).distance(path_start),
            Criterion::EachPush => each,
            Criterion::Max => max_distance,
        };
        (displacement.is_finite() && displacement <= protocol.threshold, displacement, path_start.distance(placed))
    }
}

/// A rapier world and its stepping state.
struct World {
    pipeline: PhysicsPipeline,
    islands: IslandManager,
    broad_phase: DefaultBroadPhase,
    narrow_phase: NarrowPhase,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    joints: ImpulseJointSet,
    multibody: MultibodyJointSet,
    soft: SoftBodySet,
    ccd: CCDSolver,
    parameters: IntegrationParameters,
    gravity: Vec3,
    /// Rapier steps per [`World::step`] ([`REFINE`]).
    refine: usize,
}

impl World {
    fn step(&mut self) {
        for _ in 0..self.refine {
            self.step_once();
        }
    }

    fn step_once(&mut self) {
        self.pipeline.step(
            self.gravity,
            &self.parameters,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.joints,
            &mut self.multibody,
            &mut self.soft,
            &mut self.ccd,
            &(),
            &(),
        );
    }
}

/// The object collision the ignored cross-check tests use: `VM_RAPIER_COLLISION=mesh` for the
/// mesh itself, else convex parts.
#[cfg(test)]
pub(crate) fn collision_from_env() -> ObjectCollision {
    match std::env::var("VM_RAPIER_COLLISION").as_deref() {
        Ok("mesh") => ObjectCollision::Mesh,
        _ => ObjectCollision::ConvexParts,
    }
}

/// Our hand points in the cross-check tests: `VM_SIM_POINTS`, else
/// [`crate::sim::CONTACT_POINTS`].
#[cfg(test)]
pub(crate) fn sim_points_from_env() -> usize {
    std::env::var("VM_SIM_POINTS").ok().and_then(|v| v.parse().ok()).unwrap_or(crate::sim::CONTACT_POINTS)
}

/// The per-video folders of an `eval grasps` work folder (`VM_RAPIER_SETS`), sorted; `None`
/// when the variable is not set.
#[cfg(test)]
pub(crate) fn video_dirs_from_env() -> Option<Vec<std::path::PathBuf>> {
    let work = std::env::var("VM_RAPIER_SETS").ok()?;
    let mut dirs: Vec<_> =
        std::fs::read_dir(&work).expect("VM_RAPIER_SETS is a folder").map(|e| e.expect("listed").path()).collect();
    dirs.sort();
    Some(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::LoadOptions;
    use crate::sim::{SimObject, grasps};
    use parry3d::query::PointQuery;
    use parry3d::shape::ConvexPolyhedron;
    use std::collections::BTreeMap;

    /// Where the two engines part on the grasp sets `eval grasps` wrote (`VM_RAPIER_SETS`: its
    /// work folder; `VM_RAPIER_LABEL`: the variant, `truth` by default): per grasp, how close the
    /// hand starts to the mesh, how many of its contact points start outside the mesh but inside
    /// the object's convex parts and how deep, and the object's path through the squeeze in each
    /// engine; after the squeeze, the links touching in each engine (rapier's normal forces per
    /// link), the squeezed joints' values in both, and the links whose positions differ most.
    /// `VM_RAPIER_COLLISION=mesh` collides the mesh, `VM_SIM_POINTS` sets our hand points. A
    /// measurement for investigating disagreements, not a check.
    #[test]
    #[ignore]
    fn rapier_where_grasps_part() {
        let Some(dirs) = video_dirs_from_env() else {
            eprintln!("skipped: VM_RAPIER_SETS is not set");
            return;
        };
        let label = std::env::var("VM_RAPIER_LABEL").unwrap_or_else(|_| "truth".into());
        let collision = collision_from_env();
        let protocol = Protocol::videomanip();
        let options = LoadOptions { floating_wrist: true, ..Default::default() };
        for dir in dirs {
            let path = dir.join("grasps.json");
            let set = grasps::GraspSet::read(&path).unwrap();
            let hand = crate::robot::Hand::bundled(&set.hand, &options).unwrap();
            let sim_hand = SimHand::new(&hand.model, &hand.closing, sim_points_from_env()).unwrap();
            let trials = set.trials(&hand.model, &path).unwrap();
            for (g, record) in set.grasps.iter().enumerate() {
                if record.label.as_deref() != Some(label.as_str()) {
                    continue;
                }
                let mesh = TriMesh::load(&dir.join(record.mesh.as_ref().unwrap())).unwrap();
                let object = SimObject::from_mesh(&mesh, record.mass, "object").unwrap();
                let trial = &trials[g];
                let hulls: Vec<ConvexPolyhedron> = crate::geom::convex::convex_parts(&mesh)
                    .unwrap()
                    .iter()
                    .filter_map(|p| ConvexPolyhedron::from_convex_hull(p))
                    .collect();
                let (start, target) = sim_hand.squeeze(&trial.q, &protocol);
                let poses = hand.model.forward(&start);
                let object_T_world = trial.world_T_object.inverse();
                let (mut clearance, mut in_hulls_only, mut hull_depth) = (f32::MAX, 0, 0f32);
                for point in &sim_hand.points {
                    let p = object_T_world.transform_point3(poses[point.link].transform_point3(point.local)).as_vec3();
                    let distance = object.sdf.sample(p).map_or(f32::MAX, |s| s.0);
                    clearance = clearance.min(distance);
                    let depth = hulls
                        .iter()
                        .filter(|h| h.contains_local_point(p))
                        .map(|h| h.distance_to_local_point(p, false).abs())
                        .fold(None, |a: Option<f32>, d| Some(a.map_or(d, |a| a.max(d))));
                    if let Some(depth) = depth
                        && distance > 0.0
                    {
                        in_hulls_only += 1;
                        hull_depth = hull_depth.max(depth);
                    }
                }
                // Ours once, with its state at every control step.
                let (ours, frames) = crate::sim::simulate_frames(&sim_hand, &object, trial, &protocol, 1).unwrap();
                let placed = trial.world_T_object.transform_point3(object.centre);
                let ours_path: Vec<String> = [0, 3, 7, 15, 31, protocol.squeeze.steps - 1]
                    .iter()
                    .filter_map(|&k| frames.iter().find(|f| f.step == k + 1))
                    .map(|f| {
                        format!(
                            "{}:{:.1}",
                            f.step,
                            1e3 * f.world_T_object.transform_point3(object.centre).distance(placed)
                        )
                    })
                    .collect();
                let mass = object.mass_under(&protocol);
                let object_start = Some((&mesh, mass, trial.world_T_object));
                let mut scene = Scene::with_collision(&sim_hand, &start, &target, object_start, collision, &protocol);
                let body = scene.object.unwrap();
                let com = |scene: &Scene| scene.world.bodies[body].center_of_mass().as_dvec3();
                let com_start = com(&scene);
                let mut theirs_path = Vec::new();
                for step in 0..protocol.squeeze.steps {
                    for _ in 0..protocol.substeps {
                        scene.step();
                    }
                    if [0, 3, 7, 15, 31, protocol.squeeze.steps - 1].contains(&step) {
                        theirs_path.push(format!("{}:{:.1}", step + 1, 1e3 * com(&scene).distance(com_start)));
                    }
                }
                // Rapier's grip at the end of the squeeze: per hand link touching, its normal
                // force (friction is not in it) and their vector sum on the object (world frame).
                let (mut touching, mut impulse) = (0, 0.0f32);
                let mut per_link: BTreeMap<String, (f32, Vec3)> = BTreeMap::new();
                let link_of = |collider: ColliderHandle| {
                    let body = scene.world.colliders[collider].parent()?;
                    scene.links.iter().position(|h| *h == Some(body))
                };
                for pair in scene.world.narrow_phase.contact_pairs() {
                    if pair.has_any_active_contact() {
                        touching += 1;
                        impulse += pair.total_impulse_magnitude();
                        let Some(l) = link_of(pair.collider1).or_else(|| link_of(pair.collider2)) else { continue };
                        let sign = if link_of(pair.collider1).is_some() { 1.0 } else { -1.0 };
                        let entry = per_link.entry(hand.model.links[l].name.clone()).or_default();
                        entry.0 += pair.total_impulse_magnitude() / scene.world.parameters.dt;
                        entry.1 += sign * pair.total_impulse() / scene.world.parameters.dt;
                    }
                }
                let grip = impulse / scene.world.parameters.dt;
                for (name, (force, push)) in &per_link {
                    eprintln!(
                        "    rapier {name}: normal force {force:.1} N, summed as vectors {:.1} N along {:.2}",
                        push.length(),
                        push.normalize_or_zero()
                    );
                }
                // Ours at the end of the squeeze: hand points in contact per link.
                let squeezed_frame = frames.iter().find(|f| f.step == protocol.squeeze.steps).unwrap();
                let ours_poses = hand.model.forward(&squeezed_frame.q);
                let ours_object_T_world = squeezed_frame.world_T_object.inverse();
                let mut ours_touching: BTreeMap<String, usize> = BTreeMap::new();
                for point in &sim_hand.points {
                    let p = ours_object_T_world
                        .transform_point3(ours_poses[point.link].transform_point3(point.local))
                        .as_vec3();
                    if object.sdf.sample(p).is_some_and(|s| s.0 < 0.0) {
                        *ours_touching.entry(hand.model.links[point.link].name.clone()).or_default() += 1;
                    }
                }
                eprintln!("    ours touching points per link: {ours_touching:?}");
                // Squeezed joints at the end of the squeeze: start, target, ours, rapier's (from
                // its bodies' relative rotation), and the limits.
                for joint in &hand.model.joints {
                    let crate::robot::JointSource::Actuated(i) = joint.source else { continue };
                    if (target[i] - start[i]).abs() < 1e-9 {
                        continue;
                    }
                    let (Some(parent), Some(child)) = (scene.link_pose(joint.parent), scene.link_pose(joint.child))
                    else {
                        continue;
                    };
                    let turn = (joint.origin.inverse() * parent.inverse() * child).to_scale_rotation_translation().1;
                    let (axis, angle) = turn.to_axis_angle();
                    // Axis-angle gives [0, 2π): wrap into (−π, π] as joint values are.
                    let theirs = (angle * axis.dot(joint.axis) + std::f64::consts::PI)
                        .rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI;
                    let (lo, hi) = joint.limits.unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
                    eprintln!(
                        "    joint {} ({}): start {:.3} target {:.3} ours {:.3} rapier {:.3} limits [{lo:.2}, {hi:.2}]",
                        joint.name,
                        hand.model.links[joint.child].name,
                        start[i],
                        target[i],
                        squeezed_frame.q[i],
                        theirs
                    );
                }
                // Finger configurations compared in the hand's root frame (the fixed wrist).
                let root = (0..hand.model.links.len()).find(|&l| scene.links[l].is_some()).unwrap();
                let (theirs_root, ours_root) = (scene.link_pose(root).unwrap().inverse(), ours_poses[root].inverse());
                let mut apart: Vec<(f64, String)> = (0..hand.model.links.len())
                    .filter_map(|l| {
                        let theirs = theirs_root * scene.link_pose(l)?;
                        let ours = ours_root * ours_poses[l];
                        Some((theirs.translation.distance(ours.translation), hand.model.links[l].name.clone()))
                    })
                    .collect();
                apart.sort_by(|a, b| b.0.total_cmp(&a.0));
                let apart: Vec<String> = apart.iter().take(4).map(|(d, n)| format!("{n} {:.1} mm", 1e3 * d)).collect();
                eprintln!("    links farthest apart between the engines (hand root frame): {}", apart.join(", "));
                eprintln!(
                    "  grip after the squeeze: ours {} contact points; rapier {touching} colliders, {grip:.2} N",
                    ours.contacts_after_squeeze
                );
                // Rapier's trial goes on from the squeeze it has done.
                let theirs = scene.push_and_judge(&protocol, com_start);
                eprintln!(
                    "{} {label}: start clearance {:.2} mm; {in_hulls_only} points inside the parts only, {:.1} mm deep",
                    dir.file_name().unwrap().to_string_lossy(),
                    1e3 * clearance,
                    1e3 * hull_depth,
                );
                eprintln!(
                    "  ours holds {} ({:.4} m), squeeze path mm {}",
                    ours.success,
                    ours.displacement,
                    ours_path.join(" ")
                );
                eprintln!("  rapier holds {} ({:.4} m), squeeze path mm {}", theirs.0, theirs.1, theirs_path.join(" "));
            }
        }
    }
}
