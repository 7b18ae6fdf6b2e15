//! Admin routes: API tokens and dashboard users. Admin role only; a token's
//! secret is shown once, at creation, and only its hash is stored.

use axum::extract::rejection::{JsonRejection, PathRejection};
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::{hash_password, new_secret, Role};
use crate::store::TokenRecord;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewToken {
    /// Who uses it, e.g. `mes-line-3`.
    pub name: String,
    /// `viewer`, `operator` or `admin`.
    pub role: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct CreatedToken {
    pub name: String,
    pub role: String,
    /// The bearer token. Shown only now; store it safely.
    pub token: String,
}

fn check_name(name: &str) -> Result<(), ApiError> {
    if name.trim().is_empty() || name.chars().count() > 100 || name.chars().any(char::is_control) {
        return Err(ApiError::invalid(
            "name must be 1 to 100 printable characters",
        ));
    }
    Ok(())
}

fn parse_role(role: &str) -> Result<Role, ApiError> {
    role.parse().map_err(|_| {
        ApiError::invalid(format!(
            "role `{role}` is not one of viewer, operator, admin"
        ))
    })
}

/// Lists API tokens (names and roles, never secrets).
#[utoipa::path(get, path = "/api/v1/admin/tokens", tag = "admin",
    responses((status = 200, body = [TokenRecord]), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody)))]
pub async fn list_tokens(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<Vec<TokenRecord>>, ApiError> {
    caller.require(Role::Admin)?;
    Ok(Json(state.runner.store().list_tokens().await?))
}

/// Creates an API token; its secret is in the answer and nowhere else.
#[utoipa::path(post, path = "/api/v1/admin/tokens", tag = "admin", request_body = NewToken,
    responses((status = 201, body = CreatedToken), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub async fn create_token(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<NewToken>, JsonRejection>,
) -> Result<(StatusCode, Json<CreatedToken>), ApiError> {
    caller.require(Role::Admin)?;
    let Json(req) = body.map_err(|e| ApiError::invalid(e.body_text()))?;
    check_name(&req.name)?;
    let role = parse_role(&req.role)?;
    let (secret, hash) = new_secret().map_err(|e| ApiError::internal(&e))?;
    state
        .runner
        .store()
        .add_token(&req.name, role.as_str(), &hash)
        .await?;
    tracing::info!(by = %caller.who, name = %req.name, role = role.as_str(), "token created");
    Ok((
        StatusCode::CREATED,
        Json(CreatedToken {
            name: req.name,
            role: role.as_str().to_owned(),
            token: secret,
        }),
    ))
}

/// Revokes an API token.
#[utoipa::path(delete, path = "/api/v1/admin/tokens/{id}", tag = "admin",
    params(("id" = i64, Path, description = "token id")),
    responses((status = 204, description = "revoked"), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn delete_token(
    State(state): State<AppState>,
    caller: Caller,
    id: Result<Path<i64>, PathRejection>,
) -> Result<StatusCode, ApiError> {
    caller.require(Role::Admin)?;
    let Path(id) = id.map_err(|_| ApiError::not_found("token ids are numbers"))?;
    if state.runner.store().delete_token(id).await? {
        tracing::info!(by = %caller.who, id, "token revoked");
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no token with id {id}")))
    }
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewUser {
    pub name: String,
    pub role: String,
    /// At least 8 characters.
    pub password: String,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct UserSummary {
    pub name: String,
    pub role: String,
    pub created_at: String,
}

/// Lists dashboard users.
#[utoipa::path(get, path = "/api/v1/admin/users", tag = "admin",
    responses((status = 200, body = [UserSummary]), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody)))]
pub async fn list_users(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<Vec<UserSummary>>, ApiError> {
    caller.require(Role::Admin)?;
    let users = state.runner.store().list_users().await?;
    Ok(Json(
        users
            .into_iter()
            .map(|(name, role, created_at)| UserSummary {
                name,
                role,
                created_at,
            })
            .collect(),
    ))
}

/// Adds a dashboard user.
#[utoipa::path(post, path = "/api/v1/admin/users", tag = "admin", request_body = NewUser,
    responses((status = 201, body = UserSummary), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 409, description = "name taken", body = ErrorBody),
        (status = 422, body = ErrorBody)))]
pub async fn create_user(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<Json<NewUser>, JsonRejection>,
) -> Result<(StatusCode, Json<UserSummary>), ApiError> {
    caller.require(Role::Admin)?;
    let Json(req) = body.map_err(|e| ApiError::invalid(e.body_text()))?;
    check_name(&req.name)?;
    let role = parse_role(&req.role)?;
    if req.password.chars().count() < 8 {
        return Err(ApiError::invalid(
            "the password needs at least 8 characters",
        ));
    }
    let password = req.password;
    let hash = tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(|e| ApiError::internal(&e))?
        .map_err(|e| ApiError::internal(&e))?;
    let store = state.runner.store();
    store.add_user(&req.name, role.as_str(), &hash).await?;
    tracing::info!(by = %caller.who, name = %req.name, role = role.as_str(), "user created");
    Ok((
        StatusCode::CREATED,
        Json(UserSummary {
            name: req.name,
            role: role.as_str().to_owned(),
            created_at: crate::store::now(),
        }),
    ))
}
