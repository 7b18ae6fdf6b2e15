//! Test harness: the daemon in-process on port 0 with a temporary data
//! directory, SQLite and a scripted executor.
#![allow(dead_code)]

pub mod cell;
pub mod mtconnect;

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use mendcell::app::Application;
use mendcell::auth::{new_secret, Role};
use mendcell::runner::scripted::ScriptedExecutor;
use mendcell::Settings;
use serde_json::Value;
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

/// A closed tetrahedron, ASCII STL.
pub const TETRA_STL: &str = "solid t
facet normal 0 0 0
 outer loop
  vertex 0 0 0
  vertex 0 1 0
  vertex 1 0 0
 endloop
endfacet
facet normal 0 0 0
 outer loop
  vertex 0 0 0
  vertex 1 0 0
  vertex 0 0 1
 endloop
endfacet
facet normal 0 0 0
 outer loop
  vertex 1 0 0
  vertex 0 1 0
  vertex 0 0 1
 endloop
endfacet
facet normal 0 0 0
 outer loop
  vertex 0 0 0
  vertex 0 0 1
  vertex 0 1 0
 endloop
endfacet
endsolid t
";

/// A fresh, empty PostgreSQL schema named `schema` on the server at
/// MENDCELL_TEST_POSTGRES_URL (scripts/test starts one and sets it), as a
/// URL whose connections use it. None when the variable is unset: then
/// `what` is printed as SKIPPED, and under CI (where nothing may be
/// skipped) the test fails.
pub async fn fresh_postgres_schema(schema: &str, what: &str) -> Option<String> {
    match std::env::var("MENDCELL_TEST_POSTGRES_URL") {
        Ok(url) if !url.is_empty() => {
            let admin = sqlx::postgres::PgPool::connect(&url)
                .await
                .expect("the PostgreSQL server at MENDCELL_TEST_POSTGRES_URL answers");
            for sql in [
                format!("DROP SCHEMA IF EXISTS {schema} CASCADE"),
                format!("CREATE SCHEMA {schema}"),
            ] {
                sqlx::query(&sql).execute(&admin).await.unwrap();
            }
            admin.close().await;
            let sep = if url.contains('?') { '&' } else { '?' };
            Some(format!("{url}{sep}options=-c%20search_path%3D{schema}"))
        }
        _ => {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI must run {what} on PostgreSQL: set MENDCELL_TEST_POSTGRES_URL"
            );
            println!("SKIPPED: {what} on PostgreSQL (set MENDCELL_TEST_POSTGRES_URL)");
            None
        }
    }
}

pub struct TestApp {
    pub base: String,
    pub port: u16,
    pub client: reqwest::Client,
    pub admin: String,
    pub operator: String,
    pub viewer: String,
    pub executor: Arc<ScriptedExecutor>,
    pub runner: mendcell::runner::Runner,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<()>>,
}

pub fn settings(data_dir: &Path) -> Settings {
    let mut settings = Settings::default();
    settings.server.bind = "127.0.0.1:0".into();
    settings.server.data_dir = data_dir.to_owned();
    settings.server.max_upload_mb = 1;
    settings
}

/// Starts the daemon on `data_dir` with a fresh scripted executor and three tokens.
pub async fn spawn_app(data_dir: &Path) -> TestApp {
    spawn_app_with(data_dir, Arc::new(ScriptedExecutor::new())).await
}

pub async fn spawn_app_with(data_dir: &Path, executor: Arc<ScriptedExecutor>) -> TestApp {
    spawn(settings(data_dir), executor.clone(), executor).await
}

/// Starts the daemon with `settings` and a real executor (`executor` in the
/// returned `TestApp` is then an unused scripted one).
pub async fn spawn_app_with_executor(
    settings: Settings,
    executor: Arc<dyn mendcell::runner::StepExecutor>,
) -> TestApp {
    spawn(settings, executor, Arc::new(ScriptedExecutor::new())).await
}

async fn spawn(
    settings: Settings,
    executor: Arc<dyn mendcell::runner::StepExecutor>,
    scripted: Arc<ScriptedExecutor>,
) -> TestApp {
    let app = Application::build(settings, executor)
        .await
        .expect("the daemon starts");
    let port = app.port();
    let runner = app.runner();
    let mut tokens = Vec::new();
    for role in [Role::Admin, Role::Operator, Role::Viewer] {
        let (secret, hash) = new_secret().unwrap();
        runner
            .store()
            .add_token(&format!("test-{role}"), role.as_str(), &hash)
            .await
            .unwrap();
        tokens.push(secret);
    }
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(async move {
        app.run_until_stopped(async {
            let _ = stopped.await;
        })
        .await
        .expect("the daemon stops cleanly");
    });
    TestApp {
        base: format!("http://127.0.0.1:{port}"),
        port,
        client: reqwest::Client::new(),
        admin: tokens[0].clone(),
        operator: tokens[1].clone(),
        viewer: tokens[2].clone(),
        executor: scripted,
        runner,
        stop: Some(stop),
        handle: Some(handle),
    }
}

impl TestApp {
    /// Graceful stop, as on SIGTERM; waits until the daemon has exited.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(handle) = self.handle.take() {
            handle.await.unwrap();
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn get(&self, path: &str, token: &str) -> (u16, Value) {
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

    pub async fn post(&self, path: &str, token: &str) -> (u16, Value) {
        let r = self
            .client
            .post(self.url(path))
            .bearer_auth(token)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    pub async fn upload(&self, token: &str, stl: Vec<u8>, parameters: &str) -> (u16, Value) {
        let form = reqwest::multipart::Form::new()
            .part(
                "nominal",
                reqwest::multipart::Part::bytes(stl).file_name("blade.stl"),
            )
            .text("parameters", parameters.to_owned());
        let r = self
            .client
            .post(self.url("/api/v1/jobs"))
            .bearer_auth(token)
            .multipart(form)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    pub async fn create_job(&self) -> i64 {
        let (status, body) = self
            .upload(
                &self.operator,
                TETRA_STL.as_bytes().to_vec(),
                r#"{"layer_height_mm": 0.6}"#,
            )
            .await;
        assert_eq!(status, 201, "{body}");
        body["job"]["id"].as_i64().unwrap()
    }

    pub async fn state(&self, id: i64) -> String {
        let (status, body) = self.get(&format!("/api/v1/jobs/{id}"), &self.viewer).await;
        assert_eq!(status, 200, "{body}");
        body["job"]["state"].as_str().unwrap().to_owned()
    }

    pub async fn ws(&self, topics: &str) -> Ws {
        connect_ws(&format!("127.0.0.1:{}", self.port), &self.viewer, topics).await
    }
}

/// Opens `/api/v1/events?topics=...` on the daemon at `host` (host:port)
/// with `token`, and waits for the subscription's acknowledgement.
pub async fn connect_ws(host: &str, token: &str, topics: &str) -> Ws {
    let mut request =
        tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(format!(
            "ws://{host}/api/v1/events?topics={topics}"
        ))
        .unwrap();
    request
        .headers_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    let (stream, _) = tokio_tungstenite::connect_async(request).await.unwrap();
    let mut ws = Ws { stream };
    let ack = ws.next_json().await;
    assert_eq!(ack["type"], "subscribed", "{ack}");
    ws
}

pub struct Ws {
    pub stream: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

/// A safety net so a broken test fails instead of hanging; no test relies on it.
const HANG: Duration = Duration::from_secs(60);

impl Ws {
    pub async fn next_message(&mut self) -> Message {
        tokio::time::timeout(HANG, self.stream.next())
            .await
            .expect("an event within the safety timeout")
            .expect("the feed is open")
            .expect("a WebSocket message")
    }

    pub async fn next_json(&mut self) -> Value {
        loop {
            match self.next_message().await {
                Message::Text(t) => return serde_json::from_str(&t).unwrap(),
                Message::Ping(_) | Message::Pong(_) => continue,
                other => panic!("expected a JSON event, got {other:?}"),
            }
        }
    }

    pub async fn send_json(&mut self, v: Value) {
        self.stream
            .send(Message::Text(v.to_string().into()))
            .await
            .unwrap();
    }

    /// Reads events until a transition to `state` for `job`; returns the
    /// to_states seen on the way (including `state`).
    pub async fn until_state(&mut self, job: i64, state: &str) -> Vec<String> {
        let mut seen = Vec::new();
        loop {
            let ev = self.next_json().await;
            if ev["type"] == "job_transition" && ev["job_id"] == job {
                let to = ev["transition"]["to_state"].as_str().unwrap().to_owned();
                seen.push(to.clone());
                if to == state {
                    return seen;
                }
            }
        }
    }
}
