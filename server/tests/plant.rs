//! Plant integration (issue #9) end to end: the MTConnect agent (every
//! document checked against the MTConnect 2.4 XSDs with xmllint), trusted
//! networks, /metrics, idempotent job creation, signed and retried webhooks
//! received on a loopback server, the job report and the deploy config.

mod common;

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::future::BoxFuture;
use mend_cell::{AxesPosition, CellSnapshot, MotionState, MotionStatus, TorchStatus};
use mendcell::events::CellEvent;
use mendcell::runner::scripted::ScriptedExecutor;
use mendcell::runner::{NewArtifact, StepError};
use mendcell::runner::{StepContext, StepExecutor, StepOutput};
use mendcell::Settings;
use serde_json::Value;

use common::mtconnect::{header_attr, observations, read_stream, validate, values_of};
use common::TETRA_STL;

// ---------------------------------------------------------------- harness

/// The daemon with the common harness (tokens for every role), plus the
/// plant-facing requests below.
struct App(common::TestApp);

impl std::ops::Deref for App {
    type Target = common::TestApp;
    fn deref(&self) -> &common::TestApp {
        &self.0
    }
}

async fn spawn(
    data_dir: &Path,
    executor: Arc<dyn StepExecutor>,
    tweak: impl FnOnce(&mut Settings),
) -> App {
    let mut settings = common::settings(data_dir);
    tweak(&mut settings);
    App(common::spawn_app_with_executor(settings, executor).await)
}

impl App {
    async fn stop(self) {
        self.0.stop().await
    }

    /// GET without a token: (status, content type, body).
    async fn fetch(&self, path: &str) -> (u16, String, String) {
        let r = self.client.get(self.url(path)).send().await.unwrap();
        let status = r.status().as_u16();
        let ct = r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or_default()
            .to_owned();
        (status, ct, r.text().await.unwrap())
    }

    async fn get_json(&self, path: &str, token: &str) -> (u16, Value) {
        let r = self
            .client
            .get(self.url(path))
            .bearer_auth(token)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    async fn upload(&self, key: Option<&str>, parameters: &str) -> (u16, Value) {
        let form = reqwest::multipart::Form::new()
            .part(
                "nominal",
                reqwest::multipart::Part::bytes(TETRA_STL.as_bytes().to_vec())
                    .file_name("blade.stl"),
            )
            .text("parameters", parameters.to_owned());
        let mut req = self
            .client
            .post(self.url("/api/v1/jobs"))
            .bearer_auth(&self.operator)
            .multipart(form);
        if let Some(key) = key {
            req = req.header("Idempotency-Key", key);
        }
        let r = req.send().await.unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    async fn action(&self, id: i64, action: &str) {
        let r = self
            .client
            .post(self.url(&format!("/api/v1/jobs/{id}/{action}")))
            .bearer_auth(&self.operator)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{action} job {id}");
    }

    async fn wait_state(&self, id: i64, state: &str) {
        eventually(&format!("job {id} reaches {state}"), || {
            let this = self;
            async move {
                let (_, body) = this
                    .get_json(&format!("/api/v1/jobs/{id}"), &this.viewer)
                    .await;
                body["job"]["state"] == state
            }
        })
        .await;
    }
}

/// Polls `check` until it holds; a safety net so a broken test fails
/// instead of hanging (no test relies on the timeout).
async fn eventually<F, Fut>(what: &str, mut check: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    while !check().await {
        assert!(tokio::time::Instant::now() < deadline, "timed out: {what}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

// --------------------------------------------------------------- the story

fn snapshot(state: MotionState, x: f64, a: f64, t: u64) -> CellSnapshot {
    CellSnapshot {
        kind: "sim".into(),
        motion: MotionStatus {
            connected: true,
            state,
            position: AxesPosition {
                x,
                y: 20.0,
                z: 5.0,
                a,
                b: -15.0,
            },
            feed_mm_per_min: if state == MotionState::Running {
                600.0
            } else {
                0.0
            },
            spindle_rpm: 0.0,
            program_line: (state != MotionState::Idle).then_some(3 + t),
            buffer_fill: 0.25,
            alarm: None,
        },
        torch: TorchStatus {
            connected: true,
            current_code: 10,
            current_a: 10.0,
            gas_code: 20,
            gas_l_per_min: 3.0,
            arc: state == MotionState::Running,
            ..Default::default()
        },
        program: (state != MotionState::Idle).then(|| "job-7/deposit.nc".to_owned()),
        job_id: None,
        time_ms: 1_800_000_000_000 + t * 100,
        ..Default::default()
    }
}

#[tokio::test]
async fn mtconnect_stream_tells_the_story_of_a_program() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), |_| {}).await;

    let (status, ct, probe) = app.fetch("/mtconnect/probe").await;
    assert_eq!(status, 200, "{probe}");
    assert!(ct.starts_with("application/xml"), "{ct}");
    validate(&probe);
    for needle in [
        "type=\"EXECUTION\"",
        "type=\"CONTROLLER_MODE\"",
        "type=\"EMERGENCY_STOP\"",
        "type=\"PROGRAM\"",
        "type=\"LINE_NUMBER\"",
        "<Linear id=\"x\" name=\"X\">",
        "<Rotary id=\"a\" name=\"A\">",
        "type=\"ROTARY_VELOCITY\"",
        "type=\"AMPERAGE_DC\"",
        "type=\"FLOW\"",
        "<Sensor id=\"scanner\"",
    ] {
        assert!(probe.contains(needle), "probe lacks {needle}");
    }
    let (_, _, root) = app.fetch("/mtconnect").await;
    validate(&root);
    // Device-scoped requests (Part 1 §8.2) by name or uuid.
    for path in [
        "/mtconnect/mendcell/probe",
        "/mtconnect/mendcell-cell-1/current",
    ] {
        let (status, _, doc) = app.fetch(path).await;
        assert_eq!(status, 200, "{path}: {doc}");
        validate(&doc);
    }
    let (status, _, doc) = app.fetch("/mtconnect/lathe-2/sample").await;
    assert_eq!(status, 404);
    validate(&doc);
    assert!(doc.contains("errorCode=\"NO_DEVICE\""), "{doc}");

    // Before any snapshot the controller is UNAVAILABLE.
    let (_, _, current) = app.fetch("/mtconnect/current").await;
    validate(&current);
    assert_eq!(values_of(&current, "execution"), ["UNAVAILABLE"]);
    let start = header_attr(&current, "nextSequence");

    // A streaming client from here on.
    let stream = app
        .client
        .get(app.url(&format!(
            "/mtconnect/sample?from={start}&interval=20&count=1000"
        )))
        .send()
        .await
        .unwrap();
    assert_eq!(stream.status(), 200);

    // The story: READY, a program runs (X moves), feed hold, resume, e-stop.
    let mut t = 0;
    let send = |s: CellSnapshot| {
        app.runner.announce(CellEvent::CellStatus { snapshot: s });
    };
    send(snapshot(MotionState::Idle, 0.0, 0.0, t));
    for i in 1..=5 {
        t += 1;
        send(snapshot(
            MotionState::Running,
            f64::from(i) * 2.5,
            f64::from(i) * 3.0,
            t,
        ));
    }
    t += 1;
    send(snapshot(MotionState::Hold, 12.5, 15.0, t));
    for i in 6..=8 {
        t += 1;
        send(snapshot(MotionState::Running, f64::from(i) * 2.5, 15.0, t));
    }
    t += 1;
    let mut stopped = snapshot(MotionState::Idle, 20.0, 15.0, t);
    stopped.estop = true;
    send(stopped);

    let docs = read_stream(stream, |docs| {
        docs.iter()
            .any(|d| values_of(d, "execution").contains(&"STOPPED".to_owned()))
    })
    .await;
    let mut execution = Vec::new();
    let mut x = Vec::new();
    let mut last_next = start;
    for d in &docs {
        validate(d);
        // The stream goes on where the last document ended: no gap, no repeat.
        let obs = observations(d);
        if let Some(first) = obs.iter().map(|o| o.2).min() {
            assert_eq!(first, last_next, "the stream skipped or repeated sequences");
        }
        last_next = header_attr(d, "nextSequence");
        execution.extend(values_of(d, "execution"));
        x.extend(values_of(d, "x_pos"));
    }
    assert_eq!(
        execution,
        ["READY", "ACTIVE", "FEED_HOLD", "ACTIVE", "STOPPED"],
        "EXECUTION tells the story"
    );
    let x: Vec<f64> = x.iter().map(|v| v.parse().unwrap()).collect();
    assert_eq!(x.first(), Some(&0.0));
    assert!(x.windows(2).all(|w| w[1] > w[0]), "X moves forward: {x:?}");
    assert_eq!(x.last(), Some(&20.0));

    // The same story from the buffer, in sequence order.
    let (_, _, sample) = app
        .fetch(&format!("/mtconnect/sample?from={start}&count=1000"))
        .await;
    validate(&sample);
    assert_eq!(
        values_of(&sample, "execution"),
        ["READY", "ACTIVE", "FEED_HOLD", "ACTIVE", "STOPPED"]
    );
    let a: Vec<f64> = values_of(&sample, "a_pos")
        .iter()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(a, [0.0, 3.0, 6.0, 9.0, 12.0, 15.0], "the table yawed");
    assert_eq!(
        values_of(&sample, "estop"),
        ["ARMED", "TRIGGERED"],
        "the e-stop was armed, then triggered"
    );
    assert!(values_of(&sample, "program").contains(&"job-7/deposit.nc".to_owned()));

    // current: the final state; current?at: the state during the feed hold.
    let (_, _, current) = app.fetch("/mtconnect/current").await;
    validate(&current);
    assert_eq!(values_of(&current, "execution"), ["STOPPED"]);
    assert_eq!(values_of(&current, "x_pos"), ["20"]);
    assert_eq!(
        values_of(&current, "gas_flow"),
        ["0.05"],
        "3 l/min is 0.05 L/s"
    );
    let obs = observations(&sample);
    let hold_seq = obs
        .iter()
        .find(|o| o.1 == "execution" && o.3 == "FEED_HOLD")
        .unwrap()
        .2;
    let (_, _, at) = app
        .fetch(&format!("/mtconnect/current?at={hold_seq}"))
        .await;
    validate(&at);
    assert_eq!(values_of(&at, "execution"), ["FEED_HOLD"]);
    assert_eq!(values_of(&at, "x_pos"), ["12.5"]);

    // A job: its state is the PROCESS_STATE, its id the occurrence.
    let (status, body) = app.upload(None, "{}").await;
    assert_eq!(status, 201, "{body}");
    let id = body["job"]["id"].as_i64().unwrap();
    app.action(id, "start").await;
    app.wait_state(id, "awaiting_approval:machine").await;
    let (_, _, current) = app.fetch("/mtconnect/current").await;
    validate(&current);
    assert_eq!(values_of(&current, "job_id"), [id.to_string()]);
    assert_eq!(values_of(&current, "job_state"), ["READY"]);
    let (_, _, sample) = app
        .fetch(&format!("/mtconnect/sample?from={last_next}&count=1000"))
        .await;
    assert!(values_of(&sample, "job_state").contains(&"ACTIVE".to_owned()));

    // JSON when asked.
    let (status, ct, json) = app.fetch("/mtconnect/current?format=json").await;
    assert_eq!(status, 200);
    assert_eq!(ct, "application/json");
    let json: Value = serde_json::from_str(&json).unwrap();
    assert!(
        json["MTConnectStreams"]["Header"]["nextSequence"]
            .as_u64()
            .unwrap()
            > last_next
    );
    let (_, _, assets) = app.fetch("/mtconnect/assets").await;
    validate(&assets);
    app.stop().await;
}

#[tokio::test]
async fn bad_requests_and_a_small_buffer_get_mtconnect_errors() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), |s| {
        s.mtconnect.buffer_size = 64;
    })
    .await;
    for i in 0..200u32 {
        app.runner.announce(CellEvent::CellStatus {
            snapshot: snapshot(MotionState::Running, f64::from(i), 0.0, u64::from(i)),
        });
    }
    eventually("every snapshot is in the buffer", || {
        let app = &app;
        async move {
            let (_, _, current) = app.fetch("/mtconnect/current").await;
            values_of(&current, "x_pos") == ["199"]
        }
    })
    .await;
    let (_, _, current) = app.fetch("/mtconnect/current").await;
    validate(&current);
    assert_eq!(header_attr(&current, "bufferSize"), 64);
    let first = header_attr(&current, "firstSequence");
    let last = header_attr(&current, "lastSequence");
    assert_eq!(
        last - first + 1,
        64,
        "the buffer holds mtconnect.buffer_size observations"
    );

    for (query, code) in [
        ("/mtconnect/sample?from=1".to_owned(), "OUT_OF_RANGE"),
        (
            format!("/mtconnect/sample?from={}", last + 5),
            "OUT_OF_RANGE",
        ),
        ("/mtconnect/sample?count=0".to_owned(), "OUT_OF_RANGE"),
        ("/mtconnect/sample?count=abc".to_owned(), "INVALID_REQUEST"),
        ("/mtconnect/sample?frm=3".to_owned(), "INVALID_REQUEST"),
        ("/mtconnect/current?at=1".to_owned(), "OUT_OF_RANGE"),
        ("/mtconnect/current?path=//Axes".to_owned(), "UNSUPPORTED"),
        ("/mtconnect/probe?format=yaml".to_owned(), "INVALID_REQUEST"),
    ] {
        let (status, _, doc) = app.fetch(&query).await;
        assert_eq!(status, 400, "{query}: {doc}");
        validate(&doc);
        assert!(
            doc.contains(&format!("errorCode=\"{code}\"")),
            "{query}: {doc}"
        );
    }
    // A sample within the buffer: count bounds it, nextSequence goes on.
    let (_, _, sample) = app
        .fetch(&format!("/mtconnect/sample?from={first}&count=10"))
        .await;
    validate(&sample);
    let obs = observations(&sample);
    assert_eq!(obs.len(), 10);
    assert_eq!(header_attr(&sample, "nextSequence"), first + 10);

    // Streaming with nothing new: an empty document after `heartbeat` ms.
    let next = header_attr(&current, "nextSequence");
    let r = app
        .client
        .get(app.url(&format!(
            "/mtconnect/sample?from={next}&interval=10&heartbeat=200"
        )))
        .send()
        .await
        .unwrap();
    let started = std::time::Instant::now();
    let docs = read_stream(r, |docs| !docs.is_empty()).await;
    assert!(
        started.elapsed() >= Duration::from_millis(150),
        "waited for the heartbeat"
    );
    validate(&docs[0]);
    assert!(
        observations(&docs[0]).is_empty(),
        "a heartbeat carries no data"
    );
    assert_eq!(header_attr(&docs[0], "nextSequence"), next);

    // An open stream does not hold the daemon up when it stops.
    let r = app
        .client
        .get(app.url("/mtconnect/sample?interval=10&heartbeat=3600000"))
        .send()
        .await
        .unwrap();
    let docs = read_stream(r, |docs| !docs.is_empty()).await;
    validate(&docs[0]);
    tokio::time::timeout(Duration::from_secs(30), app.stop())
        .await
        .expect("the daemon stops with a client streaming");
}

#[tokio::test]
async fn monitoring_reads_without_a_token_only_from_trusted_networks() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), |_| {}).await;
    // Loopback is trusted by default.
    let (status, _, _) = app.fetch("/metrics").await;
    assert_eq!(status, 200);
    let (status, _, _) = app.fetch("/mtconnect/current").await;
    assert_eq!(status, 200);
    // But not the REST API.
    let (status, _, _) = app.fetch("/api/v1/jobs").await;
    assert_eq!(status, 401);
    app.stop().await;

    let dir = tempfile::tempdir().unwrap();
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), |s| {
        s.metrics.trusted_networks = vec!["10.20.0.0/16".parse().unwrap()];
    })
    .await;
    let (status, _, body) = app.fetch("/metrics").await;
    assert_eq!(status, 401, "{body}");
    assert!(body.contains("trusted_networks"), "{body}");
    let (status, _, doc) = app.fetch("/mtconnect/probe").await;
    assert_eq!(status, 401);
    validate(&doc);
    assert!(doc.contains("errorCode=\"UNAUTHORIZED\""), "{doc}");
    for path in ["/metrics", "/mtconnect/probe"] {
        let r = app
            .client
            .get(app.url(path))
            .bearer_auth(&app.viewer)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "a viewer token reads {path}");
    }
    let r = app
        .client
        .get(app.url("/metrics"))
        .bearer_auth("mc_wrong")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    app.stop().await;
}

fn metric(text: &str, name_and_labels: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name_and_labels)?.strip_prefix(' '))
        .unwrap_or_else(|| panic!("no {name_and_labels} in\n{text}"))
        .parse()
        .unwrap()
}

#[tokio::test]
async fn metrics_count_jobs_steps_devices_and_clients() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), |_| {}).await;
    let (_, body) = app.upload(None, "{}").await;
    let id = body["job"]["id"].as_i64().unwrap();
    let (_, body) = app.upload(None, "{}").await;
    assert!(body["job"]["id"].as_i64().is_some());
    app.action(id, "start").await;
    app.wait_state(id, "awaiting_approval:machine").await;

    let (ws, _) = tokio_tungstenite::connect_async({
        let mut req =
            tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
                app.url("/api/v1/events?topics=cell")
                    .replace("http://", "ws://"),
            )
            .unwrap();
        req.headers_mut().insert(
            "authorization",
            format!("Bearer {}", app.viewer).parse().unwrap(),
        );
        req
    })
    .await
    .unwrap();
    let mut s = snapshot(MotionState::Running, 1.0, 0.0, 1);
    s.scanner.connected = false;
    s.motion.buffer_fill = 0.75;
    app.runner.announce(CellEvent::CellStatus { snapshot: s });

    eventually("the snapshot and the client are counted", || {
        let app = &app;
        async move {
            let text = app.fetch("/metrics").await.2;
            text.contains("mendcell_motion_buffer_fill 0.75")
                && text.contains("mendcell_websocket_clients 1")
        }
    })
    .await;
    let text = app.fetch("/metrics").await.2;
    assert!(text.contains("# TYPE mendcell_step_duration_seconds histogram"));
    assert_eq!(
        metric(&text, "mendcell_jobs{state=\"awaiting_approval:machine\"}"),
        1.0
    );
    assert_eq!(metric(&text, "mendcell_jobs{state=\"created\"}"), 1.0);
    for step in ["scan", "align", "extract", "prepare"] {
        assert_eq!(
            metric(
                &text,
                &format!("mendcell_step_duration_seconds_count{{step=\"{step}\",outcome=\"ok\"}}")
            ),
            1.0,
            "{step} ran once"
        );
        assert_eq!(
            metric(
                &text,
                &format!("mendcell_step_duration_seconds_bucket{{step=\"{step}\",outcome=\"ok\",le=\"+Inf\"}}")
            ),
            1.0
        );
    }
    // The scripted geometry steps report the stages "started" and "done".
    assert_eq!(
        metric(
            &text,
            "mendcell_geometry_stage_duration_seconds_count{step=\"align\",stage=\"started\"}"
        ),
        1.0
    );
    assert_eq!(
        metric(&text, "mendcell_device_link_up{device=\"motion\"}"),
        1.0
    );
    assert_eq!(
        metric(&text, "mendcell_device_link_up{device=\"torch\"}"),
        1.0
    );
    assert_eq!(
        metric(&text, "mendcell_device_link_up{device=\"scanner\"}"),
        0.0
    );
    drop(ws);
    eventually("a closed client is no longer counted", || {
        let app = &app;
        async move {
            app.fetch("/metrics")
                .await
                .2
                .contains("mendcell_websocket_clients 0")
        }
    })
    .await;
    app.stop().await;
}

#[tokio::test]
async fn an_idempotency_key_never_makes_a_second_job() {
    let dir = tempfile::tempdir().unwrap();
    let app = Arc::new(spawn(dir.path(), Arc::new(ScriptedExecutor::new()), |_| {}).await);
    let (status, first) = app
        .upload(Some("mes-order-4711"), r#"{"layer_height_mm": 0.6}"#)
        .await;
    assert_eq!(status, 201, "{first}");
    let (status, again) = app
        .upload(Some("mes-order-4711"), r#"{"layer_height_mm": 0.6}"#)
        .await;
    assert_eq!(status, 200, "a retry answers the first job: {again}");
    assert_eq!(again["job"]["id"], first["job"]["id"]);

    // Retries racing each other still make one job.
    let mut racing = Vec::new();
    for _ in 0..6 {
        let app = app.clone();
        racing.push(tokio::spawn(async move {
            app.upload(Some("mes-order-4712"), "{}").await
        }));
    }
    let mut ids = Vec::new();
    for r in racing {
        let (status, body) = r.await.unwrap();
        assert!(status == 200 || status == 201, "{status} {body}");
        ids.push(body["job"]["id"].as_i64().unwrap());
    }
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), 1, "one job for one key: {ids:?}");

    let (status, body) = app
        .upload(Some("mes-order-4711"), r#"{"layer_height_mm": 0.7}"#)
        .await;
    assert_eq!(status, 422, "a key reused for another request: {body}");
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("new key"));
    let (status, body) = app.upload(Some("bad key with spaces"), "{}").await;
    assert_eq!(status, 422, "{body}");
    let (status, _) = app.upload(None, "{}").await;
    assert_eq!(status, 201, "no key: a new job every time");

    let (_, jobs) = app.get_json("/api/v1/jobs", &app.viewer).await;
    assert_eq!(jobs.as_array().unwrap().len(), 3);
    match Arc::try_unwrap(app) {
        Ok(app) => app.stop().await,
        Err(_) => panic!("the app is still shared"),
    }
}

// ---------------------------------------------------------------- webhooks

#[derive(Clone, Default)]
struct Receiver {
    got: Arc<Mutex<Vec<(axum::http::HeaderMap, String)>>>,
    /// Answer 500 to this many requests first.
    fail_first: Arc<Mutex<usize>>,
}

async fn receive(
    axum::extract::State(r): axum::extract::State<Receiver>,
    headers: axum::http::HeaderMap,
    body: String,
) -> axum::http::StatusCode {
    r.got.lock().unwrap().push((headers, body));
    let mut fail = r.fail_first.lock().unwrap();
    if *fail > 0 {
        *fail -= 1;
        axum::http::StatusCode::INTERNAL_SERVER_ERROR
    } else {
        axum::http::StatusCode::NO_CONTENT
    }
}

#[tokio::test]
async fn webhooks_are_signed_retried_and_recorded() {
    let receiver = Receiver::default();
    *receiver.fail_first.lock().unwrap() = 2;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let hook_url = format!("http://{}/mes/hook", listener.local_addr().unwrap());
    let router = axum::Router::new()
        .route("/mes/hook", axum::routing::post(receive))
        .with_state(receiver.clone());
    tokio::spawn(async move { axum::serve(listener, router).await.unwrap() });

    let dir = tempfile::tempdir().unwrap();
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), |s| {
        s.webhooks.initial_backoff_ms = 20;
        s.webhooks.max_backoff_ms = 40;
        // The receiver is on loopback: allow-listed for this test only.
        s.webhooks.allowed_networks = vec!["127.0.0.0/8".parse().unwrap()];
    })
    .await;
    let register = |token: &str, body: Value| {
        app.client
            .post(app.url("/api/v1/webhooks"))
            .bearer_auth(token)
            .json(&body)
            .send()
    };
    let r = register(&app.viewer, serde_json::json!({"url": hook_url}))
        .await
        .unwrap();
    assert_eq!(r.status(), 403, "a viewer cannot register hooks");
    for bad in [
        serde_json::json!({"url": "ftp://mes/x"}),
        serde_json::json!({"url": "not a url"}),
        serde_json::json!({"url": hook_url, "events": ["job_deleted"]}),
    ] {
        let r = register(&app.operator, bad.clone()).await.unwrap();
        assert_eq!(r.status(), 422, "{bad}");
    }
    let r = register(
        &app.operator,
        serde_json::json!({"url": hook_url, "events": ["job_created", "job_transition"]}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 201);
    let created: Value = r.json().await.unwrap();
    let secret = created["secret"].as_str().unwrap().to_owned();
    let hook_id = created["webhook"]["id"].as_i64().unwrap();
    let (status, list) = app.get_json("/api/v1/webhooks", &app.admin).await;
    assert_eq!(status, 200);
    assert_eq!(list[0]["url"], hook_url.as_str());
    assert!(list[0].get("secret").is_none(), "secrets are shown once");

    let (_, job) = app.upload(None, "{}").await;
    let id = job["job"]["id"].as_i64().unwrap();
    app.action(id, "start").await;
    app.wait_state(id, "awaiting_approval:machine").await;

    // created + 9 transitions to the gate; the first delivery failed twice.
    let expected = 1 + 9;
    eventually("every event is delivered", || {
        let got = receiver.got.lock().unwrap().len();
        async move { got >= expected + 2 }
    })
    .await;
    let got = receiver.got.lock().unwrap().clone();
    let mut delivered = std::collections::BTreeMap::new();
    for (headers, body) in &got {
        let signature = headers["x-mendcell-signature-256"].to_str().unwrap();
        assert!(
            mendcell::webhooks::verify(&secret, body.as_bytes(), signature),
            "the signature matches the body"
        );
        assert!(!mendcell::webhooks::verify(
            "another secret",
            body.as_bytes(),
            signature
        ));
        let delivery = headers["x-mendcell-delivery"].to_str().unwrap().to_owned();
        let json: Value = serde_json::from_str(body).unwrap();
        assert_eq!(json["cell"], "mendcell-cell-1");
        if let Some(previous) = delivered.insert(delivery.clone(), body.clone()) {
            assert_eq!(&previous, body, "a retry re-sends the same body");
        }
    }
    assert_eq!(delivered.len(), expected, "one delivery per event");
    let kinds: Vec<String> = delivered
        .values()
        .map(|b| {
            serde_json::from_str::<Value>(b).unwrap()["type"]
                .as_str()
                .unwrap()
                .to_owned()
        })
        .collect();
    assert_eq!(kinds.iter().filter(|k| *k == "job_created").count(), 1);
    assert_eq!(kinds.iter().filter(|k| *k == "job_transition").count(), 9);

    // The record: every delivery, every attempt (written after each answer).
    let deliveries_path = format!("/api/v1/webhooks/{hook_id}/deliveries");
    eventually("every delivery is recorded as delivered", || {
        let (app, path) = (&app, &deliveries_path);
        async move {
            let (status, body) = app.get_json(path, &app.operator).await;
            assert_eq!(status, 200);
            let all = body.as_array().cloned().unwrap_or_default();
            all.len() == expected && all.iter().all(|d| d["delivered"] == true)
        }
    })
    .await;
    let (_, deliveries) = app.get_json(&deliveries_path, &app.operator).await;
    let deliveries = deliveries.as_array().unwrap();
    let attempts: usize = deliveries
        .iter()
        .map(|d| d["attempts"].as_array().unwrap().len())
        .sum();
    assert_eq!(attempts, expected + 2, "two failed attempts were retried");
    let retried: Vec<&Value> = deliveries
        .iter()
        .filter(|d| d["attempts"].as_array().unwrap().len() > 1)
        .collect();
    assert!(!retried.is_empty());
    for d in retried {
        let a = d["attempts"].as_array().unwrap();
        assert_eq!(a[0]["status_code"], 500);
        assert_eq!(a[0]["ok"], false);
        assert_eq!(a.last().unwrap()["status_code"], 204);
    }

    // Removed: no more deliveries.
    let r = app
        .client
        .delete(app.url(&format!("/api/v1/webhooks/{hook_id}")))
        .bearer_auth(&app.operator)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let (_, list) = app.get_json("/api/v1/webhooks", &app.admin).await;
    assert_eq!(list.as_array().unwrap().len(), 0);
    // A second hook gets the next event; the removed one does not (both
    // are chosen in one pass over the hooks, so this cannot race).
    let other = Receiver::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let other_url = format!("http://{}/other", listener.local_addr().unwrap());
    let router = axum::Router::new()
        .route("/other", axum::routing::post(receive))
        .with_state(other.clone());
    tokio::spawn(async move { axum::serve(listener, router).await.unwrap() });
    let r = register(
        &app.operator,
        serde_json::json!({"url": other_url, "events": ["job_created"]}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 201);
    let before = receiver.got.lock().unwrap().len();
    let (_, job) = app.upload(None, "{}").await;
    let second = job["job"]["id"].as_i64().unwrap();
    eventually("the other hook gets the new job", || {
        let got = other.got.lock().unwrap().len();
        async move { got >= 1 }
    })
    .await;
    let body: Value = serde_json::from_str(&other.got.lock().unwrap()[0].1).unwrap();
    assert_eq!(body["event"]["job"]["id"], second);
    assert_eq!(
        receiver.got.lock().unwrap().len(),
        before,
        "the removed hook got nothing"
    );
    let (text_status, _, metrics) = app.fetch("/metrics").await;
    assert_eq!(text_status, 200);
    assert_eq!(
        metric(
            &metrics,
            "mendcell_webhook_deliveries_total{result=\"failed_attempt\"}"
        ),
        2.0
    );
    app.stop().await;
}

// ------------------------------------------------------------------ report

/// Succeeds every step; `align` and `extract` write a report like
/// `mendcell repair`'s.
struct ReportingExecutor;

impl StepExecutor for ReportingExecutor {
    fn run(&self, ctx: StepContext) -> BoxFuture<'static, Result<StepOutput, StepError>> {
        Box::pin(async move {
            let body = match ctx.step.to_string().as_str() {
                "align" => {
                    serde_json::json!({"alignment": {"rms_mm": 0.031, "inlier_fraction": 0.97}})
                }
                "extract" => serde_json::json!({
                    "damage": {"scan_density_per_mm2": 4.0, "damage_density_per_mm2": 3.5,
                        "regions": [{"volume_mm3": 10.0}, {"volume_mm3": 2.5}]},
                    "timings_ms": {"extract": 120.0},
                }),
                _ => return Ok(StepOutput::default()),
            };
            Ok(StepOutput {
                artifacts: vec![NewArtifact {
                    kind: "report".into(),
                    name: format!("{}.json", ctx.step),
                    bytes: body.to_string().into_bytes(),
                }],
            })
        })
    }
    fn stop_hardware(&self) -> BoxFuture<'static, ()> {
        Box::pin(async {})
    }
}

#[tokio::test]
async fn the_job_report_fills_the_validation_table_from_the_artifacts() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(dir.path(), Arc::new(ReportingExecutor), |_| {}).await;
    let (_, job) = app.upload(None, "{}").await;
    let id = job["job"]["id"].as_i64().unwrap();

    // Before anything ran: every row says so.
    let (status, report) = app
        .get_json(&format!("/api/v1/jobs/{id}/report"), &app.viewer)
        .await;
    assert_eq!(status, 200, "{report}");
    let rows = report["validation"].as_array().unwrap();
    assert!(rows.len() >= 10);
    assert!(rows
        .iter()
        .all(|r| r["status"] == "not measured yet" && r["value"].is_null()));
    assert!(report["steps"].as_array().unwrap().is_empty());

    app.action(id, "start").await;
    app.wait_state(id, "awaiting_approval:machine").await;
    let (_, report) = app
        .get_json(&format!("/api/v1/jobs/{id}/report"), &app.viewer)
        .await;
    let row = |key: &str| {
        report["validation"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["key"] == key)
            .unwrap_or_else(|| panic!("no row {key}"))
            .clone()
    };
    assert_eq!(row("alignment_rms_mm")["value"], 0.031);
    assert_eq!(row("alignment_rms_mm")["status"], "measured");
    assert_eq!(row("scan_density_per_mm2")["value"], 4.0);
    assert_eq!(row("damage_density_per_mm2")["value"], 3.5);
    assert_eq!(
        row("missing_volume_mm3")["value"],
        12.5,
        "the regions' volumes summed"
    );
    assert_eq!(row("removed_volume_mm3")["status"], "not measured yet");
    assert_eq!(row("verify_max_deviation_mm")["status"], "not measured yet");
    let steps: Vec<&str> = report["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["step"].as_str().unwrap())
        .collect();
    assert_eq!(steps, ["scan", "align", "extract", "prepare"]);
    assert!(report["steps"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["duration_s"].as_f64().is_some_and(|d| d >= 0.0)));
    assert_eq!(report["steps"][0]["outcome"], "scanned");
    assert_eq!(report["geometry_timings_ms"]["extract"], 120.0);

    let r = app
        .client
        .get(app.url(&format!("/api/v1/jobs/{id}/report?format=html")))
        .bearer_auth(&app.viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    let html = r.text().await.unwrap();
    assert!(
        html.contains("Alignment error (RMS after ICP)</td><td class=\"n\">0.0310 mm"),
        "{html}"
    );
    assert!(html.contains("not measured yet"));
    assert!(html.contains("<td>extract</td>"));
    let (status, _) = app
        .get_json(&format!("/api/v1/jobs/{id}/report?format=pdf"), &app.viewer)
        .await;
    assert_eq!(status, 422);
    let (status, _) = app.get_json("/api/v1/jobs/999/report", &app.viewer).await;
    assert_eq!(status, 404);
    app.stop().await;
}

#[test]
fn the_deploy_reference_config_is_valid() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/config.toml");
    let settings = Settings::load(&path).unwrap_or_else(|e| panic!("{e}"));
    assert!(settings.database.url.starts_with("postgres://"));
    assert_ne!(
        settings.mtconnect.device_uuid,
        Settings::default().mtconnect.device_uuid
    );
    assert!(!settings.metrics.trusted_networks.is_empty());
    assert!(
        !settings.fleet.cell_id.is_empty(),
        "a fleet cell names itself"
    );
}

// ------------------------------------------------------------------- fleet

/// One database for several daemons: a fresh PostgreSQL schema when
/// MENDCELL_TEST_POSTGRES_URL is set (scripts/test sets it), else a SQLite
/// file (WAL lets two daemons share it on one host).
async fn shared_database(dir: &Path, test: &str) -> String {
    let schema = format!("fleet_{test}_{}", std::process::id());
    match common::fresh_postgres_schema(&schema, "the fleet test").await {
        Some(url) => url,
        None => {
            println!("the fleet test runs on a shared SQLite file instead");
            format!("sqlite://{}?mode=rwc", dir.join("fleet.db").display())
        }
    }
}

fn ids(list: &Value) -> Vec<i64> {
    list.as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_i64().unwrap())
        .collect()
}

#[tokio::test]
async fn two_cells_on_one_database_never_touch_each_others_jobs() {
    use mendcell::jobs::Step;
    use mendcell::runner::scripted::Script;
    let dir = tempfile::tempdir().unwrap();
    let url = shared_database(dir.path(), "two_cells").await;
    let cell = |id: &'static str| {
        let url = url.clone();
        move |s: &mut Settings| {
            s.database.url = url;
            s.fleet.cell_id = id.to_owned();
            s.mtconnect.device_uuid = format!("mendcell-{id}");
        }
    };
    let executor_a = Arc::new(ScriptedExecutor::new());
    executor_a.script(Step::Scan, Script::Block);
    let a = spawn(&dir.path().join("a"), executor_a.clone(), cell("hall2-a")).await;
    let b = spawn(
        &dir.path().join("b"),
        Arc::new(ScriptedExecutor::new()),
        cell("hall2-b"),
    )
    .await;

    let (status, job) = a.upload(None, "{}").await;
    assert_eq!(status, 201, "{job}");
    assert_eq!(job["job"]["cell_id"], "hall2-a");
    let ja = job["job"]["id"].as_i64().unwrap();
    a.action(ja, "start").await;
    a.wait_state(ja, "running:scan").await;
    let (_, job) = b.upload(None, "{}").await;
    let jb = job["job"]["id"].as_i64().unwrap();
    assert_eq!(job["job"]["cell_id"], "hall2-b");
    // The same idempotency key on two cells makes two jobs.
    let (s1, k1) = a.upload(Some("order-1"), "{}").await;
    let (s2, k2) = b.upload(Some("order-1"), "{}").await;
    assert_eq!((s1, s2), (201, 201));
    assert_ne!(k1["job"]["id"], k2["job"]["id"]);
    let (ka, kb) = (
        k1["job"]["id"].as_i64().unwrap(),
        k2["job"]["id"].as_i64().unwrap(),
    );

    // Each cell sees and acts on its own jobs only.
    let (_, list) = a.get_json("/api/v1/jobs", &a.viewer).await;
    assert_eq!(ids(&list), [ka, ja]);
    let (_, list) = b.get_json("/api/v1/jobs", &b.viewer).await;
    assert_eq!(ids(&list), [kb, jb]);
    let (status, _) = b.get_json(&format!("/api/v1/jobs/{ja}"), &b.viewer).await;
    assert_eq!(status, 404, "cell b cannot read cell a's job");
    let r = b
        .client
        .post(b.url(&format!("/api/v1/jobs/{ja}/abort")))
        .bearer_auth(&b.operator)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404, "cell b cannot abort cell a's job");
    let (_, report) = b
        .get_json(&format!("/api/v1/jobs/{ja}/report"), &b.viewer)
        .await;
    assert_eq!(report["error"]["code"], "not_found");
    let (_, detail) = a.get_json(&format!("/api/v1/jobs/{ja}"), &a.viewer).await;
    let nominal = detail["artifacts"][0]["id"].as_i64().unwrap();
    let (status, _) = b
        .get_json(&format!("/api/v1/jobs/{ja}/artifacts/{nominal}"), &b.viewer)
        .await;
    assert_eq!(status, 404, "cell b cannot download cell a's artifacts");
    let r = a
        .client
        .get(a.url(&format!("/api/v1/jobs/{ja}/artifacts/{nominal}")))
        .bearer_auth(&a.viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "its own cell can");
    assert_eq!(r.bytes().await.unwrap().as_ref(), TETRA_STL.as_bytes());

    // A restart of cell b recovers only its own jobs: a's running job stays.
    b.stop().await;
    let b = spawn(
        &dir.path().join("b"),
        Arc::new(ScriptedExecutor::new()),
        cell("hall2-b"),
    )
    .await;
    let (_, detail) = a.get_json(&format!("/api/v1/jobs/{ja}"), &a.viewer).await;
    assert_eq!(detail["job"]["state"], "running:scan", "{detail}");

    // The fleet view, read-only, from either cell.
    let (status, fleet) = b.get_json("/api/v1/fleet/jobs", &b.viewer).await;
    assert_eq!(status, 200, "{fleet}");
    assert_eq!(fleet["this_cell"], "hall2-b");
    let cells: Vec<(i64, String)> = fleet["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| {
            (
                j["id"].as_i64().unwrap(),
                j["cell_id"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    for (id, owner) in [
        (ja, "hall2-a"),
        (jb, "hall2-b"),
        (ka, "hall2-a"),
        (kb, "hall2-b"),
    ] {
        assert!(
            cells.contains(&(id, owner.to_owned())),
            "{id} of {owner} in {cells:?}"
        );
    }
    let (_, only_a) = b
        .get_json("/api/v1/fleet/jobs?cell=hall2-a", &b.viewer)
        .await;
    assert_eq!(ids(&only_a["jobs"]), [ka, ja]);
    let metrics = a.fetch("/metrics").await.2;
    assert_eq!(
        metric(&metrics, "mendcell_jobs{state=\"running:scan\"}"),
        1.0
    );
    assert_eq!(
        metric(&metrics, "mendcell_jobs{state=\"created\"}"),
        1.0,
        "b's jobs are not a's"
    );

    // Cell a's job goes on undisturbed.
    executor_a.release(Step::Scan);
    a.wait_state(ja, "awaiting_approval:machine").await;
    a.stop().await;
    b.stop().await;
}

#[test]
fn the_daemon_logs_json_lines_when_stderr_is_not_a_terminal() {
    use std::io::BufRead;
    use std::process::{Command, Stdio};
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("config.toml");
    std::fs::write(&config, "").unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_mendcell"))
        .arg("--config")
        .arg(&config)
        .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path().join("data"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.contains("listening on"), "{line}");
    let term = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "SIGTERM stops the daemon cleanly");
    let stderr = String::from_utf8(out.stderr).unwrap();
    let lines: Vec<Value> = stderr
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    assert!(
        lines.iter().any(|l| l["level"] == "INFO"
            && l["message"]
                .as_str()
                .is_some_and(|m| m.contains("stopping"))),
        "{stderr}"
    );
}

#[tokio::test]
async fn undelivered_webhooks_resume_after_a_restart_and_stop_with_the_daemon() {
    let receiver = Receiver::default();
    *receiver.fail_first.lock().unwrap() = usize::MAX;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let hook_url = format!("http://{}/mes/hook", listener.local_addr().unwrap());
    let router = axum::Router::new()
        .route("/mes/hook", axum::routing::post(receive))
        .with_state(receiver.clone());
    tokio::spawn(async move { axum::serve(listener, router).await.unwrap() });
    let dir = tempfile::tempdir().unwrap();
    let tweak = |s: &mut Settings| {
        s.webhooks.initial_backoff_ms = 10;
        s.webhooks.max_backoff_ms = 10;
        s.webhooks.max_attempts = 100;
        // The receiver is on loopback: allow-listed for this test only.
        s.webhooks.allowed_networks = vec!["127.0.0.0/8".parse().unwrap()];
    };
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), tweak).await;
    let r = app
        .client
        .post(app.url("/api/v1/webhooks"))
        .bearer_auth(&app.operator)
        .json(&serde_json::json!({"url": hook_url, "events": ["job_created"]}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let hook: Value = r.json().await.unwrap();
    let hook_id = hook["webhook"]["id"].as_i64().unwrap();
    let (_, job) = app.upload(None, "{}").await;
    let job_id = job["job"]["id"].as_i64().unwrap();
    eventually("the receiver refuses a few attempts", || {
        let got = receiver.got.lock().unwrap().len();
        async move { got >= 3 }
    })
    .await;
    app.stop().await;

    // Stopped: no more attempts, even though the receiver would now accept.
    *receiver.fail_first.lock().unwrap() = 0;
    let after_stop = receiver.got.lock().unwrap().len();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let quiet = receiver.got.lock().unwrap().len();
    assert!(
        quiet <= after_stop + 1,
        "at most the attempt in flight: {after_stop} → {quiet}"
    );

    // Started again: the delivery resumes and gets through.
    let app = spawn(dir.path(), Arc::new(ScriptedExecutor::new()), tweak).await;
    let path = format!("/api/v1/webhooks/{hook_id}/deliveries");
    eventually("the delivery resumes and is delivered", || {
        let (app, path) = (&app, &path);
        async move {
            let (_, d) = app.get_json(path, &app.operator).await;
            d[0]["delivered"] == true
        }
    })
    .await;
    let (_, deliveries) = app.get_json(&path, &app.operator).await;
    assert_eq!(
        deliveries.as_array().unwrap().len(),
        1,
        "no new delivery, the same one"
    );
    let attempts = deliveries[0]["attempts"].as_array().unwrap();
    let numbers: Vec<i64> = attempts
        .iter()
        .map(|a| a["attempt"].as_i64().unwrap())
        .collect();
    assert_eq!(
        numbers,
        (1..=numbers.len() as i64).collect::<Vec<_>>(),
        "numbered on"
    );
    assert!(numbers.len() >= 4);
    let got = receiver.got.lock().unwrap().clone();
    let (headers, body) = got.last().unwrap();
    assert_eq!(
        headers["x-mendcell-delivery"].to_str().unwrap(),
        deliveries[0]["id"].to_string()
    );
    let body: Value = serde_json::from_str(body).unwrap();
    assert_eq!(body["event"]["job"]["id"], job_id);
    app.stop().await;
}
