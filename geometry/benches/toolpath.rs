//! Issue 5's speed bars: both toolpaths for a case with about 500 mm³ to
//! remove in ≤ 1.0 s; the digital-twin verification at 0.1 mm in ≤ 3 s.

use criterion::{criterion_group, criterion_main, Criterion};
use mend_geometry::toolpath::cases::{pocket_case, Face, PocketSpec};
use mend_geometry::toolpath::{plan_and_verify, plan_programs, verify_programs, ToolpathConfig};

fn bench(c: &mut Criterion) {
    // Floor radius 6.5 mm, 3.4 mm deep, 18° walls, a 1.5 mm dent: ≈ 500 mm³ to remove.
    let spec = PocketSpec {
        floor_radius_mm: 6.5,
        depth_mm: 3.4,
        ..PocketSpec::default()
    };
    let case = pocket_case(Face::Side, &spec);
    let cfg = ToolpathConfig::default();
    let regions = std::slice::from_ref(&case.region);
    let out = plan_and_verify(&case.prepared, regions, &case.stock, &cfg).unwrap();
    eprintln!(
        "case: {:.0} mm³ to remove ({:.0} removed by the twin), mill {} moves, deposit {} moves, failures {:?}",
        case.pocket_volume_mm3 - case.dent_volume_mm3,
        out.verify.mill.removed_mm3,
        out.mill.moves,
        out.deposit.moves,
        out.verify.failures()
    );
    let mut group = c.benchmark_group("toolpath");
    group.sample_size(10);
    group.bench_function("both_toolpaths_500mm3", |b| {
        b.iter(|| plan_programs(&case.prepared, regions, &case.stock, &cfg).unwrap())
    });
    group.bench_function("verify_only_0.1mm", |b| {
        b.iter(|| {
            verify_programs(
                &out.mill_nc,
                &out.deposit_nc,
                &case.prepared,
                regions,
                &case.stock,
                &cfg,
            )
            .unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
