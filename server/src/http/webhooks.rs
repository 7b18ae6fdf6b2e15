//! `/api/v1/webhooks`: an MES registers URLs for job events (operator or
//! admin). Deliveries are described in `crate::webhooks`.

use axum::extract::rejection::{JsonRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::Role;
use crate::store::plant::{DeliveryRecord, WebhookRecord};
use crate::webhooks::EVENT_TYPES;

/// `POST /api/v1/webhooks`.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewWebhook {
    /// Where to POST events: an `http://` or `https://` URL without
    /// credentials, on a network in `[webhooks] allowed_networks`.
    #[schema(min_length = 1, max_length = 2048)]
    pub url: String,
    /// Event types to deliver (default: `job_created`, `job_transition`).
    #[schema(max_items = 4)]
    pub events: Option<Vec<String>>,
}

/// A registered webhook with its secret (shown only here, once).
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct CreatedWebhook {
    pub webhook: WebhookRecord,
    /// Key of the `X-Mendcell-Signature-256` HMAC-SHA256 of every body.
    pub secret: String,
}

fn parse_id(raw: &str) -> Result<i64, ApiError> {
    raw.parse::<i64>()
        .map_err(|_| ApiError::not_found(format!("no webhook with id `{raw}`")))
}

/// Registers a webhook.
#[utoipa::path(post, path = "/api/v1/webhooks", tag = "webhooks", request_body = NewWebhook,
    responses((status = 201, body = CreatedWebhook), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 422, description = "bad URL or event type, a URL with credentials, or a target outside [webhooks] allowed_networks (nothing is registered)", body = ErrorBody)))]
pub async fn create_webhook(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<NewWebhook>, JsonRejection>,
) -> Result<(StatusCode, Json<CreatedWebhook>), ApiError> {
    caller.require(Role::Operator)?;
    let Json(req) = body.map_err(|e| {
        ApiError::invalid(format!(
            "{}; send JSON like {{\"url\": \"https://mes.example/hooks/cell\", \"events\": [\"job_transition\"]}}",
            e.body_text()
        ))
    })?;
    let url = crate::webhooks::check_target(&req.url, &state.settings.webhooks.allowed_networks)
        .await
        .map_err(|e| ApiError::invalid(e.to_string()))?;
    let mut events = req
        .events
        .unwrap_or_else(|| vec!["job_created".into(), "job_transition".into()]);
    events.sort();
    events.dedup();
    if events.is_empty() {
        return Err(ApiError::invalid(format!(
            "events must name at least one of {}",
            EVENT_TYPES.join(", ")
        )));
    }
    if let Some(bad) = events.iter().find(|e| !EVENT_TYPES.contains(&e.as_str())) {
        return Err(ApiError::invalid(format!(
            "`{bad}` is not an event type; use {}",
            EVENT_TYPES.join(", ")
        )));
    }
    let (secret, _) = crate::auth::new_secret().map_err(|e| ApiError::internal(&e))?;
    let webhook = state
        .runner
        .store()
        .add_webhook(url.as_str(), &events, &secret, &caller.who)
        .await?;
    tracing::info!(webhook = webhook.id, url = %webhook.url, by = %caller.who, "webhook registered");
    Ok((
        StatusCode::CREATED,
        Json(CreatedWebhook { webhook, secret }),
    ))
}

/// Lists the registered webhooks (without secrets).
#[utoipa::path(get, path = "/api/v1/webhooks", tag = "webhooks",
    responses((status = 200, body = [WebhookRecord]), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)))]
pub async fn list_webhooks(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<Vec<WebhookRecord>>, ApiError> {
    caller.require(Role::Operator)?;
    let mut hooks = state.runner.store().webhooks().await?;
    for hook in &mut hooks {
        hook.url = crate::webhooks::redact_credentials(&hook.url);
    }
    Ok(Json(hooks))
}

/// Removes a webhook; its delivery record stays.
#[utoipa::path(delete, path = "/api/v1/webhooks/{id}", tag = "webhooks",
    params(("id" = i64, Path, description = "webhook id")),
    responses((status = 204, description = "removed"), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn delete_webhook(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    caller.require(Role::Operator)?;
    let id = parse_id(&id)?;
    if state.runner.store().remove_webhook(id).await? {
        tracing::info!(webhook = id, by = %caller.who, "webhook removed");
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no webhook with id {id}")))
    }
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct DeliveriesQuery {
    /// 1 to 1000, default 100.
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
}

/// A webhook's deliveries, newest first, with every attempt.
#[utoipa::path(get, path = "/api/v1/webhooks/{id}/deliveries", tag = "webhooks",
    params(("id" = i64, Path, description = "webhook id"), DeliveriesQuery),
    responses((status = 200, body = [DeliveryRecord]), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn list_deliveries(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    query: Result<Query<DeliveriesQuery>, QueryRejection>,
) -> Result<Json<Vec<DeliveryRecord>>, ApiError> {
    caller.require(Role::Operator)?;
    let id = parse_id(&id)?;
    let Query(q) = query.map_err(|e| ApiError::invalid(e.body_text()))?;
    let limit = q.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(ApiError::invalid("limit must be 1 to 1000"));
    }
    let store = state.runner.store();
    if store.webhook(id).await?.is_none() {
        return Err(ApiError::not_found(format!("no webhook with id {id}")));
    }
    Ok(Json(store.deliveries(id, limit).await?))
}
