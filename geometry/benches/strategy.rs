//! The repair strategy for a 100k-point case (issue 4): envelopes,
//! orientation search, both meshes (and the per-run checks) of
//! `strategy::plan` on the die with two damage sites, the damaged points
//! sampled densely on the true damaged surface. Goal: ≤ 1.0 s on the 2-core
//! reference machine. Measured: 754 ms (625–876 ms) for 103,595 points with
//! walls at the true 18° and the lower diagonal at floor rims (load average
//! ~11); before, 752 ms (719–790 ms) and 798 ms (754–841 ms), against
//! 762 / 821 ms for the walls flattened to 24.7° in alternating runs; all on
//! the shared 2-core box under load from other builds.
//!
//! `MENDCELL_BENCH_POINTS` overrides the number of points.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::strategy::{self, RegionInput, StrategyConfig};
use mend_geometry::synth::{standard_case, DamageCase, DamagedPart, PartKind};
use mend_geometry::TriMesh;

fn perpendicular(n: &Vector3) -> Vector3 {
    let helper = if n.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    n.cross(&helper).normalize()
}

/// Hits of rays along each damage's normal on its damaged surface, at `spacing` mm.
fn damaged_points(part: &DamagedPart, spacing: f64) -> Vec<Vec<Point3>> {
    part.damages()
        .iter()
        .map(|d| {
            let n = d.normal.normalize();
            let (a, b) = (perpendicular(&n), n.cross(&perpendicular(&n)));
            let extent = 2.5 * d.size_mm + 3.0;
            let steps = (extent / spacing) as i32;
            let mut pts = Vec::new();
            for i in -steps..=steps {
                for j in -steps..=steps {
                    let origin =
                        d.anchor + n * 60.0 + a * (i as f64 * spacing) + b * (j as f64 * spacing);
                    if let Some(hit) = part.cast_ray(&origin, &-n, 120.0) {
                        if hit.damaged {
                            pts.push(hit.point);
                        }
                    }
                }
            }
            pts
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let target: usize = std::env::var("MENDCELL_BENCH_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000);
    let part = standard_case(PartKind::Die, DamageCase::TwoSites).expect("case");
    // Pick the ray spacing that gives about `target` points.
    let coarse = 0.5;
    let n_coarse: usize = damaged_points(&part, coarse).iter().map(Vec::len).sum();
    let spacing = coarse * (n_coarse as f64 / target as f64).sqrt();
    let points = damaged_points(&part, spacing);
    let machine_from_nominal =
        Isometry3::new(Vector3::new(150.0, 150.0, 0.0), Vector3::new(0.0, 0.0, 0.5));
    let nominal = TriMesh {
        vertices: part
            .nominal()
            .vertices
            .iter()
            .map(|p| machine_from_nominal * p)
            .collect(),
        triangles: part.nominal().triangles.clone(),
    };
    let regions: Vec<RegionInput> = points
        .iter()
        .enumerate()
        .map(|(k, pts)| RegionInput {
            id: k as u32,
            points_in_machine: pts.iter().map(|p| machine_from_nominal * p).collect(),
            mean_outward_normal: machine_from_nominal.rotation * part.damages()[k].normal,
        })
        .collect();
    let total: usize = regions.iter().map(|r| r.points_in_machine.len()).sum();
    let config = StrategyConfig::default();
    let mut group = c.benchmark_group("strategy");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(10));
    group.bench_function(format!("plan_{total}_points_two_sites"), |b| {
        b.iter(|| {
            let plan =
                strategy::plan(black_box(&nominal), black_box(&regions), &config).expect("plan");
            assert!(plan.checks.all_ok);
            black_box(plan)
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
