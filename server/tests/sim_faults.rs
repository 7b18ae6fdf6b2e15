//! The cell faults the simulator injects (issue #7, "Simulated cell"; the
//! thesis saw them on its cell, §5.2): a wrong steps-per-mm on one axis
//! (`[sim] axis_scale`), an offset between the scanner and tool origins
//! (`[sim] tool_offset_mm`) and a tilted table axis (`[sim]
//! yaw_axis_tilt_deg`). Each must show in the re-scan deviation the job
//! computes after a program, and a cell without faults must pass it.
//!
//! The job's own chain runs here on the in-process simulated cell: scan the
//! worn part at the plan's views, merge with the cell's calibration, align
//! the nominal to the merged scan, let the program's result (the part where
//! the alignment put it) appear on the simulated table, re-scan, merge,
//! clean, and compare with the expected part (executor/steps.rs,
//! `rescan_and_compare`).

use std::path::Path;

use mend_cell::events::EventSink;
use mend_cell::runtime::CellRuntime;
use mend_cell::{CellOps, SimHint};
use mend_geometry::damage::deviation::{deviation, DEFAULT_IGNORE_BEYOND_MM};
use mend_geometry::damage::NominalSurface;
use mend_geometry::math::Isometry3;
use mend_geometry::pipeline;
use mend_geometry::registration::merge::{merge_views, View};
use mend_geometry::{PointCloud, TriMesh};
use mendcell::Settings;

/// Smaller frames than the default PhoXi (~0.9 mm sampling): enough for
/// the alignment, and quick on a 2-core box.
const BASE: &str = "[scanner]\nsim_columns = 640\nsim_rows = 480\n\n";

async fn merged_scan(cell: &CellRuntime, settings: &Settings) -> PointCloud {
    let mut views = Vec::new();
    for [a, b] in &settings.job.scan_views_deg {
        let raw = cell.scan_at(*a, *b).await.expect("a view");
        let ply =
            mend_geometry::io::read_ply(raw.ply.as_slice(), Some(raw.ply.len() as u64), "view")
                .expect("the shim's PLY parses");
        views.push(View {
            alpha_deg: *a,
            beta_deg: *b,
            cloud_in_scanner: ply.cloud,
        });
    }
    let calibration = cell.calibration();
    let merge = settings.merge.config();
    tokio::task::spawn_blocking(move || {
        merge_views(
            &views,
            &calibration.table,
            &calibration.machine_from_scanner,
            &merge,
        )
        .cloud
    })
    .await
    .unwrap()
}

/// p95 |deviation| (mm) of the re-scan after a program, on a cell with
/// `faults` (the `[sim]` keys).
async fn rescan_p95(faults: &str) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let settings = Settings::from_toml(
        &format!("{BASE}[sim]\n{faults}\n"),
        Path::new("faults.toml"),
    )
    .expect("valid fault settings");
    let cell = CellRuntime::start(
        &settings.cell_sections(),
        EventSink::none(),
        &dir.path().join("run"),
    )
    .await
    .expect("the simulated cell starts");
    let mut status = cell.snapshot();
    tokio::time::timeout(
        std::time::Duration::from_secs(30),
        status.wait_for(|s| s.motion.connected && s.torch.connected && s.scanner.connected),
    )
    .await
    .expect("the simulated devices answer within 30 s")
    .unwrap();
    cell.cell().reset("test").await.expect("reset");
    let nominal: TriMesh = mend_geometry::synth::PartKind::Die.nominal();
    cell.sim_hint(SimHint::PartLoaded {
        nominal: nominal.clone(),
    });

    let first = merged_scan(&cell, &settings).await;
    let config = settings.repair_config();
    let aligned = {
        let nominal = nominal.clone();
        tokio::task::spawn_blocking(move || {
            pipeline::scan_to_damage(&nominal, &first, &config, &mut |_| {})
                .expect("the worn die aligns")
                .alignment
                .machine_from_nominal
        })
        .await
        .unwrap()
    };
    let mut expected = nominal;
    for v in &mut expected.vertices {
        *v = aligned * *v;
    }
    // The program leaves the part where the alignment says it is; the
    // simulator distorts that by its faults.
    cell.sim_hint(SimHint::Machined {
        prepared_in_machine: expected.clone(),
    });
    let rescan = merged_scan(&cell, &settings).await;
    tokio::task::spawn_blocking(move || {
        let (clean, _, _) = pipeline::clean(&rescan, &config.clean).expect("clean");
        let surface = NominalSurface::new(&expected).expect("a closed part");
        deviation(
            &clean.points,
            &surface,
            &Isometry3::identity(),
            config.damage.smoothing_radius_mm,
            DEFAULT_IGNORE_BEYOND_MM,
        )
        .expect("the re-scan sees the part")
        .p95_abs_mm
    })
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_injected_cell_fault_fails_the_rescan_deviation_check() {
    let tolerance = Settings::default().job.machined_p95_tolerance_mm;
    let clean = rescan_p95("").await;
    eprintln!("no fault: p95 {clean:.3} mm (tolerance {tolerance} mm)");
    assert!(
        clean <= tolerance,
        "a cell without faults passes the re-scan: p95 {clean:.3} mm > {tolerance} mm"
    );
    // Magnitudes of the order the thesis measured on its cell (0.2–0.3 mm
    // deviations, §5.2) and a little beyond, so each must be caught.
    for (what, faults) in [
        (
            "X travels 2 % long (steps-per-mm)",
            "axis_scale = [1.02, 1.0, 1.0]",
        ),
        (
            "tool origin 0.6 mm off the scanner's along X",
            "tool_offset_mm = [0.6, 0.0, 0.0]",
        ),
        ("yaw axis tilted 1°", "yaw_axis_tilt_deg = 1.0"),
    ] {
        let p95 = rescan_p95(faults).await;
        eprintln!("{what}: p95 {p95:.3} mm");
        assert!(
            p95 > tolerance,
            "{what}: the re-scan deviation p95 {p95:.3} mm stays within {tolerance} mm, the fault goes unseen"
        );
    }
}
