//! `shaders/distances.wgsl` ↔ `src/kernels/distances`: matrices and nearest neighbours.

use vm_engine::glam::Vec3;
use vm_engine::kernels::distances::{
    self, DistanceMatrices, Nearest, NearestNeighbors, PointPairs, cpu, gpu as dist_gpu, reference,
};
use vm_engine::{Backend, Error};

use crate::common::{backends, close, gpu, random_sets};

/// Shapes `(pairs, robot sizes, object sizes)`: one point, sizes that are not multiples of the
/// workgroup (64), tile (16) or row block (8), B = 1 and B = 1000, per-pair sizes that differ.
const SHAPES: &[(usize, (usize, usize), (usize, usize))] = &[
    (1, (1, 1), (1, 1)),
    (1, (1, 1), (7, 7)),
    (1, (7, 7), (1, 1)),
    (1, (63, 63), (65, 65)),
    (1, (64, 64), (64, 64)),
    (1, (65, 65), (129, 129)),
    (3, (1, 100), (1, 300)),
    (1000, (1, 40), (1, 40)),
    (1, (1024, 1024), (2048, 2048)),
    (4, (512, 512), (512, 512)),
];

fn pairs_for(seed: u64, shape: &(usize, (usize, usize), (usize, usize))) -> PointPairs {
    let (b, (n0, n1), (m0, m1)) = *shape;
    let (robot, object) = random_sets(seed, b, n0..=n1, m0..=m1);
    PointPairs::new(&robot, &object).expect("valid random input")
}

fn assert_matrices_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(close(*g, *w), "{what}: entry {k}: {g} vs {w}");
    }
}

/// Checks nearest-neighbour results against the reference: same distance within tolerance, and
/// the reported index really is at that distance (ties may pick different targets).
fn assert_nearest_close(what: &str, pairs: &PointPairs, got: &NearestNeighbors, want: &[Nearest]) {
    let points = pairs.points();
    for (b, span) in pairs.spans().iter().enumerate() {
        for (results, queries, targets) in [
            (got.robot_to_object(b), span.robot(), span.object()),
            (got.object_to_robot(b), span.object(), span.robot()),
        ] {
            assert_eq!(results.len(), queries.len(), "{what}: pair {b} result count");
            for (found, q) in results.iter().zip(queries) {
                let expected = want[q];
                assert!(
                    close(found.distance, expected.distance),
                    "{what}: pair {b} point {q}: {found:?} vs {expected:?}"
                );
                assert!((found.index as usize) < targets.len(), "{what}: index out of range");
                let t = points[targets.start + found.index as usize];
                let p = points[q];
                let actual = Vec3::new(p[0] - t[0], p[1] - t[1], p[2] - t[2]).length();
                assert!(
                    close(actual, found.distance),
                    "{what}: pair {b} point {q}: index {} is at {actual}, reported {}",
                    found.index,
                    found.distance
                );
            }
        }
    }
}

// ---- literal cases, every backend -------------------------------------------------------------

fn literal_pairs() -> PointPairs {
    let robot = vec![vec![Vec3::ZERO, Vec3::X]];
    let object = vec![vec![Vec3::new(0.0, 3.0, 4.0), Vec3::X, Vec3::ZERO]];
    PointPairs::new(&robot, &object).unwrap()
}

#[test]
fn distances_literal_matrix_on_every_backend() {
    for backend in backends() {
        let d = distances::distance_matrix(&backend, &literal_pairs()).unwrap();
        assert_eq!(d.shape(0), (2, 3));
        let want = [5.0, 1.0, 0.0, 26f32.sqrt(), 0.0, 1.0];
        assert_matrices_close(&format!("{backend:?}"), d.matrix(0), &want);
        assert_eq!(d.get(0, 1, 0), 26f32.sqrt());
    }
}

#[test]
fn distances_literal_nearest_on_every_backend() {
    for backend in backends() {
        let nn = distances::nearest_neighbors(&backend, &literal_pairs()).unwrap();
        let r2o: Vec<(f32, u32)> = nn.robot_to_object(0).iter().map(|n| (n.distance, n.index)).collect();
        let o2r: Vec<(f32, u32)> = nn.object_to_robot(0).iter().map(|n| (n.distance, n.index)).collect();
        assert_eq!(r2o, vec![(0.0, 2), (0.0, 1)], "{backend:?}");
        assert_eq!(o2r, vec![(5.0, 0), (0.0, 1), (0.0, 0)], "{backend:?}");
    }
}

#[test]
fn distances_two_pairs_of_different_sizes_stay_apart() {
    // Pair 1's points are far from pair 0's: results must come from the pair's own sets only.
    let robot = vec![vec![Vec3::ZERO], vec![Vec3::new(10.0, 0.0, 0.0), Vec3::new(11.0, 0.0, 0.0)]];
    let object = vec![vec![Vec3::Y, Vec3::new(0.0, 2.0, 0.0)], vec![Vec3::new(10.0, 0.0, 1.0)]];
    let pairs = PointPairs::new(&robot, &object).unwrap();
    for backend in backends() {
        let d = distances::distance_matrix(&backend, &pairs).unwrap();
        assert_eq!(d.matrix(0), &[1.0, 2.0]);
        assert_matrices_close("pair 1", d.matrix(1), &[1.0, 2f32.sqrt()]);
        let nn = distances::nearest_neighbors(&backend, &pairs).unwrap();
        assert_eq!(nn.robot_to_object(1)[1].index, 0);
        assert_eq!(nn.object_to_robot(0)[1], Nearest { distance: 2.0, index: 0 });
    }
}

// ---- CPU twin against the plain loops, GPU against the CPU twin --------------------------------

#[test]
fn distances_cpu_twin_matches_reference_loops() {
    for (seed, shape) in SHAPES.iter().enumerate() {
        let pairs = pairs_for(seed as u64, shape);
        let d = distances::distance_matrix(&Backend::Cpu, &pairs).unwrap();
        assert_matrices_close(&format!("shape {shape:?}"), d.values(), &reference::distance_matrix(&pairs));
        let nn = distances::nearest_neighbors(&Backend::Cpu, &pairs).unwrap();
        assert_nearest_close(&format!("shape {shape:?}"), &pairs, &nn, &reference::nearest_neighbors(&pairs));
    }
}

#[test]
fn distances_gpu_matches_cpu_twin() {
    let Some(gpu) = gpu() else { return };
    for (seed, shape) in SHAPES.iter().enumerate() {
        let pairs = pairs_for(100 + seed as u64, shape);
        let want = distances::distance_matrix(&Backend::Cpu, &pairs).unwrap();
        let got = distances::distance_matrix(&gpu, &pairs).unwrap();
        assert_matrices_close(&format!("shape {shape:?}"), got.values(), want.values());
        let want_nn = distances::nearest_neighbors(&Backend::Cpu, &pairs).unwrap();
        let got_nn = distances::nearest_neighbors(&gpu, &pairs).unwrap();
        assert_nearest_close(&format!("shape {shape:?}"), &pairs, &got_nn, want_nn.all());
    }
}

#[test]
fn distances_gpu_chunked_by_a_small_budget_matches_cpu() {
    let Some(gpu) = gpu() else { return };
    let ctx = gpu.gpu().unwrap();
    let pairs = pairs_for(7, &(37, (1, 90), (1, 70)));
    // 4 KiB chunks: dozens of chunks, each a separate upload, dispatch and read-back.
    let plan = distances::plan_matrix(&pairs, 4096).unwrap();
    assert!(plan.len() > 10, "expected many chunks, got {}", plan.len());
    let mut got = vec![0f32; pairs.matrix_len()];
    dist_gpu::distance_matrix(ctx, &pairs, &plan, &mut got).unwrap();
    assert_matrices_close("chunked matrix", &got, &reference::distance_matrix(&pairs));

    let plan = distances::plan_nearest(&pairs, 4096).unwrap();
    assert!(plan.chunks.len() > 10, "expected many chunks, got {}", plan.chunks.len());
    let mut sorted = vec![Nearest::default(); pairs.points().len()];
    dist_gpu::nearest_neighbors(ctx, &plan, &mut sorted).unwrap();
    let mut cpu_sorted = vec![Nearest::default(); pairs.points().len()];
    cpu::nearest_neighbors(&plan, &mut cpu_sorted);
    for (k, (g, c)) in sorted.iter().zip(&cpu_sorted).enumerate() {
        assert!(close(g.distance, c.distance), "sorted point {k}: {g:?} vs {c:?}");
    }
}

#[test]
fn distances_gpu_output_larger_than_one_binding_is_chunked() {
    let Some(gpu) = gpu() else { return };
    let ctx = gpu.gpu().unwrap();
    // 6200 x 6200 distances = 147 MiB: over lavapipe's 128 MiB binding.
    let pairs = pairs_for(11, &(1, (6200, 6200), (6200, 6200)));
    let plan = distances::plan_matrix(&pairs, ctx.max_binding_bytes()).unwrap();
    if ctx.max_binding_bytes() < (pairs.matrix_len() * 4) as u64 {
        assert!(plan.len() > 1, "output over the binding limit must be chunked");
    }
    let got = distances::distance_matrix(&gpu, &pairs).unwrap();
    let mut want = vec![0f32; pairs.matrix_len()];
    cpu::distance_matrix(&pairs, &distances::plan_matrix(&pairs, cpu::CHUNK_BYTES).unwrap(), &mut want);
    // Spot-check every 997th entry plus both chunk-boundary rows: full compares of 38M values in
    // an unoptimised test build would dominate the suite's time.
    let values = got.values();
    let boundary = plan.first().map_or(0, |c| c.output.end);
    for k in (0..values.len()).step_by(997).chain(boundary.saturating_sub(6200)..(boundary + 6200).min(values.len())) {
        assert!(close(values[k], want[k]), "entry {k}: {} vs {}", values[k], want[k]);
    }
}

// ---- plans ------------------------------------------------------------------------------------

#[test]
fn distances_matrix_plan_covers_output_in_order() {
    let pairs = pairs_for(3, &(9, (1, 50), (1, 50)));
    for budget in [2000u64, 5000, 1 << 20] {
        let plan = distances::plan_matrix(&pairs, budget).unwrap();
        let mut next = 0;
        for chunk in &plan {
            assert_eq!(chunk.output.start, next);
            assert!((chunk.output.len() * 4) as u64 <= budget);
            assert!((chunk.points.len() * 16) as u64 <= budget);
            let in_chunk: u32 = chunk.items.iter().map(|i| i.rows * i.cols).sum();
            assert_eq!(in_chunk as usize, chunk.output.len());
            assert!(chunk.items.iter().all(|i| i.rows >= 1 && i.rows <= distances::ROWS_PER_ITEM));
            next = chunk.output.end;
        }
        assert_eq!(next, pairs.matrix_len());
    }
}

#[test]
fn distances_nearest_plan_sorts_within_each_set() {
    let pairs = pairs_for(5, &(6, (1, 90), (1, 90)));
    let plan = distances::plan_nearest(&pairs, 1 << 20).unwrap();
    // `original` is a permutation that keeps every point inside its own set.
    let mut seen = vec![false; pairs.points().len()];
    for span in pairs.spans() {
        for set in [span.robot(), span.object()] {
            for k in set.clone() {
                let o = plan.original[k] as usize;
                assert!(set.contains(&o), "point {k} left its set");
                assert_eq!(plan.points[k], pairs.points()[o]);
                seen[o] = true;
            }
        }
    }
    assert!(seen.iter().all(|&s| s));
    // Every tile box holds its points.
    let boxes = plan.tile_bounds.len() / 2;
    let expected: usize = pairs
        .spans()
        .iter()
        .map(|s| {
            s.robot_len.div_ceil(distances::TILE_LEN as usize) + s.object_len.div_ceil(distances::TILE_LEN as usize)
        })
        .sum();
    assert_eq!(boxes, expected);
}

// ---- bad input --------------------------------------------------------------------------------

#[test]
fn distances_reject_bad_input_with_clear_errors() {
    let good = vec![Vec3::ZERO, Vec3::X];
    let err = PointPairs::new(&[good.clone()], &[good.clone(), good.clone()]).unwrap_err();
    assert!(matches!(err, Error::ShapeMismatch { expected: 1, got: 2, .. }), "{err}");

    let none: [Vec<Vec3>; 0] = [];
    let err = PointPairs::new(&none, &none).unwrap_err();
    assert!(matches!(err, Error::Empty { .. }), "{err}");

    let err = PointPairs::new(&[good.clone(), Vec::new()], &[good.clone(), good.clone()]).unwrap_err();
    assert_eq!(err.to_string(), "robot point set 1 is empty");

    let nan = vec![Vec3::ZERO, Vec3::new(0.0, f32::NAN, 0.0)];
    let err = PointPairs::new(&[good.clone()], &[nan]).unwrap_err();
    assert!(err.to_string().starts_with("object point set 0, point 1, y: NaN"), "{err}");

    let inf = vec![Vec3::new(f32::INFINITY, 0.0, 0.0)];
    let err = PointPairs::new(&[inf], &[good.clone()]).unwrap_err();
    assert!(err.to_string().starts_with("robot point set 0, point 0, x: inf"), "{err}");

    let huge = vec![Vec3::new(0.0, 0.0, 1e20)];
    let err = PointPairs::new(&[huge], &[good.clone()]).unwrap_err();
    assert!(matches!(err, Error::InvalidValue { .. }), "{err}");

    // Many tiny pairs: outputs fit easily, their points decide the chunks.
    let (robot, object) = (vec![good.clone(); 500], vec![good.clone(); 500]);
    let tiny = PointPairs::new(&robot, &object).unwrap();
    let plan = distances::plan_matrix(&tiny, 1024).unwrap();
    assert!(plan.iter().all(|c| c.points.len() * 16 <= 1024), "points over budget");

    // A single row block larger than the budget cannot be chunked.
    let wide = PointPairs::new(&[good.clone()], &[vec![Vec3::ZERO; 100]]).unwrap();
    let err = distances::plan_matrix(&wide, 100).unwrap_err();
    assert!(matches!(err, Error::LimitExceeded { limit: "max_storage_buffer_binding_size", .. }), "{err}");
}

#[test]
fn distances_results_are_deterministic() {
    let pairs = pairs_for(9, &(20, (1, 80), (1, 80)));
    for backend in backends() {
        let a: DistanceMatrices = distances::distance_matrix(&backend, &pairs).unwrap();
        let b = distances::distance_matrix(&backend, &pairs).unwrap();
        assert_eq!(a, b);
        let a = distances::nearest_neighbors(&backend, &pairs).unwrap();
        let b = distances::nearest_neighbors(&backend, &pairs).unwrap();
        assert_eq!(a, b);
    }
}
