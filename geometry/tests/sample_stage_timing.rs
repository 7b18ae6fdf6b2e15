//! Where the "sample" stage's time goes (issue 3, "Speed"): the two branches
//! of its `rayon::join` — Yuksel's elimination of the nominal's samples and
//! the global alignment search — timed one at a time on the cases the
//! Open3D comparison runs (`mendcell synth --damage cavity --seed 5`).
//! Not a check (timings depend on the machine): run with
//! `cargo test -p mend-geometry --release --test sample_stage_timing -- --ignored --nocapture`.
//! `MENDCELL_TIMING_CASES` picks the parts (default `die,revolved`).

use std::time::Instant;

use mend_geometry::cloud::filter::point_spacing;
use mend_geometry::cloud::sampling::{sample_uniform, sample_with_spacing};
use mend_geometry::cloud::PointIndex;
use mend_geometry::pipeline::{clean, RepairConfig};
use mend_geometry::registration::merge::{merge_views, MergeConfig, View};
use mend_geometry::registration::search;
use mend_geometry::synth::{
    default_scan_plan, default_scene, simulate_views, standard_case, DamageCase, DamageKind,
    PartKind, ScannerModel,
};

fn part(name: &str) -> PartKind {
    match name {
        "die" => PartKind::Die,
        "bracket" => PartKind::Bracket,
        "wedge" => PartKind::Wedge,
        "revolved" => PartKind::Revolved,
        other => panic!("unknown part {other}"),
    }
}

/// Best of `runs` wall-clock seconds of `f` (the minimum is the least
/// disturbed by the other jobs on a shared machine).
fn best_of<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..runs {
        let t = Instant::now();
        let v = f();
        best = best.min(t.elapsed().as_secs_f64());
        out = Some(v);
    }
    (best, out.expect("at least one run"))
}

#[test]
#[ignore = "timing report, not a check"]
fn time_the_sample_stage_branches() {
    let cases = std::env::var("MENDCELL_TIMING_CASES").unwrap_or_else(|_| "die,revolved".into());
    let runs: usize = std::env::var("MENDCELL_TIMING_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let config = RepairConfig::default();
    for name in cases.split(',') {
        let damaged = standard_case(part(name), DamageCase::One(DamageKind::Cavity)).unwrap();
        let scene = default_scene(damaged);
        let sims =
            simulate_views(&scene, &ScannerModel::default(), &default_scan_plan(), 5).unwrap();
        let views: Vec<View> = sims
            .into_iter()
            .map(mend_geometry::synth::SimView::into_view)
            .collect();
        let merged = merge_views(
            &views,
            &scene.table,
            &scene.machine_from_scanner,
            &MergeConfig::default(),
        );
        let nominal = scene.part.nominal().clone();
        let (clean_scan, _, _) = clean(&merged.cloud, &config.clean).unwrap();
        let index = PointIndex::new(&clean_scan.points);
        let spacing = point_spacing(&clean_scan.points, &index).unwrap_or(0.5);
        let area = nominal.area();
        let guide = |voxel_mm: f64| {
            let n = (area / (0.5 * voxel_mm).powi(2)).ceil() as usize;
            sample_uniform(
                &nominal,
                n.clamp(1, config.sampling.max_points),
                config.sampling.seed,
            )
        };
        let (t_sample, samples) = best_of(runs, || {
            sample_with_spacing(
                &nominal,
                spacing * config.sampling.spacing_factor,
                config.sampling.max_points,
                config.sampling.seed,
            )
        });
        let (t_guides, (coarse, medium)) = best_of(runs, || {
            (
                guide(config.align.coarse_voxel_mm),
                guide(config.align.medium_voxel_mm),
            )
        });
        let (t_search, found) = best_of(runs, || {
            search(&clean_scan.points, &coarse, &medium, &config.align).unwrap()
        });
        let (t_join, _) = best_of(runs, || {
            rayon::join(
                || {
                    sample_with_spacing(
                        &nominal,
                        spacing * config.sampling.spacing_factor,
                        config.sampling.max_points,
                        config.sampling.seed,
                    )
                },
                || search(&clean_scan.points, &coarse, &medium, &config.align),
            )
        });
        // Which samples were kept, to tell a faster elimination that keeps
        // the same ones from one that does not.
        let fingerprint: f64 = samples
            .points
            .iter()
            .map(|p| p.x + 2.0 * p.y + 3.0 * p.z)
            .sum();
        eprintln!(
            "{name}: raw {} clean {} pts, {} samples ({} candidates, fingerprint {fingerprint:.6}); elimination {:.3} s, \
             guides {:.3} s, search {:.3} s ({} coarse/{} medium targets, {} iterations), \
             join {:.3} s; {} threads",
            merged.cloud.len(),
            clean_scan.len(),
            samples.len(),
            5 * samples.len(),
            t_sample,
            t_guides,
            t_search,
            coarse.len(),
            medium.len(),
            found.iterations,
            t_join,
            rayon::current_num_threads(),
        );
    }
}

#[test]
#[ignore = "timing report, not a check"]
fn time_the_elimination_alone() {
    let runs: usize = std::env::var("MENDCELL_TIMING_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    // The die case's sample count (see the other test's report).
    let mesh = PartKind::Die.nominal();
    let (t, samples) = best_of(runs, || {
        mend_geometry::cloud::sampling::sample_poisson_disk(&mesh, 91_913, 1)
    });
    let fingerprint: f64 = samples
        .points
        .iter()
        .map(|p| p.x + 2.0 * p.y + 3.0 * p.z)
        .sum();
    eprintln!(
        "die nominal: {} samples in {t:.3} s (fingerprint {fingerprint:.6})",
        samples.len()
    );
}
