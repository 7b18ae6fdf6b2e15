//! `Idempotency-Key` on `POST /api/v1/jobs` (the IETF HTTPAPI draft
//! "The Idempotency-Key HTTP Header Field"): an MES that retries a create
//! after a timeout gets the job its first request made, never a second.
//! Keys are per caller; reusing a key for a different request (other name,
//! parameters or STL) is refused with 422 rather than answered with a job
//! that does not match.

use axum::http::{HeaderMap, StatusCode};

use super::{ApiError, AppState, Caller};
use crate::events::CellEvent;
use crate::jobs::state::ArtifactRef;
use crate::store::plant::Idempotent;
use crate::store::StoreError;

/// The request's key, checked: 1 to 255 visible ASCII characters.
pub fn key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(value) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let text = value
        .to_str()
        .ok()
        .map(str::trim)
        // The draft sends the key as a structured-field string: "abc".
        .map(|t| {
            t.strip_prefix('"')
                .and_then(|t| t.strip_suffix('"'))
                .unwrap_or(t)
        })
        .filter(|t| (1..=255).contains(&t.len()) && t.bytes().all(|b| b.is_ascii_graphic()))
        .ok_or_else(|| {
            ApiError::invalid(
                "Idempotency-Key must be 1 to 255 visible ASCII characters (a UUID is a good key)",
            )
        })?;
    Ok(Some(text.to_owned()))
}

/// The fingerprint of a create request: name, parameters and STL.
fn fingerprint(name: &str, parameters: &serde_json::Value, nominal_sha256: &str) -> String {
    crate::artifacts::sha256_hex(format!("{name}\u{0}{parameters}\u{0}{nominal_sha256}").as_bytes())
}

fn reused(key: &str) -> ApiError {
    ApiError::invalid(format!(
        "Idempotency-Key `{key}` was already used for a different job request; \
         use a new key for a new job"
    ))
}

/// 422 when `key` was used before by this caller for another request.
pub async fn refuse_reuse(
    state: &AppState,
    caller: &Caller,
    key: &str,
    name: &str,
    parameters: &serde_json::Value,
    nominal_sha256: &str,
) -> Result<(), ApiError> {
    let fingerprint = fingerprint(name, parameters, nominal_sha256);
    match state
        .runner
        .store()
        .idempotent_job(&caller.who, key, &fingerprint)
        .await
    {
        Ok(_) => Ok(()),
        Err(StoreError::Duplicate { .. }) => Err(reused(key)),
        Err(other) => Err(other.into()),
    }
}

/// Creates the job once per (caller, key).
pub async fn create(
    state: &AppState,
    caller: &Caller,
    key: &str,
    name: &str,
    parameters: &serde_json::Value,
    nominal: &ArtifactRef,
) -> Result<(StatusCode, i64), ApiError> {
    let fingerprint = fingerprint(name, parameters, &nominal.sha256);
    let runner = &state.runner;
    let outcome = runner
        .store()
        .create_job_idempotent(key, &fingerprint, name, parameters, &caller.who, nominal)
        .await
        .map_err(|e| match e {
            StoreError::Duplicate { .. } => reused(key),
            other => other.into(),
        })?;
    match outcome {
        Idempotent::Created(job) => {
            let id = job.id;
            runner.announce(CellEvent::JobCreated { job });
            Ok((StatusCode::CREATED, id))
        }
        Idempotent::Replayed(id) => {
            tracing::info!(job = id, key, by = %caller.who, "job creation replayed by Idempotency-Key");
            Ok((StatusCode::OK, id))
        }
    }
}
