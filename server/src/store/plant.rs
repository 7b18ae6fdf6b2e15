//! SQL of the plant integration: idempotency keys, webhooks and
//! their deliveries, and the job counts `/metrics` reports.

use sqlx::any::AnyRow;
use sqlx::Row;

use super::{job_from_row, now, JobRecord, Result, Store, StoreError, JOB_COLUMNS};
use crate::jobs::state::ArtifactRef;

/// A registered webhook (the secret is only returned at registration).
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct WebhookRecord {
    pub id: i64,
    pub url: String,
    /// Event types delivered: `job_created`, `job_transition`, `e_stop`, `fault`.
    pub events: Vec<String>,
    pub created_by: String,
    /// RFC 3339, UTC.
    pub created_at: String,
    #[serde(skip)]
    pub secret: String,
}

/// One attempt at a delivery.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct AttemptRecord {
    pub attempt: i64,
    /// RFC 3339, UTC.
    pub at: String,
    /// The receiver's HTTP status; none when it did not answer.
    pub status_code: Option<i64>,
    /// Why the attempt failed; empty when it succeeded.
    pub error: String,
    pub ok: bool,
}

/// One event delivered (or being delivered) to one hook.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct DeliveryRecord {
    pub id: i64,
    pub webhook_id: i64,
    pub event_type: String,
    pub job_id: Option<i64>,
    /// The exact body that was signed and sent.
    pub body: String,
    pub created_at: String,
    /// Oldest first.
    pub attempts: Vec<AttemptRecord>,
    /// Whether an attempt succeeded.
    pub delivered: bool,
}

/// What an idempotent create found or did.
#[derive(Debug, Clone, PartialEq)]
pub enum Idempotent {
    /// A new job.
    Created(JobRecord),
    /// The key was used before for the same request: that job.
    Replayed(i64),
}

fn webhook_from_row(r: &AnyRow) -> Result<WebhookRecord> {
    let events: String = r.try_get("events")?;
    Ok(WebhookRecord {
        id: r.try_get("id")?,
        url: r.try_get("url")?,
        events: serde_json::from_str(&events)
            .map_err(|e| StoreError::Corrupt(format!("webhook events: {e}")))?,
        created_by: r.try_get("created_by")?,
        created_at: r.try_get("created_at")?,
        secret: r.try_get("secret")?,
    })
}

impl Store {
    /// Jobs per full state (`running:scan`, `printed`, …).
    pub async fn count_jobs_by_state(&self) -> Result<Vec<(String, i64)>> {
        let rows = sqlx::query(
            "SELECT s.state AS state, COUNT(*) AS n FROM (SELECT \
             (SELECT t.to_state FROM transitions t WHERE t.job_id = j.id ORDER BY t.id DESC LIMIT 1) AS state \
             FROM jobs j WHERE j.cell_id = $1) s GROUP BY s.state ORDER BY s.state",
        )
        .bind(&*self.cell)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let state: Option<String> = r.try_get("state")?;
                Ok((state.unwrap_or_default(), r.try_get::<i64, _>("n")?))
            })
            .collect()
    }

    /// The job `who` created with `key`, if any; [`StoreError::Duplicate`]
    /// when the key was used for a request with another fingerprint.
    pub async fn idempotent_job(
        &self,
        who: &str,
        key: &str,
        fingerprint: &str,
    ) -> Result<Option<i64>> {
        self.idempotent_lookup(who, key, fingerprint).await
    }

    async fn idempotent_lookup(
        &self,
        who: &str,
        key: &str,
        fingerprint: &str,
    ) -> Result<Option<i64>> {
        let row = sqlx::query(
            "SELECT job_id, fingerprint FROM idempotency_keys \
             WHERE cell_id = $1 AND created_by = $2 AND idem_key = $3",
        )
        .bind(&*self.cell)
        .bind(who)
        .bind(key)
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let stored: String = row.try_get("fingerprint")?;
        if stored != fingerprint {
            return Err(StoreError::Duplicate {
                what: "Idempotency-Key (used before for a different request; use a new key for a new job)",
                name: key.to_owned(),
            });
        }
        Ok(Some(row.try_get("job_id")?))
    }

    /// Creates a job unless `who` already created one with `key`: then the
    /// existing job's id. `fingerprint` identifies the request; the same key
    /// with another request is [`StoreError::Duplicate`]. Safe with several
    /// daemons on one database: the key's primary key decides the race.
    pub async fn create_job_idempotent(
        &self,
        key: &str,
        fingerprint: &str,
        name: &str,
        parameters: &serde_json::Value,
        who: &str,
        nominal: &ArtifactRef,
    ) -> Result<Idempotent> {
        let _guard = self.write.lock().await;
        if let Some(id) = self.idempotent_lookup(who, key, fingerprint).await? {
            return Ok(Idempotent::Replayed(id));
        }
        let at = now();
        let attempt: Result<JobRecord> = async {
            let mut tx = self.pool.begin().await?;
            let (job, _) = self
                .insert_new_job(&mut tx, name, parameters, who, nominal, &at)
                .await?;
            let job_id = job.id;
            sqlx::query(
                "INSERT INTO idempotency_keys (cell_id, created_by, idem_key, fingerprint, job_id, created_at) \
                 VALUES ($1, $2, $3, $4, $5, $6)",
            )
            .bind(&*self.cell)
            .bind(who)
            .bind(key)
            .bind(fingerprint)
            .bind(job_id)
            .bind(&at)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(job)
        }
        .await;
        match attempt {
            Ok(job) => Ok(Idempotent::Created(job)),
            // Another daemon on the same database won the race for the key.
            Err(e) => match self.idempotent_lookup(who, key, fingerprint).await? {
                Some(id) => Ok(Idempotent::Replayed(id)),
                None => Err(e),
            },
        }
    }

    /// Jobs of every cell sharing this database, newest first (read-only
    /// fleet view; `cell_id` filters to one cell).
    pub async fn fleet_jobs(
        &self,
        cell_id: Option<&str>,
        limit: i64,
        offset: i64,
    ) -> Result<Vec<JobRecord>> {
        let rows = match cell_id {
            Some(cell) => {
                sqlx::query(&format!(
                    "SELECT {JOB_COLUMNS} FROM jobs j WHERE j.cell_id = $3 \
                     ORDER BY j.id DESC LIMIT $1 OFFSET $2"
                ))
                .bind(limit)
                .bind(offset)
                .bind(cell)
                .fetch_all(&self.pool)
                .await?
            }
            None => {
                sqlx::query(&format!(
                    "SELECT {JOB_COLUMNS} FROM jobs j ORDER BY j.id DESC LIMIT $1 OFFSET $2"
                ))
                .bind(limit)
                .bind(offset)
                .fetch_all(&self.pool)
                .await?
            }
        };
        rows.iter().map(job_from_row).collect()
    }

    /// Registers a webhook.
    pub async fn add_webhook(
        &self,
        url: &str,
        events: &[String],
        secret: &str,
        who: &str,
    ) -> Result<WebhookRecord> {
        let _guard = self.write.lock().await;
        let at = now();
        let events_json = serde_json::to_string(events)
            .map_err(|e| StoreError::Corrupt(format!("webhook events: {e}")))?;
        let row = sqlx::query(
            "INSERT INTO webhooks (cell_id, url, secret, events, created_by, created_at) \
             VALUES ($1, $2, $3, $4, $5, $6) RETURNING id",
        )
        .bind(&*self.cell)
        .bind(url)
        .bind(secret)
        .bind(&events_json)
        .bind(who)
        .bind(&at)
        .fetch_one(&self.pool)
        .await?;
        Ok(WebhookRecord {
            id: row.try_get("id")?,
            url: url.to_owned(),
            events: events.to_vec(),
            created_by: who.to_owned(),
            created_at: at,
            secret: secret.to_owned(),
        })
    }

    /// Webhooks not removed, oldest first.
    pub async fn webhooks(&self) -> Result<Vec<WebhookRecord>> {
        let rows = sqlx::query(
            "SELECT id, url, secret, events, created_by, created_at FROM webhooks \
             WHERE deleted_at IS NULL AND cell_id = $1 ORDER BY id",
        )
        .bind(&*self.cell)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(webhook_from_row).collect()
    }

    /// One webhook (removed ones included, for their delivery history).
    pub async fn webhook(&self, id: i64) -> Result<Option<WebhookRecord>> {
        let row = sqlx::query(
            "SELECT id, url, secret, events, created_by, created_at FROM webhooks \
             WHERE id = $1 AND cell_id = $2",
        )
        .bind(id)
        .bind(&*self.cell)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| webhook_from_row(&r)).transpose()
    }

    /// Removes a webhook; false when there is no such active hook.
    pub async fn remove_webhook(&self, id: i64) -> Result<bool> {
        let _guard = self.write.lock().await;
        let done = sqlx::query(
            "UPDATE webhooks SET deleted_at = $1 WHERE id = $2 AND cell_id = $3 AND deleted_at IS NULL",
        )
        .bind(now())
        .bind(id)
        .bind(&*self.cell)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Records an event to deliver; returns the delivery id.
    pub async fn add_delivery(
        &self,
        webhook_id: i64,
        event_type: &str,
        job_id: Option<i64>,
        body: &str,
    ) -> Result<i64> {
        let _guard = self.write.lock().await;
        let row = sqlx::query(
            "INSERT INTO webhook_deliveries (webhook_id, event_type, job_id, body, created_at) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(webhook_id)
        .bind(event_type)
        .bind(job_id)
        .bind(body)
        .bind(now())
        .fetch_one(&self.pool)
        .await?;
        Ok(row.try_get("id")?)
    }

    /// Records one attempt at a delivery.
    pub async fn add_attempt(
        &self,
        delivery_id: i64,
        attempt: i64,
        status_code: Option<i64>,
        error: &str,
        ok: bool,
    ) -> Result<()> {
        let _guard = self.write.lock().await;
        sqlx::query(
            "INSERT INTO webhook_attempts (delivery_id, attempt, at, status_code, error, ok) \
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(delivery_id)
        .bind(attempt)
        .bind(now())
        .bind(status_code)
        .bind(error)
        .bind(i64::from(ok))
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Deliveries of this cell's active hooks that no attempt delivered,
    /// oldest first, with how many attempts they had.
    pub async fn pending_deliveries(&self) -> Result<Vec<(DeliveryRecord, i64)>> {
        let rows = sqlx::query(
            "SELECT d.id AS id, d.webhook_id AS webhook_id, d.event_type AS event_type, \
             d.job_id AS job_id, d.body AS body, d.created_at AS created_at, \
             (SELECT COUNT(*) FROM webhook_attempts a WHERE a.delivery_id = d.id) AS attempts \
             FROM webhook_deliveries d JOIN webhooks w ON w.id = d.webhook_id \
             WHERE w.cell_id = $1 AND w.deleted_at IS NULL AND NOT EXISTS \
             (SELECT 1 FROM webhook_attempts a WHERE a.delivery_id = d.id AND a.ok = 1) \
             ORDER BY d.id",
        )
        .bind(&*self.cell)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok((
                    DeliveryRecord {
                        id: r.try_get("id")?,
                        webhook_id: r.try_get("webhook_id")?,
                        event_type: r.try_get("event_type")?,
                        job_id: r.try_get("job_id")?,
                        body: r.try_get("body")?,
                        created_at: r.try_get("created_at")?,
                        attempts: Vec::new(),
                        delivered: false,
                    },
                    r.try_get::<i64, _>("attempts")?,
                ))
            })
            .collect()
    }

    /// A hook's deliveries, newest first, with their attempts.
    pub async fn deliveries(&self, webhook_id: i64, limit: i64) -> Result<Vec<DeliveryRecord>> {
        let rows = sqlx::query(
            "SELECT id, webhook_id, event_type, job_id, body, created_at FROM webhook_deliveries \
             WHERE webhook_id = $1 ORDER BY id DESC LIMIT $2",
        )
        .bind(webhook_id)
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in &rows {
            let id: i64 = r.try_get("id")?;
            let attempts = sqlx::query(
                "SELECT attempt, at, status_code, error, ok FROM webhook_attempts \
                 WHERE delivery_id = $1 ORDER BY id",
            )
            .bind(id)
            .fetch_all(&self.pool)
            .await?
            .iter()
            .map(|a| {
                Ok(AttemptRecord {
                    attempt: a.try_get("attempt")?,
                    at: a.try_get("at")?,
                    status_code: a.try_get("status_code")?,
                    error: a.try_get("error")?,
                    ok: a.try_get::<i64, _>("ok")? != 0,
                })
            })
            .collect::<Result<Vec<_>>>()?;
            out.push(DeliveryRecord {
                id,
                webhook_id: r.try_get("webhook_id")?,
                event_type: r.try_get("event_type")?,
                job_id: r.try_get("job_id")?,
                body: r.try_get("body")?,
                created_at: r.try_get("created_at")?,
                delivered: attempts.iter().any(|a| a.ok),
                attempts,
            });
        }
        Ok(out)
    }
}
