//! Load benchmark (issue 6): 200 requests/s of mixed REST reads and 50
//! WebSocket subscribers while a job's geometry steps (align, extract,
//! prepare: the scan-to-damage pipeline and the strategy, on the daemon's
//! blocking pool) run on a simulated-cell scan of about 100k points of the
//! part (after cleaning; about 2.4M merged points with the fixture plate).
//! Goal: p99 REST latency ≤ 25 ms, no WebSocket client starved, no error.
//!
//! `cargo bench --workspace --bench load [-- --seconds 30 --rps 200 --ws 50 --columns 1650 --rows 1238]`
//!
//! `--latency-report-only` prints the latency figures without holding the
//! run to the p99 goal (CI runs it so in a debug build, where the figures
//! say nothing about the product: errors, starved subscribers and a window
//! without geometry still fail).
//!
//! The daemon runs on its own runtime (the worker count of `mendcell serve`),
//! the load on another, both in this process. Requests are open-loop: each
//! is sent at its scheduled time whatever the earlier ones do, and its
//! latency counts from that time (a late send counts against the daemon's
//! figure, not in its favour). The measured window opens when the job
//! enters `running:align` (the scan before it is warm-up) and closes when
//! the job leaves its geometry steps, or after `--seconds`. A subscriber is
//! starved when it was dropped or went more than `--starved-ms` (1 s, ten
//! status periods) without a message inside the window.
//!
//! Exits 1 when the goal is missed or no geometry step ran in the window.
//! A debug build misses it by design (the daemon's own code unoptimised).

use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use futures_util::StreamExt;
use mend_geometry::io::{self, StlFormat};
use mendcell::auth::{new_secret, Role};
use mendcell::Settings;
use tokio::sync::watch;

/// Read paths, one after the other.
const PATHS: [&str; 4] = [
    "/api/v1/jobs",
    "/api/v1/jobs/{id}",
    "/api/v1/cell/status",
    "/healthz",
];

/// States during which a geometry step is running or about to (between
/// two steps the runner advances at once).
const GEOMETRY: [&str; 5] = [
    "running:align",
    "aligned",
    "running:extract",
    "extracted",
    "running:prepare",
];

struct Options {
    seconds: f64,
    rps: f64,
    ws_clients: usize,
    starved_ms: f64,
    goal_p99_ms: f64,
    /// Print p99 against the goal, but do not fail on it.
    latency_report_only: bool,
    columns: usize,
    rows: usize,
}

fn arg(name: &str, default: f64) -> anyhow::Result<f64> {
    let args: Vec<String> = std::env::args().collect();
    match args.iter().position(|a| a == name) {
        None => Ok(default),
        Some(i) => args
            .get(i + 1)
            .and_then(|v| v.parse().ok())
            .filter(|v: &f64| v.is_finite() && *v > 0.0)
            .with_context(|| format!("{name} needs a positive number")),
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() -> anyhow::Result<()> {
    let options = Options {
        seconds: arg("--seconds", 30.0)?,
        rps: arg("--rps", 200.0)?,
        ws_clients: arg("--ws", 50.0)? as usize,
        starved_ms: arg("--starved-ms", 1000.0)?,
        goal_p99_ms: arg("--goal-p99-ms", 25.0)?,
        latency_report_only: std::env::args().any(|a| a == "--latency-report-only"),
        // Six views of 1650 × 1238 pixels (a PhoXi M frame is 2064 × 1544):
        // about 100k points of the part once the plate and outliers are
        // cleaned away (1400 × 1050 gave 72k of 1.72M merged).
        columns: arg("--columns", 1650.0)? as usize,
        rows: arg("--rows", 1238.0)? as usize,
    };
    // The daemon's runtime, as `mendcell serve` builds it.
    let daemon = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("daemon")
        .build()?;
    // The load's: one thread is plenty for 200 requests/s and 50 sockets,
    // and leaves the other core to the daemon.
    let load = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .thread_name("load")
        .build()?;
    let dir = tempfile::tempdir()?;
    let (port, secret, stop, server) = daemon.block_on(start(dir.path(), &options))?;
    let outcome = load.block_on(run(port, &secret, &options));
    let _ = stop.send(());
    let _ = daemon.block_on(server);
    if !outcome? {
        std::process::exit(1);
    }
    Ok(())
}

type Started = (
    u16,
    String,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), mendcell::app::ServeError>>,
);

/// The daemon as `mendcell serve` starts it (simulated cell), and an
/// operator token.
async fn start(dir: &std::path::Path, options: &Options) -> anyhow::Result<Started> {
    let mut settings = Settings::default();
    settings.server.bind = "127.0.0.1:0".into();
    settings.server.data_dir = dir.to_owned();
    settings.server.max_upload_mb = 16;
    settings.scanner.sim_columns = options.columns;
    settings.scanner.sim_rows = options.rows;
    // The table moves 400 times faster than the real one: the scan is the
    // warm-up, not what is measured.
    settings.motion.time_scale = 400.0;
    settings.motion.link_timeout_ms = 3000;
    let app = mendcell::cli::serve::start_daemon(settings).await?;
    let port = app.port();
    let (secret, hash) = new_secret()?;
    app.runner()
        .store()
        .add_token("bench", Role::Operator.as_str(), &hash)
        .await?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until_stopped(async {
        let _ = stopped.await;
    }));
    Ok((port, secret, stop, server))
}

/// The cell starts latched; an operator resets it once its devices are up.
async fn reset_cell(client: &reqwest::Client, base: &str, secret: &str) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let r = client
            .post(format!("{base}/api/v1/cell/reset"))
            .bearer_auth(secret)
            .send()
            .await?;
        if r.status().is_success() {
            return Ok(());
        }
        let body = r.text().await.unwrap_or_default();
        if Instant::now() > deadline {
            bail!("the simulated cell could not be reset in 60 s: {body}");
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn connect(
    port: u16,
    secret: &str,
    topics: &str,
) -> anyhow::Result<
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
> {
    let url = format!("ws://127.0.0.1:{port}/api/v1/events?topics={topics}");
    let mut request =
        tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(url)?;
    request
        .headers_mut()
        .insert("Authorization", format!("Bearer {secret}").parse()?);
    let (ws, _) = tokio_tungstenite::connect_async(request).await?;
    Ok(ws)
}

/// What one subscriber saw: arrival times, and whether the daemon closed it.
struct Subscriber {
    arrivals: Vec<Instant>,
    dropped: Option<String>,
}

/// One request: when it was due, how long until its whole body was in, ok.
struct Sample {
    due: Instant,
    path: usize,
    latency_ms: f64,
    error: Option<String>,
}

async fn run(port: u16, secret: &str, options: &Options) -> anyhow::Result<bool> {
    let base = format!("http://127.0.0.1:{port}");
    let client = reqwest::Client::new();
    reset_cell(&client, &base, secret).await?;
    let mut stl = Vec::new();
    io::write_stl(
        &mut stl,
        &mend_geometry::synth::PartKind::Die.nominal(),
        StlFormat::Binary,
        "die",
    )?;
    let form = reqwest::multipart::Form::new()
        .part(
            "nominal",
            reqwest::multipart::Part::bytes(stl).file_name("die.stl"),
        )
        .text("parameters", "{}");
    let job: serde_json::Value = client
        .post(format!("{base}/api/v1/jobs"))
        .bearer_auth(secret)
        .multipart(form)
        .send()
        .await?
        .error_for_status()?
        .json()
        .await?;
    let id = job["job"]["id"]
        .as_i64()
        .context("the created job has no id")?;

    // The job's transitions, timed, from a subscriber of its own.
    let mut monitor = connect(port, secret, &format!("job:{id}")).await?;
    let (state_tx, mut state_rx) = watch::channel(("created".to_owned(), Instant::now()));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut stop_monitor = stop_rx.clone();
    let transitions = tokio::spawn(async move {
        let mut seen = Vec::new();
        loop {
            let msg = tokio::select! {
                msg = monitor.next() => msg,
                _ = stop_monitor.changed() => break,
            };
            let Some(Ok(msg)) = msg else { break };
            let Ok(text) = msg.to_text() else { continue };
            let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else {
                continue;
            };
            if v["type"] == "job_transition" {
                let to = v["transition"]["to_state"]
                    .as_str()
                    .unwrap_or("")
                    .to_owned();
                let at = Instant::now();
                seen.push((to.clone(), at));
                state_tx.send_replace((to, at));
            }
        }
        seen
    });

    // The subscribers, connected before the load starts.
    let mut subscribers = Vec::new();
    for _ in 0..options.ws_clients {
        let mut ws = connect(port, secret, "cell,jobs,position").await?;
        let mut stop = stop_rx.clone();
        subscribers.push(tokio::spawn(async move {
            let mut seen = Subscriber {
                arrivals: Vec::with_capacity(2048),
                dropped: None,
            };
            loop {
                tokio::select! {
                    msg = ws.next() => match msg {
                        Some(Ok(tokio_tungstenite::tungstenite::Message::Close(frame))) => {
                            seen.dropped = Some(format!("closed by the daemon: {frame:?}"));
                            break;
                        }
                        Some(Ok(_)) => seen.arrivals.push(Instant::now()),
                        Some(Err(e)) => {
                            seen.dropped = Some(e.to_string());
                            break;
                        }
                        None => {
                            seen.dropped = Some("the stream ended".into());
                            break;
                        }
                    },
                    _ = stop.changed() => break,
                }
            }
            seen
        }));
    }

    client
        .post(format!("{base}/api/v1/jobs/{id}/start"))
        .bearer_auth(secret)
        .send()
        .await?
        .error_for_status()?;

    // The load: open loop, from now until the window closes.
    let (done_tx, mut done_rx) = watch::channel(false);
    let generator = {
        let (client, secret, base) = (client.clone(), secret.to_owned(), base.clone());
        let period = Duration::from_secs_f64(1.0 / options.rps);
        tokio::spawn(async move {
            let first = Instant::now();
            let mut handles = Vec::new();
            for n in 0u32.. {
                let due = first + period * n;
                tokio::select! {
                    _ = tokio::time::sleep_until(due.into()) => {}
                    _ = done_rx.changed() => break,
                }
                let path = n as usize % PATHS.len();
                let url = format!("{base}{}", PATHS[path].replace("{id}", &id.to_string()));
                let (client, secret) = (client.clone(), secret.clone());
                handles.push(tokio::spawn(async move {
                    let error = match client.get(&url).bearer_auth(&secret).send().await {
                        Ok(r) if r.status().is_success() => match r.bytes().await {
                            Ok(_) => None,
                            Err(e) => Some(format!("{url}: body: {e}")),
                        },
                        Ok(r) => Some(format!("{url}: HTTP {}", r.status())),
                        Err(e) => Some(format!("{url}: {e}")),
                    };
                    Sample {
                        due,
                        path,
                        latency_ms: due.elapsed().as_secs_f64() * 1e3,
                        error,
                    }
                }));
            }
            let mut samples = Vec::with_capacity(handles.len());
            for h in handles {
                if let Ok(s) = h.await {
                    samples.push(s);
                }
            }
            samples
        })
    };

    // The window: from running:align until the geometry steps are over.
    let scan_deadline = Instant::now() + Duration::from_secs(600);
    let window_start = loop {
        let (state, at) = state_rx.borrow_and_update().clone();
        if state == "running:align" {
            break at;
        }
        if state.starts_with("failed") || state.starts_with("aborted") {
            bail!("the job stopped at {state} before its geometry steps; see the daemon's log");
        }
        if Instant::now() > scan_deadline {
            bail!("the scan did not finish in 600 s (job is {state})");
        }
        let _ = tokio::time::timeout(Duration::from_secs(1), state_rx.changed()).await;
    };
    // A geometry step that fails (prepare: the digital twin refuses some
    // programs on simulated scans) is retried, as an operator would: the
    // retry re-runs the real step on the same scan.
    let cap = window_start + Duration::from_secs_f64(options.seconds);
    let mut retries = 0u32;
    let window_end = loop {
        let (state, at) = state_rx.borrow_and_update().clone();
        if Instant::now() >= cap {
            break cap;
        }
        let failed_geometry =
            ["failed:align", "failed:extract", "failed:prepare"].contains(&state.as_str());
        if failed_geometry {
            let r = client
                .post(format!("{base}/api/v1/jobs/{id}/retry"))
                .bearer_auth(secret)
                .send()
                .await?;
            if !r.status().is_success() {
                bail!(
                    "retry of {state} refused: {}",
                    r.text().await.unwrap_or_default()
                );
            }
            retries += 1;
        } else if !GEOMETRY.contains(&state.as_str()) {
            break at;
        }
        let _ = tokio::time::timeout(
            cap.saturating_duration_since(Instant::now()),
            state_rx.changed(),
        )
        .await;
    };
    let final_state = state_rx.borrow().0.clone();
    let _ = done_tx.send(true);
    let samples = generator.await?;
    let _ = stop_tx.send(true);
    let mut seen = Vec::new();
    for s in subscribers {
        seen.push(s.await?);
    }

    // The scan the geometry ran on.
    let detail: serde_json::Value = client
        .get(format!("{base}/api/v1/jobs/{id}"))
        .bearer_auth(secret)
        .send()
        .await?
        .json()
        .await?;
    let failures: std::collections::BTreeSet<String> = detail["transitions"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|t| t["event"] == "step_failed")
        .map(|t| format!("{}: {}", t["from_state"], t["why"].as_str().unwrap_or("")))
        .collect();
    let mut scan_points = None;
    if let Some(a) = detail["artifacts"]
        .as_array()
        .and_then(|a| a.iter().find(|a| a["kind"] == "alignment"))
    {
        let alignment: serde_json::Value = client
            .get(format!("{base}/api/v1/jobs/{id}/artifacts/{}", a["id"]))
            .bearer_auth(secret)
            .send()
            .await?
            .json()
            .await?;
        scan_points = Some((
            alignment["clean"]["input_points"].as_u64().unwrap_or(0),
            alignment["clean"]["points"].as_u64().unwrap_or(0),
            alignment["elapsed_ms"].as_f64().unwrap_or(f64::NAN),
        ));
    }
    let transitions = transitions.await?;

    Ok(report(
        options,
        &Run {
            samples,
            seen,
            window: (window_start, window_end),
            transitions,
            final_state,
            scan_points,
            retries,
            failures,
        },
    ))
}

/// Everything one run measured.
struct Run {
    samples: Vec<Sample>,
    seen: Vec<Subscriber>,
    window: (Instant, Instant),
    /// The job's states, with when each was announced.
    transitions: Vec<(String, Instant)>,
    final_state: String,
    /// Merged points, points after cleaning, the align pipeline's ms.
    scan_points: Option<(u64, u64, f64)>,
    retries: u32,
    failures: std::collections::BTreeSet<String>,
}

fn report(options: &Options, run: &Run) -> bool {
    let Run {
        samples,
        seen,
        window: (start, end),
        transitions,
        final_state,
        scan_points,
        retries,
        failures,
    } = run;
    let (start, end) = (*start, *end);
    let window_s = end.duration_since(start).as_secs_f64();
    let inside: Vec<&Sample> = samples
        .iter()
        .filter(|s| s.due >= start && s.due < end)
        .collect();
    let errors: Vec<&str> = inside.iter().filter_map(|s| s.error.as_deref()).collect();
    let mut latencies: Vec<f64> = inside
        .iter()
        .filter(|s| s.error.is_none())
        .map(|s| s.latency_ms)
        .collect();
    latencies.sort_by(f64::total_cmp);
    let p99 = percentile(&latencies, 0.99);

    println!("load benchmark (issue 6)");
    if let Some((raw, clean, align_ms)) = scan_points {
        println!(
            "scan: {raw} merged points, {clean} after cleaning; align step's pipeline {:.1} s",
            align_ms / 1e3
        );
    }
    // Runs of each step: how many, and their mean duration.
    let mut runs: Vec<(String, u32, f64)> = Vec::new();
    for w in transitions.windows(2) {
        let Some(step) = w[0].0.strip_prefix("running:") else {
            continue;
        };
        let d = w[1].1.duration_since(w[0].1).as_secs_f64();
        match runs.iter_mut().find(|r| r.0 == step) {
            Some(r) => {
                r.1 += 1;
                r.2 += d;
            }
            None => runs.push((step.to_owned(), 1, d)),
        }
    }
    let runs: Vec<String> = runs
        .iter()
        .map(|(step, n, total)| format!("{step} {n} × {:.2} s", total / f64::from(*n)))
        .collect();
    println!(
        "steps run: {} ({retries} retries of a failed geometry step)",
        runs.join(", ")
    );
    for f in failures.iter().take(3) {
        println!("  failed {f}");
    }
    // How much of the window had a geometry step running.
    let geometry_s: f64 = transitions
        .iter()
        .zip(transitions.iter().skip(1).map(|t| t.1).chain([end]))
        .filter(|((state, _), _)| state.starts_with("running:") && state != "running:scan")
        .map(|((_, from), to)| {
            let (from, to) = ((*from).max(start), to.min(end));
            to.saturating_duration_since(from).as_secs_f64()
        })
        .sum();
    println!(
        "window: {window_s:.1} s from running:align to {} ({:.0} % of it with a geometry step running); job ended the window {final_state}",
        if end < start + Duration::from_secs_f64(options.seconds) {
            "the end of the geometry steps"
        } else {
            "the --seconds cap"
        },
        100.0 * geometry_s / window_s.max(1e-9)
    );
    println!(
        "REST: {} requests in the window ({:.0}/s, open loop at {}/s), {} errors",
        inside.len(),
        inside.len() as f64 / window_s.max(1e-9),
        options.rps,
        errors.len()
    );
    for e in errors.iter().take(5) {
        println!("  error: {e}");
    }
    println!(
        "REST latency ms: p50 {:.2}, p95 {:.2}, p99 {:.2}, max {:.2} (goal p99 ≤ {})",
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.95),
        p99,
        latencies.last().copied().unwrap_or(f64::NAN),
        options.goal_p99_ms
    );
    for (i, path) in PATHS.iter().enumerate() {
        let mut l: Vec<f64> = inside
            .iter()
            .filter(|s| s.path == i && s.error.is_none())
            .map(|s| s.latency_ms)
            .collect();
        l.sort_by(f64::total_cmp);
        println!(
            "  {path}: p50 {:.2}, p99 {:.2}, max {:.2}",
            percentile(&l, 0.5),
            percentile(&l, 0.99),
            l.last().copied().unwrap_or(f64::NAN)
        );
    }

    let starved_after = Duration::from_secs_f64(options.starved_ms / 1e3);
    let mut counts = Vec::new();
    let mut starved = 0;
    let mut worst_gap = Duration::ZERO;
    for s in seen {
        let inside: Vec<Instant> = s
            .arrivals
            .iter()
            .copied()
            .filter(|t| *t >= start && *t < end)
            .collect();
        let gap = [start]
            .into_iter()
            .chain(inside.iter().copied())
            .chain([end])
            .collect::<Vec<_>>()
            .windows(2)
            .map(|w| w[1].duration_since(w[0]))
            .max()
            .unwrap_or(Duration::ZERO);
        worst_gap = worst_gap.max(gap);
        if s.dropped.is_some() || gap > starved_after {
            starved += 1;
        }
        counts.push(inside.len());
    }
    counts.sort_unstable();
    let dropped: Vec<&str> = seen.iter().filter_map(|s| s.dropped.as_deref()).collect();
    println!(
        "WebSocket: {} subscribers (cell, jobs, position); messages each in the window: min {}, median {}, max {} (status and position at 10 Hz each: {:.0} expected); longest silence {:.0} ms; {} dropped, {starved} starved (silent > {} ms or dropped)",
        seen.len(),
        counts.first().copied().unwrap_or(0),
        counts.get(counts.len() / 2).copied().unwrap_or(0),
        counts.last().copied().unwrap_or(0),
        window_s * 20.0,
        worst_gap.as_secs_f64() * 1e3,
        dropped.len(),
        options.starved_ms
    );
    for d in dropped.iter().take(3) {
        println!("  dropped: {d}");
    }
    let geometry_ran = geometry_s > 0.5 * window_s && window_s > 1.0;
    let latency_met = p99 <= options.goal_p99_ms;
    let met = (latency_met || options.latency_report_only) && errors.is_empty() && starved == 0;
    println!(
        "goal (p99 ≤ {} ms, no error, no subscriber starved): {}{}{}",
        options.goal_p99_ms,
        if met { "met" } else { "MISSED" },
        if options.latency_report_only {
            if latency_met {
                " (p99 within the goal; --latency-report-only)"
            } else {
                " (p99 over the goal, not held to it: --latency-report-only)"
            }
        } else {
            ""
        },
        if geometry_ran {
            ""
        } else {
            "; but no geometry step ran for most of the window: not a valid measurement"
        }
    );
    met && geometry_ran
}
