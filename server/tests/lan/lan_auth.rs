//! Logins and sessions on the shop LAN: backoff per name and per address,
//! the same work for unknown names, sessions that end (idle, absolute,
//! logout, user removed, password changed), Origin checks for the session
//! cookie, and the dashboard's security headers.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::{settings, spawn_app_with_executor, TestApp};
use mendcell::auth::hash_password;
use mendcell::runner::scripted::ScriptedExecutor;
use mendcell::store::sessions::SessionExpiry;
use serde_json::{json, Value};

const PASSWORD: &str = "correct horse battery";

async fn app_with(dir: &std::path::Path, edit: impl FnOnce(&mut mendcell::Settings)) -> TestApp {
    let mut s = settings(dir);
    edit(&mut s);
    let app = spawn_app_with_executor(s, Arc::new(ScriptedExecutor::new())).await;
    for (name, role) in [("ana", "operator"), ("bob", "viewer")] {
        let hash = hash_password(PASSWORD).unwrap();
        app.runner
            .store()
            .add_user(name, role, &hash)
            .await
            .unwrap();
    }
    app
}

async fn login(app: &TestApp, name: &str, password: &str) -> (u16, Option<String>, Value) {
    let r = app
        .client
        .post(app.url("/api/v1/login"))
        .json(&json!({ "name": name, "password": password }))
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let cookie = r
        .headers()
        .get("set-cookie")
        .map(|v| v.to_str().unwrap().split(';').next().unwrap().to_owned());
    let retry = r
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_owned());
    let mut body: Value = r.json().await.unwrap_or(Value::Null);
    if let Some(retry) = retry {
        body["retry_after"] = json!(retry);
    }
    (status, cookie, body)
}

async fn with_cookie(
    app: &TestApp,
    method: reqwest::Method,
    path: &str,
    cookie: &str,
    origin: Option<&str>,
) -> u16 {
    let mut r = app
        .client
        .request(method, app.url(path))
        .header("cookie", cookie);
    if let Some(origin) = origin {
        r = r.header("origin", origin);
    }
    r.send().await.unwrap().status().as_u16()
}

#[tokio::test]
async fn failed_logins_earn_a_wait_per_name_and_per_address() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |s| {
        s.http.login_failures_before_backoff = 5;
        s.http.login_backoff_initial_ms = 60_000;
    })
    .await;
    for i in 0..5 {
        let (status, _, body) = login(&app, "ana", "wrong password").await;
        assert_eq!(status, 401, "try {i}: {body}");
    }
    // The reproduction: after 50 wrong ones the right one got 200 at once.
    let (status, cookie, body) = login(&app, "ana", PASSWORD).await;
    assert_eq!(status, 429, "{body}");
    assert!(cookie.is_none());
    assert!(
        body["retry_after"]
            .as_str()
            .unwrap()
            .parse::<u64>()
            .unwrap()
            >= 59,
        "{body}"
    );
    // The address earned the same wait: guessing another name does not help.
    let (status, _, body) = login(&app, "bob", PASSWORD).await;
    assert_eq!(status, 429, "{body}");
    app.stop().await;
}

#[tokio::test]
async fn the_wait_passes_and_a_right_password_then_logs_in() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |s| {
        s.http.login_failures_before_backoff = 2;
        s.http.login_backoff_initial_ms = 300;
    })
    .await;
    for _ in 0..2 {
        assert_eq!(login(&app, "ana", "wrong password").await.0, 401);
    }
    assert_eq!(login(&app, "ana", PASSWORD).await.0, 429);
    tokio::time::sleep(Duration::from_millis(400)).await;
    let (status, cookie, body) = login(&app, "ana", PASSWORD).await;
    assert_eq!(status, 200, "{body}");
    assert!(cookie.unwrap().starts_with("mendcell_session=mc_"));
    app.stop().await;
}

#[tokio::test]
async fn unknown_names_cost_what_known_names_cost() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |s| {
        s.http.login_failures_before_backoff = 1000;
    })
    .await;
    // Warm both paths (the stand-in hash is made once).
    login(&app, "nobody", "wrong password").await;
    login(&app, "ana", "wrong password").await;
    let median = |name: &'static str| {
        let app = &app;
        async move {
            let mut times = Vec::new();
            for _ in 0..7 {
                let t = Instant::now();
                assert_eq!(login(app, name, "wrong password").await.0, 401);
                times.push(t.elapsed());
            }
            times.sort();
            times[3]
        }
    };
    let known = median("ana").await;
    let unknown = median("nobody-at-all").await;
    // Both verify one argon2 hash, so an unknown name costs what a known one does.
    assert!(
        unknown * 3 > known && known * 3 > unknown,
        "known {known:?}, unknown {unknown:?}"
    );
    app.stop().await;
}

#[tokio::test]
async fn a_session_ends_on_logout_and_a_password_change_or_removal_ends_all() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |_| {}).await;
    let origin = app.base.clone();
    let (status, cookie, _) = login(&app, "ana", PASSWORD).await;
    assert_eq!(status, 200);
    let cookie = cookie.unwrap();
    let get = reqwest::Method::GET;
    let post = reqwest::Method::POST;
    assert_eq!(
        with_cookie(&app, get.clone(), "/api/v1/jobs", &cookie, None).await,
        200
    );
    assert_eq!(
        with_cookie(&app, post.clone(), "/api/v1/logout", &cookie, Some(&origin)).await,
        204
    );
    assert_eq!(
        with_cookie(&app, get.clone(), "/api/v1/jobs", &cookie, None).await,
        401
    );

    // A password change ends every session of the user; the new one logs in.
    let (_, cookie, _) = login(&app, "ana", PASSWORD).await;
    let cookie = cookie.unwrap();
    let r = app
        .client
        .put(app.url("/api/v1/admin/users/ana/password"))
        .bearer_auth(&app.admin)
        .json(&json!({ "password": "a new long password" }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(
        with_cookie(&app, get.clone(), "/api/v1/jobs", &cookie, None).await,
        401
    );
    assert_eq!(login(&app, "ana", PASSWORD).await.0, 401);
    let (status, cookie, _) = login(&app, "ana", "a new long password").await;
    assert_eq!(status, 200);

    // Removal ends them too, and the name no longer logs in.
    let cookie = cookie.unwrap();
    let r = app
        .client
        .delete(app.url("/api/v1/admin/users/ana"))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(
        with_cookie(&app, get, "/api/v1/jobs", &cookie, None).await,
        401
    );
    assert_eq!(login(&app, "ana", "a new long password").await.0, 401);
    let r = app
        .client
        .delete(app.url("/api/v1/admin/users/ana"))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404, "removed once");
    let (status, users) = app.get("/api/v1/admin/users", &app.admin).await;
    assert_eq!(status, 200);
    assert_eq!(users.as_array().unwrap().len(), 1, "{users}");
    app.stop().await;
}

#[tokio::test]
async fn sessions_expire_when_idle_and_at_their_absolute_age() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |_| {}).await;
    let store = app.runner.store();
    let expiry = SessionExpiry {
        idle_s: 60,
        max_s: 300,
    };
    let (a, b) = ("a".repeat(64), "b".repeat(64));
    store.add_session(&a, "ana", 1_000).await.unwrap();
    store.add_session(&b, "ana", 1_000).await.unwrap();
    // Used every 50 s: never idle for 60 s.
    for t in [1_050, 1_100, 1_150, 1_200, 1_250, 1_290] {
        assert!(store.session(&a, t, expiry).await.unwrap().is_some(), "{t}");
    }
    assert!(
        store.session(&b, 1_061, expiry).await.unwrap().is_none(),
        "unused since its login at 1000"
    );
    assert!(
        store.session(&a, 1_301, expiry).await.unwrap().is_none(),
        "300 s after the login, however busy"
    );
    assert_eq!(
        store.session_count("ana").await.unwrap(),
        0,
        "expired rows are deleted"
    );
    app.stop().await;
}

#[tokio::test]
async fn passwords_over_the_limit_are_422_not_500() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |_| {}).await;
    let long = "x".repeat(1025);
    let r = app
        .client
        .post(app.url("/api/v1/admin/users"))
        .bearer_auth(&app.admin)
        .json(&json!({ "name": "carl", "role": "viewer", "password": long }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let r = app
        .client
        .put(app.url("/api/v1/admin/users/bob/password"))
        .bearer_auth(&app.admin)
        .json(&json!({ "password": long }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    assert_eq!(login(&app, "bob", &long).await.0, 422);
    let r = app
        .client
        .post(app.url("/api/v1/admin/users"))
        .bearer_auth(&app.admin)
        .json(&json!({ "name": "carl", "role": "viewer", "password": "x".repeat(1024) }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201, "1024 is allowed");
    app.stop().await;
}

#[tokio::test]
async fn the_session_cookie_works_only_from_the_daemons_own_origin() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |_| {}).await;
    let (_, cookie, _) = login(&app, "ana", PASSWORD).await;
    let cookie = cookie.unwrap();
    let post = reqwest::Method::POST;
    // The reproduction: another site's page, the browser adds the cookie.
    assert_eq!(
        with_cookie(
            &app,
            post.clone(),
            "/api/v1/cell/estop",
            &cookie,
            Some("http://other:9000")
        )
        .await,
        403
    );
    let same_host_other_port = format!("http://127.0.0.1:{}", app.port + 1);
    assert_eq!(
        with_cookie(
            &app,
            post.clone(),
            "/api/v1/cell/estop",
            &cookie,
            Some(&same_host_other_port)
        )
        .await,
        403
    );
    assert_eq!(
        with_cookie(&app, post.clone(), "/api/v1/cell/estop", &cookie, None).await,
        403,
        "no Origin, no cookie-authenticated change"
    );
    assert_eq!(
        with_cookie(&app, post, "/api/v1/cell/estop", &cookie, Some(&app.base)).await,
        200,
        "the dashboard itself"
    );
    // Reads need no Origin; tokens need none either.
    assert_eq!(
        with_cookie(&app, reqwest::Method::GET, "/api/v1/jobs", &cookie, None).await,
        200
    );
    let r = app
        .client
        .post(app.url("/api/v1/cell/estop"))
        .bearer_auth(&app.viewer)
        .header("origin", "http://other:9000")
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.status(),
        200,
        "a token is never sent by a browser on its own"
    );

    // The WebSocket upgrade with the cookie from another site is refused.
    let ws = |origin: &'static str| {
        let mut request =
            tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
                format!("ws://127.0.0.1:{}/api/v1/events?topics=cell", app.port),
            )
            .unwrap();
        request
            .headers_mut()
            .insert("cookie", cookie.parse().unwrap());
        request
            .headers_mut()
            .insert("origin", origin.parse().unwrap());
        request
    };
    let err = tokio_tungstenite::connect_async(ws("http://other:9000"))
        .await
        .unwrap_err();
    assert!(err.to_string().contains("403"), "{err}");
    let own: &'static str = Box::leak(app.base.clone().into_boxed_str());
    assert!(tokio_tungstenite::connect_async(ws(own)).await.is_ok());
    app.stop().await;
}

#[tokio::test]
async fn the_dashboard_forbids_framing_and_foreign_scripts() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |_| {}).await;
    for path in ["/", "/assets/app.js"] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        let h = r.headers();
        assert_eq!(h["x-frame-options"], "DENY", "{path}");
        assert_eq!(h["x-content-type-options"], "nosniff", "{path}");
        let csp = h["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("frame-ancestors 'none'"), "{csp}");
        assert!(csp.contains("script-src 'self' 'sha256-"), "{csp}");
        assert!(!csp.contains("script-src 'self' 'unsafe-inline'"), "{csp}");
    }
    app.stop().await;
}

#[test]
fn user_remove_and_passwd_work_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let run = |args: &[&str], stdin: &str| {
        use std::io::Write;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_mendcell"))
            .args(args)
            .arg("--data-dir")
            .arg(&data)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        child
            .stdin
            .take()
            .unwrap()
            .write_all(stdin.as_bytes())
            .unwrap();
        child.wait_with_output().unwrap()
    };
    let out = run(
        &["user", "add", "--role", "viewer", "--name", "dora"],
        "first password\n",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(&["user", "passwd", "--name", "dora"], "second password\n");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(&["user", "passwd", "--name", "dora"], "short\n");
    assert!(!out.status.success(), "too short");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let hash = rt.block_on(async {
        let store = mendcell::store::Store::open("", &data).await.unwrap();
        let user = store.user("dora").await.unwrap().unwrap();
        store.close().await;
        user.password_hash
    });
    assert!(mendcell::auth::verify_password("second password", &hash));
    let out = run(&["user", "remove", "--name", "dora"], "");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(&["user", "remove", "--name", "dora"], "");
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no user named `dora`"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
