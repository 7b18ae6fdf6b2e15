//! The HTTP API under `/api/v1`: REST, the WebSocket event feed and the
//! OpenAPI document. Handlers parse and check input, call the runner or the
//! store, and answer JSON; every error has the shape
//! `{"error": {"code": "...", "message": "..."}}`.

mod admin;
pub mod auth;
mod calibration;
pub mod conn;
mod display;
mod error;
mod events;
mod fleet;
mod idempotency;
mod jobs;
pub mod metrics;
pub mod mtconnect;
pub mod openapi;
mod report;
pub mod web;
mod webhooks;

use std::sync::Arc;

use axum::extract::DefaultBodyLimit;
use axum::routing::{delete, get, post, MethodRouter};
use axum::{Json, Router};
use tokio::sync::{broadcast, watch};

pub use auth::Caller;
pub use error::{ApiError, ErrorBody};

use crate::events::CellEvent;
use crate::runner::Runner;

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    pub runner: Runner,
    pub events: broadcast::Sender<CellEvent>,
    /// Flips to `true` when the daemon stops: WebSocket feeds close.
    pub stopping: watch::Receiver<bool>,
    /// STL weld tolerance for validating uploads, mm.
    pub weld_tolerance_mm: f64,
    pub max_upload_bytes: usize,
    pub cors_origins: Arc<Vec<String>>,
    /// MTConnect agent, metrics, webhooks.
    pub plant: crate::plant::Plant,
    /// The cell's devices, when the daemon runs one (`mendcell serve` does;
    /// API tests with a scripted executor do not).
    pub cell: Option<Arc<mend_cell::runtime::CellRuntime>>,
    /// The configuration the daemon started with (file, defaults and
    /// command-line overrides), for `GET /api/v1/admin/config`.
    pub settings: Arc<crate::config::Settings>,
    /// Failed logins and the waits they earned.
    pub logins: Arc<auth::LoginGuard>,
}

/// Every route: method, path, handler. The router is built from this table
/// and a test checks that each entry is in the OpenAPI document.
fn route_table() -> Vec<(&'static str, &'static str, MethodRouter<AppState>)> {
    vec![
        ("GET", "/healthz", get(healthz)),
        ("GET", "/api/v1/openapi.json", get(openapi_json)),
        ("POST", "/api/v1/login", post(auth::login)),
        ("POST", "/api/v1/logout", post(auth::logout)),
        ("GET", "/api/v1/jobs", get(jobs::list_jobs)),
        ("POST", "/api/v1/jobs", post(jobs::create_job)),
        ("GET", "/api/v1/job-parameters", get(jobs::job_parameters)),
        ("GET", "/api/v1/jobs/{id}", get(jobs::get_job)),
        ("POST", "/api/v1/jobs/{id}/{action}", post(jobs::job_action)),
        (
            "GET",
            "/api/v1/jobs/{id}/artifacts/{artifact_id}",
            get(jobs::download_artifact),
        ),
        ("GET", "/api/v1/cell/status", get(jobs::cell_status)),
        ("POST", "/api/v1/cell/estop", post(jobs::estop)),
        ("POST", "/api/v1/cell/reset", post(jobs::cell_reset)),
        (
            "GET",
            "/api/v1/cell/calibration",
            get(calibration::get_calibration),
        ),
        (
            "POST",
            "/api/v1/cell/calibration",
            post(calibration::post_calibration),
        ),
        ("GET", "/api/v1/events", get(events::events)),
        ("GET", "/api/v1/admin/tokens", get(admin::list_tokens)),
        ("POST", "/api/v1/admin/tokens", post(admin::create_token)),
        (
            "DELETE",
            "/api/v1/admin/tokens/{id}",
            axum::routing::delete(admin::delete_token),
        ),
        ("GET", "/api/v1/admin/users", get(admin::list_users)),
        ("POST", "/api/v1/admin/users", post(admin::create_user)),
        (
            "DELETE",
            "/api/v1/admin/users/{name}",
            delete(admin::delete_user),
        ),
        (
            "PUT",
            "/api/v1/admin/users/{name}/password",
            axum::routing::put(admin::set_password),
        ),
        ("GET", "/api/v1/admin/config", get(admin::get_config)),
        (
            "POST",
            "/api/v1/admin/config/check",
            post(admin::check_config),
        ),
        ("GET", "/api/v1/jobs/{id}/report", get(report::job_report)),
        ("GET", "/api/v1/webhooks", get(webhooks::list_webhooks)),
        ("POST", "/api/v1/webhooks", post(webhooks::create_webhook)),
        (
            "DELETE",
            "/api/v1/webhooks/{id}",
            delete(webhooks::delete_webhook),
        ),
        (
            "GET",
            "/api/v1/webhooks/{id}/deliveries",
            get(webhooks::list_deliveries),
        ),
        ("GET", "/api/v1/fleet/jobs", get(fleet::fleet_jobs)),
        ("GET", "/metrics", get(metrics::metrics)),
        ("GET", "/mtconnect", get(mtconnect::root)),
        ("GET", "/mtconnect/probe", get(mtconnect::probe)),
        ("GET", "/mtconnect/current", get(mtconnect::current)),
        ("GET", "/mtconnect/sample", get(mtconnect::sample)),
        ("GET", "/mtconnect/assets", get(mtconnect::assets)),
        (
            "GET",
            "/mtconnect/{device}/probe",
            get(mtconnect::device_probe),
        ),
        (
            "GET",
            "/mtconnect/{device}/current",
            get(mtconnect::device_current),
        ),
        (
            "GET",
            "/mtconnect/{device}/sample",
            get(mtconnect::device_sample),
        ),
        ("GET", "/", get(web::index)),
        ("GET", "/assets/{*path}", get(web::asset)),
        (
            "GET",
            "/api/v1/jobs/{id}/artifacts/{artifact_id}/display",
            get(display::display_artifact),
        ),
    ]
}

/// (method, path) of every route, the path as OpenAPI writes it (a
/// wildcard segment `{*path}` is the parameter `{path}`).
pub fn routes() -> Vec<(&'static str, String)> {
    route_table()
        .into_iter()
        .map(|(m, p, _)| (m, p.replace("{*", "{")))
        .collect()
}

/// The application's router.
pub fn router(state: AppState) -> Router {
    let mut router = Router::new();
    for (_, path, handler) in route_table() {
        router = router.route(path, handler);
    }
    let limits = &state.settings.http;
    let mut router = router
        .fallback(|| async { ApiError::not_found("no such route; see /api/v1/openapi.json") })
        .layer(DefaultBodyLimit::max(state.max_upload_bytes))
        // A body that trickles in slower than this fails its read (the
        // handler answers 400), and a handler that has not answered in
        // time answers 408: a slow client cannot hold a request open.
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
            std::time::Duration::from_millis(limits.body_read_timeout_ms),
        ))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            axum::http::StatusCode::REQUEST_TIMEOUT,
            std::time::Duration::from_millis(limits.request_timeout_ms),
        ));
    if !state.cors_origins.is_empty() {
        let origins: Vec<axum::http::HeaderValue> = state
            .cors_origins
            .iter()
            .filter_map(|o| o.parse().ok())
            .collect();
        router = router.layer(
            tower_http::cors::CorsLayer::new()
                .allow_origin(origins)
                .allow_methods([axum::http::Method::GET, axum::http::Method::POST])
                .allow_headers([
                    axum::http::header::AUTHORIZATION,
                    axum::http::header::CONTENT_TYPE,
                ]),
        );
    }
    router.with_state(state)
}

/// Liveness: answers without authentication.
#[utoipa::path(get, path = "/healthz", tag = "cell", security(()),
    responses((status = 200, description = "the daemon is up", body = Object)))]
pub async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok", "version": env!("CARGO_PKG_VERSION") }))
}

/// This document.
#[utoipa::path(get, path = "/api/v1/openapi.json", tag = "cell", security(()),
    responses((status = 200, description = "the OpenAPI 3 document", body = Object)))]
pub async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(openapi::document())
}
