//! Who is calling: a bearer token (`Authorization: Bearer mc_…`) or the
//! session cookie set by `POST /api/v1/login`.
//!
//! Sessions end `http.session_idle_minutes` after their last use and
//! `http.session_max_minutes` after the login; `POST /api/v1/logout` ends one
//! at once. A browser sends the cookie with requests other sites make, so a
//! cookie-authenticated request that changes anything (every method but
//! GET/HEAD/OPTIONS) and every cookie-authenticated WebSocket upgrade must
//! carry an `Origin` of the daemon itself (or of `server.cors_origins`): the
//! OWASP CSRF cheat sheet's "verifying origin with standard headers". Tokens
//! are not sent by browsers on their own and need no such check.
//!
//! Logins are rate limited per user name and per address (after
//! `http.login_failures_before_backoff` failures each try waits, the wait
//! doubling), and an unknown name costs the same argon2 verification as a
//! known one, so answer times do not tell which names exist.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use axum::extract::rejection::JsonRejection;
use axum::extract::{ConnectInfo, FromRequestParts, State};
use axum::http::header::{AUTHORIZATION, COOKIE, HOST, ORIGIN, SET_COOKIE, UPGRADE};
use axum::http::request::Parts;
use axum::http::{HeaderMap, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;

use super::{ApiError, AppState};
use crate::auth::{hash_password, new_secret, secret_hash, verify_password, Role, PASSWORD_CHARS};
use crate::store::sessions::SessionExpiry;

/// The session cookie's name.
pub const SESSION_COOKIE: &str = "mendcell_session";

/// An authenticated caller.
#[derive(Debug, Clone)]
pub struct Caller {
    /// `token:NAME` or `user:NAME`, as written in transitions.
    pub who: String,
    pub role: Role,
    /// The sha256 of the session cookie, when the caller logged in.
    pub session: Option<String>,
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

fn cookie_value<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get_all(COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v)
}

/// Seconds since the Unix epoch.
pub fn now_unix() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_secs()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

pub(super) fn expiry(state: &AppState) -> SessionExpiry {
    let http = &state.settings.http;
    let minutes = |m: u64| i64::try_from(m.saturating_mul(60)).unwrap_or(i64::MAX);
    SessionExpiry {
        idle_s: minutes(http.session_idle_minutes),
        max_s: minutes(http.session_max_minutes),
    }
}

/// Whether the request's `Origin` is the daemon's own (the `Host` it was
/// sent to) or one of `server.cors_origins`.
fn same_origin(headers: &HeaderMap, cors_origins: &[String]) -> bool {
    let Some(origin) = headers.get(ORIGIN).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    if cors_origins.iter().any(|o| o == origin) {
        return true;
    }
    let Some(host) = headers.get(HOST).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    origin
        .strip_prefix("http://")
        .or_else(|| origin.strip_prefix("https://"))
        .is_some_and(|o| o.eq_ignore_ascii_case(host))
}

fn needs_origin(parts: &Parts) -> bool {
    let changes = !matches!(parts.method, Method::GET | Method::HEAD | Method::OPTIONS);
    let upgrade = parts
        .headers
        .get(UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("websocket"));
    changes || upgrade
}

/// Refuses a cookie-authenticated request from another site.
fn check_origin(headers: &HeaderMap, state: &AppState) -> Result<(), ApiError> {
    if same_origin(headers, &state.cors_origins) {
        return Ok(());
    }
    let origin = headers
        .get(ORIGIN)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("(none)");
    Err(ApiError::forbidden(format!(
        "a request with the session cookie must come from the dashboard's own origin (Origin {origin}); \
         scripts and other sites use `Authorization: Bearer <token>` instead"
    )))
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
            return caller("token", name, &role, None);
        }
        if let Some(session) = cookie_value(&parts.headers, SESSION_COOKIE) {
            let hash = secret_hash(session);
            let (name, role) = store
                .session(&hash, now_unix(), expiry(state))
                .await?
                .ok_or_else(|| ApiError::unauthorized("the session has expired; log in again"))?;
            if needs_origin(parts) {
                check_origin(&parts.headers, state)?;
            }
            return caller("user", name, &role, Some(hash));
        }
        Err(ApiError::unauthorized(
            "authentication required: send `Authorization: Bearer <token>` or log in at POST /api/v1/login",
        ))
    }
}

fn caller(
    kind: &str,
    name: String,
    role: &str,
    session: Option<String>,
) -> Result<Caller, ApiError> {
    let role: Role = role.parse().map_err(|e| ApiError::internal(&e))?;
    Ok(Caller {
        who: format!("{kind}:{name}"),
        role,
        session,
    })
}

/// The client's IP address (from the accept loop), when known.
pub struct PeerIp(pub Option<IpAddr>);

impl<S: Send + Sync> FromRequestParts<S> for PeerIp {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<PeerIp, Self::Rejection> {
        Ok(PeerIp(
            parts
                .extensions
                .get::<ConnectInfo<SocketAddr>>()
                .map(|c| c.0.ip()),
        ))
    }
}

/// Failed logins per key (`user:NAME`, `addr:IP`) and the backoff they
/// earned: a small in-memory table, bounded (the oldest quiet entries go
/// first), forgotten at a restart.
#[derive(Debug, Default)]
pub struct LoginGuard {
    entries: Mutex<HashMap<String, Failures>>,
}

#[derive(Debug, Clone, Copy)]
struct Failures {
    count: u32,
    blocked_until: Instant,
    last: Instant,
}

/// Keys the guard holds at most; more (a scan of many names) drops the
/// entries whose backoff has passed, then the oldest.
const GUARD_CAPACITY: usize = 10_000;

/// The backoff rules, from `[http]`.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    pub free_failures: u32,
    pub initial: Duration,
    pub max: Duration,
}

impl LoginGuard {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Failures>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// How long the caller must still wait, if any key is blocked.
    pub fn wait(&self, keys: &[String], now: Instant) -> Option<Duration> {
        let entries = self.lock();
        keys.iter()
            .filter_map(|k| entries.get(k))
            .filter(|f| f.blocked_until > now)
            .map(|f| f.blocked_until - now)
            .max()
    }

    /// Records a failed try for every key.
    pub fn fail(&self, keys: &[String], now: Instant, rules: Backoff) {
        let mut entries = self.lock();
        if entries.len() + keys.len() > GUARD_CAPACITY {
            entries.retain(|_, f| f.blocked_until > now);
            while entries.len() + keys.len() > GUARD_CAPACITY {
                let Some(oldest) = entries
                    .iter()
                    .min_by_key(|(_, f)| f.last)
                    .map(|(k, _)| k.clone())
                else {
                    break;
                };
                entries.remove(&oldest);
            }
        }
        for key in keys {
            let f = entries.entry(key.clone()).or_insert(Failures {
                count: 0,
                blocked_until: now,
                last: now,
            });
            // A key quiet for longer than the longest wait starts afresh.
            if now.saturating_duration_since(f.last) > rules.max {
                f.count = 0;
            }
            f.count = f.count.saturating_add(1);
            f.last = now;
            if f.count >= rules.free_failures {
                let doublings = (f.count - rules.free_failures).min(30);
                let wait = rules
                    .initial
                    .saturating_mul(1u32 << doublings)
                    .min(rules.max);
                f.blocked_until = now + wait;
            }
        }
    }

    /// Clears the keys after a successful login.
    pub fn succeed(&self, keys: &[String]) {
        let mut entries = self.lock();
        for key in keys {
            entries.remove(key);
        }
    }
}

/// Computes the stand-in hash ahead of the first login (blocking: call
/// from a blocking thread).
pub fn warm_up() {
    dummy_hash();
}

/// A hash of a password nobody has, verified for unknown user names so that
/// they cost what a known name costs (argon2 with the same parameters).
fn dummy_hash() -> &'static str {
    static DUMMY: OnceLock<String> = OnceLock::new();
    DUMMY.get_or_init(|| {
        hash_password("no user has this password, it only costs time")
            .unwrap_or_else(|_| String::new())
    })
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
pub struct LoginRequest {
    #[schema(min_length = 1, max_length = 100)]
    pub name: String,
    #[schema(min_length = 1, max_length = 1024)]
    pub password: String,
}

/// Logs a user in: sets the session cookie.
#[utoipa::path(post, path = "/api/v1/login", tag = "auth", request_body = LoginRequest,
    security(()),
    responses(
        (status = 200, description = "logged in; the `mendcell_session` cookie is set", body = Object),
        (status = 401, description = "wrong name or password", body = super::ErrorBody),
        (status = 403, description = "sent by a page of another site (Origin)", body = super::ErrorBody),
        (status = 422, description = "malformed request, or a name or password longer than allowed", body = super::ErrorBody),
        (status = 429, description = "too many failed logins for this name or from this address; wait Retry-After seconds", body = super::ErrorBody)))]
pub async fn login(
    State(state): State<AppState>,
    PeerIp(peer): PeerIp,
    headers: HeaderMap,
    body: Result<Json<LoginRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    // Login CSRF: a page of another site may not log a browser in.
    if headers.contains_key(ORIGIN) {
        check_origin(&headers, &state)?;
    }
    let Json(req) = body.map_err(|e| ApiError::invalid(e.body_text()))?;
    if req.name.chars().count() > 100
        || !(1..=PASSWORD_CHARS.1).contains(&req.password.chars().count())
    {
        return Err(ApiError::invalid(format!(
            "name must have at most 100 characters and password 1 to {}",
            PASSWORD_CHARS.1
        )));
    }
    let http = &state.settings.http;
    let rules = Backoff {
        free_failures: http.login_failures_before_backoff,
        initial: Duration::from_millis(http.login_backoff_initial_ms),
        max: Duration::from_millis(http.login_backoff_max_ms),
    };
    let mut keys = vec![format!("user:{}", req.name)];
    if let Some(ip) = peer {
        keys.push(format!("addr:{ip}"));
    }
    if let Some(wait) = state.logins.wait(&keys, Instant::now()) {
        let s = wait.as_secs() + 1;
        return Err(ApiError::too_many(
            format!(
                "too many failed logins for this name or from this address; try again in {s} s"
            ),
            s,
        ));
    }
    let user = state.runner.store().user(&req.name).await?;
    let stored = user.as_ref().map(|u| u.password_hash.clone());
    let password = req.password;
    let ok = tokio::task::spawn_blocking(move || match stored {
        Some(hash) => verify_password(&password, &hash),
        None => {
            verify_password(&password, dummy_hash());
            false
        }
    })
    .await
    .map_err(|e| ApiError::internal(&e))?;
    let Some(user) = user.filter(|_| ok) else {
        state.logins.fail(&keys, Instant::now(), rules);
        tracing::info!(name = %req.name, peer = ?peer, "failed login");
        return Err(ApiError::unauthorized("wrong user name or password"));
    };
    state.logins.succeed(&keys);
    let (secret, hash) = new_secret().map_err(|e| ApiError::internal(&e))?;
    state
        .runner
        .store()
        .add_session(&hash, &user.name, now_unix())
        .await?;
    let max_age = http.session_max_minutes.saturating_mul(60);
    let cookie =
        format!("{SESSION_COOKIE}={secret}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age}");
    Ok((
        [(SET_COOKIE, cookie)],
        Json(serde_json::json!({ "name": user.name, "role": user.role })),
    )
        .into_response())
}

/// Ends the caller's session (the cookie is cleared). A token has no
/// session: revoke it with `DELETE /api/v1/admin/tokens/{id}`.
#[utoipa::path(post, path = "/api/v1/logout", tag = "auth",
    responses(
        (status = 204, description = "the session ended and the cookie is cleared (with a token: nothing to end)"),
        (status = 401, description = "no live session", body = super::ErrorBody),
        (status = 403, description = "sent by a page of another site (Origin)", body = super::ErrorBody)))]
pub async fn logout(State(state): State<AppState>, caller: Caller) -> Result<Response, ApiError> {
    let Some(session) = &caller.session else {
        // A token has no session: nothing to end (an admin revokes tokens
        // with DELETE /api/v1/admin/tokens/{id}).
        return Ok(StatusCode::NO_CONTENT.into_response());
    };
    state.runner.store().delete_session(session).await?;
    tracing::info!(who = %caller.who, "logged out");
    let cookie = format!("{SESSION_COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0");
    Ok((StatusCode::NO_CONTENT, [(SET_COOKIE, cookie)]).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules() -> Backoff {
        Backoff {
            free_failures: 3,
            initial: Duration::from_secs(1),
            max: Duration::from_secs(8),
        }
    }

    #[test]
    fn failures_earn_a_doubling_wait_and_success_clears_it() {
        let g = LoginGuard::default();
        let keys = vec!["user:ana".to_owned(), "addr:10.0.0.9".to_owned()];
        let t0 = Instant::now();
        for _ in 0..2 {
            g.fail(&keys, t0, rules());
        }
        assert_eq!(g.wait(&keys, t0), None, "two failures are free");
        g.fail(&keys, t0, rules());
        assert_eq!(g.wait(&keys, t0), Some(Duration::from_secs(1)));
        g.fail(&keys, t0, rules());
        assert_eq!(g.wait(&keys, t0), Some(Duration::from_secs(2)));
        for _ in 0..10 {
            g.fail(&keys, t0, rules());
        }
        assert_eq!(g.wait(&keys, t0), Some(Duration::from_secs(8)), "capped");
        assert_eq!(g.wait(&keys, t0 + Duration::from_secs(9)), None);
        assert!(g.wait(&["user:bob".to_owned()], t0).is_none(), "per key");
        assert!(
            g.wait(&["addr:10.0.0.9".to_owned()], t0).is_some(),
            "per address"
        );
        g.succeed(&keys);
        assert_eq!(g.wait(&keys, t0), None);
    }

    #[test]
    fn the_guard_stays_bounded() {
        let g = LoginGuard::default();
        let t0 = Instant::now();
        for i in 0..(GUARD_CAPACITY + 500) {
            g.fail(&[format!("user:{i}")], t0, rules());
        }
        assert!(g.lock().len() <= GUARD_CAPACITY);
    }

    #[test]
    fn origin_must_be_the_daemon_or_a_cors_origin() {
        let mut h = HeaderMap::new();
        h.insert(HOST, "cell.lan:8080".parse().unwrap());
        assert!(!same_origin(&h, &[]), "no Origin");
        h.insert(ORIGIN, "http://cell.lan:8080".parse().unwrap());
        assert!(same_origin(&h, &[]));
        h.insert(ORIGIN, "http://cell.lan:9000".parse().unwrap());
        assert!(!same_origin(&h, &[]), "another port is another origin");
        assert!(same_origin(&h, &["http://cell.lan:9000".to_owned()]));
    }
}
