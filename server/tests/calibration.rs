//! The cell calibration on the API (issue #7; thesis §3.2.2): computed from
//! measurements by the calibration routines, stored in the database with a
//! version, used for merging the scans of a real scanner shim (`[scanner]
//! kind = "http"`) and recorded with every scan; still in use after a
//! restart.
//!
//! The shim here is the simulated one, served by the test, but the daemon
//! does not know it (no `sim_world`): to the daemon it is a PhoXi shim.

use std::path::Path;
use std::time::{Duration, Instant};

use mend_cell::scanner::sim::{SimShim, SimShimState};
use mend_geometry::kinematics::TableKinematics;
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mendcell::auth::{new_secret, Role};
use mendcell::Settings;

mod common;
use common::cell::CellClient;
use serde_json::{json, Value};

fn settings(shim_url: &str, data_dir: &Path) -> Settings {
    Settings::from_toml(
        &format!(
            "[server]\nbind = \"127.0.0.1:0\"\ndata_dir = {data:?}\n\n\
             [motion]\ntime_scale = 400.0\nlink_timeout_ms = 3000\n\n\
             [torch]\nsim_watchdog_ms = 3000\nack_timeout_ms = 2000\n\n\
             [scanner]\nkind = \"http\"\nurl = \"{shim_url}\"\nhealth_interval_ms = 200\n",
            data = data_dir.to_string_lossy()
        ),
        Path::new("calibration.toml"),
    )
    .expect("valid settings")
}

async fn start(
    settings: Settings,
) -> (
    CellClient,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<()>,
) {
    let app = mendcell::cli::serve::start_daemon(settings).await.unwrap();
    let (token, hash) = new_secret().unwrap();
    app.runner()
        .store()
        .add_token(
            &format!("t{}", rand_suffix()),
            Role::Operator.as_str(),
            &hash,
        )
        .await
        .unwrap();
    let client = CellClient {
        host: format!("127.0.0.1:{}", app.port()),
        base: format!("http://127.0.0.1:{}", app.port()),
        token,
        http: reqwest::Client::new(),
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(async move {
        app.run_until_stopped(async {
            let _ = stopped.await;
        })
        .await
        .unwrap();
    });
    (client, stop, server)
}

fn rand_suffix() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos()
}

fn p(v: &Point3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// What an operator measures on a cell whose scanner sits at
/// `machine_from_scanner` and whose table is `table`.
fn measurements(machine_from_scanner: &Isometry3, table: &TableKinematics) -> Value {
    let scanner_from_machine = machine_from_scanner.inverse();
    let plate: [Point3; 5] = [
        Point3::new(150.0, 150.0, 0.0),
        Point3::new(0.0, 0.0, 0.0),
        Point3::new(300.0, 0.0, 0.0),
        Point3::new(300.0, 300.0, 0.0),
        Point3::new(0.0, 300.0, 0.0),
    ];
    let marker = Point3::new(185.0, 165.0, 15.0);
    let seen_at =
        |a: f64, b: f64| p(&(scanner_from_machine * (table.posed_from_home(a, b) * marker)));
    json!({
        "plate_in_scanner": plate.iter().map(|q| p(&(scanner_from_machine * q))).collect::<Vec<_>>(),
        "plate_in_machine": plate.iter().map(p).collect::<Vec<_>>(),
        "yaw_positions_in_scanner": [seen_at(0.0, 0.0), seen_at(45.0, 0.0), seen_at(135.0, 0.0)],
        "pitch_positions_in_scanner": [seen_at(0.0, -30.0), seen_at(0.0, 0.0), seen_at(0.0, 30.0)],
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stored_calibration_merges_the_real_shims_scans_and_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let data_dir = dir.path().join("data");
    let mut scanner = Settings::default().scanner;
    scanner.sim_columns = 320;
    scanner.sim_rows = 240;
    let shim = SimShim::spawn(SimShimState::from_settings(
        &scanner,
        mend_cell::runtime::starting_scene(),
    ))
    .await
    .unwrap();
    let (c, stop, server) = start(settings(&shim.url(), &data_dir)).await;

    let before = c.get("/api/v1/cell/calibration").await;
    assert_eq!(before["in_use"]["version"], "uncalibrated", "{before:#}");
    assert_eq!(before["stored"], Value::Null, "{before:#}");

    // The cell as it really is: the scanner 2.5° and 4 mm off the default
    // pose, the yaw axis leaning 0.8°.
    let truth_scanner =
        Isometry3::new(Vector3::new(4.0, -2.0, 1.0), Vector3::new(0.0, 0.0, 0.0436))
            * mend_cell::runtime::starting_scene().machine_from_scanner;
    let truth_table = TableKinematics {
        yaw_axis_direction: Vector3::new(0.0, 0.014, 1.0).normalize(),
        ..TableKinematics::default()
    };
    let mut swapped = measurements(&truth_scanner, &truth_table);
    let corners = swapped["plate_in_machine"].as_array_mut().unwrap();
    corners.swap(1, 2);
    let (code, body) = c.post_json("/api/v1/cell/calibration", &swapped).await;
    assert_eq!(code, 422, "two corners swapped: {body:#}");
    assert!(
        body.to_string().contains("plate"),
        "the error names the plate: {body:#}"
    );

    let (code, body) = c
        .post_json(
            "/api/v1/cell/calibration",
            &measurements(&truth_scanner, &truth_table),
        )
        .await;
    assert_eq!(code, 201, "{body:#}");
    assert_eq!(body["stored"]["version"], "cal-1", "{body:#}");
    assert_eq!(body["in_use"]["version"], "cal-1", "{body:#}");
    let yaw: Vec<f64> = serde_json::from_value(body["in_use"]["yaw_axis"].clone()).unwrap();
    let lean = Vector3::new(yaw[0], yaw[1], yaw[2]).angle(&truth_table.yaw_axis_direction);
    assert!(lean.to_degrees() < 0.01, "yaw axis {yaw:?}");
    let rows: [[f64; 4]; 4] =
        serde_json::from_value(body["in_use"]["machine_from_scanner"].clone()).unwrap();
    let fitted = mendcell::scan_plan::isometry_from_rows(&rows).unwrap();
    assert!((fitted.inverse() * truth_scanner).translation.vector.norm() < 0.01);

    // A job's scan records the calibration it was merged with.
    let (code, body) = c.post_json("/api/v1/cell/reset", &json!({})).await;
    assert_eq!(code, 200, "{body:#}");
    let id = c.create_die_job().await;
    let (code, body) = c
        .post_json(&format!("/api/v1/jobs/{id}/start"), &json!({}))
        .await;
    assert_eq!(code, 200, "{body:#}");
    let deadline = Instant::now() + Duration::from_secs(300);
    let plan_id = loop {
        let job = c.get(&format!("/api/v1/jobs/{id}")).await;
        if let Some(a) = job["artifacts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["kind"] == "scan_plan")
        {
            break a["id"].as_i64().unwrap();
        }
        let state = job["job"]["state"].as_str().unwrap_or("").to_owned();
        assert!(
            !state.starts_with("failed"),
            "{state}: {:#}",
            job["transitions"]
        );
        assert!(
            Instant::now() < deadline,
            "no scan plan after 300 s; job is {state}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let plan = c
        .get(&format!("/api/v1/jobs/{id}/artifacts/{plan_id}"))
        .await;
    assert_eq!(plan["calibration_version"], "cal-1", "{plan:#}");
    let plan_yaw: Vec<f64> = serde_json::from_value(plan["yaw_axis"].clone()).unwrap();
    assert!(
        (plan_yaw[1] - yaw[1]).abs() < 1e-9,
        "the plan holds the stored axes: {plan:#}"
    );
    let _ = c.post_json("/api/v1/cell/estop", &json!({})).await;
    let _ = stop.send(());
    server.await.unwrap();

    // After a restart the daemon merges with the stored calibration again.
    let (c, stop, server) = start(settings(&shim.url(), &data_dir)).await;
    let after = c.get("/api/v1/cell/calibration").await;
    assert_eq!(after["in_use"]["version"], "cal-1", "{after:#}");
    assert_eq!(after["stored"]["version"], "cal-1", "{after:#}");
    let _ = stop.send(());
    server.await.unwrap();
}
