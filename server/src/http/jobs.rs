//! Jobs, artifacts and the cell.

use axum::body::Body;
use axum::extract::multipart::MultipartRejection;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Multipart, Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::Role;
use crate::events::CellEvent;
use crate::jobs::{Event, State as JobState};
use crate::store::{ArtifactRecord, JobRecord, TransitionRecord};

/// One job with its history.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct JobDetail {
    pub job: JobRecord,
    /// Oldest first; the first one created the job.
    pub transitions: Vec<TransitionRecord>,
    /// Oldest first; the first one is the nominal STL.
    pub artifacts: Vec<ArtifactRecord>,
}

/// The multipart form of `POST /api/v1/jobs`.
#[allow(dead_code)]
#[derive(utoipa::ToSchema)]
pub struct CreateJobForm {
    /// The nominal CAD model, STL (ASCII or binary), mm.
    #[schema(value_type = String, format = Binary)]
    nominal: Vec<u8>,
    /// JSON object of job parameters (default `{}`): keys and ranges as
    /// `GET /api/v1/job-parameters` lists them; each replaces one
    /// config.toml value for this job.
    parameters: Option<String>,
    /// A name for people (default: the uploaded file name).
    name: Option<String>,
}

fn parse_id(raw: &str, what: &str) -> Result<i64, ApiError> {
    raw.parse::<i64>()
        .map_err(|_| ApiError::not_found(format!("no {what} with id `{raw}`")))
}

pub(super) async fn detail(state: &AppState, id: i64) -> Result<JobDetail, ApiError> {
    let store = state.runner.store();
    let job = store
        .job(id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job with id {id}")))?;
    Ok(JobDetail {
        transitions: store.transitions(id).await?,
        artifacts: store.artifacts(id).await?,
        job,
    })
}

fn multipart_error(e: axum::extract::multipart::MultipartError) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!(
            "the upload is larger than server.max_upload_mb in config.toml allows: {}",
            e.body_text()
        ))
    } else {
        ApiError::bad_request(format!(
            "cannot read the multipart upload: {}",
            e.body_text()
        ))
    }
}

/// Creates a job from an uploaded nominal STL and parameters.
#[utoipa::path(post, path = "/api/v1/jobs", tag = "jobs",
    params(("Idempotency-Key" = Option<String>, Header, pattern = "^[!-~]{1,255}$",
        description = "1 to 255 visible ASCII characters: a retry with the same key gets the same job, never a second one")),
    request_body(content = CreateJobForm, content_type = "multipart/form-data"),
    responses(
        (status = 201, description = "created", body = JobDetail),
        (status = 200, description = "the job an earlier request with this Idempotency-Key created", body = JobDetail),
        (status = 400, description = "not a multipart upload", body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 413, description = "larger than server.max_upload_mb", body = ErrorBody),
        (status = 422, description = "the STL or the parameters are invalid (the message names the parameter and its range)", body = ErrorBody)))]
pub async fn create_job(
    State(state): State<AppState>,
    caller: Caller,
    headers: axum::http::HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<(StatusCode, Json<JobDetail>), ApiError> {
    caller.require(Role::Operator)?;
    let idempotency_key = super::idempotency::key(&headers)?;
    let mut multipart = multipart.map_err(|e| {
        ApiError::bad_request(format!(
            "{}; send multipart/form-data with a `nominal` file and a `parameters` JSON field",
            e.body_text()
        ))
    })?;
    let mut nominal = None;
    let mut parameters = serde_json::json!({});
    let mut name = None;
    while let Some(field) = multipart.next_field().await.map_err(multipart_error)? {
        match field.name().unwrap_or_default() {
            "nominal" => {
                let file_name = field.file_name().unwrap_or("nominal.stl").to_owned();
                let bytes = field.bytes().await.map_err(multipart_error)?;
                nominal = Some((file_name, bytes));
            }
            "parameters" => {
                let text = field.text().await.map_err(multipart_error)?;
                parameters = serde_json::from_str(&text)
                    .map_err(|e| ApiError::invalid(format!("parameters is not valid JSON: {e}")))?;
                if !parameters.is_object() {
                    return Err(ApiError::invalid("parameters must be a JSON object"));
                }
            }
            "name" => name = Some(field.text().await.map_err(multipart_error)?),
            other => {
                return Err(ApiError::invalid(format!(
                    "unexpected form field `{other}`; expected nominal, parameters, name"
                )))
            }
        }
    }
    // Checked before anything is stored: a refused job leaves nothing behind.
    crate::executor::parameters::job_settings(&state.settings, &parameters)
        .map_err(|e| ApiError::invalid(e.to_string()))?;
    let Some((file_name, bytes)) = nominal else {
        return Err(ApiError::invalid(
            "the form has no `nominal` file (the part's STL)",
        ));
    };
    let name = name
        .filter(|n| !n.trim().is_empty())
        .unwrap_or_else(|| file_name.clone());
    if name.chars().count() > 200 {
        return Err(ApiError::invalid("name must have at most 200 characters"));
    }
    let tol = state.weld_tolerance_mm;
    let bytes = bytes.to_vec();
    let checked = {
        let file_name = file_name.clone();
        tokio::task::spawn_blocking(move || {
            let stl =
                mend_geometry::io::parse_stl(&bytes, &file_name, tol).map_err(|e| e.to_string())?;
            // The check `mendcell repair` makes of a nominal: a part must
            // bound a volume, or alignment and the cut fail much later.
            let t = stl.mesh.topology();
            if !t.is_watertight() {
                return Err(format!(
                    "{file_name}: the nominal is not a closed, consistently oriented solid \
                     ({} triangles; {} boundary, {} non-manifold, {} misoriented edges, {} degenerate triangles); \
                     repair it in CAD or raise io.stl_weld_tolerance_mm if it only has slits",
                    stl.mesh.triangles.len(),
                    t.boundary_edges,
                    t.non_manifold_edges,
                    t.misoriented_edges,
                    t.degenerate_triangles
                ));
            }
            Ok(bytes)
        })
        .await
        .map_err(|e| ApiError::internal(&e))?
    };
    let bytes =
        checked.map_err(|msg| ApiError::invalid(format!("the nominal STL is not valid: {msg}")))?;
    let runner = &state.runner;
    if let Some(key) = &idempotency_key {
        // A key reused for another request is refused before the blob is
        // written, so a refused request leaves nothing on disk.
        super::idempotency::refuse_reuse(
            &state,
            &caller,
            key,
            &name,
            &parameters,
            &crate::artifacts::sha256_hex(&bytes),
        )
        .await?;
    }
    let nominal = runner
        .artifacts()
        .put_async("nominal".into(), "nominal.stl".into(), bytes)
        .await
        .map_err(|e| ApiError::internal(&e))?;
    if let Some(key) = idempotency_key {
        let (status, id) =
            super::idempotency::create(&state, &caller, &key, &name, &parameters, &nominal).await?;
        return Ok((status, Json(detail(&state, id).await?)));
    }
    let (job, _) = runner
        .store()
        .create_job(&name, &parameters, &caller.who, &nominal)
        .await?;
    runner.announce(CellEvent::JobCreated { job: job.clone() });
    Ok((StatusCode::CREATED, Json(detail(&state, job.id).await?)))
}

/// The parameters a job may carry, with their units, ranges and the value
/// config.toml gives each (what a job without it runs with).
#[utoipa::path(get, path = "/api/v1/job-parameters", tag = "jobs",
    responses((status = 200, body = [crate::executor::parameters::JobParameterDefault]),
        (status = 401, body = ErrorBody)))]
pub async fn job_parameters(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<Vec<crate::executor::parameters::JobParameterDefault>>, ApiError> {
    caller.require(Role::Viewer)?;
    Ok(Json(crate::executor::parameters::defaults(&state.settings)))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListQuery {
    /// A state name (`running`, `failed`, …); a full state (`running:scan`)
    /// is accepted too.
    #[param(
        pattern = "^(created|running|scanned|aligned|extracted|prepared|machined|printed|awaiting_approval|paused|failed|aborted|interrupted)$"
    )]
    pub state: Option<String>,
    /// 1 to 1000, default 100.
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    /// Default 0.
    #[param(minimum = 0)]
    pub offset: Option<i64>,
}

const STATE_NAMES: [&str; 13] = [
    "created",
    "running",
    "scanned",
    "aligned",
    "extracted",
    "prepared",
    "machined",
    "printed",
    "awaiting_approval",
    "paused",
    "failed",
    "aborted",
    "interrupted",
];

/// Lists jobs, newest first.
#[utoipa::path(get, path = "/api/v1/jobs", tag = "jobs", params(ListQuery),
    responses((status = 200, body = [JobRecord]), (status = 401, body = ErrorBody),
        (status = 422, description = "bad filter", body = ErrorBody)))]
pub async fn list_jobs(
    State(state): State<AppState>,
    caller: Caller,
    query: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Json<Vec<JobRecord>>, ApiError> {
    caller.require(Role::Viewer)?;
    let Query(q) = query.map_err(|e| ApiError::invalid(e.body_text()))?;
    if let Some(s) = &q.state {
        if !STATE_NAMES.contains(&s.as_str()) && s.parse::<JobState>().is_err() {
            return Err(ApiError::invalid(format!(
                "`{s}` is not a job state; use one of {}",
                STATE_NAMES.join(", ")
            )));
        }
    }
    let limit = q.limit.unwrap_or(100);
    let offset = q.offset.unwrap_or(0);
    if !(1..=1000).contains(&limit) || offset < 0 {
        return Err(ApiError::invalid(
            "limit must be 1 to 1000 and offset 0 or more",
        ));
    }
    Ok(Json(
        state
            .runner
            .store()
            .list_jobs(q.state.as_deref(), limit, offset)
            .await?,
    ))
}

/// One job with its transitions and artifacts.
#[utoipa::path(get, path = "/api/v1/jobs/{id}", tag = "jobs",
    params(("id" = i64, Path, description = "job id")),
    responses((status = 200, body = JobDetail), (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody)))]
pub async fn get_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<JobDetail>, ApiError> {
    caller.require(Role::Viewer)?;
    let id = parse_id(&id, "job")?;
    Ok(Json(detail(&state, id).await?))
}

/// Optional body of an action.
#[derive(Debug, Default, Deserialize, utoipa::ToSchema)]
pub struct ActionRequest {
    /// Why, for the record.
    pub why: Option<String>,
}

/// Applies an operator action: start, approve, pause, resume, abort, retry.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/{action}", tag = "jobs",
    params(("id" = i64, Path, description = "job id"),
        ("action" = String, Path, description = "start, approve, pause, resume, abort or retry")),
    request_body(content = Option<ActionRequest>, content_type = "application/json"),
    responses((status = 200, description = "applied", body = JobDetail),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, description = "unknown job or action", body = ErrorBody),
        (status = 409, description = "the job's state does not allow the action, the cell's e-stop is latched, or another job holds the cell (code `cell_held`, naming it)", body = ErrorBody),
        (status = 422, description = "the body is not JSON like {\"why\": \"...\"}", body = ErrorBody)))]
pub async fn job_action(
    State(state): State<AppState>,
    caller: Caller,
    Path((id, action)): Path<(String, String)>,
    body: axum::body::Bytes,
) -> Result<Json<JobDetail>, ApiError> {
    let id = parse_id(&id, "job")?;
    let event = match action.as_str() {
        "start" => Event::Start,
        "approve" => Event::Approve {
            by: caller.who.clone(),
        },
        "pause" => Event::Pause,
        "resume" => Event::Resume,
        "abort" => Event::Abort,
        "retry" => Event::Retry,
        other => {
            return Err(ApiError::not_found(format!(
                "no action `{other}`; use start, approve, pause, resume, abort or retry"
            )))
        }
    };
    caller.require(Role::Operator)?;
    let req: ActionRequest = if body.is_empty() {
        ActionRequest::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| {
            ApiError::invalid(format!(
                "the body must be JSON like {{\"why\": \"...\"}}: {e}"
            ))
        })?
    };
    if matches!(event, Event::Start | Event::Resume | Event::Retry) {
        if let Some(cell) = &state.cell {
            if cell.snapshot().borrow().estop {
                return Err(ApiError::conflict(format!(
                    "the cell's e-stop is latched: nothing can {action} until an operator resets it \
                     (POST /api/v1/cell/reset or the dashboard's Reset button)"
                )));
            }
        }
    }
    let why = req.why.unwrap_or_else(|| format!("{action} requested"));
    state.runner.apply(id, event, &caller.who, &why).await?;
    Ok(Json(detail(&state, id).await?))
}

/// Downloads an artifact (streamed, with its content type).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/artifacts/{artifact_id}", tag = "jobs",
    params(("id" = i64, Path, description = "job id"), ("artifact_id" = i64, Path, description = "artifact id")),
    responses((status = 200, description = "the file", content_type = "application/octet-stream"),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn download_artifact(
    State(state): State<AppState>,
    caller: Caller,
    Path((id, artifact_id)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    caller.require(Role::Viewer)?;
    let id = parse_id(&id, "job")?;
    let artifact_id = parse_id(&artifact_id, "artifact")?;
    let record = state
        .runner
        .store()
        .artifact(id, artifact_id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("job {id} has no artifact {artifact_id}")))?;
    let path = state
        .runner
        .artifacts()
        .path_of(&record.sha256)
        .map_err(|e| ApiError::internal(&e))?;
    let file = tokio::fs::File::open(&path).await.map_err(|e| {
        ApiError::internal(&format!(
            "artifact {artifact_id} is missing from {}: {e}",
            path.display()
        ))
    })?;
    let body = Body::from_stream(tokio_util::io::ReaderStream::new(file));
    Ok((
        [
            (header::CONTENT_TYPE, record.content_type.clone()),
            (header::CONTENT_LENGTH, record.size.to_string()),
            (
                header::CONTENT_DISPOSITION,
                // The name is validated: letters, digits, '.', '_', '-'.
                format!("attachment; filename=\"{}\"", record.name),
            ),
            (header::ETAG, format!("\"{}\"", record.sha256)),
        ],
        body,
    )
        .into_response())
}

/// The cell right now.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct CellStatus {
    /// Jobs with a step running.
    pub running_jobs: Vec<i64>,
    /// The snapshot's `kind` (`sim`, `sim-process`, `hardware`, `mixed`),
    /// or `none` when the daemon runs without a cell.
    pub hardware: String,
    /// The devices' latest status (all defaults when there is no cell).
    pub snapshot: mend_cell::CellSnapshot,
}

/// Cell status.
#[utoipa::path(get, path = "/api/v1/cell/status", tag = "cell",
    responses((status = 200, body = CellStatus), (status = 401, body = ErrorBody)))]
pub async fn cell_status(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<CellStatus>, ApiError> {
    caller.require(Role::Viewer)?;
    let (hardware, snapshot) = match &state.cell {
        Some(cell) => {
            let snapshot = cell.snapshot().borrow().clone();
            (snapshot.kind.clone(), snapshot)
        }
        None => ("none".to_owned(), mend_cell::CellSnapshot::default()),
    };
    Ok(Json(CellStatus {
        running_jobs: state.runner.running_jobs().await,
        hardware,
        snapshot,
    }))
}

/// Resets a latched e-stop (after an e-stop, a fault or a restart the cell
/// stays stopped until an operator resets it). Operator role.
#[utoipa::path(post, path = "/api/v1/cell/reset", tag = "cell",
    responses((status = 200, body = CellStatus), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody),
        (status = 409, description = "the cell cannot be reset (a device is down or in alarm)", body = ErrorBody)))]
pub async fn cell_reset(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<CellStatus>, ApiError> {
    caller.require(Role::Operator)?;
    let Some(cell) = state.cell.clone() else {
        return Err(ApiError::conflict(
            "this daemon runs without a cell; nothing to reset",
        ));
    };
    cell.cell()
        .reset(&caller.who)
        .await
        .map_err(|e| ApiError::conflict(format!("the cell cannot be reset: {e}")))?;
    cell_status(State(state), caller).await
}

/// What an e-stop did.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct EStopResult {
    /// Jobs that were running and are now aborted.
    pub aborted: Vec<i64>,
}

/// E-stop: stops motion and the arc, aborts running jobs. Any role.
#[utoipa::path(post, path = "/api/v1/cell/estop", tag = "cell",
    responses((status = 200, body = EStopResult), (status = 401, body = ErrorBody)))]
pub async fn estop(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<EStopResult>, ApiError> {
    caller.require(Role::Viewer)?;
    let aborted = state.runner.estop(&caller.who).await?;
    Ok(Json(EStopResult { aborted }))
}
