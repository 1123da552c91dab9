//! Criterion benchmarks of the exact ring / cylinder field kernels.

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use magrs_core::physics::exact::{ring_field, ring_field_and_gradient};
use nalgebra::Vector3;

/// Deterministic points around a ring (a1 = 2, a2 = 5, L = 4 mm), outside
/// the material, at 0.1–40 mm.
fn points() -> Vec<Vector3<f64>> {
    let mut pts = Vec::new();
    let mut s: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    while pts.len() < 1024 {
        let p = Vector3::new(next() - 0.5, next() - 0.5, next() - 0.5) * 40.0;
        let rho = p.x.hypot(p.y);
        if !(rho > 1.9 && rho < 5.1 && p.z.abs() < 2.1) {
            pts.push(p);
        }
    }
    pts
}

fn bench_exact(c: &mut Criterion) {
    let pts = points();
    let j = Vector3::new(0.1e6, 0.2e6, 1.2e6);
    let mut g = c.benchmark_group("exact");
    g.throughput(Throughput::Elements(pts.len() as u64));
    g.bench_function("ring_field", |b| {
        b.iter(|| {
            let mut acc = Vector3::zeros();
            for p in &pts {
                if let Ok(f) = ring_field(black_box(*p), 2.0, 5.0, 4.0, j) {
                    acc += f;
                }
            }
            acc
        })
    });
    g.bench_function("cylinder_field", |b| {
        b.iter(|| {
            let mut acc = Vector3::zeros();
            for p in &pts {
                if let Ok(f) = ring_field(black_box(*p), 0.0, 5.0, 4.0, j) {
                    acc += f;
                }
            }
            acc
        })
    });
    g.bench_function("ring_field_and_gradient", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for p in &pts {
                if let Ok((_, gr)) = ring_field_and_gradient(black_box(*p), 2.0, 5.0, 4.0, j) {
                    acc += gr[(0, 0)];
                }
            }
            acc
        })
    });
    g.finish();
}

criterion_group!(benches, bench_exact);
criterion_main!(benches);
