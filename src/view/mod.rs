//! Pictures for people: a robot or human hand with the object, for a grasp-set entry, a
//! trajectory frame or a simulated trial; contact sheets of captures and trajectories; animated
//! trials.
//!
//! Everything is drawn with the engine's rasterizer ([`draw`]) on the chosen backend and captioned
//! with the bundled font ([`text`]). Hand points touching the object are marked green and points
//! inside it red (as [`hand_contacts`] finds them on the object's signed distance grid), so a
//! reader sees at a glance where a grasp touches and where it penetrates.

pub mod draw;
pub mod plot;
pub mod text;

use std::path::Path;

use glam::{DAffine3, DVec3};
use serde::Serialize;

pub use draw::{Framing, Marker, RobotParts, Scene, View, contact_sheet, shrink};

use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::geom::sdf::SdfGrid;
use crate::io::Image8;
use crate::recon::Trajectory;
use crate::robot::{RobotModel, SurfaceOptions, SurfaceSource};
use crate::sim::grasps::GraspSet;
use crate::sim::{Protocol, TrialFrame, TrialResult};

/// A hand point this close outside the object's surface, or nearer, counts as touching it, m.
pub const TOUCH_BAND: f64 = 0.002;
/// A hand point deeper than this inside the object counts as penetrating, m (the distance grid's
/// interpolation is good to a fraction of this).
pub const INSIDE_DEPTH: f64 = 0.0005;
/// Hand surface points tested for contact in pictures.
pub const CONTACT_POINTS: usize = 1536;
/// Distance-grid spacing for the contact test, m.
const SDF_CELL: f32 = 0.002;

/// How a hand touches an object in one picture.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ContactSummary {
    /// Hand surface points tested.
    pub points: usize,
    /// Points within [`TOUCH_BAND`] of the surface and not inside.
    pub touching: usize,
    /// Points deeper than [`INSIDE_DEPTH`] inside.
    pub inside: usize,
    /// The deepest point's depth inside the object, m (0 if none is inside).
    pub deepest: f64,
}

impl ContactSummary {
    /// A caption: `"12 touching, 3 inside (deepest 2.1 mm)"`.
    pub fn caption(&self) -> String {
        if self.inside == 0 {
            format!("{} touching, none inside", self.touching)
        } else {
            format!("{} touching, {} inside (deepest {:.1} mm)", self.touching, self.inside, 1e3 * self.deepest)
        }
    }
}

/// The signed distance grid of `mesh` for [`hand_contacts`]. Errors: a mesh that is not closed.
pub fn object_distance_grid(mesh: &TriMesh, name: &str) -> Result<SdfGrid> {
    SdfGrid::from_mesh(mesh, SDF_CELL, 4.0 * SDF_CELL, name)
}

/// Markers for the surface points of `model` at `q` (`count` of them, on its collision geometry)
/// that touch or penetrate the object whose distance grid is `sdf` (mesh frame) placed at
/// `world_T_object`; and their count.
pub fn hand_contacts(
    model: &RobotModel,
    q: &[f64],
    sdf: &SdfGrid,
    world_T_object: &DAffine3,
    count: usize,
) -> Result<(Vec<Marker>, ContactSummary)> {
    let points = model.surface_points(&SurfaceOptions { count, source: SurfaceSource::Collision, seed: 0 })?;
    let poses = model.forward(q);
    let object_T_world = world_T_object.inverse();
    let mut summary = ContactSummary { points: points.len(), ..Default::default() };
    let mut markers = Vec::new();
    for point in points.iter() {
        let world = poses[point.link as usize].transform_point3(DVec3::from_array(point.position.map(f64::from)));
        let Some((distance, _)) = sdf.sample(object_T_world.transform_point3(world).as_vec3()) else { continue };
        let distance = f64::from(distance);
        if distance < -INSIDE_DEPTH {
            summary.inside += 1;
            summary.deepest = summary.deepest.max(-distance);
            markers.push(Marker { position: world, colour: draw::INSIDE_COLOUR, radius: 3.0 });
        } else if distance <= TOUCH_BAND {
            summary.touching += 1;
            markers.push(Marker { position: world, colour: draw::TOUCH_COLOUR, radius: 3.0 });
        }
    }
    Ok((markers, summary))
}

/// The object grasp `g` of `set` (read from `path`) names: its mesh (own frame, metres) and mass
/// if known; found as `eval-grasps` finds it: the grasp's own `mesh`, then a `specs` entry
/// (`--objects`) of that name, then a bundled object. Errors name the grasp file.
pub fn grasp_object(set: &GraspSet, path: &Path, g: usize, specs: &[String]) -> Result<(TriMesh, Option<f64>)> {
    let grasp = set.grasps.get(g).ok_or_else(|| Error::InvalidValue {
        what: format!("grasp {g} of {}", path.display()),
        problem: format!("the file has {} grasps", set.grasps.len()),
    })?;
    let fail = |e: Error| Error::Format { path: path.to_path_buf(), message: format!("grasp {g}: {e}") };
    if let Some(mesh) = &grasp.mesh {
        let mesh_path = path.parent().unwrap_or(Path::new("")).join(mesh);
        return Ok((TriMesh::load(&mesh_path).map_err(fail)?, grasp.mass));
    }
    let spec = specs.iter().find(|s| crate::sim::eval::object_key(s) == grasp.object);
    match spec {
        Some(spec) => crate::sim::objects::read_object(spec).map(|(mesh, mass, _)| (mesh, mass)).map_err(fail),
        None => crate::sim::objects::read_object(&grasp.object).map(|(mesh, mass, _)| (mesh, mass)).map_err(|_| {
            Error::Format {
                path: path.to_path_buf(),
                message: format!(
                    "grasp {g}: object {:?} has no mesh in the file, is not bundled and is not among --objects",
                    grasp.object
                ),
            }
        }),
    }
}

/// A hand at `q` and an object mesh at `world_T_object`, with the hand's touching and
/// penetrating points marked: the scene, the robot's parts, the object's part and the contacts.
pub fn hand_with_object(
    model: &RobotModel,
    q: &[f64],
    mesh: &TriMesh,
    sdf: &SdfGrid,
    world_T_object: DAffine3,
) -> Result<(Scene, RobotParts, usize, ContactSummary)> {
    let mut scene = Scene::new();
    let object = scene.add_mesh(mesh, world_T_object, draw::OBJECT_COLOUR)?;
    let robot = scene.add_robot(model, q)?;
    let (markers, contacts) = hand_contacts(model, q, sdf, &world_T_object, CONTACT_POINTS)?;
    scene.markers = markers;
    Ok((scene, robot, object, contacts))
}

/// [`View::around`]`(count)` turned about +z so that the first view is the one of twelve around
/// the scene (every 30°, 25° up) that sees the most of part `part`: pictures of a grasp then
/// start from the side where the hand hides the object least.
pub fn views_facing(
    backend: &crate::Backend,
    scene: &Scene,
    framing: &Framing,
    part: usize,
    count: usize,
) -> Result<Vec<View>> {
    let candidates: Vec<View> = (0..12)
        .map(|k| View { azimuth_deg: -60.0 + 30.0 * f64::from(k), elevation_deg: 25.0, label: String::new() })
        .collect();
    let best = scene.clearest_view(backend, &candidates, framing, part)?;
    let turn = best.azimuth_deg + 60.0;
    Ok(View::around(count)?
        .into_iter()
        .map(|v| {
            let azimuth = (v.azimuth_deg + turn + 180.0).rem_euclid(360.0) - 180.0;
            let label = if v.elevation_deg > 45.0 { v.label } else { format!("az {azimuth:.0}°") };
            View { azimuth_deg: azimuth, label, ..v }
        })
        .collect())
}

/// A picture of `model` at `q` holding `mesh` at `world_T_object` from `views` sides
/// ([`views_facing`]; `size` pixels square each), side by side under `title`, each view's caption
/// its angle; and the contacts (the same in every view).
#[allow(clippy::too_many_arguments)] // the grasp, its object and the picture's settings, each once
pub fn grasp_sheet(
    backend: &crate::Backend,
    model: &RobotModel,
    q: &[f64],
    mesh: &TriMesh,
    world_T_object: DAffine3,
    views: usize,
    size: u32,
    title: &str,
) -> Result<(Image8, ContactSummary)> {
    let sdf = object_distance_grid(mesh, "object")?;
    let (scene, _, object, contacts) = hand_with_object(model, q, mesh, &sdf, world_T_object)?;
    let framing = scene.framing().ok_or_else(|| Error::Empty { what: "scene to draw".into() })?;
    let views = views_facing(backend, &scene, &framing, object, views)?;
    let pictures = scene.render(backend, &views, &framing, size)?;
    let captioned: Vec<(Image8, String)> = pictures.into_iter().zip(views.iter().map(|v| v.label.clone())).collect();
    let title = format!("{title} | {}", contacts.caption());
    Ok((contact_sheet(&captioned, views.len().min(4), &title)?, contacts))
}

/// Pictures of a simulated trial's `frames` (from [`crate::sim::simulate_frames`]) of `model`
/// and `mesh`, each from `view` (default: the first of [`views_facing`] at the start) at `size`
/// pixels, with contacts marked; the framing is the first frame's, a little wider, so an object
/// that falls is seen leaving.
pub fn trial_pictures(
    backend: &crate::Backend,
    model: &RobotModel,
    mesh: &TriMesh,
    frames: &[TrialFrame],
    view: Option<&View>,
    size: u32,
) -> Result<Vec<(Image8, ContactSummary)>> {
    let first = frames.first().ok_or_else(|| Error::Empty { what: "trial frames".into() })?;
    let sdf = object_distance_grid(mesh, "object")?;
    // Markers are found per frame below; the scene needs only the parts.
    let mut scene = Scene::new();
    let object = scene.add_mesh(mesh, first.world_T_object, draw::OBJECT_COLOUR)?;
    let robot = scene.add_robot(model, &first.q)?;
    let mut framing = scene.framing().ok_or_else(|| Error::Empty { what: "scene to draw".into() })?;
    let view = match view {
        Some(view) => view.clone(),
        None => views_facing(backend, &scene, &framing, object, 1)?.remove(0),
    };
    framing.radius *= 1.2;
    let mut out = Vec::with_capacity(frames.len());
    for frame in frames {
        scene.pose_robot(&robot, model, &frame.q)?;
        scene.place(object, frame.world_T_object);
        let (markers, contacts) = hand_contacts(model, &frame.q, &sdf, &frame.world_T_object, CONTACT_POINTS)?;
        scene.markers = markers;
        let picture = scene.render(backend, std::slice::from_ref(&view), &framing, size)?.remove(0);
        out.push((picture, contacts));
    }
    Ok(out)
}

/// The key frames of a trial for a sheet: the start, the end of the squeeze and the end of each
/// push, with captions saying what the object did then (`protocol` names the pushes).
pub fn trial_key_frames<'f>(
    frames: &'f [TrialFrame],
    result: &TrialResult,
    protocol: &Protocol,
) -> Vec<(&'f TrialFrame, String)> {
    let mut keys = Vec::new();
    if let Some(first) = frames.first() {
        keys.push((first, format!("start, deepest {:.1} mm", 1e3 * result.start.max_penetration)));
    }
    let phases = 1 + protocol.pushes.len();
    for phase in 0..phases {
        let Some(last) = frames.iter().rev().find(|f| f.phase == phase && f.step > 0) else { continue };
        let caption = if phase == 0 {
            format!("squeezed, {} touching", result.contacts_after_squeeze)
        } else {
            let push = &protocol.pushes[phase - 1];
            let moved = result.push_displacements.get(phase - 1).copied().unwrap_or(f64::NAN);
            format!("push {}: {:.1} mm", direction_name(push.direction), 1e3 * moved)
        };
        keys.push((last, caption));
    }
    keys
}

/// The object's path in a trial as a chart: how far its centre of mass (`centre`, mesh frame) is
/// from where the squeeze left it, mm, per control step, with the protocol's threshold and its
/// phases marked. `frames` should hold every step ([`crate::sim::simulate_frames`] with
/// `every = 1`).
pub fn trial_chart(frames: &[TrialFrame], centre: DVec3, protocol: &Protocol, title: &str) -> Result<Image8> {
    let squeeze_end = protocol.squeeze.steps;
    let position = |f: &TrialFrame| f.world_T_object.transform_point3(centre);
    let reference = frames
        .iter()
        .find(|f| f.step == squeeze_end)
        .or(frames.last())
        .map(position)
        .ok_or_else(|| Error::Empty { what: "trial frames".into() })?;
    let path = plot::Series {
        name: "object".into(),
        points: frames.iter().map(|f| (f.step as f64, 1e3 * position(f).distance(reference))).collect(),
    };
    let last = frames.last().map_or(0, |f| f.step) as f64;
    let threshold = plot::Series {
        name: format!("threshold {:.0} mm", 1e3 * protocol.threshold),
        points: vec![(0.0, 1e3 * protocol.threshold), (last, 1e3 * protocol.threshold)],
    };
    let mut marks = Vec::new();
    let mut at = squeeze_end;
    if squeeze_end > 0 {
        marks.push((0.0, "squeeze".to_string()));
    }
    for push in &protocol.pushes {
        marks.push((at as f64, direction_name(push.direction)));
        at += push.steps;
    }
    plot::line_chart(title, "control step", "mm from the squeezed pose", &[path, threshold], &marks, (720, 320))
}

/// A retargeted hand's finger joints over the frames (the floating wrist left out), with the
/// grasp segment marked when `segment` is given. `joint_names` name the columns of `q`.
pub fn joint_chart(
    joint_names: &[String],
    q: &[Option<Vec<f64>>],
    segment: Option<(usize, usize)>,
    title: &str,
) -> Result<Image8> {
    let series: Vec<plot::Series> = joint_names
        .iter()
        .enumerate()
        .filter(|(_, name)| !name.starts_with("wrist_"))
        .map(|(j, name)| plot::Series {
            name: name.clone(),
            points: q
                .iter()
                .enumerate()
                .map(|(f, row)| (f as f64, row.as_ref().and_then(|r| r.get(j)).copied().unwrap_or(f64::NAN)))
                .collect(),
        })
        .collect();
    let marks: Vec<(f64, String)> =
        segment.map(|(t1, t2)| vec![(t1 as f64, "t1".into()), (t2 as f64, "t2".into())]).unwrap_or_default();
    plot::line_chart(title, "frame", "joint value (rad or m)", &series, &marks, (820, 380))
}

/// `+x`, `-z`, … for an axis direction; the vector otherwise.
fn direction_name(d: [f64; 3]) -> String {
    let axes = ["x", "y", "z"];
    let nonzero: Vec<usize> = (0..3).filter(|&k| d[k].abs() > 1e-9).collect();
    match nonzero[..] {
        [k] => format!("{}{}", if d[k] > 0.0 { "+" } else { "-" }, axes[k]),
        _ => format!("({:.2}, {:.2}, {:.2})", d[0], d[1], d[2]),
    }
}

/// What to draw of a trajectory frame.
pub struct FrameHands<'a> {
    /// The fitted human hand (drawn if the frame has one).
    pub human: bool,
    /// A robot and its trajectory's configuration per frame (`None`: unsolved frame).
    pub robot: Option<(&'a RobotModel, &'a [Option<Vec<f64>>])>,
    /// The trajectory object's distance grid ([`object_distance_grid`]), built once by the caller
    /// for every frame it draws; needed with `robot` (the contacts).
    pub object_sdf: Option<&'a SdfGrid>,
}

/// The scene of frame `f` of `trajectory`: the object at its pose, and the hands `hands` asks
/// for. Errors: a frame past the end.
pub fn trajectory_scene(trajectory: &Trajectory, f: usize, hands: &FrameHands<'_>) -> Result<(Scene, ContactSummary)> {
    if f >= trajectory.frames {
        return Err(Error::InvalidValue {
            what: format!("frame {f}"),
            problem: format!("the trajectory has {} frames", trajectory.frames),
        });
    }
    let world_T_object = trajectory.object_pose(f);
    let mut scene = Scene::new();
    let _ = scene.add_mesh(&trajectory.object_mesh, world_T_object, draw::OBJECT_COLOUR)?;
    let mut contacts = ContactSummary::default();
    if hands.human
        && let Some(Some(q)) = trajectory.hand_q.get(f)
    {
        let human = trajectory.human()?;
        let _ = scene.add_robot(&human.model, q)?;
    }
    if let Some((model, qs)) = hands.robot
        && let Some(Some(q)) = qs.get(f)
    {
        let _ = scene.add_robot(model, q)?;
        if let Some(sdf) = hands.object_sdf {
            let (markers, summary) = hand_contacts(model, q, sdf, &world_T_object, CONTACT_POINTS)?;
            scene.markers = markers;
            contacts = summary;
        }
    }
    Ok((scene, contacts))
}

/// The smallest sphere holding all of `framings` (`None` for none).
pub fn framing_union(framings: &[Framing]) -> Option<Framing> {
    let low = framings.iter().map(|f| f.centre - DVec3::splat(f.radius)).reduce(DVec3::min)?;
    let high = framings.iter().map(|f| f.centre + DVec3::splat(f.radius)).reduce(DVec3::max)?;
    let centre = 0.5 * (low + high);
    let radius = framings.iter().map(|f| f.centre.distance(centre) + f.radius).fold(0.0, f64::max);
    Some(Framing { centre, radius })
}

#[cfg(test)]
mod tests;
