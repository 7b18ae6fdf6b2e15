//! Load benchmark (issue 6): 200 requests/s of mixed REST reads and 50
//! WebSocket subscribers while a job's geometry steps run on the simulated
//! cell. Goal: p99 REST latency ≤ 25 ms, no WebSocket client starved, no
//! error.
//!
//! `cargo bench -p mendcell --bench load [-- --seconds 20 --rps 200 --ws 50]`

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use mend_geometry::io::{self, StlFormat};
use mendcell::app::Application;
use mendcell::auth::{new_secret, Role};
use mendcell::executor::CellExecutor;
use mendcell::hardware::runtime::CellRuntime;
use mendcell::Settings;

fn arg(name: &str, default: f64) -> f64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() -> anyhow::Result<()> {
    let seconds = arg("--seconds", 20.0);
    let rps = arg("--rps", 200.0);
    let ws_clients = arg("--ws", 50.0) as usize;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(run(seconds, rps, ws_clients))
}

async fn run(seconds: f64, rps: f64, ws_clients: usize) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let mut settings = Settings::default();
    settings.server.bind = "127.0.0.1:0".into();
    settings.server.data_dir = dir.path().to_owned();
    // About 100k points over the six views of the scan.
    settings.scanner.sim_columns = 180;
    settings.scanner.sim_rows = 135;
    let events = tokio::sync::broadcast::channel(mendcell::app::EVENT_CAPACITY).0;
    let runtime = Arc::new(CellRuntime::start(&settings, events.clone(), &dir.path().join("run")).await?);
    runtime.cell().reset("bench").await?;
    let executor = Arc::new(CellExecutor::new(Arc::new(settings.clone()), runtime.clone()));
    let app = Application::build_with_cell(settings, executor, events, Some(runtime.clone())).await?;
    let port = app.port();
    let runner = app.runner();
    let (secret, hash) = new_secret()?;
    runner.store().add_token("bench", Role::Operator.as_str(), &hash).await?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until_stopped(async {
        let _ = stopped.await;
    }));
    let base = format!("http://127.0.0.1:{port}");
    let client = reqwest::Client::new();

    // A job whose scan, alignment and extraction run during the load.
    let mut stl = Vec::new();
    io::write_stl(
        &mut stl,
        &mend_geometry::synth::PartKind::Die.nominal(),
        StlFormat::Binary,
        "die",
    )?;
    let form = reqwest::multipart::Form::new()
        .part("nominal", reqwest::multipart::Part::bytes(stl).file_name("die.stl"))
        .text("parameters", "{}");
    let job: serde_json::Value = client
        .post(format!("{base}/api/v1/jobs"))
        .bearer_auth(&secret)
        .multipart(form)
        .send()
        .await?
        .json()
        .await?;
    let id = job["job"]["id"].as_i64().unwrap_or(1);
    client
        .post(format!("{base}/api/v1/jobs/{id}/start"))
        .bearer_auth(&secret)
        .send()
        .await?
        .error_for_status()?;

    // WebSocket subscribers: count what each receives.
    let received: Arc<Vec<AtomicU64>> = Arc::new((0..ws_clients).map(|_| AtomicU64::new(0)).collect());
    let mut ws_tasks = Vec::new();
    for i in 0..ws_clients {
        let url = format!("ws://127.0.0.1:{port}/api/v1/events?topics=cell,jobs,position");
        let mut request = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(url)?;
        request
            .headers_mut()
            .insert("Authorization", format!("Bearer {secret}").parse()?);
        let (mut ws, _) = tokio_tungstenite::connect_async(request).await?;
        let received = received.clone();
        ws_tasks.push(tokio::spawn(async move {
            while let Some(Ok(_)) = ws.next().await {
                received[i].fetch_add(1, Ordering::Relaxed);
            }
        }));
    }

    let paths = [
        "/api/v1/jobs".to_owned(),
        format!("/api/v1/jobs/{id}"),
        "/api/v1/cell/status".to_owned(),
        "/healthz".to_owned(),
    ];
    let errors = Arc::new(AtomicU64::new(0));
    let latencies = Arc::new(std::sync::Mutex::new(Vec::<f64>::new()));
    let started = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rps));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let mut sent = 0u64;
    let mut handles = Vec::new();
    while started.elapsed().as_secs_f64() < seconds {
        tick.tick().await;
        let url = format!("{base}{}", paths[(sent % paths.len() as u64) as usize]);
        sent += 1;
        let (client, secret, errors, latencies) =
            (client.clone(), secret.clone(), errors.clone(), latencies.clone());
        handles.push(tokio::spawn(async move {
            let t = Instant::now();
            match client.get(&url).bearer_auth(&secret).send().await {
                Ok(r) if r.status().is_success() => {
                    let _ = r.bytes().await;
                    if let Ok(mut l) = latencies.lock() {
                        l.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                }
                _ => {
                    errors.fetch_add(1, Ordering::Relaxed);
                }
            }
        }));
    }
    for h in handles {
        let _ = h.await;
    }
    let elapsed = started.elapsed().as_secs_f64();
    let job: serde_json::Value = client
        .get(format!("{base}/api/v1/jobs/{id}"))
        .bearer_auth(&secret)
        .send()
        .await?
        .json()
        .await?;
    let mut l = latencies.lock().map(|l| l.clone()).unwrap_or_default();
    l.sort_by(f64::total_cmp);
    let counts: Vec<u64> = received.iter().map(|c| c.load(Ordering::Relaxed)).collect();
    let min_ws = counts.iter().copied().min().unwrap_or(0);
    let max_ws = counts.iter().copied().max().unwrap_or(0);
    println!("load: {sent} requests in {elapsed:.1} s ({:.0}/s), {} errors", sent as f64 / elapsed, errors.load(Ordering::Relaxed));
    println!(
        "REST latency ms: p50 {:.2}, p95 {:.2}, p99 {:.2}, max {:.2}",
        percentile(&l, 0.5),
        percentile(&l, 0.95),
        percentile(&l, 0.99),
        l.last().copied().unwrap_or(f64::NAN)
    );
    println!(
        "WebSocket: {ws_clients} clients, messages per client min {min_ws}, max {max_ws} (status and position at 10 Hz each: {:.0} expected)",
        elapsed * 20.0
    );
    println!("job during the load: {}", job["job"]["state"]);
    let _ = stop.send(());
    for t in ws_tasks {
        t.abort();
    }
    let _ = server.await;
    Ok(())
}
