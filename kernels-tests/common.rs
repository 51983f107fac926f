//! Shared test harness: the one GPU context of this binary, backend lists, tolerances, data.

use std::sync::OnceLock;

use vm_engine::glam::Vec3;
use vm_engine::rng::Rng;
use vm_engine::{Backend, BackendChoice};

/// The GPU backend of this test binary, created once: `None` when there is no adapter (and
/// `VM_REQUIRE_GPU` is not set).
pub fn gpu() -> Option<Backend> {
    static GPU: OnceLock<Result<Backend, String>> = OnceLock::new();
    let gpu = GPU.get_or_init(|| match Backend::select(BackendChoice::Gpu) {
        Ok(selection) => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "GPU tests run on: {}", selection.reason);
            Ok(selection.backend)
        }
        Err(err) => Err(err.to_string()),
    });
    match gpu {
        Ok(backend) => Some(backend.clone()),
        Err(reason) => {
            if std::env::var("VM_REQUIRE_GPU").is_ok_and(|v| v == "1") {
                panic!("VM_REQUIRE_GPU=1 but no GPU adapter could be opened: {reason}");
            }
            // Written past the test harness's output capture, so that a run shows what it skipped.
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "skipped: no GPU adapter ({reason})");
            None
        }
    }
}

/// The CPU backend, then the GPU backend if there is one: literal tests run on each.
pub fn backends() -> Vec<Backend> {
    let mut all = vec![Backend::Cpu];
    all.extend(gpu());
    all
}

/// Distance tolerance between backends (and against the reference loops): 1 µm absolute plus
/// 1e-5 relative. Both compute sqrt(dx² + dy² + dz²) in f32; a GPU may fuse multiply-adds and
/// round differently by a few ulps.
pub fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-6 + 1e-5 * b.abs()
}

/// `pairs` pairs of random point sets with sizes drawn from the given ranges, in boxes that
/// overlap, with a few exact duplicates to exercise ties.
pub fn random_sets(
    seed: u64,
    pairs: usize,
    robot_len: std::ops::RangeInclusive<usize>,
    object_len: std::ops::RangeInclusive<usize>,
) -> (Vec<Vec<Vec3>>, Vec<Vec<Vec3>>) {
    let mut rng = Rng::new(seed);
    let draw_len = |range: &std::ops::RangeInclusive<usize>, rng: &mut Rng| {
        range.start() + rng.below(range.end() - range.start() + 1)
    };
    let mut robot = Vec::new();
    let mut object = Vec::new();
    for _ in 0..pairs {
        let n = draw_len(&robot_len, &mut rng);
        let m = draw_len(&object_len, &mut rng);
        let mut r: Vec<Vec3> = (0..n).map(|_| rng.point_in_box(Vec3::ZERO, 0.1)).collect();
        let mut o: Vec<Vec3> = (0..m).map(|_| rng.point_in_box(Vec3::new(0.05, 0.0, 0.0), 0.1)).collect();
        if n > 2 && m > 2 {
            // Exact duplicates: equidistant targets and zero distances.
            o[m / 2] = r[n / 2];
            r[n - 1] = r[0];
        }
        robot.push(r);
        object.push(o);
    }
    (robot, object)
}
