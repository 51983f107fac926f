//! Objects for the simulator, by name or path: a bundled object (mass from its catalog), a YCB
//! object folder (`model.urdf` with its mass and `collision_vhacd.obj` placed by the collision
//! origin, as pybullet-object-models packages them), or a mesh file (mass from the protocol's
//! density).

use std::path::Path;

use super::SimObject;
use crate::error::{Error, Result};
use crate::geom::TriMesh;

/// Loads `spec`: a bundled object name, a folder with `model.urdf` (YCB), or a mesh file.
/// Errors name the file: no such object, a URDF without a collision mesh, a mesh that is not
/// watertight.
pub fn load_object(spec: &str) -> Result<SimObject> {
    let (mesh, mass, name) = read_object(spec)?;
    SimObject::from_mesh(&mesh, mass, &name)
}

/// The mesh `spec` names (as [`load_object`] reads it), in the object's frame.
pub fn load_mesh(spec: &str) -> Result<TriMesh> {
    Ok(read_object(spec)?.0)
}

/// The mesh (its own frame, metres), mass (kg, if `spec` gives one) and display name of `spec`
/// (as [`load_object`] takes it), each file read once.
pub fn read_object(spec: &str) -> Result<(TriMesh, Option<f64>, String)> {
    let path = Path::new(spec);
    if path.is_dir() {
        let urdf = path.join("model.urdf");
        let model = crate::robot::RobotModel::load(&urdf, &Default::default())?;
        let link = model
            .links
            .iter()
            .find(|l| !l.collisions.is_empty())
            .ok_or_else(|| Error::Format { path: urdf.clone(), message: "no link with collision geometry".into() })?;
        let mut mesh = TriMesh::default();
        for geometry in &link.collisions {
            mesh.append(&geometry.shape.to_mesh().transformed(glam::Vec3::ONE, &geometry.origin));
        }
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or(spec);
        return Ok((mesh, (link.mass > 0.0).then_some(link.mass), format!("{name} ({})", urdf.display())));
    }
    if path.is_file() {
        return Ok((TriMesh::load(path)?, None, path.display().to_string()));
    }
    let object = crate::geom::objects::bundled_object(spec)?;
    Ok((object.mesh, Some(object.mass), object.name))
}

/// Every object of `specs` (as [`load_object`] takes them), keyed by the name grasp files use
/// ([`super::eval::object_key`]), loaded in parallel. Errors as [`load_object`].
pub fn load_objects(specs: &[String]) -> Result<std::collections::BTreeMap<String, SimObject>> {
    use rayon::prelude::*;
    specs.par_iter().map(|spec| Ok((super::eval::object_key(spec), load_object(spec)?))).collect()
}

/// Writes `mesh` (closed, its own frame, metres) of `mass` kg as an object folder in the layout
/// [`load_object`] reads and URDF simulators (pybullet, IsaacGym) take: `model.urdf` (one link:
/// mass, centre of mass and inertia of the solid at uniform density; the visual mesh; the
/// collision mesh), `textured.obj` (the mesh) and `collision_vhacd.obj` (its convex parts,
/// [`crate::geom::convex::convex_parts`], as one mesh of closed hulls). Written whole or not at
/// all; an existing folder is replaced only if it holds a `model.urdf`. Returns the number of
/// convex parts. Errors: a mass that is not positive, a mesh without volume, one that cannot be
/// decomposed, a folder that cannot be written.
pub fn write_object_folder(mesh: &TriMesh, mass: f64, name: &str, out: &Path) -> Result<usize> {
    if !(mass.is_finite() && mass > 0.0) {
        return Err(Error::InvalidValue {
            what: format!("mass of {name}"),
            problem: format!("{mass} kg is not positive"),
        });
    }
    let properties = crate::geom::shapes::mass_properties(mesh);
    if !(properties.volume.is_finite() && properties.volume > 0.0) {
        return Err(Error::InvalidValue {
            what: format!("mesh of {name}"),
            problem: format!("volume {} m³: not a closed, outward-oriented solid", properties.volume),
        });
    }
    let parts = crate::geom::convex::convex_parts(mesh)?;
    let mut collision = TriMesh::default();
    for part in &parts {
        collision.append(&crate::geom::convex::hull_mesh(part));
    }
    let inertia = properties.inertia_per_density * (mass / properties.volume);
    let c = properties.centre;
    let urdf = format!(
        r#"<?xml version="1.0"?>
<!-- Written by vm-engine: {name}, {mass} kg, {parts} convex collision parts. -->
<robot name="{name}">
  <link name="base_link">
    <inertial>
      <origin xyz="{} {} {}" rpy="0 0 0"/>
      <mass value="{mass}"/>
      <inertia ixx="{}" ixy="{}" ixz="{}" iyy="{}" iyz="{}" izz="{}"/>
    </inertial>
    <visual><geometry><mesh filename="textured.obj"/></geometry></visual>
    <collision><geometry><mesh filename="collision_vhacd.obj"/></geometry></collision>
  </link>
</robot>
"#,
        c.x,
        c.y,
        c.z,
        inertia.x_axis.x,
        inertia.y_axis.x,
        inertia.z_axis.x,
        inertia.y_axis.y,
        inertia.z_axis.y,
        inertia.z_axis.z,
        parts = parts.len(),
    );
    crate::io::write_dir_atomically(out, "model.urdf", |dir| {
        crate::io::write_obj(&dir.join("textured.obj"), mesh)?;
        crate::io::write_obj(&dir.join("collision_vhacd.obj"), &collision)?;
        crate::io::write_atomically(&dir.join("model.urdf"), urdf.as_bytes())
    })?;
    Ok(parts.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bundled mug written as an object folder reads back as an object of the same mass whose
    /// collision mesh is its convex parts.
    #[test]
    fn object_folders_round_trip_with_their_convex_parts() {
        let mug = crate::geom::objects::bundled_object("mug").unwrap();
        let dir = std::env::temp_dir().join(format!("vm-engine-object-folder-{}", std::process::id()));
        let parts = write_object_folder(&mug.mesh, mug.mass, "mug", &dir).unwrap();
        assert!(parts > 2, "the mug is split: {parts} parts");
        let (collision, mass, _) = read_object(dir.to_str().unwrap()).unwrap();
        assert_eq!(mass, Some(mug.mass));
        assert_eq!(crate::geom::convex::closed_parts(&collision).len(), parts);
        let (lo, hi) = collision.bounds();
        let (mlo, mhi) = mug.mesh.bounds();
        assert!(lo.distance(mlo) < 2e-3 && hi.distance(mhi) < 2e-3, "parts span the mug: {lo} {hi} vs {mlo} {mhi}");
        let object = load_object(dir.to_str().unwrap()).unwrap();
        assert_eq!(object.mass, Some(mug.mass));
        // Refused: no mass; and a folder that is not an object folder is not replaced.
        assert!(write_object_folder(&mug.mesh, 0.0, "mug", &dir).is_err());
        let other = dir.with_extension("other");
        std::fs::create_dir_all(&other).unwrap();
        std::fs::write(other.join("notes.txt"), "mine").unwrap();
        assert!(write_object_folder(&mug.mesh, mug.mass, "mug", &other).is_err());
        assert!(other.join("notes.txt").exists());
        std::fs::remove_dir_all(&dir).unwrap();
        std::fs::remove_dir_all(&other).unwrap();
    }
}
