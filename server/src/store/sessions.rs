//! SQL of logins: dashboard sessions with idle and absolute expiry, and
//! removing users or changing their password (which ends their sessions).

use sqlx::Row;

use super::{now, Result, Store};

/// When a session ends: `idle_s` after its last use, `max_s` after its login.
#[derive(Debug, Clone, Copy)]
pub struct SessionExpiry {
    pub idle_s: i64,
    pub max_s: i64,
}

/// A last-use time is written at most this often per session, so a busy
/// dashboard does not write to the database on every request. Seconds.
const TOUCH_EVERY_S: i64 = 30;

impl Store {
    /// Stores a login session by the sha256 of its cookie value.
    pub async fn add_session(
        &self,
        token_sha256: &str,
        user_name: &str,
        now_unix: i64,
    ) -> Result<()> {
        let _guard = self.write.lock().await;
        sqlx::query(
            "INSERT INTO sessions (token_sha256, user_name, created_at, created_unix, last_seen_unix) \
             VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(token_sha256)
        .bind(user_name)
        .bind(now())
        .bind(now_unix)
        .bind(now_unix)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// The (user name, role) of the live session with this sha256, its last
    /// use moved to `now_unix`. An expired session is deleted and `None`.
    pub async fn session(
        &self,
        token_sha256: &str,
        now_unix: i64,
        expiry: SessionExpiry,
    ) -> Result<Option<(String, String)>> {
        let row = sqlx::query(
            "SELECT u.name AS name, u.role AS role, s.created_unix AS created_unix, \
             s.last_seen_unix AS last_seen_unix FROM sessions s \
             JOIN users u ON u.name = s.user_name WHERE s.token_sha256 = $1",
        )
        .bind(token_sha256)
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let created: i64 = row.try_get("created_unix")?;
        let last_seen: i64 = row.try_get("last_seen_unix")?;
        if now_unix - last_seen > expiry.idle_s || now_unix - created > expiry.max_s {
            self.delete_session(token_sha256).await?;
            return Ok(None);
        }
        if now_unix - last_seen >= TOUCH_EVERY_S {
            let _guard = self.write.lock().await;
            sqlx::query("UPDATE sessions SET last_seen_unix = $1 WHERE token_sha256 = $2")
                .bind(now_unix)
                .bind(token_sha256)
                .execute(&self.pool)
                .await?;
        }
        Ok(Some((row.try_get("name")?, row.try_get("role")?)))
    }

    /// Ends a session (logout); `false` when there was none.
    pub async fn delete_session(&self, token_sha256: &str) -> Result<bool> {
        let _guard = self.write.lock().await;
        let done = sqlx::query("DELETE FROM sessions WHERE token_sha256 = $1")
            .bind(token_sha256)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Removes a user and ends their sessions; `false` when there was none.
    /// Their name stays in the transitions they wrote.
    pub async fn remove_user(&self, name: &str) -> Result<bool> {
        let _guard = self.write.lock().await;
        let mut tx = self.pool.begin().await?;
        sqlx::query("DELETE FROM sessions WHERE user_name = $1")
            .bind(name)
            .execute(&mut *tx)
            .await?;
        let done = sqlx::query("DELETE FROM users WHERE name = $1")
            .bind(name)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected() > 0)
    }

    /// Replaces a user's password hash and ends their sessions; `false`
    /// when there is no such user.
    pub async fn set_password(&self, name: &str, password_hash: &str) -> Result<bool> {
        let _guard = self.write.lock().await;
        let mut tx = self.pool.begin().await?;
        let done = sqlx::query("UPDATE users SET password_hash = $1 WHERE name = $2")
            .bind(password_hash)
            .bind(name)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM sessions WHERE user_name = $1")
            .bind(name)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected() > 0)
    }

    /// Live sessions of a user (for tests and the admin's view).
    pub async fn session_count(&self, name: &str) -> Result<i64> {
        let row = sqlx::query("SELECT COUNT(*) AS n FROM sessions WHERE user_name = $1")
            .bind(name)
            .fetch_one(&self.pool)
            .await?;
        Ok(row.try_get("n")?)
    }
}
