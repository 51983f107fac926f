//! Criterion benches of the kinematics kernels: forward kinematics plus 512 surface points of the
//! bundled LEAP hand (22 DoF with the floating wrist) for 4096 configurations, on the CPU twin
//! and, where an adapter exists, the GPU (timestamp time).

use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use vm_engine::bench::{HAND_CONFIGS, HAND_POINTS};
use vm_engine::gpu::timing::PassTimer;
use vm_engine::kernels::kinematics::{self, GpuJob, KinematicTable, LinkPose, PlacedPoints};
use vm_engine::rng::Rng;
use vm_engine::robot::{Hand, LoadOptions, SurfaceOptions};
use vm_engine::{Backend, BackendChoice};

fn kinematics_benches(c: &mut Criterion) {
    let hand =
        Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() }).expect("bundled hand");
    let model = &hand.model;
    let table = KinematicTable::new(model);
    let points = model.surface_points(&SurfaceOptions { count: HAND_POINTS, ..Default::default() }).unwrap();
    let mut rng = Rng::new(9);
    let configurations: Vec<f32> = (0..HAND_CONFIGS * model.actuated_len()).map(|_| rng.uniform(-0.5, 0.5)).collect();

    let mut group = c.benchmark_group(format!("kinematics/leap22x{HAND_POINTS}x{HAND_CONFIGS}"));
    group.sample_size(10).measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300));
    group.throughput(Throughput::Elements(HAND_CONFIGS as u64));
    let mut poses = vec![LinkPose::default(); HAND_CONFIGS * model.links.len()];
    let mut placed = PlacedPoints {
        positions: vec![[0.0; 4]; HAND_CONFIGS * HAND_POINTS],
        normals: vec![[0.0; 4]; HAND_CONFIGS * HAND_POINTS],
    };
    group.bench_function("hand_points/cpu", |bench| {
        bench.iter(|| {
            kinematics::forward_cpu(&table, &configurations, &mut poses);
            kinematics::place_cpu(&table, &poses, &points, &mut placed);
        })
    });
    if let Some(ctx) = Backend::select(BackendChoice::Gpu).ok().and_then(|s| s.backend.gpu().cloned()) {
        let job = GpuJob::new(&ctx, &table, &configurations, &points).unwrap();
        let mut timer = PassTimer::new(&ctx, 2);
        group.bench_function("hand_points/gpu", |bench| {
            bench.iter_custom(|iters| {
                (0..iters)
                    .map(|_| {
                        let started = Instant::now();
                        let gpu_ms = job.run(&ctx, timer.as_mut()).unwrap();
                        gpu_ms.map_or_else(|| started.elapsed(), |ms| Duration::from_secs_f64(ms * 1e-3))
                    })
                    .sum()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, kinematics_benches);
criterion_main!(benches);
