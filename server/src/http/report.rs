//! `GET /api/v1/jobs/{id}/report`: one job's validation table (the thesis's
//! validation of a repair: alignment error, damage density against scan
//! density, removed and deposited volume, nominal against repaired volume,
//! verification deviations, time per step), as JSON or, with
//! `?format=html`, a printable page.
//!
//! Values come from the job's JSON artifacts of kind `report` and `verify`
//! (newest first: a re-run's numbers win). Each row lists the JSON pointers
//! it reads, so the steps that write those artifacts know the names; a row
//! no artifact fills says "not measured yet".

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::Role;
use crate::store::{JobRecord, TransitionRecord};

/// Largest artifact read for the report, bytes.
const MAX_REPORT_BYTES: u64 = 8 << 20;

/// Not measured yet, in words.
pub const NOT_MEASURED: &str = "not measured yet";

/// One row of the validation table.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ValidationRow {
    /// Stable key, e.g. `alignment_rms_mm`.
    pub key: String,
    /// For people.
    pub quantity: String,
    pub unit: String,
    /// The value, when an artifact holds it.
    pub value: Option<f64>,
    /// `measured` or `not measured yet`.
    pub status: String,
    /// The artifact it came from (`name` #id).
    pub source: Option<String>,
}

/// Time spent in one step run.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct StepTime {
    pub step: String,
    /// RFC 3339.
    pub started_at: String,
    pub ended_at: Option<String>,
    /// The state the step ended in (`scanned`, `failed`, …); none while running.
    pub outcome: Option<String>,
    pub duration_s: Option<f64>,
}

/// The report.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct JobReport {
    pub job: JobRecord,
    pub validation: Vec<ValidationRow>,
    pub steps: Vec<StepTime>,
    /// Geometry timings the report artifacts carry (`timings_ms`), ms.
    #[schema(value_type = Object)]
    pub geometry_timings_ms: serde_json::Map<String, serde_json::Value>,
}

/// (key, quantity, unit, JSON pointers tried in order).
const ROWS: [(&str, &str, &str, &[&str]); 11] = [
    (
        "alignment_rms_mm",
        "Alignment error (RMS after ICP)",
        "mm",
        &["/alignment/rms_mm", "/alignment_rms_mm"],
    ),
    (
        "scan_density_per_mm2",
        "Scan density",
        "points/mm²",
        &["/damage/scan_density_per_mm2", "/scan_density_per_mm2"],
    ),
    (
        "damage_density_per_mm2",
        "Damage density",
        "points/mm²",
        &["/damage/damage_density_per_mm2", "/damage_density_per_mm2"],
    ),
    (
        "missing_volume_mm3",
        "Missing (damaged) volume",
        "mm³",
        &[
            "/damage/missing_volume_mm3",
            "/missing_volume_mm3",
            "/damage/regions/*/volume_mm3",
        ],
    ),
    (
        "removed_volume_mm3",
        "Removed volume (milling)",
        "mm³",
        &[
            "/removed_volume_mm3",
            "/machining/removed_volume_mm3",
            "/volumes/removed_mm3",
        ],
    ),
    (
        "deposited_volume_mm3",
        "Deposited volume (PTA)",
        "mm³",
        &[
            "/deposited_volume_mm3",
            "/deposition/deposited_volume_mm3",
            "/volumes/deposited_mm3",
        ],
    ),
    (
        "nominal_volume_mm3",
        "Nominal part volume",
        "mm³",
        &["/nominal_volume_mm3", "/volumes/nominal_mm3"],
    ),
    (
        "repaired_volume_mm3",
        "Repaired part volume",
        "mm³",
        &["/repaired_volume_mm3", "/volumes/repaired_mm3"],
    ),
    (
        "verify_max_deviation_mm",
        "Verification: largest deviation from nominal",
        "mm",
        &["/verification/max_deviation_mm", "/max_deviation_mm"],
    ),
    (
        "verify_mean_deviation_mm",
        "Verification: mean deviation from nominal",
        "mm",
        &["/verification/mean_deviation_mm", "/mean_deviation_mm"],
    ),
    (
        "verify_rms_deviation_mm",
        "Verification: RMS deviation from nominal",
        "mm",
        &["/verification/rms_deviation_mm", "/rms_deviation_mm"],
    ),
];

/// The number at `pointer`; `/a/*/b` sums `b` over the array `a`.
fn lookup(doc: &serde_json::Value, pointer: &str) -> Option<f64> {
    if let Some((array, field)) = pointer.split_once("/*/") {
        let items = doc.pointer(array)?.as_array()?;
        let values: Vec<f64> = items
            .iter()
            .filter_map(|i| i.pointer(&format!("/{field}"))?.as_f64())
            .collect();
        return (!values.is_empty()).then(|| values.iter().sum());
    }
    doc.pointer(pointer)?.as_f64().filter(|v| v.is_finite())
}

/// The validation rows from `docs` (newest first: (source, JSON)).
pub fn validation(docs: &[(String, serde_json::Value)]) -> Vec<ValidationRow> {
    ROWS.iter()
        .map(|(key, quantity, unit, pointers)| {
            let found = docs.iter().find_map(|(source, doc)| {
                pointers
                    .iter()
                    .find_map(|p| lookup(doc, p))
                    .map(|v| (source.clone(), v))
            });
            ValidationRow {
                key: (*key).to_owned(),
                quantity: (*quantity).to_owned(),
                unit: (*unit).to_owned(),
                status: if found.is_some() {
                    "measured"
                } else {
                    NOT_MEASURED
                }
                .to_owned(),
                value: found.as_ref().map(|(_, v)| *v),
                source: found.map(|(s, _)| s),
            }
        })
        .collect()
}

fn seconds_between(a: &str, b: &str) -> Option<f64> {
    let a = humantime::parse_rfc3339_weak(a).ok()?;
    let b = humantime::parse_rfc3339_weak(b).ok()?;
    b.duration_since(a).ok().map(|d| d.as_secs_f64())
}

/// Every step run, from the job's transitions.
pub fn step_times(transitions: &[TransitionRecord]) -> Vec<StepTime> {
    let mut out: Vec<StepTime> = Vec::new();
    for t in transitions {
        if let Some(open) = out.last_mut().filter(|s| s.ended_at.is_none()) {
            if t.from_state == format!("running:{}", open.step) {
                open.ended_at = Some(t.at.clone());
                open.outcome = Some(t.to_state.clone());
                open.duration_s = seconds_between(&open.started_at, &t.at);
            }
        }
        if let Some(step) = t.to_state.strip_prefix("running:") {
            out.push(StepTime {
                step: step.to_owned(),
                started_at: t.at.clone(),
                ended_at: None,
                outcome: None,
                duration_s: None,
            });
        }
    }
    out
}

async fn build(state: &AppState, id: i64) -> Result<JobReport, ApiError> {
    let store = state.runner.store();
    let job = store
        .job(id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job with id {id}")))?;
    let transitions = store.transitions(id).await?;
    let mut docs = Vec::new();
    for a in store.artifacts(id).await?.iter().rev() {
        if !(a.kind == "report" || a.kind == "verify")
            || a.size < 0
            || a.size as u64 > MAX_REPORT_BYTES
        {
            continue;
        }
        let artifacts = state.runner.artifacts().clone();
        let sha = a.sha256.clone();
        let bytes = tokio::task::spawn_blocking(move || artifacts.read(&sha))
            .await
            .map_err(|e| ApiError::internal(&e))?;
        match bytes {
            // Non-JSON reports (a PLY, a log) are not part of the table.
            Ok(bytes) => {
                if let Ok(doc) = serde_json::from_slice::<serde_json::Value>(&bytes) {
                    docs.push((format!("{} #{}", a.name, a.id), doc));
                }
            }
            Err(e) => tracing::warn!(job = id, artifact = a.id, "report artifact unreadable: {e}"),
        }
    }
    let geometry_timings_ms = docs
        .iter()
        .find_map(|(_, d)| d.get("timings_ms")?.as_object().cloned())
        .unwrap_or_default();
    Ok(JobReport {
        validation: validation(&docs),
        steps: step_times(&transitions),
        geometry_timings_ms,
        job,
    })
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn number(v: f64) -> String {
    if v.abs() >= 1000.0 {
        format!("{v:.1}")
    } else if v.abs() >= 1.0 {
        format!("{v:.3}")
    } else {
        format!("{v:.4}")
    }
}

/// The printable page.
pub fn html(report: &JobReport) -> String {
    let job = &report.job;
    let mut rows = String::new();
    for r in &report.validation {
        let value = match r.value {
            Some(v) => format!("{} {}", number(v), html_escape(&r.unit)),
            None => format!("<em>{NOT_MEASURED}</em>"),
        };
        rows.push_str(&format!(
            "<tr><td>{}</td><td class=\"n\">{value}</td><td class=\"src\">{}</td></tr>\n",
            html_escape(&r.quantity),
            html_escape(r.source.as_deref().unwrap_or(""))
        ));
    }
    let mut steps = String::new();
    for s in &report.steps {
        steps.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td class=\"n\">{}</td></tr>\n",
            html_escape(&s.step),
            html_escape(&s.started_at),
            html_escape(s.outcome.as_deref().unwrap_or("running")),
            s.duration_s
                .map_or_else(|| NOT_MEASURED.to_owned(), |d| format!("{d:.1} s"))
        ));
    }
    if steps.is_empty() {
        steps =
            format!("<tr><td colspan=\"4\"><em>no step has run ({NOT_MEASURED})</em></td></tr>\n");
    }
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <title>Repair report: job {id} {name}</title>\n<style>\
         body{{font:11pt sans-serif;margin:2em;color:#000}} table{{border-collapse:collapse;width:100%;margin-bottom:1.5em}}\
         th,td{{border:1px solid #888;padding:.3em .6em;text-align:left}} td.n{{text-align:right;white-space:nowrap}}\
         td.src{{color:#555;font-size:9pt}} em{{color:#777}} @media print{{body{{margin:0}}}}\
         </style></head><body>\n<h1>Repair report: job {id}</h1>\n\
         <p>{name} &middot; state <strong>{state}</strong> &middot; created {created} by {by}</p>\n\
         <h2>Validation</h2>\n<table><thead><tr><th>Quantity</th><th>Value</th><th>Source</th></tr></thead><tbody>\n{rows}</tbody></table>\n\
         <h2>Time per step</h2>\n<table><thead><tr><th>Step</th><th>Started</th><th>Outcome</th><th>Duration</th></tr></thead><tbody>\n{steps}</tbody></table>\n\
         </body></html>\n",
        id = job.id,
        name = html_escape(&job.name),
        state = html_escape(&job.state.to_string()),
        created = html_escape(&job.created_at),
        by = html_escape(&job.created_by),
    )
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ReportQuery {
    /// `json` (default) or `html` (a printable page).
    #[param(pattern = "^(json|html)$")]
    pub format: Option<String>,
}

/// The job's validation report.
#[utoipa::path(get, path = "/api/v1/jobs/{id}/report", tag = "jobs",
    params(("id" = i64, Path, description = "job id"), ReportQuery),
    responses((status = 200, body = JobReport), (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 422, description = "unknown format", body = ErrorBody)))]
pub async fn job_report(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    query: Result<Query<ReportQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    caller.require(Role::Viewer)?;
    let id = id
        .parse::<i64>()
        .map_err(|_| ApiError::not_found(format!("no job with id `{id}`")))?;
    let Query(q) = query.map_err(|e| ApiError::invalid(e.body_text()))?;
    let html_page = match q.format.as_deref() {
        None | Some("json") => false,
        Some("html") => true,
        Some(other) => {
            return Err(ApiError::invalid(format!(
                "format must be json or html, not `{other}`"
            )))
        }
    };
    let report = build(&state, id).await?;
    if html_page {
        Ok((
            [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
            html(&report),
        )
            .into_response())
    } else {
        Ok(Json(report).into_response())
    }
}
