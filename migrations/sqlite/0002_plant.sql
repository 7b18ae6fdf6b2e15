-- Plant integration (issue #9), SQLite dialect (keep in step with
-- ../postgres/0002_plant.sql): the cell id of a fleet sharing one
-- database, idempotent job creation and MES webhooks.

-- Several cells may share one database; a daemon touches only the jobs of
-- its own cell (config fleet.cell_id, '' for a database of its own).
ALTER TABLE jobs ADD COLUMN cell_id TEXT NOT NULL DEFAULT '';
ALTER TABLE artifacts ADD COLUMN cell_id TEXT NOT NULL DEFAULT '';
CREATE INDEX jobs_cell ON jobs (cell_id, id);

-- An MES retry of POST /api/v1/jobs with the same Idempotency-Key gets the
-- job the first request made. Keys are per caller; fingerprint is the
-- sha256 of the request (name, parameters, nominal STL) so a key reused for
-- a different request is refused instead of silently answered.
CREATE TABLE idempotency_keys (
    cell_id      TEXT NOT NULL,
    created_by   TEXT NOT NULL,
    idem_key     TEXT NOT NULL,
    fingerprint  TEXT NOT NULL,
    job_id       INTEGER NOT NULL REFERENCES jobs (id),
    created_at   TEXT NOT NULL,
    PRIMARY KEY (cell_id, created_by, idem_key)
);

-- A registered webhook. The secret is kept as written: HMAC signing needs
-- it (it is shown once, at registration). Removing a hook sets deleted_at;
-- the row stays so its deliveries keep their history.
CREATE TABLE webhooks (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    cell_id     TEXT NOT NULL,
    url         TEXT NOT NULL,
    secret      TEXT NOT NULL,
    events      TEXT NOT NULL,
    created_by  TEXT NOT NULL,
    created_at  TEXT NOT NULL,
    deleted_at  TEXT
);

-- One event to deliver to one hook, with the exact body that is signed.
CREATE TABLE webhook_deliveries (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    webhook_id  INTEGER NOT NULL REFERENCES webhooks (id),
    event_type  TEXT NOT NULL,
    job_id      INTEGER,
    body        TEXT NOT NULL,
    created_at  TEXT NOT NULL
);
CREATE INDEX webhook_deliveries_hook ON webhook_deliveries (webhook_id, id);

-- Every attempt at a delivery: status_code NULL when there was no HTTP
-- answer; ok = 1 for a 2xx answer.
CREATE TABLE webhook_attempts (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    delivery_id  INTEGER NOT NULL REFERENCES webhook_deliveries (id),
    attempt      INTEGER NOT NULL,
    at           TEXT NOT NULL,
    status_code  INTEGER,
    error        TEXT NOT NULL,
    ok           INTEGER NOT NULL
);
CREATE INDEX webhook_attempts_delivery ON webhook_attempts (delivery_id, id);
