//! End-to-end tests of the daemon over HTTP and WebSocket, in-process on
//! port 0 with a temporary SQLite data directory and a scripted executor.

mod common;

use std::sync::Arc;

use common::{spawn_app, spawn_app_with, TETRA_STL};
use mendcell::jobs::Step;
use mendcell::runner::scripted::{Script, ScriptedExecutor};
use serde_json::Value;

fn to_states(detail: &Value) -> Vec<String> {
    detail["transitions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["to_state"].as_str().unwrap().to_owned())
        .collect()
}

#[tokio::test]
async fn a_job_runs_from_created_to_printed_through_both_gates() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let mut ws = app.ws("jobs").await;
    let id = app.create_job().await;
    let created = ws.next_json().await;
    assert_eq!(created["type"], "job_created", "{created}");
    assert_eq!(created["job"]["id"], id);

    let (status, body) = app
        .post(&format!("/api/v1/jobs/{id}/start"), &app.operator)
        .await;
    assert_eq!(status, 200, "{body}");
    let seen = ws.until_state(id, "awaiting_approval:machine").await;
    assert_eq!(
        seen,
        [
            "running:scan",
            "scanned",
            "running:align",
            "aligned",
            "running:extract",
            "extracted",
            "running:prepare",
            "prepared",
            "awaiting_approval:machine"
        ]
    );
    // The gate holds: nothing runs until an operator approves.
    assert_eq!(app.state(id).await, "awaiting_approval:machine");
    let (status, _) = app
        .post(&format!("/api/v1/jobs/{id}/approve"), &app.viewer)
        .await;
    assert_eq!(status, 403, "a viewer cannot approve");
    let (status, body) = app
        .post(&format!("/api/v1/jobs/{id}/approve"), &app.operator)
        .await;
    assert_eq!(status, 200, "{body}");
    let seen = ws.until_state(id, "awaiting_approval:print").await;
    assert_eq!(
        seen,
        ["running:machine", "machined", "awaiting_approval:print"]
    );
    let (status, _) = app
        .post(&format!("/api/v1/jobs/{id}/approve"), &app.operator)
        .await;
    assert_eq!(status, 200);
    let seen = ws.until_state(id, "printed").await;
    assert_eq!(seen, ["running:print", "printed"]);

    let (status, detail) = app.get(&format!("/api/v1/jobs/{id}"), &app.viewer).await;
    assert_eq!(status, 200);
    assert_eq!(detail["job"]["state"], "printed");
    let states = to_states(&detail);
    assert_eq!(states.first().map(String::as_str), Some("created"));
    assert_eq!(states.last().map(String::as_str), Some("printed"));
    assert_eq!(states.len(), 1 + 9 + 3 + 2);
    let approvals: Vec<&Value> = detail["transitions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["event"] == "approve")
        .collect();
    assert_eq!(approvals.len(), 2);
    assert!(approvals.iter().all(|t| t["who"] == "token:test-operator"
        && t["parameters"]["approved_by"] == "token:test-operator"));
    assert_eq!(
        app.executor.calls(),
        [
            Step::Scan,
            Step::Align,
            Step::Extract,
            Step::Prepare,
            Step::Machine,
            Step::Print
        ]
    );

    // Artifacts: the nominal first, then one report per step.
    let artifacts = detail["artifacts"].as_array().unwrap();
    assert_eq!(artifacts.len(), 7);
    assert_eq!(artifacts[0]["name"], "nominal.stl");
    let r = app
        .client
        .get(app.url(&format!(
            "/api/v1/jobs/{id}/artifacts/{}",
            artifacts[0]["id"]
        )))
        .bearer_auth(&app.viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "model/stl");
    assert_eq!(r.bytes().await.unwrap(), TETRA_STL.as_bytes());
    let report = &artifacts[6];
    assert_eq!(report["name"], "print.json");
    let r = app
        .client
        .get(app.url(&format!("/api/v1/jobs/{id}/artifacts/{}", report["id"])))
        .bearer_auth(&app.viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["content-type"], "application/json");
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["step"], "print");
    // The blob is on disk under its hash.
    let sha = report["sha256"].as_str().unwrap();
    assert!(dir
        .path()
        .join("artifacts")
        .join(&sha[..2])
        .join(&sha[2..])
        .is_file());
    app.stop().await;
}

/// Asserts the JSON error shape and returns the code.
fn error_code(status: u16, body: &Value, want: u16) -> String {
    assert_eq!(status, want, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "{body}"
    );
    body["error"]["code"].as_str().unwrap().to_owned()
}

#[tokio::test]
async fn bad_input_gets_a_clear_4xx_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let id = app.create_job().await;
    let (_, before) = app.get(&format!("/api/v1/jobs/{id}"), &app.viewer).await;

    // Missing and unknown tokens, wrong roles.
    let r = app
        .client
        .get(app.url("/api/v1/jobs"))
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    assert_eq!(
        error_code(status, &r.json().await.unwrap(), 401),
        "unauthorized"
    );
    let (s, b) = app.get("/api/v1/jobs", "mc_not-a-token").await;
    assert_eq!(error_code(s, &b, 401), "unauthorized");
    let (s, b) = app
        .upload(&app.viewer, TETRA_STL.as_bytes().to_vec(), "{}")
        .await;
    assert_eq!(error_code(s, &b, 403), "forbidden");
    let (s, b) = app
        .post(&format!("/api/v1/jobs/{id}/start"), &app.viewer)
        .await;
    assert_eq!(error_code(s, &b, 403), "forbidden");

    // Malformed and oversized uploads, bad parameters.
    let (s, b) = app
        .upload(&app.operator, b"solid x\nfacet nonsense\n".to_vec(), "{}")
        .await;
    assert_eq!(error_code(s, &b, 422), "invalid_input");
    let message = b["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("blade.stl") && message.contains("line"),
        "{message}"
    );
    let (s, b) = app.upload(&app.operator, Vec::new(), "{}").await;
    assert_eq!(error_code(s, &b, 422), "invalid_input");
    let (s, b) = app
        .upload(&app.operator, TETRA_STL.as_bytes().to_vec(), "[1,")
        .await;
    assert_eq!(error_code(s, &b, 422), "invalid_input");
    let (s, b) = app.upload(&app.operator, vec![b' '; 3 << 19], "{}").await;
    assert_eq!(error_code(s, &b, 413), "too_large");
    let r = app
        .client
        .post(app.url("/api/v1/jobs"))
        .bearer_auth(&app.operator)
        .body("not multipart")
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    assert_eq!(
        error_code(status, &r.json().await.unwrap(), 400),
        "bad_request"
    );

    // Unknown ids and actions, wrong-state actions.
    for path in [
        "/api/v1/jobs/999",
        "/api/v1/jobs/abc",
        "/api/v1/jobs/1/artifacts/999",
        "/api/v1/nothing",
    ] {
        let (s, b) = app.get(path, &app.viewer).await;
        assert_eq!(error_code(s, &b, 404), "not_found", "{path}");
    }
    let (s, b) = app.post("/api/v1/jobs/999/start", &app.operator).await;
    assert_eq!(error_code(s, &b, 404), "not_found");
    let (s, b) = app
        .post(&format!("/api/v1/jobs/{id}/launch"), &app.operator)
        .await;
    assert_eq!(error_code(s, &b, 404), "not_found");
    for action in ["approve", "pause", "resume", "retry"] {
        let (s, b) = app
            .post(&format!("/api/v1/jobs/{id}/{action}"), &app.operator)
            .await;
        assert_eq!(error_code(s, &b, 409), "conflict", "{action}");
        assert!(
            b["error"]["message"].as_str().unwrap().contains("created"),
            "{b}"
        );
    }
    let (s, b) = app.get("/api/v1/jobs?state=bogus", &app.viewer).await;
    assert_eq!(error_code(s, &b, 422), "invalid_input");
    let (s, b) = app.get("/api/v1/jobs?limit=0", &app.viewer).await;
    assert_eq!(error_code(s, &b, 422), "invalid_input");

    // Nothing changed: one job, still created, same transitions.
    let (_, after) = app.get(&format!("/api/v1/jobs/{id}"), &app.viewer).await;
    assert_eq!(before, after);
    let (_, jobs) = app.get("/api/v1/jobs", &app.viewer).await;
    assert_eq!(jobs.as_array().unwrap().len(), 1);
    assert!(app.executor.calls().is_empty());
    app.stop().await;
}

#[tokio::test]
async fn jobs_are_listed_and_filtered_by_state() {
    let dir = tempfile::tempdir().unwrap();
    let executor = Arc::new(ScriptedExecutor::new());
    executor.script(
        Step::Scan,
        Script::Fail("scanner returned 0 points; check the lens cover".into()),
    );
    let app = spawn_app_with(dir.path(), executor).await;
    let mut ws = app.ws("jobs").await;
    let a = app.create_job().await;
    let b = app.create_job().await;
    let c = app.create_job().await;
    app.post(&format!("/api/v1/jobs/{b}/start"), &app.operator)
        .await;
    ws.until_state(b, "failed:scan").await;
    let (_, failed) = app.get("/api/v1/jobs?state=failed", &app.viewer).await;
    let ids: Vec<i64> = failed
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_i64().unwrap())
        .collect();
    assert_eq!(ids, [b]);
    let (_, detail) = app.get(&format!("/api/v1/jobs/{b}"), &app.viewer).await;
    let last = detail["transitions"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .clone();
    assert_eq!(
        last["why"],
        "scanner returned 0 points; check the lens cover"
    );
    let (_, created) = app.get("/api/v1/jobs?state=created", &app.viewer).await;
    let ids: Vec<i64> = created
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_i64().unwrap())
        .collect();
    assert_eq!(ids, [c, a], "newest first");
    let (_, page) = app.get("/api/v1/jobs?limit=1&offset=1", &app.viewer).await;
    assert_eq!(page.as_array().unwrap().len(), 1);
    assert_eq!(page[0]["id"], b);
    app.stop().await;
}

#[tokio::test]
async fn pause_resume_abort_and_estop_go_through_the_hardware_stop() {
    let dir = tempfile::tempdir().unwrap();
    let executor = Arc::new(ScriptedExecutor::new());
    executor.script(Step::Scan, Script::Block);
    let app = spawn_app_with(dir.path(), executor.clone()).await;
    let mut ws = app.ws("jobs,cell").await;
    let id = app.create_job().await;
    app.post(&format!("/api/v1/jobs/{id}/start"), &app.operator)
        .await;
    assert_eq!(app.state(id).await, "running:scan");

    let (s, b) = app
        .post(&format!("/api/v1/jobs/{id}/pause"), &app.operator)
        .await;
    assert_eq!(s, 200, "{b}");
    assert_eq!(b["job"]["state"], "paused:scan");
    assert_eq!(
        (
            executor.hardware_stops(),
            executor.hardware_holds_and_resumes()
        ),
        (0, (1, 0)),
        "pausing a scan is a feed hold, not a stop"
    );
    let (s, b) = app
        .post(&format!("/api/v1/jobs/{id}/resume"), &app.operator)
        .await;
    assert_eq!((s, b["job"]["state"].as_str()), (200, Some("running:scan")));
    ws.until_state(id, "running:scan").await;
    ws.until_state(id, "running:scan").await;
    assert_eq!(
        executor.hardware_holds_and_resumes(),
        (1, 1),
        "resuming continues the held program"
    );
    assert_eq!(
        executor.calls(),
        [Step::Scan],
        "the scan step was not run again"
    );

    // E-stop: any role, aborts the running job, hardware stops first.
    let (s, b) = app.post("/api/v1/cell/estop", &app.viewer).await;
    assert_eq!(s, 200, "{b}");
    assert_eq!(b["aborted"], serde_json::json!([id]));
    assert_eq!(app.state(id).await, "aborted");
    assert_eq!(
        executor.hardware_stops(),
        2,
        "the e-stop, and the abort of the scan"
    );
    let (s, _) = app
        .post(&format!("/api/v1/jobs/{id}/abort"), &app.operator)
        .await;
    assert_eq!(s, 409, "an aborted job stays aborted");
    let (s, status) = app.get("/api/v1/cell/status", &app.viewer).await;
    assert_eq!(s, 200);
    assert_eq!(status["running_jobs"], serde_json::json!([]));
    app.stop().await;
}

#[tokio::test]
async fn a_restart_keeps_every_job_and_interrupts_the_one_mid_step() {
    let dir = tempfile::tempdir().unwrap();
    let executor = Arc::new(ScriptedExecutor::new());
    executor.script(Step::Scan, Script::Block);
    let app = spawn_app_with(dir.path(), executor.clone()).await;
    let moving = app.create_job().await;
    let idle = app.create_job().await;
    app.post(&format!("/api/v1/jobs/{moving}/start"), &app.operator)
        .await;
    assert_eq!(app.state(moving).await, "running:scan");
    let (_, before_moving) = app
        .get(&format!("/api/v1/jobs/{moving}"), &app.viewer)
        .await;
    let (_, before_idle) = app.get(&format!("/api/v1/jobs/{idle}"), &app.viewer).await;
    app.stop().await;

    let fresh = Arc::new(ScriptedExecutor::new());
    let app = spawn_app_with(dir.path(), fresh.clone()).await;
    let (_, after_idle) = app.get(&format!("/api/v1/jobs/{idle}"), &app.viewer).await;
    assert_eq!(before_idle, after_idle, "an idle job is untouched");
    let (_, after) = app
        .get(&format!("/api/v1/jobs/{moving}"), &app.viewer)
        .await;
    assert_eq!(after["job"]["state"], "interrupted:scan");
    let old = before_moving["transitions"].as_array().unwrap();
    let new = after["transitions"].as_array().unwrap();
    assert_eq!(&new[..old.len()], &old[..], "transitions survive unchanged");
    assert_eq!(new.len(), old.len() + 1);
    assert_eq!(new[old.len()]["event"], "daemon_restarted");
    assert_eq!(new[old.len()]["who"], "daemon");
    assert!(fresh.calls().is_empty(), "nothing resumed by itself");
    assert_eq!(
        fresh.hardware_stops(),
        1,
        "the scan's hardware is brought to a stop"
    );

    // An operator decides: retry runs the scan again.
    let mut ws = app.ws(&format!("job:{moving}")).await;
    let (s, b) = app
        .post(&format!("/api/v1/jobs/{moving}/retry"), &app.operator)
        .await;
    assert_eq!(s, 200, "{b}");
    ws.until_state(moving, "awaiting_approval:machine").await;
    app.stop().await;
}

#[tokio::test]
async fn users_log_in_with_a_password_and_get_a_session_cookie() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let hash = mendcell::auth::hash_password("correct horse battery").unwrap();
    app.runner
        .store()
        .add_user("ana", "operator", &hash)
        .await
        .unwrap();
    let login = |password: &'static str| {
        app.client
            .post(app.url("/api/v1/login"))
            .json(&serde_json::json!({"name": "ana", "password": password}))
            .send()
    };
    let r = login("wrong horse").await.unwrap();
    assert_eq!(r.status(), 401);
    let r = login("correct horse battery").await.unwrap();
    assert_eq!(r.status(), 200);
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_owned();
    assert!(cookie.contains("HttpOnly"), "{cookie}");
    let session = cookie.split(';').next().unwrap().to_owned();
    let r = app
        .client
        .get(app.url("/api/v1/jobs"))
        .header("cookie", &session)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let r = app
        .client
        .get(app.url("/api/v1/jobs"))
        .header("cookie", "mendcell_session=mc_forged")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    // healthz needs no auth.
    let r = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn every_route_is_in_the_openapi_document() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let r = app
        .client
        .get(app.url("/api/v1/openapi.json"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let doc: Value = r.json().await.unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    let routes = mendcell::http::routes();
    // And the other way round: nothing documented that is not served.
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            assert!(
                routes
                    .iter()
                    .any(|(m, p)| p == path && m.eq_ignore_ascii_case(method)),
                "{method} {path} is documented but not routed"
            );
        }
    }
    for (method, path) in routes {
        assert!(
            doc["paths"][path.as_str()][method.to_lowercase()].is_object(),
            "{method} {path} is missing from the OpenAPI document"
        );
    }
    app.stop().await;
}

/// A client that stops reading is dropped with close code 4000 once it is a
/// channel's capacity behind; publishing never waits for it.
#[tokio::test(flavor = "current_thread")]
async fn a_slow_websocket_client_is_dropped_not_waited_for() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let mut slow = app.ws("cell").await;
    // On a single-threaded runtime the feed task cannot run while this loop
    // publishes, so it falls behind by more than the capacity.
    for i in 0..(mendcell::app::EVENT_CAPACITY + 10) {
        app.runner.announce(mendcell::events::CellEvent::EStop {
            by: format!("test {i}"),
        });
    }
    loop {
        match slow.next_message().await {
            tokio_tungstenite::tungstenite::Message::Close(Some(frame)) => {
                assert_eq!(u16::from(frame.code), 4000);
                assert!(frame.reason.contains("lagged"), "{}", frame.reason);
                break;
            }
            tokio_tungstenite::tungstenite::Message::Text(t) => panic!("unexpected event {t}"),
            _ => {}
        }
    }
    // Other clients still subscribe and receive.
    let mut ws = app.ws("cell").await;
    app.runner
        .announce(mendcell::events::CellEvent::EStop { by: "after".into() });
    let ev = ws.next_json().await;
    assert_eq!(ev["by"], "after");
    app.stop().await;
}

#[tokio::test]
async fn websocket_clients_choose_their_topics() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let a = app.create_job().await;
    let b = app.create_job().await;
    let mut ws = app.ws(&format!("job:{b}")).await;
    app.post(&format!("/api/v1/jobs/{a}/abort"), &app.operator)
        .await;
    app.post(&format!("/api/v1/jobs/{b}/abort"), &app.operator)
        .await;
    let ev = ws.next_json().await;
    assert_eq!(
        (ev["type"].as_str(), ev["job_id"].as_i64()),
        (Some("job_transition"), Some(b))
    );
    ws.send_json(serde_json::json!({"subscribe": ["nope"]}))
        .await;
    let reply = ws.next_json().await;
    assert_eq!(reply["type"], "error");
    ws.send_json(serde_json::json!({"subscribe": ["cell"], "unsubscribe": [format!("job:{b}")]}))
        .await;
    let reply = ws.next_json().await;
    assert_eq!(reply["topics"], serde_json::json!(["cell"]));
    let r = app
        .client
        .get(app.url("/api/v1/events?topics=bogus"))
        .bearer_auth(&app.viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    app.stop().await;
}

/// Admins manage tokens and users over the API; nobody else can, and a
/// revoked token stops working at once.
#[tokio::test]
async fn admins_create_and_revoke_tokens_and_users_others_cannot() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let body = serde_json::json!({"name": "mes-line-3", "role": "operator"});
    for token in [&app.operator, &app.viewer] {
        let r = app
            .client
            .post(app.url("/api/v1/admin/tokens"))
            .bearer_auth(token)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 403);
    }
    let r = app
        .client
        .post(app.url("/api/v1/admin/tokens"))
        .bearer_auth(&app.admin)
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let created: serde_json::Value = r.json().await.unwrap();
    let secret = created["token"].as_str().unwrap().to_owned();
    let (status, _) = app.get("/api/v1/jobs", &secret).await;
    assert_eq!(status, 200, "the new token works");
    let (status, list) = app.get("/api/v1/admin/tokens", &app.admin).await;
    assert_eq!(status, 200);
    let listed = list
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "mes-line-3")
        .expect("listed");
    assert!(listed.get("token").is_none() && !list.to_string().contains(&secret));
    let id = listed["id"].as_i64().unwrap();
    let r = app
        .client
        .delete(app.url(&format!("/api/v1/admin/tokens/{id}")))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    let (status, _) = app.get("/api/v1/jobs", &secret).await;
    assert_eq!(status, 401, "a revoked token is refused");

    // Bad role and short password are 422; a user can then log in.
    let r = app
        .client
        .post(app.url("/api/v1/admin/users"))
        .bearer_auth(&app.admin)
        .json(&serde_json::json!({"name": "ana", "role": "boss", "password": "long enough"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 422);
    let r = app
        .client
        .post(app.url("/api/v1/admin/users"))
        .bearer_auth(&app.admin)
        .json(&serde_json::json!({"name": "ana", "role": "operator", "password": "short"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 422);
    let r = app
        .client
        .post(app.url("/api/v1/admin/users"))
        .bearer_auth(&app.admin)
        .json(&serde_json::json!({"name": "ana", "role": "operator", "password": "long enough"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let r = app
        .client
        .post(app.url("/api/v1/login"))
        .json(&serde_json::json!({"name": "ana", "password": "long enough"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    app.stop().await;
}
