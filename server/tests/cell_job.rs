//! A repair job runs created → printed on the simulated cell through the
//! daemon, exactly as `mendcell serve` runs it: the motion simulator on a
//! pty streamed by the KFLOP driver, the PTA bridge simulator behind the
//! bridge driver, the simulated scanner shim over HTTP, the Cell's
//! interlocks, and every geometry step on real generated scans.

mod common;

use std::time::{Duration, Instant};

use common::cell::CellClient;
use common::mtconnect::{header_attr, validate, values_of};

use mendcell::auth::{new_secret, Role};
use mendcell::Settings;
use serde_json::Value;

/// Settings for a fast simulated cell: time-scaled motion, short gas times,
/// smaller scanner frames.
pub fn fast_cell_settings(data_dir: &std::path::Path) -> Settings {
    let mut s = Settings::default();
    s.server.bind = "127.0.0.1:0".into();
    s.server.data_dir = data_dir.to_owned();
    s.server.max_upload_mb = 16;
    s.motion.time_scale = 400.0;
    // A loaded 2-core CI box can stall a status reply past 250 ms.
    s.motion.link_timeout_ms = 3000;
    // The simulated bridge shares this loaded box's two cores with the
    // daemon (and with every other test): its watchdog and the driver's
    // ack timeout get slack the firmware on its own clock does not need.
    s.torch.sim_watchdog_ms = 3000;
    s.torch.ack_timeout_ms = 2000;
    s.torch.pre_flow_s = 0.05;
    s.torch.post_flow_s = 0.05;
    s.toolpath.deposit.interlayer_dwell_s = 0.5;
    // Frames at half the PhoXi's resolution in each direction would take
    // minutes per step in a debug build; at 960 × 720 the part is sampled
    // every ~0.6 mm and a cavity of 5 mm radius holds ~100 scan points
    // (a region needs 25).
    s.scanner.sim_columns = 960;
    s.scanner.sim_rows = 720;
    s.sim.damage_size_mm = 5.0;
    s
}

/// Starts the daemon on the simulated cell, resets the cell, uploads the
/// generated die and starts a job on it.
async fn started_job(
    dir: &std::path::Path,
) -> (
    CellClient,
    i64,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), mendcell::app::ServeError>>,
) {
    let (c, id, stop, server) = created_job(fast_cell_settings(dir)).await;
    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/start")).await;
    assert_eq!(code, 200, "{body}");
    (c, id, stop, server)
}

/// Starts the daemon with `settings`, resets the cell and uploads the
/// generated die as a new job (not started).
async fn created_job(
    settings: Settings,
) -> (
    CellClient,
    i64,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), mendcell::app::ServeError>>,
) {
    let app = mendcell::cli::serve::start_daemon(settings).await.unwrap();
    let port = app.port();
    let (token, hash) = new_secret().unwrap();
    app.runner()
        .store()
        .add_token("test", Role::Operator.as_str(), &hash)
        .await
        .unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until_stopped(async {
        let _ = stopped.await;
    }));
    let c = CellClient {
        host: format!("127.0.0.1:{port}"),
        base: format!("http://127.0.0.1:{port}"),
        token,
        http: reqwest::Client::new(),
    };

    // After a start the cell is latched: nothing moves until an operator
    // resets it.
    let status = c.get("/api/v1/cell/status").await;
    assert_eq!(status["hardware"], "sim");
    assert_eq!(status["snapshot"]["estop"], true, "{status:#}");
    let (code, body) = c.post("/api/v1/cell/reset").await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(body["snapshot"]["estop"], false);

    let id = c.create_die_job().await;
    (c, id, stop, server)
}

/// The simulated devices (motion on a pty, the bridge, the scanner shim
/// over HTTP) scan the part through M119 programs, the daemon aligns and
/// extracts the damage and plans; the operator approves milling, pauses
/// the job (a feed hold), resumes it, and presses the e-stop. The MTConnect
/// agent tells that story (issue 9): READY at the gate, then ACTIVE,
/// FEED_HOLD, ACTIVE, STOPPED, positions moving, every document valid
/// against the MTConnect 2.4 schemas.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulated_cell_job_is_held_resumed_and_stopped_and_mtconnect_tells_it() {
    let dir = tempfile::tempdir().unwrap();
    let (c, id, stop, server) = started_job(dir.path()).await;
    let job = c
        .wait_state(id, "awaiting_approval:machine", Duration::from_secs(600))
        .await;
    let artifacts = job["artifacts"].as_array().unwrap();
    assert_eq!(
        artifacts.iter().filter(|a| a["kind"] == "raw_view").count(),
        6
    );
    let plan = c.artifact_json(&job, "scan_plan").await;
    assert_eq!(
        plan["calibration_version"], "sim-default",
        "every scan records its calibration"
    );
    // Each view is filed under the angles the table stood at when the
    // frame was taken (the simulated shim writes them into the frame):
    // a view rendered at the previous view's angles merges 60° off.
    let mut views: Vec<&Value> = artifacts
        .iter()
        .filter(|a| a["kind"] == "raw_view")
        .collect();
    views.sort_by_key(|a| a["id"].as_i64());
    for (view, planned) in views.iter().zip(plan["views"].as_array().unwrap()) {
        let bytes = c
            .http
            .get(format!(
                "{}/api/v1/jobs/{id}/artifacts/{}",
                c.base, view["id"]
            ))
            .bearer_auth(&c.token)
            .send()
            .await
            .unwrap()
            .bytes()
            .await
            .unwrap();
        let header = String::from_utf8_lossy(&bytes[..bytes.len().min(300)]).into_owned();
        let rendered = header
            .lines()
            .find(|l| l.starts_with("comment simulated frame"))
            .unwrap_or_else(|| panic!("no frame comment in {header}"));
        let angle = |key: &str| -> f64 {
            rendered
                .split_whitespace()
                .find_map(|w| w.strip_prefix(key))
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("no {key} in {rendered:?}"))
        };
        let (a, b) = (angle("a="), angle("b="));
        let (pa, pb) = (
            planned["alpha_deg"].as_f64().unwrap(),
            planned["beta_deg"].as_f64().unwrap(),
        );
        assert!(
            (a - pa).abs() < 0.01 && (b - pb).abs() < 0.01,
            "view {} rendered at a={a} b={b}, filed at a={pa} b={pb}",
            planned["file"]
        );
    }
    let report = c.artifact_json(&job, "report").await;
    assert_eq!(
        report["damage"]["regions"].as_array().unwrap().len(),
        1,
        "one cavity: {:#}",
        report["damage"]
    );

    // At the gate the cell is idle: READY.
    let current = c.text("/mtconnect/current").await;
    validate(&current);
    assert_eq!(values_of(&current, "execution"), ["READY"], "at the gate");
    let from = header_attr(&current, "nextSequence");

    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/approve")).await;
    assert_eq!(code, 200, "{body}");
    let started = c.wait_motion("running", Duration::from_secs(60)).await;
    tokio::time::sleep(Duration::from_millis(500)).await;

    // Pause: a feed hold. Motion stops where it is, the arc is off, the
    // program stays loaded.
    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/pause")).await;
    assert_eq!(code, 200, "{body}");
    let held = c.wait_motion("hold", Duration::from_secs(10)).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    let still = c.motion().await;
    assert_eq!(still["state"], "hold", "{still}");
    assert_eq!(
        still["position"], held["position"],
        "nothing moves in a hold"
    );
    assert_ne!(held["position"], started["position"], "it had been cutting");
    let job = c.get(&format!("/api/v1/jobs/{id}")).await;
    assert_eq!(job["job"]["state"], "paused:machine");

    // Resume: the same program goes on from where it stopped.
    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/resume")).await;
    assert_eq!(code, 200, "{body}");
    c.wait_motion("running", Duration::from_secs(10)).await;
    let deadline = Instant::now() + Duration::from_secs(30);
    while c.motion().await["position"] == held["position"] {
        assert!(
            Instant::now() < deadline,
            "motion did not go on after resume"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let job = c.get(&format!("/api/v1/jobs/{id}")).await;
    assert_eq!(job["job"]["state"], "running:machine");
    // The agent samples the cell at `status_hz`: the e-stop comes once it
    // has seen the program going again.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let current = c.text("/mtconnect/current").await;
        if values_of(&current, "execution") == ["ACTIVE"] {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "MTConnect never showed ACTIVE after the resume: {:?}",
            values_of(&current, "execution")
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    // E-stop: the cell stops with the arc off and the job is aborted.
    let (code, body) = c.post("/api/v1/cell/estop").await;
    assert_eq!(code, 200, "{body}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let status = c.get("/api/v1/cell/status").await;
    assert_eq!(status["snapshot"]["estop"], true, "{status:#}");
    assert_eq!(status["snapshot"]["torch"]["arc"], false);
    let job = c.get(&format!("/api/v1/jobs/{id}")).await;
    let state = job["job"]["state"].as_str().unwrap_or("");
    assert_eq!(
        state, "aborted",
        "after the e-stop: {:#}",
        job["transitions"]
    );

    // The agent's buffer from the gate on tells the story.
    let deadline = Instant::now() + Duration::from_secs(10);
    let sample = loop {
        let sample = c
            .text(&format!("/mtconnect/sample?from={from}&count=10000"))
            .await;
        if values_of(&sample, "execution").last().map(String::as_str) == Some("STOPPED")
            || Instant::now() > deadline
        {
            break sample;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    validate(&sample);
    assert_eq!(
        values_of(&sample, "execution"),
        ["ACTIVE", "FEED_HOLD", "ACTIVE", "STOPPED"],
        "EXECUTION after the gate"
    );
    let x: Vec<f64> = values_of(&sample, "x_pos")
        .iter()
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(x.len() >= 3, "X moved while milling: {x:?}");
    assert!(
        values_of(&sample, "program")
            .iter()
            .any(|p| p.contains("mill")),
        "the mill program is the current program: {:?}",
        values_of(&sample, "program")
    );
    assert_eq!(
        values_of(&sample, "estop").last().map(String::as_str),
        Some("TRIGGERED")
    );
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

/// What the live feed told about one job while it was followed.
#[derive(Default)]
struct Feed {
    /// Every `job_transition` event, in arrival order.
    transitions: Vec<Value>,
    /// `(step, stage, fraction)` of every `step_progress` event.
    progress: Vec<(String, String, f64)>,
    /// `(state, [x, y, z, a, b])` of every `position` event.
    positions: Vec<(String, Vec<f64>)>,
}

impl Feed {
    /// Reads the feed until `job` reaches `want`; fails on a failed or
    /// aborted job, and after `limit`.
    async fn follow(&mut self, ws: &mut common::Ws, job: i64, want: &str, limit: Duration) {
        let deadline = Instant::now() + limit;
        loop {
            assert!(
                Instant::now() < deadline,
                "job {job} not {want} in {limit:?}"
            );
            let ev = ws.next_json().await;
            match ev["type"].as_str() {
                Some("job_transition") if ev["job_id"] == job => {
                    let to = ev["transition"]["to_state"].as_str().unwrap().to_owned();
                    self.transitions.push(ev["transition"].clone());
                    assert!(
                        !to.starts_with("failed") && !to.starts_with("aborted"),
                        "job {job} went {to} while waiting for {want}: {:#}",
                        ev["transition"]
                    );
                    if to == want {
                        return;
                    }
                }
                Some("step_progress") if ev["job_id"] == job => self.progress.push((
                    ev["step"].as_str().unwrap().to_owned(),
                    ev["stage"].as_str().unwrap().to_owned(),
                    ev["fraction"].as_f64().unwrap(),
                )),
                Some("position") => {
                    let p = &ev["position"];
                    let axes = ["x", "y", "z", "a", "b"]
                        .iter()
                        .map(|k| p[k].as_f64().unwrap())
                        .collect();
                    self.positions
                        .push((ev["state"].as_str().unwrap().to_owned(), axes));
                }
                _ => {}
            }
        }
    }

    /// The distinct positions reported while the machine was running.
    fn running_positions(&self) -> usize {
        let mut seen: Vec<&Vec<f64>> = self
            .positions
            .iter()
            .filter(|(state, _)| state == "running")
            .map(|(_, p)| p)
            .collect();
        seen.dedup();
        seen.len()
    }
}

/// The whole repair on the simulated cell: scanned through M119 programs,
/// aligned, extracted, prepared and proved by the twin, milled on the
/// simulated KFLOP, re-scanned against Ip, deposited through the PTA
/// bridge interlocks, re-scanned against the nominal. The test drives it
/// as a client would (issue 6): actions over REST, and it waits on the
/// WebSocket feed, not by polling: every persisted transition must be
/// announced there in order, geometry steps report their stages, and the
/// position moves on the `position` topic while the programs run.
async fn a_repair_job_runs_from_created_to_printed(settings: Settings) {
    let (c, id, stop, server) = created_job(settings).await;
    let mut ws = c.ws(&format!("job:{id},position")).await;
    let mut feed = Feed::default();
    // What was stored before the subscription (the job's creation) was
    // announced before anyone listened.
    let before = c.get(&format!("/api/v1/jobs/{id}")).await["transitions"]
        .as_array()
        .unwrap()
        .len();
    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/start")).await;
    assert_eq!(code, 200, "{body}");

    feed.follow(
        &mut ws,
        id,
        "awaiting_approval:machine",
        Duration::from_secs(600),
    )
    .await;
    for step in ["align", "extract", "prepare"] {
        let stages: Vec<&(String, String, f64)> =
            feed.progress.iter().filter(|(s, _, _)| s == step).collect();
        assert!(
            !stages.is_empty(),
            "no progress from {step}: {:?}",
            feed.progress
        );
        assert!(
            stages
                .iter()
                .all(|(_, stage, f)| !stage.is_empty() && (0.0..=1.0).contains(f)),
            "{step}: {stages:?}"
        );
    }
    assert!(
        feed.running_positions() >= 2,
        "the table moved between views on the position topic"
    );
    let job = c.get(&format!("/api/v1/jobs/{id}")).await;
    let report = c.artifact_json(&job, "report").await;
    assert_eq!(
        report["damage"]["regions"].as_array().unwrap().len(),
        1,
        "one cavity"
    );
    let v = &report["volumes"];
    assert!(v["deposit_mm3"].as_f64().unwrap() > 10.0, "{v:#}");
    let verify = c.artifact_json(&job, "verify").await;
    assert_eq!(verify["mill"]["collisions"], 0, "{verify:#}");
    assert!(
        verify["deposit"]["coverage"].as_f64().unwrap() >= 0.99,
        "{verify:#}"
    );

    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/approve")).await;
    assert_eq!(code, 200, "{body}");
    let moved_before = feed.running_positions();
    feed.follow(
        &mut ws,
        id,
        "awaiting_approval:print",
        Duration::from_secs(600),
    )
    .await;
    assert!(
        feed.running_positions() > moved_before + 10,
        "the position moves on the feed while the mill program runs"
    );
    let job = c.get(&format!("/api/v1/jobs/{id}")).await;
    let machined = c.artifact_json(&job, "deviation_machined").await;
    assert_eq!(machined["pass"], true, "{machined:#}");

    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/approve")).await;
    assert_eq!(code, 200, "{body}");
    feed.follow(&mut ws, id, "printed", Duration::from_secs(600))
        .await;
    let job = c.get(&format!("/api/v1/jobs/{id}")).await;
    assert_eq!(job["job"]["state"], "printed");
    let printed = c.artifact_json(&job, "deviation_printed").await;
    assert_eq!(printed["pass"], true, "{printed:#}");

    // Every transition the store holds was announced, in the same order,
    // and nothing else was (a transition is written before it is
    // announced, so the list is complete once `printed` arrived).
    let stored: Vec<&Value> = job["transitions"].as_array().unwrap()[before..]
        .iter()
        .collect();
    let key = |t: &Value| (t["id"].clone(), t["to_state"].clone());
    assert_eq!(
        feed.transitions.iter().map(key).collect::<Vec<_>>(),
        stored.iter().map(|t| key(t)).collect::<Vec<_>>(),
        "the feed announced every stored transition in order"
    );

    // The cell ends idle with the arc off (the status is polled at
    // `status_hz`, so the last program's end shows within a few periods).
    let deadline = Instant::now() + Duration::from_secs(5);
    let status = loop {
        let status = c.get("/api/v1/cell/status").await;
        if status["snapshot"]["motion"]["state"] == "idle" || Instant::now() > deadline {
            break status;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(status["snapshot"]["torch"]["arc"], false, "{status:#}");
    assert_eq!(status["snapshot"]["motion"]["state"], "idle", "{status:#}");
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repair_job_runs_from_created_to_printed_on_the_simulated_cell() {
    let dir = tempfile::tempdir().unwrap();
    // MENDCELL_KEEP_TEST_DIR=DIR keeps the job's data (artifacts, database)
    // for a look after a failure.
    let kept = std::env::var_os("MENDCELL_KEEP_TEST_DIR").map(std::path::PathBuf::from);
    let data_dir = kept.as_deref().unwrap_or(dir.path());
    a_repair_job_runs_from_created_to_printed(fast_cell_settings(data_dir)).await;
}

/// The same job with the store on PostgreSQL (`database.url`), the
/// daemon's other backend (issue 6: the suite runs against both).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repair_job_runs_from_created_to_printed_with_the_store_on_postgresql() {
    let schema = format!("cell_job_{}", std::process::id());
    let Some(url) = common::fresh_postgres_schema(&schema, "the cell job").await else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut settings = fast_cell_settings(dir.path());
    settings.database.url = url;
    a_repair_job_runs_from_created_to_printed(settings).await;
}
