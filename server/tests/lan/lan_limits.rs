//! Bounded resources: connections in all and per address, header and body
//! read timeouts, topics per WebSocket and the size of its messages; and
//! the daemon's memory after each abuse stops (the daemon runs as its own
//! process, its RSS read from /proc/PID/status): within 10 % of its baseline
//! after the WebSocket abuse, and for slow connections and unsent bodies at
//! the same level after a second round as after the first (no growth per
//! round; glibc keeps the first round's high-water mark).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::{connect_ws, settings, spawn_app_with_executor, TestApp};
use futures_util::{SinkExt, StreamExt};
use mendcell::runner::scripted::ScriptedExecutor;
use serde_json::json;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;

async fn app_with(dir: &Path, edit: impl FnOnce(&mut mendcell::Settings)) -> TestApp {
    let mut s = settings(dir);
    edit(&mut s);
    spawn_app_with_executor(s, Arc::new(ScriptedExecutor::new())).await
}

/// Reads until the peer closes; what it sent, and how long that took.
async fn read_to_close(stream: &mut TcpStream, limit: Duration) -> (String, Duration) {
    let t = Instant::now();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(limit.saturating_sub(t.elapsed()), stream.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => break,
            Ok(Ok(n)) => out.extend_from_slice(&buf[..n]),
            Err(_) => panic!("the daemon kept the connection open for {limit:?}"),
        }
    }
    (String::from_utf8_lossy(&out).into_owned(), t.elapsed())
}

#[tokio::test]
async fn partial_headers_are_cut_off_after_the_header_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |s| s.http.header_read_timeout_ms = 400).await;
    // The reproduction: a request line and one header, then nothing.
    let mut slow = TcpStream::connect(("127.0.0.1", app.port)).await.unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let (_, took) = read_to_close(&mut slow, Duration::from_secs(10)).await;
    assert!(took >= Duration::from_millis(300), "{took:?}");
    // A client that sends its headers in time is served.
    let mut quick = TcpStream::connect(("127.0.0.1", app.port)).await.unwrap();
    quick
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let (answer, _) = read_to_close(&mut quick, Duration::from_secs(10)).await;
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    app.stop().await;
}

#[tokio::test]
async fn a_body_that_never_arrives_is_cut_off_after_the_body_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |s| s.http.body_read_timeout_ms = 400).await;
    let mut slow = TcpStream::connect(("127.0.0.1", app.port)).await.unwrap();
    let head = format!(
        "POST /api/v1/admin/config/check HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\n\
         Content-Type: application/toml\r\nContent-Length: 1000\r\n\r\n[server]\n",
        app.admin
    );
    slow.write_all(head.as_bytes()).await.unwrap();
    let (answer, took) = read_to_close(&mut slow, Duration::from_secs(10)).await;
    assert!(answer.starts_with("HTTP/1.1 400"), "{answer}");
    assert!(took >= Duration::from_millis(300), "{took:?}");
    app.stop().await;
}

#[tokio::test]
async fn connections_over_the_limits_are_closed_at_once_and_places_free_up() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |s| {
        s.http.max_connections = 6;
        s.http.max_connections_per_address = 3;
    })
    .await;
    let mut held = Vec::new();
    for _ in 0..3 {
        held.push(TcpStream::connect(("127.0.0.1", app.port)).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut over = TcpStream::connect(("127.0.0.1", app.port)).await.unwrap();
    let (answer, _) = read_to_close(&mut over, Duration::from_secs(5)).await;
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    drop(held.pop());
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut again = TcpStream::connect(("127.0.0.1", app.port)).await.unwrap();
    again
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let (answer, _) = read_to_close(&mut again, Duration::from_secs(5)).await;
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    app.stop().await;
}

#[tokio::test]
async fn a_websocket_follows_a_bounded_number_of_topics() {
    let dir = tempfile::tempdir().unwrap();
    let app = app_with(dir.path(), |s| s.http.max_topics_per_socket = 8).await;
    let many: Vec<String> = (0..9).map(|i| format!("job:{i}")).collect();
    let (status, body) = app
        .get(
            &format!("/api/v1/events?topics={}", many.join(",")),
            &app.viewer,
        )
        .await;
    assert_eq!(status, 422, "{body}");
    let mut ws = app.ws("cell").await;
    ws.send_json(json!({ "subscribe": many[..7] })).await;
    let ack = ws.next_json().await;
    assert_eq!(ack["topics"].as_array().unwrap().len(), 8, "{ack}");
    ws.send_json(json!({ "subscribe": ["jobs"] })).await;
    let refused = ws.next_json().await;
    assert_eq!(refused["type"], "error", "{refused}");
    assert!(refused["error"]["message"]
        .as_str()
        .unwrap()
        .contains("max_topics_per_socket"));
    ws.send_json(json!({ "unsubscribe": ["cell"], "subscribe": ["jobs"] }))
        .await;
    let ack = ws.next_json().await;
    assert_eq!(
        ack["type"], "subscribed",
        "swapping one for another is fine: {ack}"
    );
    // A message over the size limit closes the socket.
    let huge = json!({ "subscribe": (0..20_000).map(|i| format!("job:{i}")).collect::<Vec<_>>() });
    let _ = ws.stream.send(Message::Text(huge.to_string().into())).await;
    let closed = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match ws.stream.next().await {
                None | Some(Err(_)) => return None,
                Some(Ok(Message::Close(frame))) => return frame.map(|f| u16::from(f.code)),
                Some(Ok(_)) => continue,
            }
        }
    })
    .await
    .expect("the socket closes");
    assert!(matches!(closed, None | Some(1009)), "{closed:?}");
    app.stop().await;
}

// ---- the daemon as its own process, for its memory ----

struct Daemon {
    child: Child,
    host: String,
    token: String,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_daemon(dir: &Path) -> Daemon {
    let bin = env!("CARGO_BIN_EXE_mendcell");
    let config = dir.join("config.toml");
    // No cell devices to start: the memory measured is the HTTP side's.
    std::fs::write(
        &config,
        "[http]\nmax_connections = 400\nmax_connections_per_address = 300\n",
    )
    .unwrap();
    let out = Command::new(bin)
        .arg("--config")
        .arg(&config)
        .args([
            "token",
            "create",
            "--role",
            "viewer",
            "--name",
            "abuse",
            "--data-dir",
        ])
        .arg(dir.join("data"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let token = String::from_utf8(out.stdout).unwrap().trim().to_owned();
    let mut child = Command::new(bin)
        .arg("--config")
        .arg(&config)
        .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
        .arg(dir.join("data"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let host = line
        .trim()
        .strip_prefix("mendcell listening on http://")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_owned();
    Daemon { child, host, token }
}

/// The daemon's resident memory, kB (VmRSS of /proc/PID/status).
fn rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/PID/status")
}

/// RSS after the daemon had a moment to drop what the abuse left.
async fn settled_rss(pid: u32) -> u64 {
    tokio::time::sleep(Duration::from_millis(1500)).await;
    rss_kb(pid)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemons_memory_returns_to_its_baseline_after_each_abuse() {
    if !Path::new("/proc/self/status").exists() {
        eprintln!("SKIPPED: no /proc on this system to read the daemon's memory");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let daemon = start_daemon(dir.path());
    let pid = daemon.child.id();
    let client = reqwest::Client::new();
    // Warm every path the abuse takes once, then take the baseline.
    for _ in 0..20 {
        let r = client
            .get(format!("http://{}/api/v1/jobs", daemon.host))
            .bearer_auth(&daemon.token)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
    }
    for _ in 0..3 {
        let mut ws = connect_ws(&daemon.host, &daemon.token, "jobs").await;
        ws.send_json(json!({ "subscribe": ["cell"] })).await;
        ws.next_json().await;
    }
    let baseline = settled_rss(pid).await;
    let within = |after: u64| after <= baseline + baseline / 10;
    eprintln!("baseline RSS {baseline} kB");

    // 1. The reproduction: three messages of a million `job:N` topics.
    let million =
        json!({ "subscribe": (0..1_000_000).map(|i| format!("job:{i}")).collect::<Vec<_>>() })
            .to_string();
    for _ in 0..3 {
        let mut ws = connect_ws(&daemon.host, &daemon.token, "jobs").await;
        let _ = ws.stream.send(Message::Text(million.clone().into())).await;
        let _ = tokio::time::timeout(Duration::from_secs(10), ws.stream.next()).await;
    }
    drop(million);
    // And 100 sockets at the topic limit, held, then closed.
    let mut sockets = Vec::new();
    for s in 0..100 {
        let mut ws = connect_ws(&daemon.host, &daemon.token, "jobs").await;
        let topics: Vec<String> = (0..63).map(|i| format!("job:{}", s * 1000 + i)).collect();
        ws.send_json(json!({ "subscribe": topics })).await;
        assert_eq!(ws.next_json().await["type"], "subscribed");
        sockets.push(ws);
    }
    let held = rss_kb(pid);
    drop(sockets);
    let after_ws = settled_rss(pid).await;
    eprintln!("WebSocket abuse: {held} kB while held, {after_ws} kB after");
    assert!(
        within(after_ws),
        "baseline {baseline} kB, after the WebSocket abuse {after_ws} kB"
    );

    // 2. 250 connections that send half a request and wait, twice. The
    // first round raises the allocator's high-water mark by a few MB that
    // glibc keeps (measured: +4.7 MB of 24 MB); what must not happen is
    // growth per round: the second round ends where the first did.
    let mut after_rounds = Vec::new();
    for round in 0..2 {
        let mut slow = Vec::new();
        for _ in 0..250 {
            let mut s = TcpStream::connect(&daemon.host).await.unwrap();
            s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                .await
                .unwrap();
            slow.push(s);
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        let held = rss_kb(pid);
        drop(slow);
        let after = settled_rss(pid).await;
        eprintln!("slow connections, round {round}: {held} kB while held, {after} kB after");
        after_rounds.push(after);
    }
    let plateau = after_rounds[0];
    assert!(
        after_rounds[1] <= plateau + plateau / 50,
        "slow connections leak: {after_rounds:?} kB after each round"
    );
    assert!(
        plateau <= baseline + baseline / 4,
        "baseline {baseline} kB, after the slow connections {plateau} kB"
    );

    // 3. Bodies announced and never sent, twice.
    let mut after_bodies = Vec::new();
    for _ in 0..2 {
        let mut bodies = Vec::new();
        for _ in 0..100 {
            let mut s = TcpStream::connect(&daemon.host).await.unwrap();
            let head = format!(
                "POST /api/v1/webhooks HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\n\
                 Content-Type: application/json\r\nContent-Length: 60000\r\n\r\n{{\"url\":",
                daemon.token
            );
            s.write_all(head.as_bytes()).await.unwrap();
            bodies.push(s);
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        drop(bodies);
        after_bodies.push(settled_rss(pid).await);
    }
    eprintln!("unsent bodies: {after_bodies:?} kB after each round");
    assert!(
        after_bodies[1] <= plateau + plateau / 50,
        "unsent bodies leak: {after_bodies:?} kB after each round, {plateau} kB before"
    );
}
