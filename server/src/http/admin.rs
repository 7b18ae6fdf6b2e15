//! Admin routes: API tokens, dashboard users and the configuration. Admin
//! role only; a token's secret is shown once, at creation, and only its hash
//! is stored.
//!
//! The configuration is read-only over the API. config.toml is the one
//! configuration file, documented in place and deployed with the cell; the
//! daemon copies its values into the drivers, the interlocks and the
//! planners when it starts, so a value changed under a running daemon would
//! leave half of it on the old one (and motion limits or arc interlocks
//! changed under a running job are a hazard). An admin reads the effective
//! configuration (`GET /api/v1/admin/config`), checks a candidate file
//! against it (`POST /api/v1/admin/config/check`: the same validation as at
//! start-up, and which keys would change), then edits the file and restarts
//! the daemon: every change needs a restart.

use axum::extract::rejection::{JsonRejection, PathRejection, StringRejection};
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::{hash_password, new_secret, Role, PASSWORD_CHARS};
use crate::store::TokenRecord;

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewToken {
    /// Who uses it, e.g. `mes-line-3`.
    #[schema(
        min_length = 1,
        max_length = 100,
        pattern = "^[^\\u0000-\\u001f\\u007f-\\u009f]*[^\\s\\u0000-\\u001f\\u007f-\\u009f][^\\u0000-\\u001f\\u007f-\\u009f]*$"
    )]
    pub name: String,
    /// `viewer`, `operator` or `admin`.
    #[schema(pattern = "^(viewer|operator|admin)$")]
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
    #[schema(
        min_length = 1,
        max_length = 100,
        pattern = "^[^\\u0000-\\u001f\\u007f-\\u009f]*[^\\s\\u0000-\\u001f\\u007f-\\u009f][^\\u0000-\\u001f\\u007f-\\u009f]*$"
    )]
    pub name: String,
    /// `viewer`, `operator` or `admin`.
    #[schema(pattern = "^(viewer|operator|admin)$")]
    pub role: String,
    /// 8 to 1024 characters.
    #[schema(min_length = 8, max_length = 1024)]
    pub password: String,
}

/// `PUT /api/v1/admin/users/{name}/password`.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewPassword {
    /// 8 to 1024 characters.
    #[schema(min_length = 8, max_length = 1024)]
    pub password: String,
}

/// The argon2 hash of a password of allowed length (422 otherwise).
async fn hash_checked(password: String) -> Result<String, ApiError> {
    let (min, max) = PASSWORD_CHARS;
    if !(min..=max).contains(&password.chars().count()) {
        return Err(ApiError::invalid(format!(
            "the password needs {min} to {max} characters"
        )));
    }
    tokio::task::spawn_blocking(move || hash_password(&password))
        .await
        .map_err(|e| ApiError::internal(&e))?
        .map_err(|e| ApiError::internal(&e))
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
    let hash = hash_checked(req.password).await?;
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

/// Removes a dashboard user and ends their sessions. Their name stays in
/// the transitions they wrote.
#[utoipa::path(delete, path = "/api/v1/admin/users/{name}", tag = "admin",
    params(("name" = String, Path, description = "user name")),
    responses((status = 204, description = "removed"), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn delete_user(
    State(state): State<AppState>,
    caller: Caller,
    name: Result<Path<String>, PathRejection>,
) -> Result<StatusCode, ApiError> {
    caller.require(Role::Admin)?;
    let Path(name) = name.map_err(|e| ApiError::not_found(e.body_text()))?;
    if state.runner.store().remove_user(&name).await? {
        tracing::info!(by = %caller.who, name = %name, "user removed");
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no user named `{name}`")))
    }
}

/// Sets a dashboard user's password and ends their sessions.
#[utoipa::path(put, path = "/api/v1/admin/users/{name}/password", tag = "admin",
    params(("name" = String, Path, description = "user name")),
    request_body = NewPassword,
    responses((status = 204, description = "changed; the user's sessions ended"),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub async fn set_password(
    State(state): State<AppState>,
    caller: Caller,
    name: Result<Path<String>, PathRejection>,
    body: Result<Json<NewPassword>, JsonRejection>,
) -> Result<StatusCode, ApiError> {
    caller.require(Role::Admin)?;
    let Path(name) = name.map_err(|e| ApiError::not_found(e.body_text()))?;
    let Json(req) = body.map_err(|e| ApiError::invalid(e.body_text()))?;
    let hash = hash_checked(req.password).await?;
    if state.runner.store().set_password(&name, &hash).await? {
        tracing::info!(by = %caller.who, name = %name, "password changed");
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!("no user named `{name}`")))
    }
}

/// What replaces a secret in the configuration the API shows.
pub const REDACTED: &str = "<redacted>";

/// How a configuration change is applied, in the answers of both config routes.
const HOW_TO_APPLY: &str = "read-only over the API: edit config.toml (or the file in \
MENDCELL_CONFIG / --config), check it with POST /api/v1/admin/config/check, then restart \
the daemon (systemctl restart mendcell); every key takes effect only at start-up, and \
--bind / --data-dir on the command line override server.bind / server.data_dir";

/// The configuration in effect.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ConfigView {
    /// Every section and key of config.toml with the value in effect: the
    /// file's, a command-line override's, or the documented default.
    #[schema(value_type = Object)]
    pub config: serde_json::Value,
    /// Dotted keys whose secret (a password, or a URL's password) was
    /// replaced by `<redacted>`.
    pub redacted: Vec<String>,
    /// Always true: nothing changes without a restart.
    pub restart_required_for_changes: bool,
    pub how_to_apply: String,
}

/// One key a candidate configuration changes.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ConfigChange {
    /// Dotted key, e.g. `motion.rapid_mm_per_min`.
    pub key: String,
    /// In effect now (secrets redacted; absent: no such value now).
    #[schema(value_type = Value)]
    pub running: serde_json::Value,
    /// In the candidate (secrets redacted).
    #[schema(value_type = Value)]
    pub candidate: serde_json::Value,
}

/// A candidate configuration that passed the start-up validation.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ConfigCheck {
    pub valid: bool,
    /// Keys whose value differs from the running configuration, in order.
    pub changed: Vec<ConfigChange>,
    /// True when anything changed: the daemon must be restarted with the
    /// new file for it to take effect.
    pub restart_required: bool,
    pub how_to_apply: String,
}

/// The configuration as JSON, unredacted (never answered as is).
fn config_json(settings: &crate::config::Settings) -> Result<serde_json::Value, ApiError> {
    serde_json::to_value(settings).map_err(|e| {
        ApiError::internal(&format!(
            "the configuration cannot be shown as JSON ({e}); is server.data_dir valid UTF-8?"
        ))
    })
}

/// Whether a key names a secret by itself (whatever its value).
fn is_secret_key(key: &str) -> bool {
    let key = key.to_ascii_lowercase();
    [
        "password",
        "passwd",
        "secret",
        "token",
        "api_key",
        "apikey",
        "private_key",
    ]
    .iter()
    .any(|s| key.contains(s))
}

/// `url` with its password (userinfo `user:PASSWORD@`, or a `password=` /
/// `sslpassword=` query parameter, as PostgreSQL URLs allow) replaced by
/// [`REDACTED`]; `None` when it carries none.
fn redact_url(url: &str) -> Option<String> {
    let scheme_end = url.find("://")? + 3;
    let rest = &url[scheme_end..];
    let authority_end = rest.find(['/', '?', '#']).unwrap_or(rest.len());
    let authority = &rest[..authority_end];
    let mut out = url[..scheme_end].to_owned();
    let mut changed = false;
    match authority.rfind('@') {
        Some(at) => {
            let userinfo = &authority[..at];
            match userinfo.find(':') {
                Some(colon) => {
                    out.push_str(&userinfo[..colon]);
                    out.push(':');
                    out.push_str(REDACTED);
                    changed = true;
                }
                None => out.push_str(userinfo),
            }
            out.push_str(&authority[at..]);
        }
        None => out.push_str(authority),
    }
    let tail = &rest[authority_end..];
    let (before_fragment, fragment) = tail.split_at(tail.find('#').unwrap_or(tail.len()));
    match before_fragment.split_once('?') {
        Some((path, query)) => {
            out.push_str(path);
            out.push('?');
            let pairs: Vec<String> = query
                .split('&')
                .map(|pair| match pair.split_once('=') {
                    Some((name, _)) if is_secret_key(name) => {
                        changed = true;
                        format!("{name}={REDACTED}")
                    }
                    _ => pair.to_owned(),
                })
                .collect();
            out.push_str(&pairs.join("&"));
        }
        None => out.push_str(before_fragment),
    }
    out.push_str(fragment);
    changed.then_some(out)
}

/// Replaces every secret in `value` by [`REDACTED`]: values of keys that
/// name a secret, and passwords inside URLs. Records the dotted keys.
fn redact(value: &mut serde_json::Value, key: &str, redacted: &mut Vec<String>) {
    use serde_json::Value;
    match value {
        Value::Object(map) => {
            for (name, v) in map.iter_mut() {
                let dotted = if key.is_empty() {
                    name.clone()
                } else {
                    format!("{key}.{name}")
                };
                let empty = v.is_null() || v.as_str() == Some("");
                if is_secret_key(name) && !empty {
                    *v = Value::String(REDACTED.to_owned());
                    redacted.push(dotted);
                } else {
                    redact(v, &dotted, redacted);
                }
            }
        }
        Value::Array(items) => {
            for (i, v) in items.iter_mut().enumerate() {
                redact(v, &format!("{key}[{i}]"), redacted);
            }
        }
        Value::String(s) => {
            if let Some(clean) = redact_url(s) {
                *s = clean;
                redacted.push(key.to_owned());
            }
        }
        _ => {}
    }
}

/// Leaves of `running` and `candidate` (dotted keys; arrays compared whole)
/// that differ, in key order.
fn changed_keys(
    running: &serde_json::Value,
    candidate: &serde_json::Value,
    key: &str,
    out: &mut Vec<ConfigChange>,
) {
    use serde_json::Value;
    match (running, candidate) {
        (Value::Object(a), Value::Object(b)) => {
            let mut names: Vec<&String> = a.keys().chain(b.keys()).collect();
            names.sort();
            names.dedup();
            for name in names {
                let dotted = if key.is_empty() {
                    name.clone()
                } else {
                    format!("{key}.{name}")
                };
                let missing = Value::Null;
                changed_keys(
                    a.get(name).unwrap_or(&missing),
                    b.get(name).unwrap_or(&missing),
                    &dotted,
                    out,
                );
            }
        }
        (a, b) if a != b => {
            // Redacted per value: a changed password shows as a change of
            // `<redacted>` to `<redacted>`, never as itself.
            let mut pair = serde_json::json!({ "v": [a, b] });
            redact(&mut pair, key, &mut Vec::new());
            let last = key.rsplit('.').next().unwrap_or(key);
            let (running, candidate) = if is_secret_key(last) {
                (Value::from(REDACTED), Value::from(REDACTED))
            } else {
                (pair["v"][0].take(), pair["v"][1].take())
            };
            out.push(ConfigChange {
                key: key.to_owned(),
                running,
                candidate,
            });
        }
        _ => {}
    }
}

/// The configuration in effect (file, documented defaults and command-line
/// overrides), secrets redacted. Read-only: see `how_to_apply`.
#[utoipa::path(get, path = "/api/v1/admin/config", tag = "admin",
    responses((status = 200, body = ConfigView), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody)))]
pub async fn get_config(
    State(state): State<AppState>,
    caller: Caller,
) -> Result<Json<ConfigView>, ApiError> {
    caller.require(Role::Admin)?;
    let mut config = config_json(&state.settings)?;
    let mut redacted = Vec::new();
    redact(&mut config, "", &mut redacted);
    Ok(Json(ConfigView {
        config,
        redacted,
        restart_required_for_changes: true,
        how_to_apply: HOW_TO_APPLY.to_owned(),
    }))
}

/// Checks a candidate config.toml (the request body, TOML text) with the
/// validation the daemon runs at start-up, and lists the keys it would
/// change. Changes nothing: a valid file takes effect at the next start.
#[utoipa::path(post, path = "/api/v1/admin/config/check", tag = "admin",
    request_body(content = Option<String>, content_type = "text/plain",
        description = "a complete config.toml as text (sent with any content type, e.g. application/toml); missing keys, or no body, mean the documented defaults"),
    responses((status = 200, body = ConfigCheck), (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 422, description = "not valid TOML, an unknown key, or a value out of range", body = ErrorBody)))]
pub async fn check_config(
    State(state): State<AppState>,
    caller: Caller,
    body: Result<String, StringRejection>,
) -> Result<Json<ConfigCheck>, ApiError> {
    caller.require(Role::Admin)?;
    let text = body.map_err(|e| {
        ApiError::bad_request(format!("{}; send config.toml as UTF-8 text", e.body_text()))
    })?;
    let candidate =
        crate::config::Settings::from_toml(&text, std::path::Path::new("(request body)"))
            .map_err(|e| ApiError::invalid(e.to_string()))?;
    let mut changed = Vec::new();
    changed_keys(
        &config_json(&state.settings)?,
        &config_json(&candidate)?,
        "",
        &mut changed,
    );
    tracing::info!(by = %caller.who, changed = changed.len(), "candidate configuration checked");
    Ok(Json(ConfigCheck {
        valid: true,
        restart_required: !changed.is_empty(),
        changed,
        how_to_apply: HOW_TO_APPLY.to_owned(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn url_passwords_are_redacted_and_the_rest_kept() {
        assert_eq!(
            redact_url("postgres://mendcell:s3cr3t@db.lan:5432/mendcell").as_deref(),
            Some("postgres://mendcell:<redacted>@db.lan:5432/mendcell")
        );
        assert_eq!(
            redact_url("postgresql://u:p@w:rd@127.0.0.1/db?sslmode=require").as_deref(),
            Some("postgresql://u:<redacted>@127.0.0.1/db?sslmode=require"),
            "a password holding `@` or `:` goes as a whole"
        );
        assert_eq!(
            redact_url("postgres://u@h/db?sslmode=disable&password=hunter2&application_name=m")
                .as_deref(),
            Some("postgres://u@h/db?sslmode=disable&password=<redacted>&application_name=m")
        );
        assert_eq!(
            redact_url("postgres://mendcell@127.0.0.1:5432/mendcell"),
            None
        );
        assert_eq!(redact_url("http://127.0.0.1:8090"), None);
        assert_eq!(redact_url("/dev/ttyACM0"), None);
        assert_eq!(redact_url(""), None);
    }

    #[test]
    fn secrets_are_redacted_wherever_they_are_and_named() {
        let mut v = serde_json::json!({
            "database": {"url": "postgres://a:b@h/d"},
            "scanner": {"url": "http://shim.lan:8090", "api_token": "t0k"},
            "hooks": [{"secret": "x", "name": "mes"}],
            "empty": {"password": ""},
        });
        let mut keys = Vec::new();
        redact(&mut v, "", &mut keys);
        keys.sort();
        assert_eq!(
            keys,
            ["database.url", "hooks[0].secret", "scanner.api_token"]
        );
        assert!(!v.to_string().contains("t0k") && !v.to_string().contains(":b@"));
        assert_eq!(v["scanner"]["url"], "http://shim.lan:8090");
        assert_eq!(v["hooks"][0]["name"], "mes");
        assert_eq!(
            v["empty"]["password"], "",
            "nothing to hide in an empty value"
        );
    }

    #[test]
    fn changes_are_listed_by_key_with_secrets_hidden() {
        let running = serde_json::json!({"database": {"url": "postgres://u:old@h/d"},
            "motion": {"baud": 115200, "device": "/dev/kflop"}, "job": {"views": [[0, 0]]}});
        let candidate = serde_json::json!({"database": {"url": "postgres://u:new@h/d"},
            "motion": {"baud": 9600, "device": "/dev/kflop"}, "job": {"views": [[0, 0], [90, 0]]}});
        let mut out = Vec::new();
        changed_keys(&running, &candidate, "", &mut out);
        let keys: Vec<&str> = out.iter().map(|c| c.key.as_str()).collect();
        assert_eq!(keys, ["database.url", "job.views", "motion.baud"]);
        assert_eq!(out[0].running, "postgres://u:<redacted>@h/d");
        assert!(!serde_json::to_string(&out[0].candidate)
            .unwrap()
            .contains("new"));
        assert_eq!(out[2].running, 115200);
        assert_eq!(out[2].candidate, 9600);
    }
}
