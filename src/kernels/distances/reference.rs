//! Plain single-threaded loops: the independent reference that tests check both backends
//! against, and the baseline `vm-engine bench` reports the CPU twin's speed-up over.
//!
//! Deliberately naive (array-of-structs points, one thread, `glam`'s `distance`), sharing no code
//! with the kernels.

use glam::Vec3;

use super::{Nearest, PointPairs};

fn vec3(p: &[f32; 4]) -> Vec3 {
    Vec3::new(p[0], p[1], p[2])
}

/// Every pair's matrix, concatenated row-major, as [`super::DistanceMatrices::values`] lays it out.
pub fn distance_matrix(pairs: &PointPairs) -> Vec<f32> {
    let mut out = Vec::with_capacity(pairs.matrix_len());
    distance_matrix_into(pairs, &mut out);
    out
}

/// [`distance_matrix`] into a reused vector (cleared first).
pub fn distance_matrix_into(pairs: &PointPairs, out: &mut Vec<f32>) {
    out.clear();
    let points = pairs.points();
    for span in pairs.spans() {
        for r in &points[span.robot()] {
            for o in &points[span.object()] {
                out.push(vec3(r).distance(vec3(o)));
            }
        }
    }
}

/// Nearest neighbours indexed like `pairs.points()`: first minimum on ties.
pub fn nearest_neighbors(pairs: &PointPairs) -> Vec<Nearest> {
    let points = pairs.points();
    let mut out = vec![Nearest::default(); points.len()];
    for span in pairs.spans() {
        for (queries, targets) in [(span.robot(), span.object()), (span.object(), span.robot())] {
            for q in queries {
                let mut best = Nearest { distance: f32::INFINITY, index: 0 };
                for (index, t) in points[targets.clone()].iter().enumerate() {
                    let distance = vec3(&points[q]).distance(vec3(t));
                    if distance < best.distance {
                        best = Nearest { distance, index: index as u32 };
                    }
                }
                out[q] = best;
            }
        }
    }
    out
}
