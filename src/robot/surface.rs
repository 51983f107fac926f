//! Surface points of a robot: area-weighted samples of its link geometry, thinned by
//! farthest-point sampling to an even cloud of N points (512 by default, as DRO uses), each
//! point keeping its link, its position and its normal in that link's frame.

use std::sync::Arc;

use glam::{DVec3, Vec3};

use super::model::RobotModel;
use crate::error::{Error, Result};
use crate::geom::sampling::{farthest_point_indices, sample_surface};
use crate::rng::Rng;

/// Which geometry the points are sampled from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SurfaceSource {
    /// Visual geometry, or collision geometry for links without visuals.
    Visual,
    /// Collision geometry, or visual geometry for links without collisions.
    Collision,
}

/// How to sample a robot's surface.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SurfaceOptions {
    /// Points in the result.
    pub count: usize,
    /// Which geometry.
    pub source: SurfaceSource,
    /// Seed of the area-weighted sampling.
    pub seed: u64,
}

impl Default for SurfaceOptions {
    fn default() -> Self {
        SurfaceOptions { count: 512, source: SurfaceSource::Visual, seed: 0 }
    }
}

/// Dense samples drawn per output point before farthest-point sampling thins them.
const OVERSAMPLING: usize = 16;

impl RobotModel {
    /// The robot's surface points for `options`, computed once per model and options and cached.
    ///
    /// Farthest-point sampling runs on the points placed at the zero configuration (clamped into
    /// the limits), so the cloud is even over the hand as a whole. Errors if the robot has no
    /// geometry with area.
    pub fn surface_points(&self, options: &SurfaceOptions) -> Result<Arc<Vec<PointOnLink>>> {
        if let Some(points) = self.lock_surface_cache().get(options) {
            return Ok(Arc::clone(points));
        }
        let points = Arc::new(self.sample_surface_points(options)?);
        let _ = self.lock_surface_cache().insert(*options, Arc::clone(&points));
        Ok(points)
    }

    fn sample_surface_points(&self, options: &SurfaceOptions) -> Result<Vec<PointOnLink>> {
        // Every link's chosen geometry as one mesh in the link frame.
        let meshes: Vec<crate::geom::TriMesh> = self
            .links
            .iter()
            .map(|link| {
                let (first, second) = match options.source {
                    SurfaceSource::Visual => (&link.visuals, &link.collisions),
                    SurfaceSource::Collision => (&link.collisions, &link.visuals),
                };
                let chosen = if first.is_empty() { second } else { first };
                let mut mesh = crate::geom::TriMesh::default();
                for geometry in chosen {
                    mesh.append(&geometry.shape.to_mesh().transformed(Vec3::ONE, &geometry.origin));
                }
                mesh
            })
            .collect();
        let areas: Vec<f64> = meshes.iter().map(|m| f64::from(m.total_area())).collect();
        let total: f64 = areas.iter().sum();
        if total.is_nan() || total <= 0.0 || options.count == 0 {
            return Err(Error::Empty { what: format!("surface of robot {:?} (no geometry with area)", self.name) });
        }
        // Dense, area-weighted samples: each link gets its share of the total.
        crate::limits::check_allocation(
            "robot surface points (count)",
            options.count,
            OVERSAMPLING * std::mem::size_of::<PointOnLink>(),
        )?;
        let dense_count = options.count * OVERSAMPLING;
        let mut rng = Rng::new(options.seed);
        let mut dense = Vec::with_capacity(dense_count + self.links.len());
        for (link, (mesh, area)) in meshes.iter().zip(&areas).enumerate() {
            let share = ((area / total) * dense_count as f64).round() as usize;
            for s in sample_surface(mesh, share, &mut rng) {
                dense.push(PointOnLink::new(link as u32, s.position.to_array(), s.normal.to_array()));
            }
        }
        let mut q = vec![0.0; self.actuated_len()];
        self.clamp(&mut q);
        let poses = self.forward(&q);
        let placed: Vec<Vec3> = dense
            .iter()
            .map(|p| poses[p.link as usize].transform_point3(DVec3::from_array(p.position.map(f64::from))).as_vec3())
            .collect();
        Ok(farthest_point_indices(&placed, options.count, 0).into_iter().map(|i| dense[i]).collect())
    }
}

/// A point and normal fixed in a link's frame; the layout of WGSL `PointOnLink`
/// (`shaders/kinematics.wgsl`), so arrays of it upload as they are.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PointOnLink {
    /// Position in the link frame, metres.
    pub position: [f32; 3],
    /// Link index.
    pub link: u32,
    /// Unit normal in the link frame.
    pub normal: [f32; 3],
    _pad: u32,
}

impl PointOnLink {
    /// A point with its normal on link `link`.
    pub fn new(link: u32, position: [f32; 3], normal: [f32; 3]) -> Self {
        PointOnLink { position, link, normal, _pad: 0 }
    }
}
