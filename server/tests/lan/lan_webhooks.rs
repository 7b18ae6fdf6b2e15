//! Webhook targets on the shop LAN: only `[webhooks] allowed_networks`,
//! resolved and checked at registration and again per delivery, no
//! redirects, no credentials. Refusals are tested as refused registrations
//! (nothing is sent to them); deliveries go only to receivers on loopback
//! that a test allow-lists.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::common::{settings, spawn_app_with_executor, TestApp};
use axum::http::{HeaderMap, StatusCode};
use axum::routing::post;
use axum::Router;
use mendcell::runner::scripted::ScriptedExecutor;
use serde_json::{json, Value};

/// A receiver on loopback: counts its requests and answers `status` (with
/// `Location: redirect` when it is a redirect).
async fn receiver(status: u16, redirect: Option<String>) -> (String, Arc<AtomicUsize>) {
    let hits = Arc::new(AtomicUsize::new(0));
    let counted = hits.clone();
    let app = Router::new().fallback(post(move |_h: HeaderMap, _b: String| {
        let counted = counted.clone();
        let redirect = redirect.clone();
        async move {
            counted.fetch_add(1, Ordering::SeqCst);
            let mut headers = HeaderMap::new();
            if let Some(to) = redirect {
                headers.insert("location", to.parse().unwrap());
            }
            (StatusCode::from_u16(status).unwrap(), headers, "")
        }
    }));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    (format!("http://127.0.0.1:{port}/hook"), hits)
}

async fn app_allowing(dir: &std::path::Path, allowed: &[&str]) -> TestApp {
    let mut s = settings(dir);
    s.webhooks.allowed_networks = allowed.iter().map(|n| n.parse().unwrap()).collect();
    s.webhooks.initial_backoff_ms = 20;
    s.webhooks.max_backoff_ms = 40;
    s.webhooks.max_attempts = 2;
    spawn_app_with_executor(s, Arc::new(ScriptedExecutor::new())).await
}

async fn register(app: &TestApp, url: &str) -> (u16, Value) {
    let r = app
        .client
        .post(app.url("/api/v1/webhooks"))
        .bearer_auth(&app.operator)
        .json(&json!({ "url": url, "events": ["job_created"] }))
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

async fn deliveries(app: &TestApp, hook: i64, attempts: usize) -> Value {
    for _ in 0..200 {
        let (status, body) = app
            .get(
                &format!("/api/v1/webhooks/{hook}/deliveries"),
                &app.operator,
            )
            .await;
        assert_eq!(status, 200, "{body}");
        let n = body[0]["attempts"].as_array().map_or(0, Vec::len);
        if n >= attempts {
            return body;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("hook {hook} has fewer than {attempts} attempts");
}

#[tokio::test]
async fn targets_outside_the_allowed_networks_are_refused_and_nothing_is_registered() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_allowing(dir.path(), &[]).await;
    let (loopback, hits) = receiver(200, None).await;
    let refused = [
        // The cloud metadata service, spelled every way a URL allows.
        "http://169.254.169.254/latest/meta-data/".to_owned(),
        "http://2852039166/latest/meta-data/".to_owned(),
        "http://0xA9FEA9FE/".to_owned(),
        "http://0251.0376.0251.0376/".to_owned(),
        "http://[::ffff:169.254.169.254]/".to_owned(),
        "http://metadata.google.internal/computeMetadata/v1/".to_owned(),
        "http://[fe80::1]/".to_owned(),
        "http://0.0.0.0:8080/".to_owned(),
        "http://[::]/".to_owned(),
        "http://localhost:1/".to_owned(),
        "http://127.0.0.1:1/".to_owned(),
        "http://10.1.2.3/".to_owned(),
        // A receiver that really listens: refused all the same, and it hears nothing.
        loopback.clone(),
    ];
    for url in &refused {
        let (status, body) = register(&app, url).await;
        assert_eq!(status, 422, "{url}: {body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(
            message.contains("allowed_networks")
                || message.contains("metadata")
                || message.contains("no destination"),
            "{url}: {message}"
        );
    }
    let (status, body) = register(&app, "http://user:pass@127.0.0.1:1/").await;
    assert_eq!(status, 422, "{body}");
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("credentials"));
    let long = format!("http://127.0.0.1/{}", "a".repeat(3000));
    let (status, body) = register(&app, &long).await;
    assert_eq!(status, 422, "{body}");
    let (status, listed) = app.get("/api/v1/webhooks", &app.operator).await;
    assert_eq!((status, listed), (200, json!([])), "nothing was registered");
    app.create_job().await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(hits.load(Ordering::SeqCst), 0, "nothing was sent");
    app.stop().await;
}

#[tokio::test]
async fn an_allow_listed_receiver_gets_deliveries_and_redirects_are_not_followed() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_allowing(dir.path(), &["127.0.0.0/8", "::1/128"]).await;
    let (ok_url, ok_hits) = receiver(200, None).await;
    let (elsewhere, elsewhere_hits) = receiver(200, None).await;
    let (redirecting, redirect_hits) = receiver(302, Some(elsewhere)).await;
    let (status, ok) = register(&app, &ok_url).await;
    assert_eq!(status, 201, "{ok}");
    // A name is resolved, every address checked, and the delivery pinned to one.
    let by_name = ok_url.replace("127.0.0.1", "localhost");
    let (status, named) = register(&app, &by_name).await;
    assert_eq!(status, 201, "{named}");
    let (status, redirect) = register(&app, &redirecting).await;
    assert_eq!(status, 201, "{redirect}");
    app.create_job().await;
    let d = deliveries(&app, ok["webhook"]["id"].as_i64().unwrap(), 1).await;
    assert_eq!(d[0]["attempts"][0]["status_code"], 200, "{d}");
    let d = deliveries(&app, named["webhook"]["id"].as_i64().unwrap(), 1).await;
    assert_eq!(d[0]["attempts"][0]["status_code"], 200, "{d}");
    let d = deliveries(&app, redirect["webhook"]["id"].as_i64().unwrap(), 2).await;
    assert_eq!(d[0]["attempts"][0]["status_code"], 302, "{d}");
    assert_eq!(d[0]["delivered"], false, "{d}");
    assert_eq!(
        ok_hits.load(Ordering::SeqCst),
        2,
        "both hooks on it delivered"
    );
    assert_eq!(redirect_hits.load(Ordering::SeqCst), 2, "two attempts");
    assert_eq!(
        elsewhere_hits.load(Ordering::SeqCst),
        0,
        "the redirect was not followed"
    );
    app.stop().await;
}

#[tokio::test]
async fn a_target_no_longer_allowed_is_checked_again_at_delivery_and_not_sent() {
    let dir = tempfile::tempdir().unwrap();
    let (url, hits) = receiver(200, None).await;
    let app = app_allowing(dir.path(), &["127.0.0.0/8"]).await;
    let (status, hook) = register(&app, &url).await;
    assert_eq!(status, 201, "{hook}");
    app.stop().await;
    // The admin narrows the networks and restarts: the hook stays, its deliveries do not go.
    let app = app_allowing(dir.path(), &["10.0.0.0/8"]).await;
    app.create_job().await;
    let d = deliveries(&app, hook["webhook"]["id"].as_i64().unwrap(), 1).await;
    let attempt = &d[0]["attempts"][0];
    assert!(attempt["status_code"].is_null(), "{d}");
    assert!(
        attempt["error"]
            .as_str()
            .unwrap()
            .contains("not sent: 127.0.0.1"),
        "{d}"
    );
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(hits.load(Ordering::SeqCst), 0);
    let d = deliveries(&app, hook["webhook"]["id"].as_i64().unwrap(), 1).await;
    assert_eq!(
        d[0]["attempts"].as_array().unwrap().len(),
        1,
        "a refused delivery is not retried"
    );
    app.stop().await;
}
