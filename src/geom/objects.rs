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
    /// A body of revolution whose two ends look alike within [`ENDS_ALIKE`] (a can, a cylinder):
    /// any rotation about z, and the half turn that swaps its ends. From images its pose is known
    /// only up to that half turn, so the error is the angle between the axes as lines.
    AxialEnds,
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
            Symmetry::AxialEnds => {
                let angle = (a * DVec3::Z).angle_between(b * DVec3::Z);
                angle.min(std::f64::consts::PI - angle)
            }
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
    if !parts.iter().all(axial) {
        return Symmetry::None;
    }
    let ends_alike = match parts {
        [part] if part.cylinder.is_some() || part.capsule.is_some() => true,
        [part] => part.revolve.as_deref().is_some_and(profile_ends_alike),
        _ => false,
    };
    if ends_alike { Symmetry::AxialEnds } else { Symmetry::Axial }
}

/// How far apart (m) the radii of a body of revolution may be at mirrored heights for its ends
/// to count as alike: about 3 % of a can's radius, under what a reconstruction from RGB frames
/// resolves (the bundled soda can's bevels differ by up to 1.9 mm; the water bottle's neck by
/// 22 mm).
pub const ENDS_ALIKE: f64 = 0.002;

/// Whether a revolve outline (radius, height pairs from the axis at the bottom to the axis at the
/// top) gives the same radius, within [`ENDS_ALIKE`], at every height and its mirror about the
/// middle. Outlines that turn back in height (a bowl's inside) are not compared: false.
fn profile_ends_alike(outline: &[[f32; 2]]) -> bool {
    let points: Vec<(f64, f64)> = outline.iter().map(|&[r, z]| (f64::from(r), f64::from(z))).collect();
    if points.len() < 2 || points.windows(2).any(|w| w[1].1 < w[0].1) {
        return false;
    }
    let (bottom, top) = (points[0].1, points[points.len() - 1].1);
    if !(top > bottom) {
        return false;
    }
    // The outer radius at height z (the largest where the outline has a flat step there).
    let radius = |z: f64| {
        points
            .windows(2)
            .filter(|w| w[0].1 <= z && z <= w[1].1)
            .map(|w| {
                let ((r0, z0), (r1, z1)) = (w[0], w[1]);
                if z1 == z0 { r0.max(r1) } else { r0 + (r1 - r0) * (z - z0) / (z1 - z0) }
            })
            .fold(0.0f64, f64::max)
    };
    const SAMPLES: usize = 64;
    (1..SAMPLES).all(|k| {
        let z = bottom + (top - bottom) * k as f64 / SAMPLES as f64;
        (radius(z) - radius(bottom + top - z)).abs() <= ENDS_ALIKE
    })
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
        // Cans: their two ends alike within 2 mm (the soda can's bevels differ by up to 1.9 mm).
        assert_eq!(bundled_object("soup_can").unwrap().symmetry, Symmetry::AxialEnds);
        assert_eq!(bundled_object("soda_can").unwrap().symmetry, Symmetry::AxialEnds);
        let flipped = glam::DQuat::from_rotation_x(std::f64::consts::PI - 0.01);
        let can = Symmetry::AxialEnds.angle_between(glam::DQuat::IDENTITY, flipped);
        assert!((can - 0.01).abs() < 1e-9, "{can}");
        assert!(
            (Symmetry::Axial.angle_between(glam::DQuat::IDENTITY, flipped) - (std::f64::consts::PI - 0.01)).abs()
                < 1e-9
        );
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
