//! One job at a time: the cell is one physical resource. A job holds it
//! from its first scan to its end (gates, failures and interruptions
//! included); a second start is refused with 409 naming the holder, under a
//! race exactly one of many starts wins, and the lease survives a restart.

mod common;

use std::sync::Arc;

use common::{spawn_app, spawn_app_with};
use mendcell::jobs::Step;
use mendcell::runner::scripted::{Script, ScriptedExecutor};
use serde_json::Value;

async fn start(app: &common::TestApp, id: i64) -> (u16, Value) {
    app.post(&format!("/api/v1/jobs/{id}/start"), &app.operator)
        .await
}

fn assert_held_by(status: u16, body: &Value, holder: i64) {
    assert_eq!(status, 409, "{body}");
    assert_eq!(body["error"]["code"], "cell_held", "{body}");
    let message = body["error"]["message"].as_str().unwrap_or_default();
    assert!(
        message.contains(&format!("job {holder} holds the cell")),
        "the refusal names the holder: {message}"
    );
}

#[tokio::test]
async fn a_second_start_is_refused_while_a_job_waits_at_a_gate_and_allowed_after_abort() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let first = app.create_job().await;
    let second = app.create_job().await;
    let mut ws = app.ws(&format!("job:{first}")).await;
    let (s, b) = start(&app, first).await;
    assert_eq!(s, 200, "{b}");
    ws.until_state(first, "awaiting_approval:machine").await;

    let (s, b) = start(&app, second).await;
    assert_held_by(s, &b, first);
    assert_eq!(
        app.state(second).await,
        "created",
        "nothing of job 2 changed"
    );

    // The first job fails at machining: the part is still clamped.
    app.executor
        .script(Step::Machine, Script::Fail("spindle stalled".into()));
    let (s, b) = app
        .post(&format!("/api/v1/jobs/{first}/approve"), &app.operator)
        .await;
    assert_eq!(s, 200, "{b}");
    ws.until_state(first, "failed:machine").await;
    let (s, b) = start(&app, second).await;
    assert_held_by(s, &b, first);

    // Aborting the failed job releases the cell.
    let (s, b) = app
        .post(&format!("/api/v1/jobs/{first}/abort"), &app.operator)
        .await;
    assert_eq!(s, 200, "{b}");
    let (s, b) = start(&app, second).await;
    assert_eq!(s, 200, "{b}");
    // And the aborted job cannot take it back.
    let (s, b) = app
        .post(&format!("/api/v1/jobs/{first}/retry"), &app.operator)
        .await;
    assert_eq!(s, 409, "{b}");
    app.stop().await;
}

#[tokio::test]
async fn of_many_concurrent_starts_exactly_one_wins_and_nothing_scans_twice() {
    let dir = tempfile::tempdir().unwrap();
    let executor = Arc::new(ScriptedExecutor::new());
    executor.script(Step::Scan, Script::Block);
    let app = spawn_app_with(dir.path(), executor.clone()).await;
    let mut ids = Vec::new();
    for _ in 0..12 {
        ids.push(app.create_job().await);
    }
    let answers = futures_util::future::join_all(ids.iter().map(|&id| {
        let app = &app;
        async move { (id, start(app, id).await) }
    }))
    .await;
    let winners: Vec<i64> = answers
        .iter()
        .filter(|(_, (s, _))| *s == 200)
        .map(|(id, _)| *id)
        .collect();
    assert_eq!(winners.len(), 1, "exactly one start wins: {answers:?}");
    let winner = winners[0];
    for (id, (s, b)) in &answers {
        if *id != winner {
            assert_held_by(*s, b, winner);
            assert_eq!(app.state(*id).await, "created");
        }
    }
    assert_eq!(executor.calls(), [Step::Scan], "one scan ran, once");
    assert_eq!(app.state(winner).await, "running:scan");
    app.stop().await;
}

#[tokio::test]
async fn an_interrupted_job_still_holds_the_cell_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let executor = Arc::new(ScriptedExecutor::new());
    executor.script(Step::Scan, Script::Block);
    let app = spawn_app_with(dir.path(), executor).await;
    let clamped = app.create_job().await;
    let next = app.create_job().await;
    let (s, b) = start(&app, clamped).await;
    assert_eq!(s, 200, "{b}");
    app.stop().await;

    let fresh = Arc::new(ScriptedExecutor::new());
    let app = spawn_app_with(dir.path(), fresh.clone()).await;
    assert_eq!(app.state(clamped).await, "interrupted:scan");
    let (s, b) = start(&app, next).await;
    assert_held_by(s, &b, clamped);
    assert!(fresh.calls().is_empty(), "nothing moved after the restart");

    let (s, b) = app
        .post(&format!("/api/v1/jobs/{clamped}/abort"), &app.operator)
        .await;
    assert_eq!(s, 200, "{b}");
    let (s, b) = start(&app, next).await;
    assert_eq!(s, 200, "{b}");
    app.stop().await;
}
