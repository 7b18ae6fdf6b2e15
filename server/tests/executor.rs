//! The cell executor drives a job through its geometry steps on a cell whose
//! scanner renders a generated worn part (mend-geometry's synth model) — the
//! same code path the daemon takes with the simulated or the real cell.

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::future::BoxFuture;
use mend_cell::{Calibration, CellOps, ProgramKind, SimHint};
use mend_cell::{HardwareError, ProgramReport, RawView};
use mend_geometry::io::{self, PlyWriteOptions, StlFormat};
use mend_geometry::synth::{
    default_scene, simulate_view, standard_case, DamageCase, DamageKind, PartKind, ScanScene,
    ScannerModel,
};
use mendcell::executor::CellExecutor;
use serde_json::Value;

/// A cell whose scanner renders `scene`; programs "run" instantly and are recorded.
struct SynthCell {
    scene: ScanScene,
    programs: Mutex<Vec<(String, ProgramKind)>>,
    stops: Mutex<u32>,
}

impl CellOps for SynthCell {
    fn scan_at(&self, a_deg: f64, b_deg: f64) -> BoxFuture<'_, Result<RawView, HardwareError>> {
        Box::pin(async move {
            let scene = self.scene.clone();
            let view = tokio::task::spawn_blocking(move || {
                simulate_view(&scene, &ScannerModel::default(), a_deg, b_deg, 7)
            })
            .await
            .map_err(|e| HardwareError::Device {
                device: "scanner",
                detail: e.to_string(),
            })?
            .map_err(|e| HardwareError::Device {
                device: "scanner",
                detail: e.to_string(),
            })?;
            let mut ply = Vec::new();
            io::write_ply(
                &mut ply,
                &view.cloud_in_scanner,
                &[],
                &PlyWriteOptions::default(),
                "view",
            )
            .map_err(|e| HardwareError::Device {
                device: "scanner",
                detail: e.to_string(),
            })?;
            Ok(RawView {
                ply,
                frame_info: serde_json::json!({"frame_index": 0}),
            })
        })
    }

    fn run_program(
        &self,
        _job_id: i64,
        name: String,
        _program_text: String,
        kind: ProgramKind,
    ) -> BoxFuture<'_, Result<ProgramReport, HardwareError>> {
        self.programs.lock().unwrap().push((name, kind));
        Box::pin(async { Ok(ProgramReport::default()) })
    }

    fn stop(&self) -> BoxFuture<'_, ()> {
        *self.stops.lock().unwrap() += 1;
        Box::pin(async {})
    }

    fn calibration(&self) -> Calibration {
        Calibration {
            machine_from_scanner: self.scene.machine_from_scanner,
            table: self.scene.table,
            version: "synth-default".into(),
        }
    }

    fn sim_hint(&self, _hint: SimHint) {}
}

async fn wait_for_state(app: &common::TestApp, id: i64, prefix: &str, secs: u64) -> Value {
    let deadline = std::time::Instant::now() + Duration::from_secs(secs);
    loop {
        let (_, job) = app.get(&format!("/api/v1/jobs/{id}"), &app.operator).await;
        let state = job["job"]["state"].as_str().unwrap_or("").to_owned();
        if state.starts_with(prefix) {
            return job;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "job {id} did not reach `{prefix}` in {secs} s; it is `{state}`: {job:#}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The layer heights of a deposit program, from its per-layer comments
/// ("(layer 2 of 5: beads 10.800 to 11.300)").
fn layer_heights(deposit_nc: &str) -> Vec<f64> {
    deposit_nc
        .lines()
        .filter_map(|l| {
            let beads = l.split_once(": beads ")?.1;
            let (bottom, top) = beads.trim_end_matches(')').split_once(" to ")?;
            Some(top.trim().parse::<f64>().ok()? - bottom.trim().parse::<f64>().ok()?)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scan_align_extract_prepare_run_on_the_cell_with_the_jobs_parameters() {
    let part = standard_case(PartKind::Die, DamageCase::One(DamageKind::Cavity)).unwrap();
    let scene = default_scene(part);
    let mut stl = Vec::new();
    io::write_stl(&mut stl, scene.part.nominal(), StlFormat::Binary, "die").unwrap();
    let truth = scene.machine_from_nominal;
    let cell = Arc::new(SynthCell {
        scene,
        programs: Mutex::new(Vec::new()),
        stops: Mutex::new(0),
    });
    let dir = tempfile::tempdir().unwrap();
    let mut settings = common::settings(dir.path());
    settings.server.max_upload_mb = 16;
    // The job asks for 0.5 mm layers; config.toml says 0.8 mm.
    settings.toolpath.deposit.layer_height_mm = 0.8;
    let executor = Arc::new(CellExecutor::new(Arc::new(settings.clone()), cell.clone()));
    let app = common::spawn_app_with_executor(settings, executor).await;

    let (status, body) = app
        .upload(&app.operator, stl, r#"{"layer_height_mm": 0.5}"#)
        .await;
    assert_eq!(status, 201, "{body}");
    let id = body["job"]["id"].as_i64().unwrap();
    let (status, body) = app
        .post(&format!("/api/v1/jobs/{id}/start"), &app.operator)
        .await;
    assert_eq!(status, 200, "{body}");
    // The job stops at the operator gate before milling, with everything
    // before it stored.
    let job = wait_for_state(&app, id, "awaiting_approval", 400).await;
    assert_eq!(job["job"]["state"], "awaiting_approval:machine", "{job:#}");
    let artifacts = job["artifacts"].as_array().unwrap();
    let count = |kind: &str| artifacts.iter().filter(|a| a["kind"] == kind).count();
    assert_eq!(
        count("raw_view"),
        6,
        "one raw view per configured table angle"
    );
    assert_eq!(count("scan_plan"), 1);
    assert_eq!(count("merged_scan"), 1);
    assert_eq!(count("clean_scan"), 1);
    assert_eq!(count("alignment"), 1);
    assert_eq!(count("damage"), 1);

    // The stored alignment matches where the part really is.
    let report_id = artifacts.iter().find(|a| a["kind"] == "report").unwrap()["id"]
        .as_i64()
        .unwrap();
    let (_, report) = app
        .get(
            &format!("/api/v1/jobs/{id}/artifacts/{report_id}"),
            &app.operator,
        )
        .await;
    let rows: [[f64; 4]; 4] =
        serde_json::from_value(report["machine_from_nominal"].clone()).unwrap();
    let est = mendcell::scan_plan::isometry_from_rows(&rows).unwrap();
    let placement = (est.translation.vector - truth.translation.vector).norm();
    assert!(placement < 0.05, "placement error {placement} mm");
    let regions = report["damage"]["regions"].as_array().unwrap();
    assert_eq!(regions.len(), 1, "one cavity, one region: {regions:#?}");

    // The alignment stores the residual histogram of its final ICP: every
    // point of the second pass (the damage left out) counted, the inliers
    // as many as its inlier fraction says, all within the kernel's cut-off.
    let alignment_id = artifacts.iter().find(|a| a["kind"] == "alignment").unwrap()["id"]
        .as_i64()
        .unwrap();
    let (_, alignment) = app
        .get(
            &format!("/api/v1/jobs/{id}/artifacts/{alignment_id}"),
            &app.operator,
        )
        .await;
    let fin = &alignment["final"];
    let h: mend_geometry::registration::ResidualHistogram =
        serde_json::from_value(fin["residuals"].clone()).expect("final.residuals is a histogram");
    assert!(!h.inliers.is_empty() && h.bin_width_mm > 0.0, "{h:?}");
    let inliers: u64 = h.inliers.iter().sum();
    let points = h.matched() + h.unmatched;
    let fraction = fin["inlier_fraction"].as_f64().unwrap();
    assert!(
        (inliers as f64 / points as f64 - fraction).abs() < 1e-9,
        "{inliers} of {points} inliers, fraction {fraction}"
    );
    for (i, &n) in h.inliers.iter().enumerate() {
        let centre = h.min_mm + (i as f64 + 0.5) * h.bin_width_mm;
        assert!(
            n == 0 || centre.abs() < h.scale_mm,
            "inliers in bin {i}: {h:?}"
        );
    }
    assert_eq!(
        report["alignment"]["residuals"], fin["residuals"],
        "report.json carries the same histogram"
    );

    // The prepare step planned the deposit with the job's layer height,
    // not config.toml's.
    let deposit_id = artifacts
        .iter()
        .find(|a| a["kind"] == "deposit_program")
        .unwrap()["id"]
        .as_i64()
        .unwrap();
    let deposit_nc = app
        .client
        .get(app.url(&format!("/api/v1/jobs/{id}/artifacts/{deposit_id}")))
        .bearer_auth(&app.operator)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let heights = layer_heights(&deposit_nc);
    assert!(
        !heights.is_empty(),
        "no layers in deposit.nc:\n{deposit_nc}"
    );
    for h in &heights {
        assert!((h - 0.5).abs() < 1e-3, "a layer {h} mm thick: {heights:?}");
    }
    assert!(deposit_nc.contains("(PTA: layer 0.5 "), "{deposit_nc}");
    app.stop().await;
}
