//! Criterion benches of the distance kernels: the CPU twin and, where an adapter exists, the GPU
//! (kernel time from timestamp queries via `iter_custom`; first dispatch excluded as warm-up).
//!
//! `cargo bench --bench distances`. `vm-engine bench` prints the same kernels as one table with
//! floor and baseline ratios; this file is for criterion's statistics and history.

use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use vm_engine::bench::{DISTANCE_SHAPES, synthetic_pairs};
use vm_engine::gpu::timing::PassTimer;
use vm_engine::kernels::distances::{self, Nearest, cpu, gpu};
use vm_engine::{Backend, BackendChoice};

fn distance_benches(c: &mut Criterion) {
    let gpu_backend = Backend::select(BackendChoice::Gpu).ok().map(|s| s.backend);
    for &(b, n, m) in DISTANCE_SHAPES {
        let pairs = synthetic_pairs(b, n, m, 42).expect("synthetic pairs");
        let mut group = c.benchmark_group(format!("distances/{b}x{n}x{m}"));
        group.sample_size(10).measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300));

        group.throughput(Throughput::Elements(pairs.matrix_len() as u64));
        let matrix_plan = distances::plan_matrix(&pairs, cpu::CHUNK_BYTES).unwrap();
        let mut out = vec![0f32; pairs.matrix_len()];
        group.bench_function("matrix/cpu", |bench| bench.iter(|| cpu::distance_matrix(&pairs, &matrix_plan, &mut out)));

        group.throughput(Throughput::Elements(pairs.points().len() as u64));
        let nearest_plan = distances::plan_nearest(&pairs, cpu::CHUNK_BYTES).unwrap();
        let mut nearest = vec![Nearest::default(); pairs.points().len()];
        group.bench_function("nearest/cpu", |bench| bench.iter(|| cpu::nearest_neighbors(&nearest_plan, &mut nearest)));

        if let Some(ctx) = gpu_backend.as_ref().and_then(Backend::gpu) {
            let matrix_chunks: Vec<gpu::PreparedChunk> = distances::plan_matrix(&pairs, ctx.max_binding_bytes())
                .unwrap()
                .iter()
                .map(|chunk| gpu::PreparedChunk::matrix(ctx, &pairs, chunk).unwrap())
                .collect();
            let plan = distances::plan_nearest(&pairs, ctx.max_binding_bytes()).unwrap();
            let nearest_chunks: Vec<gpu::PreparedChunk> =
                plan.chunks.iter().map(|chunk| gpu::PreparedChunk::nearest(ctx, &plan, chunk).unwrap()).collect();
            for (name, chunks, elements) in [
                ("matrix/gpu", &matrix_chunks, pairs.matrix_len()),
                ("nearest/gpu", &nearest_chunks, pairs.points().len()),
            ] {
                group.throughput(Throughput::Elements(elements as u64));
                let mut timer = PassTimer::new(ctx, 1);
                group.bench_function(name, |bench| {
                    bench.iter_custom(|iters| {
                        let mut total = Duration::ZERO;
                        for _ in 0..iters {
                            for chunk in chunks {
                                let started = Instant::now();
                                let gpu_ms = chunk.run(ctx, "bench", timer.as_mut()).unwrap();
                                total +=
                                    gpu_ms.map_or_else(|| started.elapsed(), |ms| Duration::from_secs_f64(ms * 1e-3));
                            }
                        }
                        total
                    })
                });
            }
        }
        group.finish();
    }
}

criterion_group!(benches, distance_benches);
criterion_main!(benches);
