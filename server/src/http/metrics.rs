//! `GET /metrics`: Prometheus text exposition format 0.0.4
//! (<https://prometheus.io/docs/instrumenting/exposition_formats/>), and
//! [`Reader`], the access rule `/metrics` and `/mtconnect/*` share.
//!
//! What is measured comes from the `CellEvent` broadcast (step durations,
//! geometry stage timings, device links, the motion buffer) and from the
//! store at scrape time (jobs by state), so a scrape is always consistent
//! with the database even after a restart.

use std::collections::{BTreeMap, HashMap};
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::extract::{ConnectInfo, FromRequestParts, State};
use axum::http::header;
use axum::http::request::Parts;
use axum::response::{IntoResponse, Response};

use super::{ApiError, AppState, Caller};
use crate::auth::Role;
use crate::events::CellEvent;
use mend_cell::CellSnapshot;

/// A caller allowed to read monitoring data: a client from a trusted
/// network (`metrics.trusted_networks`) or one with a viewer token.
#[derive(Debug, Clone)]
pub struct Reader {
    /// `trusted:<ip>` or the caller's `token:NAME` / `user:NAME`.
    pub who: String,
}

/// Whether `ip` is in one of `networks` (IPv4-mapped IPv6 counts as IPv4).
pub fn is_trusted(networks: &[ipnet::IpNet], ip: IpAddr) -> bool {
    let ip = ip.to_canonical();
    networks.iter().any(|n| n.contains(&ip))
}

impl FromRequestParts<AppState> for Reader {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Reader, ApiError> {
        // The socket's peer address, never X-Forwarded-For: a header any
        // client can write must not open the door.
        let peer = parts
            .extensions
            .get::<ConnectInfo<SocketAddr>>()
            .map(|c| c.0.ip());
        if let Some(ip) = peer {
            if is_trusted(&state.plant.trusted, ip) {
                return Ok(Reader {
                    who: format!("trusted:{ip}"),
                });
            }
        }
        let caller = Caller::from_request_parts(parts, state)
            .await
            .map_err(|e| {
                ApiError::unauthorized(format!(
                    "{} (this client is not in metrics.trusted_networks)",
                    e.message
                ))
            })?;
        caller.require(Role::Viewer)?;
        Ok(Reader { who: caller.who })
    }
}

/// Bucket upper bounds of the duration histograms, seconds: geometry
/// stages take milliseconds to minutes, machining and printing hours.
const BUCKETS: [f64; 14] = [
    0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 1800.0, 3600.0, 14400.0,
];

#[derive(Debug, Clone, Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

impl Histogram {
    fn observe(&mut self, v: f64) {
        for (i, le) in BUCKETS.iter().enumerate() {
            if v <= *le {
                self.counts[i] += 1;
            }
        }
        self.count += 1;
        self.sum += v;
    }

    fn write(&self, out: &mut String, name: &str, labels: &str) {
        for (i, le) in BUCKETS.iter().enumerate() {
            out.push_str(&format!(
                "{name}_bucket{{{labels},le=\"{le}\"}} {}\n",
                self.counts[i]
            ));
        }
        out.push_str(&format!(
            "{name}_bucket{{{labels},le=\"+Inf\"}} {}\n",
            self.count
        ));
        out.push_str(&format!("{name}_sum{{{labels}}} {}\n", self.sum));
        out.push_str(&format!("{name}_count{{{labels}}} {}\n", self.count));
    }
}

/// Steps whose work is the pure geometry pipeline (DESIGN.md "The pipeline").
const GEOMETRY_STEPS: [&str; 3] = ["align", "extract", "prepare"];

#[derive(Default)]
struct Inner {
    /// (step, outcome) → durations.
    steps: BTreeMap<(String, String), Histogram>,
    /// (step, stage) → durations of geometry stages.
    stages: BTreeMap<(String, String), Histogram>,
    /// job → (step, started at), from `running:<step>` transitions.
    running: HashMap<i64, (String, std::time::SystemTime)>,
    /// job → (step, stage, first seen), from step progress.
    stage_started: HashMap<i64, (String, String, Instant)>,
    snapshot: Option<CellSnapshot>,
    faults: BTreeMap<String, u64>,
    estops: u64,
}

/// The daemon's metrics. Share it behind an `Arc`.
#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
    ws_clients: AtomicI64,
    pub webhook_ok: AtomicU64,
    pub webhook_failed_attempts: AtomicU64,
    pub webhook_given_up: AtomicU64,
}

/// Counts one WebSocket client while alive.
pub struct WsClientGuard(Arc<Metrics>);

impl Drop for WsClientGuard {
    fn drop(&mut self) {
        self.0.ws_clients.fetch_sub(1, Ordering::Relaxed);
    }
}

fn parse_time(at: &str) -> Option<std::time::SystemTime> {
    humantime::parse_rfc3339_weak(at).ok()
}

/// Escapes a label value (exposition format: backslash, quote, newline).
fn label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Metrics {
    fn with<R>(&self, f: impl FnOnce(&mut Inner) -> R) -> R {
        let mut guard = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut guard)
    }

    /// Counts a WebSocket client until the guard is dropped.
    pub fn ws_client(self: &Arc<Self>) -> WsClientGuard {
        self.ws_clients.fetch_add(1, Ordering::Relaxed);
        WsClientGuard(self.clone())
    }

    /// Takes in one event.
    pub fn observe(&self, event: &CellEvent) {
        self.with(|m| match event {
            CellEvent::JobTransition { job_id, transition } => {
                let to = transition.to_state.as_str();
                let at = parse_time(&transition.at);
                if let Some((step, started)) = m.running.remove(job_id) {
                    if let (Some(at), true) = (at, transition.from_state.starts_with("running:")) {
                        let name = to.split(':').next().unwrap_or_default();
                        // `running:scan` → `scanned` is success; a failure,
                        // pause, abort or interruption is named.
                        let outcome = match name {
                            "failed" | "paused" | "aborted" | "interrupted" => name,
                            _ => "ok",
                        };
                        let secs = at
                            .duration_since(started)
                            .map(|d| d.as_secs_f64())
                            .unwrap_or(0.0);
                        m.steps
                            .entry((step.clone(), outcome.to_owned()))
                            .or_default()
                            .observe(secs);
                    }
                }
                if let (Some(step), Some(at)) = (to.strip_prefix("running:"), at) {
                    m.running.insert(*job_id, (step.to_owned(), at));
                }
                if !to.starts_with("running:") {
                    if let Some((step, stage, started)) = m.stage_started.remove(job_id) {
                        record_stage(m, &step, &stage, started);
                    }
                }
            }
            CellEvent::StepProgress {
                job_id,
                step,
                stage,
                ..
            } => {
                if !GEOMETRY_STEPS.contains(&step.as_str()) {
                    return;
                }
                let same = m
                    .stage_started
                    .get(job_id)
                    .is_some_and(|(s, st, _)| s == step && st == stage);
                if !same {
                    if let Some((s, st, started)) = m.stage_started.remove(job_id) {
                        record_stage(m, &s, &st, started);
                    }
                    m.stage_started
                        .insert(*job_id, (step.clone(), stage.clone(), Instant::now()));
                }
            }
            CellEvent::CellStatus { snapshot } => m.snapshot = Some(snapshot.clone()),
            // The position alone is in the snapshot too.
            CellEvent::Position { .. } => {}
            CellEvent::Fault { device, .. } => *m.faults.entry(device.clone()).or_default() += 1,
            CellEvent::EStop { .. } => m.estops += 1,
            CellEvent::JobCreated { .. } => {}
        });
    }

    /// The exposition text; `jobs` is (state name, count) from the store.
    pub fn render(&self, jobs: &[(String, i64)], mtconnect: (u64, u64)) -> String {
        let mut out = String::new();
        out.push_str("# HELP mendcell_jobs Jobs of this cell by state (created, running:scan, awaiting_approval:machine, printed, …).\n");
        out.push_str("# TYPE mendcell_jobs gauge\n");
        for (state, n) in jobs {
            out.push_str(&format!(
                "mendcell_jobs{{state=\"{}\"}} {n}\n",
                label(state)
            ));
        }
        self.with(|m| {
            out.push_str("# HELP mendcell_step_duration_seconds Time from running:<step> to the next state, by outcome.\n");
            out.push_str("# TYPE mendcell_step_duration_seconds histogram\n");
            for ((step, outcome), h) in &m.steps {
                h.write(
                    &mut out,
                    "mendcell_step_duration_seconds",
                    &format!("step=\"{}\",outcome=\"{}\"", label(step), label(outcome)),
                );
            }
            out.push_str("# HELP mendcell_geometry_stage_duration_seconds Time spent in each reported stage of the geometry steps (align, extract, prepare).\n");
            out.push_str("# TYPE mendcell_geometry_stage_duration_seconds histogram\n");
            for ((step, stage), h) in &m.stages {
                h.write(
                    &mut out,
                    "mendcell_geometry_stage_duration_seconds",
                    &format!("step=\"{}\",stage=\"{}\"", label(step), label(stage)),
                );
            }
            let s = m.snapshot.clone().unwrap_or_default();
            out.push_str("# HELP mendcell_device_link_up 1 when the daemon has a link to the device.\n");
            out.push_str("# TYPE mendcell_device_link_up gauge\n");
            for (device, up) in [
                ("motion", s.motion.connected),
                ("torch", s.torch.connected),
                ("scanner", s.scanner.connected),
            ] {
                out.push_str(&format!(
                    "mendcell_device_link_up{{device=\"{device}\"}} {}\n",
                    u8::from(up)
                ));
            }
            out.push_str("# HELP mendcell_motion_buffer_fill Motion controller's streaming buffer fill, 0 (empty) to 1 (full).\n");
            out.push_str("# TYPE mendcell_motion_buffer_fill gauge\n");
            out.push_str(&format!("mendcell_motion_buffer_fill {}\n", s.motion.buffer_fill));
            out.push_str("# HELP mendcell_estop_latched 1 while the e-stop is latched.\n");
            out.push_str("# TYPE mendcell_estop_latched gauge\n");
            out.push_str(&format!("mendcell_estop_latched {}\n", u8::from(s.estop)));
            out.push_str("# HELP mendcell_arc_on 1 while the PTA arc is on.\n");
            out.push_str("# TYPE mendcell_arc_on gauge\n");
            out.push_str(&format!("mendcell_arc_on {}\n", u8::from(s.torch.arc)));
            out.push_str("# HELP mendcell_faults_total Device faults announced, by device.\n");
            out.push_str("# TYPE mendcell_faults_total counter\n");
            for (device, n) in &m.faults {
                out.push_str(&format!(
                    "mendcell_faults_total{{device=\"{}\"}} {n}\n",
                    label(device)
                ));
            }
            out.push_str("# HELP mendcell_estops_total E-stops triggered.\n");
            out.push_str("# TYPE mendcell_estops_total counter\n");
            out.push_str(&format!("mendcell_estops_total {}\n", m.estops));
        });
        out.push_str("# HELP mendcell_websocket_clients Open WebSocket event feeds.\n");
        out.push_str("# TYPE mendcell_websocket_clients gauge\n");
        out.push_str(&format!(
            "mendcell_websocket_clients {}\n",
            self.ws_clients.load(Ordering::Relaxed)
        ));
        out.push_str("# HELP mendcell_webhook_deliveries_total Webhook deliveries by result (ok, failed_attempt, given_up).\n");
        out.push_str("# TYPE mendcell_webhook_deliveries_total counter\n");
        for (result, n) in [
            ("ok", &self.webhook_ok),
            ("failed_attempt", &self.webhook_failed_attempts),
            ("given_up", &self.webhook_given_up),
        ] {
            out.push_str(&format!(
                "mendcell_webhook_deliveries_total{{result=\"{result}\"}} {}\n",
                n.load(Ordering::Relaxed)
            ));
        }
        let (filled, capacity) = mtconnect;
        out.push_str("# HELP mendcell_mtconnect_buffer_observations Observations in the MTConnect ring buffer, and its capacity.\n");
        out.push_str("# TYPE mendcell_mtconnect_buffer_observations gauge\n");
        out.push_str(&format!(
            "mendcell_mtconnect_buffer_observations {filled}\n"
        ));
        out.push_str(
            "# HELP mendcell_mtconnect_buffer_capacity Size of the MTConnect ring buffer.\n",
        );
        out.push_str("# TYPE mendcell_mtconnect_buffer_capacity gauge\n");
        out.push_str(&format!("mendcell_mtconnect_buffer_capacity {capacity}\n"));
        out
    }
}

fn record_stage(m: &mut Inner, step: &str, stage: &str, started: Instant) {
    m.stages
        .entry((step.to_owned(), stage.to_owned()))
        .or_default()
        .observe(started.elapsed().as_secs_f64());
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "cell",
    responses((status = 200, description = "Prometheus text format 0.0.4", content_type = "text/plain"),
        (status = 401, description = "not from a trusted network and no viewer token", body = super::ErrorBody)))]
pub async fn metrics(
    State(state): State<AppState>,
    reader: Result<Reader, ApiError>,
) -> Result<Response, ApiError> {
    reader?;
    let jobs = state.runner.store().count_jobs_by_state().await?;
    let seq = state.plant.mtconnect.agent.sequences();
    let body = state.plant.metrics.render(
        &jobs,
        (seq.next - seq.first, state.plant.mtconnect.buffer_size),
    );
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        body,
    )
        .into_response())
}
