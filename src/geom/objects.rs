//! The bundled objects (`datasets/objects/objects.toml`): procedural, watertight meshes with
//! masses, in the categories of the VideoManip paper, compiled into the binary.
//!
//! Each object's mesh is in its own frame: z up, resting on z = 0, centred in x and y (metres).

use serde::Deserialize;

use super::shapes::{revolve, torus};
use super::{TriMesh, pose_from_xyz_rpy};
use crate::error::{Error, Result};

const CATALOG: &str = include_str!("../../datasets/objects/objects.toml");

/// A bundled object.
#[derive(Clone, Debug)]
pub struct BundledObject {
    /// Unique name, e.g. `mug`.
    pub name: String,
    /// Category, e.g. `bottle`.
    pub category: String,
    /// Mass, kilograms.
    pub mass: f64,
    /// The closed mesh (several closed components where the object has parts).
    pub mesh: TriMesh,
    /// Rotations that leave the object unchanged (pose errors are measured up to them).
    pub symmetry: Symmetry,
}

/// The rotational symmetry of an object in its own frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Symmetry {
    /// None: every rotation is observable.
    None,
    /// Any rotation about the object's z axis (bodies of revolution).
    Axial,
    /// Half turns about x, y and z (a box centred on its axes).
    Box,
    /// Any rotation (a ball).
    Spherical,
}

impl Symmetry {
    /// The least rotation angle (radians) between `a` and `b` over this symmetry: for axial
    /// symmetry, the angle between the two z axes.
    pub fn angle_between(self, a: glam::DQuat, b: glam::DQuat) -> f64 {
        use glam::{DQuat, DVec3};
        match self {
            Symmetry::None => super::rotation_angle_between(a, b),
            Symmetry::Spherical => 0.0,
            Symmetry::Axial => (a * DVec3::Z).angle_between(b * DVec3::Z),
            Symmetry::Box => [
                DQuat::IDENTITY,
                DQuat::from_rotation_x(std::f64::consts::PI),
                DQuat::from_rotation_y(std::f64::consts::PI),
                DQuat::from_rotation_z(std::f64::consts::PI),
            ]
            .iter()
            .map(|&g| super::rotation_angle_between(a * g, b))
            .fold(f64::INFINITY, f64::min),
        }
    }
}

fn symmetry_of(parts: &[Part]) -> Symmetry {
    let on_axis = |p: &Part| p.offset[0] == 0.0 && p.offset[1] == 0.0 && p.rpy == [0.0; 3];
    if parts.len() == 1 && parts[0].sphere.is_some() {
        return Symmetry::Spherical;
    }
    if parts.len() == 1 && parts[0].cuboid.is_some() && on_axis(&parts[0]) {
        return Symmetry::Box;
    }
    let axial = |p: &Part| {
        on_axis(p)
            && (p.revolve.is_some()
                || p.cylinder.is_some()
                || p.sphere.is_some()
                || p.torus.is_some()
                || p.capsule.is_some())
    };
    if parts.iter().all(axial) { Symmetry::Axial } else { Symmetry::None }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Catalog {
    object: Vec<Entry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    name: String,
    category: String,
    mass: f64,
    parts: Vec<Part>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Part {
    revolve: Option<Vec<[f32; 2]>>,
    #[serde(rename = "box")]
    cuboid: Option<[f32; 3]>,
    cylinder: Option<RadiusLength>,
    capsule: Option<RadiusLength>,
    sphere: Option<Radius>,
    torus: Option<Torus>,
    #[serde(default)]
    offset: [f64; 3],
    #[serde(default)]
    rpy: [f64; 3],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RadiusLength {
    radius: f32,
    length: f32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Radius {
    radius: f32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Torus {
    major: f32,
    minor: f32,
}

/// Angular resolution of the bundled meshes: small files, smooth enough for contact (a 4 cm
/// radius deviates from its polygon by under 0.2 mm).
const SEGMENTS: u32 = 48;

/// Every bundled object, in catalog order.
pub fn bundled_objects() -> Result<Vec<BundledObject>> {
    let path = std::path::PathBuf::from("datasets/objects/objects.toml");
    let fail = |message: String| Error::Format { path: path.clone(), message };
    let catalog: Catalog = toml::from_str(CATALOG).map_err(|e| fail(e.to_string()))?;
    catalog
        .object
        .into_iter()
        .map(|entry| {
            let mut mesh = TriMesh::default();
            for (k, part) in entry.parts.iter().enumerate() {
                let shape = match (&part.revolve, part.cuboid, &part.cylinder, &part.capsule, &part.sphere, &part.torus)
                {
                    (Some(profile), None, None, None, None, None) => revolve(profile, SEGMENTS),
                    (None, Some(size), None, None, None, None) => TriMesh::cuboid(glam::Vec3::from_array(size)),
                    (None, None, Some(c), None, None, None) => TriMesh::cylinder(c.radius, c.length, SEGMENTS),
                    (None, None, None, Some(c), None, None) => TriMesh::capsule(c.radius, c.length, SEGMENTS),
                    (None, None, None, None, Some(s), None) => TriMesh::sphere(s.radius, SEGMENTS),
                    (None, None, None, None, None, Some(t)) => torus(t.major, t.minor, SEGMENTS, SEGMENTS / 2),
                    _ => {
                        return Err(fail(format!("object {:?} part {k}: exactly one shape kind expected", entry.name)));
                    }
                };
                mesh.append(&shape.transformed(glam::Vec3::ONE, &pose_from_xyz_rpy(part.offset, part.rpy)));
            }
            if !(entry.mass.is_finite() && entry.mass > 0.0) {
                return Err(fail(format!("object {:?}: mass {} must be positive", entry.name, entry.mass)));
            }
            let symmetry = symmetry_of(&entry.parts);
            Ok(BundledObject { name: entry.name, category: entry.category, mass: entry.mass, mesh, symmetry })
        })
        .collect()
}

/// The bundled object called `name`.
pub fn bundled_object(name: &str) -> Result<BundledObject> {
    let all = bundled_objects()?;
    let names: Vec<String> = all.iter().map(|o| o.name.clone()).collect();
    all.into_iter().find(|o| o.name == name).ok_or_else(|| Error::InvalidSetting {
        name: "object".into(),
        value: name.into(),
        expected: format!("one of {}", names.join(", ")),
    })
}

#[cfg(test)]
mod tests {
    use super::super::shapes::{is_watertight, signed_volume};
    use super::*;

    #[test]
    fn bundled_objects_are_many_watertight_small_and_plausibly_dense() {
        let objects = bundled_objects().unwrap();
        assert!(objects.len() >= 20, "{} objects", objects.len());
        for target in ["storage_box", "hat_rack", "shelf", "jenga_box", "bulb_socket", "drawer_cabinet"] {
            assert!(objects.iter().any(|o| o.name == target), "no {target}");
        }
        let mut categories: Vec<&str> = objects.iter().map(|o| o.category.as_str()).collect();
        categories.dedup();
        for category in [
            "bottle",
            "spray bottle",
            "soap dispenser",
            "can",
            "bowl",
            "mug",
            "box",
            "apple",
            "pan",
            "hat",
            "glasses case",
            "bag",
            "bulb",
            "drawer",
            // The manipulation tasks' targets.
            "rack",
            "shelf",
            "socket",
            "cabinet",
        ] {
            assert!(categories.contains(&category), "no {category}");
        }
        for object in &objects {
            // Watertight component by component: each part is closed on its own.
            assert!(is_watertight(&object.mesh), "{} is not closed and outward-oriented", object.name);
            object.mesh.validate().unwrap();
            let (lo, hi) = object.mesh.bounds();
            assert!(lo.z.abs() < 1e-3, "{} does not rest on z = 0 ({})", object.name, lo.z);
            assert!((hi - lo).max_element() < 0.45, "{} is {} m", object.name, (hi - lo).max_element());
            let density = object.mass / f64::from(signed_volume(&object.mesh));
            assert!((20.0..5000.0).contains(&density), "{}: density {density} kg/m³", object.name);
        }
        assert_eq!(bundled_object("water_bottle").unwrap().symmetry, Symmetry::Axial);
        assert_eq!(bundled_object("mug").unwrap().symmetry, Symmetry::None);
        assert_eq!(bundled_object("cracker_box").unwrap().symmetry, Symmetry::Box);
        assert_eq!(bundled_object("tennis_ball").unwrap().symmetry, Symmetry::Spherical);
        let tilt = glam::DQuat::from_rotation_x(0.3);
        let spun = glam::DQuat::from_rotation_z(1.0);
        assert!(Symmetry::Axial.angle_between(tilt * spun, tilt) < 1e-9);
        assert!((Symmetry::None.angle_between(tilt * spun, tilt) - 1.0).abs() < 1e-9);
        assert!(Symmetry::Box.angle_between(tilt * glam::DQuat::from_rotation_y(std::f64::consts::PI), tilt) < 1e-6);
        assert!(bundled_object("teapot").unwrap_err().to_string().contains("one of water_bottle"));
    }
}
