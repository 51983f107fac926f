//! The compute kernels: each a WGSL shader in `shaders/` and its CPU twin here, side by side.
//!
//! Every kernel has one public entry taking a [`crate::Backend`] and typed inputs, returning the
//! same typed output on either backend. The CPU twin mirrors the shader's work items and loops so
//! that the two can be read together, and is the production path where there is no GPU.
//!
//! | kernel | shader | what it computes |
//! | --- | --- | --- |
//! | [`contact`] | `contact.wgsl` | contact maps (linear, capsule) with gradients and penetration |
//! | [`distances`] | `distances.wgsl` | distance matrices and nearest neighbours of point-set pairs |
//! | [`kinematics`] | `kinematics.wgsl` | batched forward kinematics and robot point clouds |
//! | [`raster`] | `raster.wgsl` | depth and instance-id images of posed meshes |
//! | [`sdf`] | `sdf_sample.wgsl` | signed distance samples of many points (the simulator's contacts) |
//! | [`dp3`] | `dp3.wgsl` | DP3's observation encoder and DDIM denoising, batched |
//! | [`multilateration`] | `multilateration.wgsl` | points placed from their ranges to anchors (DRO's matrix → cloud) |
//! | [`posed_points`] | `posed_points.wgsl` | points fixed on bodies placed by per-slot poses (DemoGen's edited clouds) |
//! | [`memcopy`] | `memcopy.wgsl` | a plain copy: the bandwidth floor benchmarks compare against |

pub mod contact;
pub mod distances;
pub mod dp3;
pub mod kinematics;
pub mod memcopy;
pub mod multilateration;
pub mod posed_points;
pub mod raster;
pub mod sdf;

use crate::gpu::ShaderSource;

/// Every shader compiled into the binary (tests validate each and check it is listed here).
pub const SHADERS: &[ShaderSource] = &[
    contact::SHADER,
    distances::gpu::SHADER,
    dp3::gpu::SHADER,
    kinematics::SHADER,
    memcopy::SHADER,
    multilateration::SHADER,
    posed_points::SHADER,
    raster::SHADER,
    sdf::SHADER,
];
