//! Who is calling: a bearer token (`Authorization: Bearer mc_…`) or the
//! session cookie set by `POST /api/v1/login`.

use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRequestParts, State};
use axum::http::header::{AUTHORIZATION, COOKIE, SET_COOKIE};
use axum::http::request::Parts;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;

use super::{ApiError, AppState};
use crate::auth::{new_secret, secret_hash, verify_password, Role};

/// The session cookie's name.
pub const SESSION_COOKIE: &str = "mendcell_session";

/// An authenticated caller.
#[derive(Debug, Clone)]
pub struct Caller {
    /// `token:NAME` or `user:NAME`, as written in transitions.
    pub who: String,
    pub role: Role,
}

impl Caller {
    /// Fails with 403 unless the caller has at least `role`.
    pub fn require(&self, role: Role) -> Result<(), ApiError> {
        if self.role >= role {
            Ok(())
        } else {
            Err(ApiError::forbidden(format!(
                "{} has role {}; this needs {role} or higher (ask an admin for a token with that role)",
                self.who, self.role
            )))
        }
    }
}

fn cookie_value<'a>(parts: &'a Parts, name: &str) -> Option<&'a str> {
    parts
        .headers
        .get_all(COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v)
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Caller, ApiError> {
        let store = state.runner.store();
        if let Some(value) = parts.headers.get(AUTHORIZATION) {
            let token = value
                .to_str()
                .ok()
                .and_then(|v| v.strip_prefix("Bearer "))
                .ok_or_else(|| {
                    ApiError::unauthorized("the Authorization header must be `Bearer <token>`")
                })?;
            let (name, role) = store
                .token(&secret_hash(token.trim()))
                .await?
                .ok_or_else(|| {
                    ApiError::unauthorized("unknown token; create one with `mendcell token create`")
                })?;
            return caller("token", name, &role);
        }
        if let Some(session) = cookie_value(parts, SESSION_COOKIE) {
            let (name, role) = store
                .session(&secret_hash(session))
                .await?
                .ok_or_else(|| ApiError::unauthorized("the session has expired; log in again"))?;
            return caller("user", name, &role);
        }
        Err(ApiError::unauthorized(
            "authentication required: send `Authorization: Bearer <token>` or log in at POST /api/v1/login",
        ))
    }
}

fn caller(kind: &str, name: String, role: &str) -> Result<Caller, ApiError> {
    let role: Role = role.parse().map_err(|e| ApiError::internal(&e))?;
    Ok(Caller {
        who: format!("{kind}:{name}"),
        role,
    })
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
pub struct LoginRequest {
    pub name: String,
    pub password: String,
}

/// Logs a user in: sets the session cookie.
#[utoipa::path(post, path = "/api/v1/login", tag = "auth", request_body = LoginRequest,
    responses(
        (status = 200, description = "logged in; the `mendcell_session` cookie is set", body = Object),
        (status = 401, description = "wrong name or password", body = super::ErrorBody),
        (status = 422, description = "malformed request", body = super::ErrorBody)))]
pub async fn login(
    State(state): State<AppState>,
    body: Result<Json<LoginRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    let Json(req) = body.map_err(|e| ApiError::invalid(e.body_text()))?;
    let user = state.runner.store().user(&req.name).await?;
    let wrong = || ApiError::unauthorized("wrong user name or password");
    let Some(user) = user else {
        return Err(wrong());
    };
    let hash = user.password_hash.clone();
    let ok = tokio::task::spawn_blocking(move || verify_password(&req.password, &hash))
        .await
        .map_err(|e| ApiError::internal(&e))?;
    if !ok {
        return Err(wrong());
    }
    let (secret, hash) = new_secret().map_err(|e| ApiError::internal(&e))?;
    state.runner.store().add_session(&hash, &user.name).await?;
    let cookie = format!("{SESSION_COOKIE}={secret}; HttpOnly; SameSite=Strict; Path=/");
    Ok((
        [(SET_COOKIE, cookie)],
        Json(serde_json::json!({ "name": user.name, "role": user.role })),
    )
        .into_response())
}
