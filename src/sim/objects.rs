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
