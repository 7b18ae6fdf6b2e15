//! Shared by the scan-to-damage tests: run a simulated case through merge
//! and `scan_to_damage`, and score it against the ground truth.
#![allow(dead_code)] // each test binary uses its own subset

use mend_geometry::math::Isometry3;
use mend_geometry::pipeline::{scan_to_damage, RepairConfig, ScanToDamage};
use mend_geometry::registration::merge::{merge_views, MergeConfig, View};
use mend_geometry::synth::scan::PosedScene;
use mend_geometry::synth::{
    default_scan_plan, simulate_views, PointTruth, ScanScene, ScannerModel,
};

pub struct Case {
    pub scene: ScanScene,
    pub truth: Vec<PointTruth>,
    /// For each merged point: (view, index in view).
    pub origin: Vec<(usize, usize)>,
    pub result: ScanToDamage,
}

/// Simulates the default scan plan of `scene` with `scanner`, merges the
/// views with the scene's calibration and runs the whole sequence.
pub fn run_scene(scene: ScanScene, scanner: &ScannerModel, seed: u64) -> Case {
    let sims = simulate_views(&scene, scanner, &default_scan_plan(), seed).expect("simulate");
    let mut truth = Vec::new();
    let mut origin = Vec::new();
    let views: Vec<View> = sims
        .into_iter()
        .enumerate()
        .map(|(v, mut s)| {
            origin.extend((0..s.truth.len()).map(|i| (v, i)));
            truth.append(&mut s.truth);
            s.into_view()
        })
        .collect();
    let merged = merge_views(
        &views,
        &scene.table,
        &scene.machine_from_scanner,
        &MergeConfig::default(),
    );
    let nominal = scene.part.nominal().clone();
    let result = scan_to_damage(
        &nominal,
        &merged.cloud,
        &RepairConfig::default(),
        &mut |_| {},
    )
    .expect("pipeline");
    Case {
        scene,
        truth,
        origin,
        result,
    }
}

/// Mean distance of the aligned nominal's surface samples to the truly placed
/// nominal surface (mm; blind to the part's own symmetries, like the
/// surface itself), and the rotation error (degrees; meaningful only for
/// parts without symmetry).
pub fn pose_error(case: &Case) -> (f64, f64) {
    let est = case.result.alignment.machine_from_nominal;
    let truth: Isometry3 = case.scene.machine_from_nominal;
    let true_from_est = truth.inverse() * est;
    let samples = &case.result.nominal_samples.points;
    let mean = samples
        .iter()
        .map(|p| {
            case.scene
                .part
                .distance_to_nominal_surface(&(true_from_est * p))
                .abs()
        })
        .sum::<f64>()
        / samples.len() as f64;
    (mean, (est * truth.inverse()).rotation.angle().to_degrees())
}

/// True depth of the surface behind a clean point (mm): the noiseless hit of
/// its scanner ray, measured against the nominal.
pub fn true_depth(case: &Case, clean_index: usize, posed: &[PosedScene]) -> f64 {
    let (view, _) = case.origin[case.result.clean_source[clean_index]];
    let p = case.result.clean_scan.points[clean_index];
    let s = posed[view].home_from_scanner.inverse() * p;
    let dir = s.coords.normalize();
    match posed[view].cast(&dir, 5000.0) {
        Some(hit) => case.scene.part.distance_to_nominal_surface(
            &(posed[view].nominal_from_scanner * hit.point_in_scanner),
        ),
        None => 0.0,
    }
}

/// (recall, precision, truly damaged, false positives) of the damage
/// classification over the cleaned points. Points whose true surface lies
/// within `band_mm` of the nominal are below any measurable depth and are
/// left out of recall (they are on the rim of the damage).
pub fn classification(case: &Case, band_mm: f64) -> (f64, f64, usize, usize) {
    let posed: Vec<PosedScene> = default_scan_plan()
        .iter()
        .map(|&(a, b)| PosedScene::new(&case.scene, a, b))
        .collect();
    let (mut tp, mut fnn, mut fp, mut truly) = (0usize, 0usize, 0usize, 0usize);
    for (ci, &raw) in case.result.clean_source.iter().enumerate() {
        let flagged = case.result.damage.region_of[ci].is_some();
        match case.truth[raw] {
            PointTruth::Part { damaged: true } => {
                if flagged {
                    tp += 1;
                } else if true_depth(case, ci, &posed) >= band_mm {
                    fnn += 1;
                }
            }
            _ if flagged => fp += 1,
            _ => {}
        }
        if matches!(case.truth[raw], PointTruth::Part { damaged: true }) {
            truly += 1;
        }
    }
    let recall = if tp + fnn == 0 {
        1.0
    } else {
        tp as f64 / (tp + fnn) as f64
    };
    let precision = if tp + fp == 0 {
        1.0
    } else {
        tp as f64 / (tp + fp) as f64
    };
    (recall, precision, truly, fp)
}
