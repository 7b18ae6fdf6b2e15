-- mendcell schema, SQLite dialect (keep in step with ../postgres/0001_jobs.sql).
-- Append-only: rows are inserted, never updated or deleted (users, tokens
-- and sessions excepted). A job's state is the to_state of its latest
-- transition; creating a job writes its first transition ("" -> created).

CREATE TABLE jobs (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    name        TEXT NOT NULL,
    parameters  TEXT NOT NULL,
    created_by  TEXT NOT NULL,
    created_at  TEXT NOT NULL
);

CREATE TABLE transitions (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id      INTEGER NOT NULL REFERENCES jobs (id),
    from_state  TEXT NOT NULL,
    to_state    TEXT NOT NULL,
    event       TEXT NOT NULL,
    who         TEXT NOT NULL,
    at          TEXT NOT NULL,
    why         TEXT NOT NULL,
    parameters  TEXT NOT NULL
);
CREATE INDEX transitions_job ON transitions (job_id, id);

CREATE TABLE artifacts (
    id             INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id         INTEGER NOT NULL REFERENCES jobs (id),
    transition_id  INTEGER NOT NULL REFERENCES transitions (id),
    kind           TEXT NOT NULL,
    name           TEXT NOT NULL,
    sha256         TEXT NOT NULL,
    size           INTEGER NOT NULL,
    content_type   TEXT NOT NULL
);
CREATE INDEX artifacts_job ON artifacts (job_id, id);

CREATE TABLE users (
    name           TEXT PRIMARY KEY,
    role           TEXT NOT NULL,
    password_hash  TEXT NOT NULL,
    created_at     TEXT NOT NULL
);

CREATE TABLE tokens (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    name          TEXT NOT NULL,
    role          TEXT NOT NULL,
    token_sha256  TEXT NOT NULL UNIQUE,
    created_at    TEXT NOT NULL
);

CREATE TABLE sessions (
    token_sha256  TEXT PRIMARY KEY,
    user_name     TEXT NOT NULL REFERENCES users (name),
    created_at    TEXT NOT NULL
);
