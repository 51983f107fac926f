//! Every kernel: the GPU against its CPU twin on seeded random inputs, both against plain
//! reference loops, plus literal cases with hand-computed answers and the error cases.
//!
//! One test binary (one link, one shared GPU context). GPU tests run on whatever adapter
//! `VM_BACKEND`/`WGPU_ADAPTER_NAME` select (lavapipe in CI). With `VM_REQUIRE_GPU=1` a missing
//! adapter fails them; without it they print that they were skipped.

mod common;

mod backend;
mod cli;
mod contact;
mod contactopt;
mod distances;
mod dp3;
#[cfg(feature = "learn")]
mod dro;
mod fuzz;
mod kinematics;
mod layers;
mod memcopy;
mod multilateration;
mod parry;
mod posed_points;
mod raster;
mod sdf;
mod shaders;
mod sim;
