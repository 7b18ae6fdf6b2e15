//! A start (or resume, or retry) while the cell's e-stop is latched is
//! refused up front with 409, not accepted and failed at the scan interlock.

use std::time::{Duration, Instant};

use crate::common::cell::CellClient;
use crate::common::TETRA_STL;
use mendcell::auth::{new_secret, Role};
use serde_json::Value;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn start_while_the_cell_is_latched_is_409_and_after_a_reset_it_runs() {
    let dir = tempfile::tempdir().unwrap();
    let mut settings = crate::common::settings(dir.path());
    settings.motion.time_scale = 400.0;
    let app = mendcell::cli::serve::start_daemon(settings).await.unwrap();
    let (token, hash) = new_secret().unwrap();
    app.runner()
        .store()
        .add_token("lan-operator", Role::Operator.as_str(), &hash)
        .await
        .unwrap();
    let cell = CellClient {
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
    let form = reqwest::multipart::Form::new()
        .part(
            "nominal",
            reqwest::multipart::Part::bytes(TETRA_STL.as_bytes().to_vec()).file_name("t.stl"),
        )
        .text("parameters", "{}");
    let created: Value = cell
        .http
        .post(format!("{}/api/v1/jobs", cell.base))
        .bearer_auth(&cell.token)
        .multipart(form)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let id = created["job"]["id"].as_i64().unwrap();
    // The cell starts latched; an e-stop latches it again.
    let (status, body) = cell.post("/api/v1/cell/estop").await;
    assert_eq!(status, 200, "{body}");
    let (status, body) = cell.post(&format!("/api/v1/jobs/{id}/start")).await;
    assert_eq!(status, 409, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("latched"),
        "{body}"
    );
    let detail = cell.get(&format!("/api/v1/jobs/{id}")).await;
    assert_eq!(
        detail["job"]["state"], "created",
        "nothing was applied: {detail}"
    );
    // Reset (the devices may still be coming up), then the start is taken.
    let t = Instant::now();
    loop {
        let (status, body) = cell.post("/api/v1/cell/reset").await;
        if status == 200 {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "reset: {status} {body}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let t = Instant::now();
    loop {
        let (status, body) = cell.post(&format!("/api/v1/jobs/{id}/start")).await;
        if status == 200 {
            break;
        }
        // The snapshot that says "latched" is published at cell.status_hz.
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "start: {status} {body}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let _ = cell.post(&format!("/api/v1/jobs/{id}/abort")).await;
    let _ = stop.send(());
    server.await.unwrap();
}
