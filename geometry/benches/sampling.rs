//! Poisson-disk sample elimination (Yuksel 2015) of the die's nominal, at
//! the density `mendcell repair` asks for on the die case (~100k samples
//! from 500k candidates): the grid-based `sample_poisson_disk` against the
//! k-d tree version it replaced (kept below, verbatim but for names, as
//! the "before" figure).
//!
//! `MENDCELL_BENCH_SAMPLES` overrides the sample count (CI runs a small one).

use std::collections::BinaryHeap;
use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use mend_geometry::cloud::sampling::{sample_poisson_disk, sample_uniform};
use mend_geometry::cloud::PointIndex;
use mend_geometry::mesh::TriMesh;
use mend_geometry::synth::PartKind;
use mend_geometry::PointCloud;
use rayon::prelude::*;

/// The elimination as it was before the grid: a kiddo radius query per
/// candidate, neighbour lists kept in memory, a lazy max-heap.
fn sample_poisson_disk_kdtree(mesh: &TriMesh, n: usize, seed: u64) -> PointCloud {
    let candidates = sample_uniform(mesh, n.saturating_mul(5), seed);
    let m = candidates.len();
    if m <= n {
        return candidates;
    }
    let area = mesh.area();
    let r_max = (area / (2.0 * 3f64.sqrt() * n as f64)).sqrt();
    let r_min = r_max * (1.0 - (n as f64 / m as f64).powf(1.5)) * 0.65;
    let index = PointIndex::new(&candidates.points);
    let neighbours: Vec<Vec<(usize, f64)>> = candidates
        .points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            index
                .within(p, 2.0 * r_max)
                .into_iter()
                .filter(|&j| j != i)
                .map(|j| {
                    let d = (candidates.points[j] - p).norm().max(r_min);
                    (j, (1.0 - d / (2.0 * r_max)).powi(8))
                })
                .collect()
        })
        .collect();
    let mut weight: Vec<f64> = neighbours
        .iter()
        .map(|nb| nb.iter().map(|&(_, w)| w).sum())
        .collect();
    let mut alive = vec![true; m];
    let mut heap: BinaryHeap<(u64, usize)> = weight
        .iter()
        .enumerate()
        .map(|(i, &w)| (w.to_bits(), i))
        .collect();
    let mut remaining = m;
    while remaining > n {
        let Some((bits, i)) = heap.pop() else { break };
        if !alive[i] || bits != weight[i].to_bits() {
            continue;
        }
        alive[i] = false;
        remaining -= 1;
        for &(j, w) in &neighbours[i] {
            if alive[j] {
                weight[j] = (weight[j] - w).max(0.0);
                heap.push((weight[j].to_bits(), j));
            }
        }
    }
    candidates.filter_by(&alive)
}

fn bench(c: &mut Criterion) {
    let n: usize = std::env::var("MENDCELL_BENCH_SAMPLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000);
    let mesh = PartKind::Die.nominal();
    let mut group = c.benchmark_group("poisson_disk");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(20));
    group.bench_function(format!("die {n} samples: uniform candidates only"), |b| {
        b.iter(|| black_box(sample_uniform(&mesh, 5 * n, 1)))
    });
    group.bench_function(format!("die {n} samples: grid (now)"), |b| {
        b.iter(|| black_box(sample_poisson_disk(&mesh, n, 1)))
    });
    group.bench_function(format!("die {n} samples: k-d tree (before)"), |b| {
        b.iter(|| black_box(sample_poisson_disk_kdtree(&mesh, n, 1)))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
