-- Session expiry, PostgreSQL dialect (keep in step with ../sqlite/0004_sessions.sql):
-- a session ends `http.session_idle_minutes` after its last use and
-- `http.session_max_minutes` after its login. Unix seconds, so the store
-- compares numbers, not text. Sessions from before this migration have 0
-- and are expired: their users log in again.
ALTER TABLE sessions ADD COLUMN created_unix BIGINT NOT NULL DEFAULT 0;
ALTER TABLE sessions ADD COLUMN last_seen_unix BIGINT NOT NULL DEFAULT 0;
CREATE INDEX sessions_by_user ON sessions (user_name);
