//! `shaders/memcopy.wgsl` ↔ `src/kernels/memcopy.rs`: the bandwidth-floor copy.

use vm_engine::Backend;
use vm_engine::kernels::memcopy::{self, BLOCK_LEN};

use crate::common::{backends, gpu};

fn source(len: usize) -> Vec<[u32; 4]> {
    (0..len as u32).map(|i| [i, i.wrapping_mul(2_654_435_761), !i, i ^ 0xA5A5_A5A5]).collect()
}

#[test]
fn memcopy_copies_exactly_on_every_backend() {
    // Lengths around the block size (4096 elements per workgroup / rayon task).
    for backend in backends() {
        for len in [1, 3, BLOCK_LEN - 1, BLOCK_LEN, BLOCK_LEN + 1, 3 * BLOCK_LEN + 17] {
            let src = source(len);
            assert_eq!(memcopy::copy(&backend, &src).unwrap(), src, "{backend:?}, {len} elements");
        }
    }
}

#[test]
fn memcopy_gpu_matches_cpu_twin_on_a_large_copy() {
    let Some(gpu) = gpu() else { return };
    let src = source(1 << 20); // 16 MiB
    assert_eq!(memcopy::copy(&gpu, &src).unwrap(), memcopy::copy(&Backend::Cpu, &src).unwrap());
}
