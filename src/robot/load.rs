//! URDF → [`RobotModel`]: parsing (urdf-rs), validation with errors naming the element, mesh
//! path resolution, mimic chains, and the optional floating wrist.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use glam::{DAffine3, DVec3};

use super::model::{Geometry, Joint, JointKind, JointSource, Link, RobotModel, Shape};
use crate::error::{Error, Result};
use crate::geom::{TriMesh, pose_from_xyz_rpy};

/// How to load a URDF.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// `package://NAME/...` search directories: `NAME → DIR` (CLI `--package NAME=DIR`).
    pub packages: BTreeMap<String, PathBuf>,
    /// Put a 6-DoF floating wrist in front of the root (see the module docs).
    pub floating_wrist: bool,
}

/// Names of the floating-wrist joints, in configuration order.
pub const WRIST_JOINTS: [&str; 6] = ["wrist_tx", "wrist_ty", "wrist_tz", "wrist_rx", "wrist_ry", "wrist_rz"];

impl RobotModel {
    /// Loads and validates the URDF at `path`, loading every mesh it references.
    pub fn load(path: &Path, options: &LoadOptions) -> Result<RobotModel> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let mut model = Self::from_urdf_str(&text, path, base, options)?;
        model.source = Some(path.to_path_buf());
        Ok(model)
    }

    /// Parses URDF `text`; `origin` names it in errors and relative mesh paths resolve against
    /// `base_dir`.
    pub fn from_urdf_str(text: &str, origin: &Path, base_dir: &Path, options: &LoadOptions) -> Result<RobotModel> {
        let urdf = read_urdf_str(text, origin)?;
        build(&urdf, base_dir, options).map_err(|message| Error::Format { path: origin.to_path_buf(), message })
    }
}

/// URDF requires `velocity` in `<limit>`, but makers' files often omit it (Inspire's does), and
/// urdf-rs rejects such files. The engine never uses velocity limits, so a missing one is given as
/// 0 before parsing rather than refusing a file users actually have.
fn with_limit_velocity(text: &str) -> std::borrow::Cow<'_, str> {
    if !text.contains("<limit") {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 64);
    let mut rest = text;
    while let Some(start) = rest.find("<limit") {
        let (before, tag_on) = rest.split_at(start);
        out.push_str(before);
        let end = tag_on.find('>').map_or(tag_on.len(), |e| e + 1);
        let (tag, after) = tag_on.split_at(end);
        // `<limit` must be the whole element name (not `<limits` or `<limitx`).
        let is_limit = tag[6..].starts_with(|c: char| c.is_whitespace() || c == '/' || c == '>');
        if is_limit && !tag.contains("velocity") {
            out.push_str("<limit velocity=\"0\"");
            out.push_str(&tag[6..]);
        } else {
            out.push_str(tag);
        }
        rest = after;
    }
    out.push_str(rest);
    std::borrow::Cow::Owned(out)
}

/// Parses URDF `text` into urdf-rs's raw description, tolerating what real files omit (see
/// a missing `<limit velocity>` is read as 0); `origin` names the file in errors. For tools that need the URDF's
/// own numbers; the engine itself uses [`RobotModel`].
pub fn read_urdf_str(text: &str, origin: &Path) -> Result<urdf_rs::Robot> {
    urdf_rs::read_from_string(&with_limit_velocity(text))
        .map_err(|e| Error::Format { path: origin.to_path_buf(), message: format!("not a valid URDF: {e}") })
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn pose(origin: &urdf_rs::Pose, what: &str) -> std::result::Result<DAffine3, String> {
    if !finite3(&origin.xyz.0) || !finite3(&origin.rpy.0) {
        return Err(format!(
            "{what}: <origin> has a non-finite value (xyz {:?}, rpy {:?})",
            origin.xyz.0, origin.rpy.0
        ));
    }
    Ok(pose_from_xyz_rpy(origin.xyz.0, origin.rpy.0))
}

fn build(urdf: &urdf_rs::Robot, base_dir: &Path, options: &LoadOptions) -> std::result::Result<RobotModel, String> {
    // ---- links ----------------------------------------------------------------------------------
    let mut link_index = HashMap::new();
    let mut links = Vec::with_capacity(urdf.links.len() + 6);
    for l in &urdf.links {
        if link_index.insert(l.name.clone(), links.len()).is_some() {
            return Err(format!("link {:?} is defined twice", l.name));
        }
        let what = format!("link {:?}", l.name);
        let mut visuals = Vec::new();
        for (k, v) in l.visual.iter().enumerate() {
            visuals.push(geometry(&v.geometry, &v.origin, &format!("{what} visual {k}"), base_dir, options)?);
        }
        let mut collisions = Vec::new();
        for (k, c) in l.collision.iter().enumerate() {
            collisions.push(geometry(&c.geometry, &c.origin, &format!("{what} collision {k}"), base_dir, options)?);
        }
        let mass = l.inertial.mass.value;
        if !mass.is_finite() || mass < 0.0 {
            return Err(format!("{what}: mass {mass} is not a finite, non-negative number"));
        }
        let i = &l.inertial.inertia;
        let inertia = [i.ixx, i.ixy, i.ixz, i.iyy, i.iyz, i.izz];
        if inertia.iter().any(|x| !x.is_finite()) {
            return Err(format!("{what}: inertia has a non-finite value"));
        }
        links.push(Link {
            name: l.name.clone(),
            parent_joint: None,
            visuals,
            collisions,
            mass,
            inertial_origin: pose(&l.inertial.origin, &format!("{what} inertial"))?,
            inertia,
        });
    }
    if links.is_empty() {
        return Err("the robot has no links".into());
    }

    // ---- joints (URDF order) -------------------------------------------------------------------
    struct Raw {
        joint: Joint,
        mimic: Option<(String, f64, f64)>,
    }
    let mut raw = Vec::with_capacity(urdf.joints.len());
    let mut joint_names = HashMap::new();
    for j in &urdf.joints {
        let what = format!("joint {:?}", j.name);
        if joint_names.insert(j.name.clone(), raw.len()).is_some() {
            return Err(format!("{what} is defined twice"));
        }
        let kind = match j.joint_type {
            urdf_rs::JointType::Revolute => JointKind::Revolute,
            urdf_rs::JointType::Continuous => JointKind::Continuous,
            urdf_rs::JointType::Prismatic => JointKind::Prismatic,
            urdf_rs::JointType::Fixed => JointKind::Fixed,
            ref other => {
                return Err(format!(
                    "{what}: joint type {other:?} is not supported (revolute, continuous, prismatic, fixed)"
                ));
            }
        };
        let find = |name: &str, role: &str| {
            link_index.get(name).copied().ok_or_else(|| format!("{what}: {role} link {name:?} is not defined"))
        };
        let parent = find(&j.parent.link, "parent")?;
        let child = find(&j.child.link, "child")?;
        if parent == child {
            return Err(format!("{what}: link {:?} is its own parent", j.parent.link));
        }
        let axis = DVec3::from_array(j.axis.xyz.0);
        if kind.is_moving() && (!axis.is_finite() || axis.length() < 1e-9) {
            return Err(format!("{what}: axis {:?} is not a finite non-zero vector", j.axis.xyz.0));
        }
        let limits = match kind {
            JointKind::Revolute | JointKind::Prismatic => {
                let (lower, upper) = (j.limit.lower, j.limit.upper);
                if lower.is_nan() || upper.is_nan() || lower > upper {
                    return Err(format!("{what}: limits [{lower}, {upper}] are not an interval"));
                }
                Some((lower, upper))
            }
            _ => None,
        };
        let mimic = match &j.mimic {
            Some(m) => {
                let (multiplier, offset) = (m.multiplier.unwrap_or(1.0), m.offset.unwrap_or(0.0));
                if !multiplier.is_finite() || !offset.is_finite() {
                    return Err(format!("{what}: mimic multiplier {multiplier} / offset {offset} must be finite"));
                }
                if !kind.is_moving() {
                    return Err(format!("{what}: a fixed joint cannot mimic"));
                }
                Some((m.joint.clone(), multiplier, offset))
            }
            None => None,
        };
        raw.push(Raw {
            joint: Joint {
                name: j.name.clone(),
                kind,
                parent,
                child,
                origin: pose(&j.origin, &what)?,
                axis: if kind.is_moving() { axis.normalize() } else { DVec3::X },
                limits,
                effort: (kind.is_moving() && j.limit.effort.is_finite() && j.limit.effort > 0.0)
                    .then_some(j.limit.effort),
                source: JointSource::Fixed,
                mimics: mimic.as_ref().map(|m| m.0.clone()),
            },
            mimic,
        });
    }

    // ---- tree: one parent per link, one root, no cycle ------------------------------------------
    let mut parent_joint: Vec<Option<usize>> = vec![None; links.len()];
    for (index, r) in raw.iter().enumerate() {
        if let Some(other) = parent_joint[r.joint.child] {
            return Err(format!(
                "link {:?} is the child of two joints ({:?} and {:?})",
                links[r.joint.child].name, raw[other].joint.name, r.joint.name
            ));
        }
        parent_joint[r.joint.child] = Some(index);
    }
    let roots: Vec<usize> = (0..links.len()).filter(|&l| parent_joint[l].is_none()).collect();
    let root = match roots.as_slice() {
        [root] => *root,
        [] => return Err("no root link: the joints form a cycle".into()),
        several => {
            let names: Vec<&str> = several.iter().map(|&l| links[l].name.as_str()).collect();
            return Err(format!("more than one root link (links without a parent joint): {}", names.join(", ")));
        }
    };
    // Breadth-first from the root gives the topological order.
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); links.len()];
    for (index, r) in raw.iter().enumerate() {
        children[r.joint.parent].push(index);
    }
    let mut order = Vec::with_capacity(raw.len());
    let mut queue = VecDeque::from([root]);
    while let Some(link) = queue.pop_front() {
        for &j in &children[link] {
            order.push(j);
            queue.push_back(raw[j].joint.child);
        }
    }
    if order.len() != raw.len() {
        let stuck = (0..raw.len()).find(|j| !order.contains(j)).unwrap_or(0);
        return Err(format!("the joints form a cycle through joint {:?}", raw[stuck].joint.name));
    }

    // ---- joints in topological order, with the floating wrist in front ---------------------------
    let mut joints = Vec::with_capacity(raw.len() + 6);
    let mut root = root;
    if options.floating_wrist {
        // world → tx → ty → tz → rx → ry → rz(child: the URDF root)
        let world = links.len();
        let axes = [DVec3::X, DVec3::Y, DVec3::Z, DVec3::X, DVec3::Y, DVec3::Z];
        let mut parent = world;
        links.push(virtual_link("world"));
        for (k, name) in WRIST_JOINTS.iter().enumerate() {
            let child = if k == 5 {
                root
            } else {
                links.push(virtual_link(&format!("{name}_link")));
                links.len() - 1
            };
            let kind = if k < 3 { JointKind::Prismatic } else { JointKind::Continuous };
            joints.push(Joint {
                name: name.to_string(),
                kind,
                parent,
                child,
                origin: DAffine3::IDENTITY,
                axis: axes[k],
                limits: if k < 3 { Some((-10.0, 10.0)) } else { None },
                effort: None,
                source: JointSource::Fixed,
                mimics: None,
            });
            parent = child;
        }
        root = world;
    }
    let offset = joints.len();
    let mut position = vec![0usize; raw.len()];
    for &j in &order {
        position[j] = joints.len();
        joints.push(raw[j].joint.clone());
    }
    for (l, parent) in parent_joint.iter().enumerate() {
        links[l].parent_joint = parent.map(|j| position[j]);
    }
    for (k, joint) in joints.iter().enumerate().take(offset) {
        links[joint.child].parent_joint = Some(k);
    }

    // ---- actuated joints and mimic chains -------------------------------------------------------
    let mut actuated = Vec::new();
    for (index, joint) in joints.iter_mut().enumerate() {
        let is_mimic = index >= offset && raw[order[index - offset]].mimic.is_some();
        if joint.kind.is_moving() && !is_mimic {
            joint.source = JointSource::Actuated(actuated.len());
            actuated.push(index);
        }
    }
    for index in offset..joints.len() {
        let Some((first, mut multiplier, mut offset_value)) = raw[order[index - offset]].mimic.clone() else {
            continue;
        };
        let mut target = first;
        let mut steps = 0;
        loop {
            let Some(&raw_index) = joint_names.get(&target) else {
                return Err(format!("joint {:?}: mimics joint {target:?}, which is not defined", joints[index].name));
            };
            let target_index = position[raw_index];
            match (&raw[raw_index].mimic, joints[target_index].source) {
                (None, JointSource::Actuated(source)) => {
                    joints[index].source = JointSource::Mimic { actuated: source, multiplier, offset: offset_value };
                    break;
                }
                (None, _) => {
                    return Err(format!("joint {:?}: mimics {target:?}, which is fixed", joints[index].name));
                }
                (Some((next, m, o)), _) => {
                    // q_index = multiplier · q_target + offset, q_target = m · q_next + o.
                    offset_value += multiplier * o;
                    multiplier *= m;
                    target = next.clone();
                    steps += 1;
                    if steps > raw.len() {
                        return Err(format!("joint {:?}: its mimic chain loops", joints[index].name));
                    }
                }
            }
        }
    }

    Ok(RobotModel {
        name: urdf.name.clone(),
        source: None,
        links,
        joints,
        root,
        actuated,
        surface_cache: Default::default(),
    })
}

fn virtual_link(name: &str) -> Link {
    Link {
        name: name.to_string(),
        parent_joint: None,
        visuals: Vec::new(),
        collisions: Vec::new(),
        mass: 0.0,
        inertial_origin: DAffine3::IDENTITY,
        inertia: [0.0; 6],
    }
}

fn positive(value: f64, what: &str, name: &str) -> std::result::Result<f64, String> {
    if value.is_finite() && value > 0.0 { Ok(value) } else { Err(format!("{what}: {name} {value} must be positive")) }
}

fn geometry(
    geometry: &urdf_rs::Geometry,
    origin: &urdf_rs::Pose,
    what: &str,
    base_dir: &Path,
    options: &LoadOptions,
) -> std::result::Result<Geometry, String> {
    let shape = match geometry {
        urdf_rs::Geometry::Box { size } => {
            for (axis, v) in size.0.iter().enumerate() {
                positive(*v, what, ["box x", "box y", "box z"][axis])?;
            }
            Shape::Box { size: DVec3::from_array(size.0) }
        }
        urdf_rs::Geometry::Cylinder { radius, length } => {
            Shape::Cylinder { radius: positive(*radius, what, "radius")?, length: positive(*length, what, "length")? }
        }
        urdf_rs::Geometry::Capsule { radius, length } => Shape::Capsule {
            radius: positive(*radius, what, "radius")?,
            length: if length.is_finite() && *length >= 0.0 {
                *length
            } else {
                return Err(format!("{what}: capsule length {length} must be non-negative"));
            },
        },
        urdf_rs::Geometry::Sphere { radius } => Shape::Sphere { radius: positive(*radius, what, "radius")? },
        urdf_rs::Geometry::Mesh { filename, scale } => {
            let scale = scale.map_or(DVec3::ONE, |s| DVec3::from_array(s.0));
            if !scale.is_finite() || scale.x * scale.y * scale.z == 0.0 {
                return Err(format!("{what}: mesh scale {scale} must be finite and non-zero"));
            }
            let path = resolve_mesh(filename, base_dir, options).map_err(|e| format!("{what}: {e}"))?;
            let mesh = TriMesh::load(&path).map_err(|e| format!("{what}: {e}"))?;
            Shape::Mesh { path, scale, mesh: Arc::new(mesh) }
        }
    };
    Ok(Geometry { origin: pose(origin, what)?, shape })
}

/// Resolves a URDF mesh `filename`: `package://NAME/rest` through `options.packages[NAME]`, then
/// next to the URDF (`base/rest`, `base/NAME/rest`, `base/../rest`); `file://` and relative paths
/// against `base`.
fn resolve_mesh(filename: &str, base: &Path, options: &LoadOptions) -> std::result::Result<PathBuf, String> {
    if let Some(rest) = filename.strip_prefix("package://") {
        let (package, relative) = rest.split_once('/').unwrap_or((rest, ""));
        let mut candidates = Vec::new();
        if let Some(dir) = options.packages.get(package) {
            candidates.push(dir.join(relative));
        }
        candidates.extend([base.join(relative), base.join(package).join(relative), base.join("..").join(relative)]);
        return candidates.iter().find(|c| c.is_file()).cloned().ok_or_else(|| {
            let tried: Vec<String> = candidates.iter().map(|c| c.display().to_string()).collect();
            format!("mesh {filename:?} not found (give --package {package}=DIR; tried {})", tried.join(", "))
        });
    }
    let path = filename.strip_prefix("file://").unwrap_or(filename);
    let path = if Path::new(path).is_absolute() { PathBuf::from(path) } else { base.join(path) };
    if path.is_file() { Ok(path) } else { Err(format!("mesh file {} does not exist", path.display())) }
}
