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

/// Creates the job once per (caller, key): its id, with 201 when this
/// request made it and 200 when an earlier one with the key did.
pub async fn create(
    state: &AppState,
    caller: &Caller,
    key: &str,
    name: &str,
    parameters: &serde_json::Value,
    nominal: &ArtifactRef,
) -> Result<(StatusCode, i64), ApiError> {
    let fingerprint = crate::artifacts::sha256_hex(
        format!("{name}\u{0}{parameters}\u{0}{}", nominal.sha256).as_bytes(),
    );
    let runner = &state.runner;
    let outcome = runner
        .store()
        .create_job_idempotent(key, &fingerprint, name, parameters, &caller.who, nominal)
        .await
        .map_err(|e| match e {
            StoreError::Duplicate { .. } => ApiError::invalid(format!(
                "Idempotency-Key `{key}` was already used for a different job request; \
                 use a new key for a new job"
            )),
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
