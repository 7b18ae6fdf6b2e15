//! All SQL of the daemon. SQLite (a file in the data directory, WAL,
//! `synchronous=FULL`) or PostgreSQL, through sqlx's `Any` driver with SQL
//! that both dialects accept; only the schema differs (`migrations/sqlite`,
//! `migrations/postgres`), embedded in the binary and applied at start-up.
//!
//! Rows are only ever inserted. A job's state is the `to_state` of its
//! latest transition; a transition and the artifacts it produced are written
//! in one database transaction.

use std::borrow::Cow;
use std::path::Path;
use std::sync::Arc;

use futures_util::future::BoxFuture;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::migrate::{Migration, MigrationSource, MigrationType, Migrator};
use sqlx::{AnyPool, Executor, Row};
use tokio::sync::Mutex;

use crate::jobs::state::{ArtifactRef, State};

pub mod calibration;
pub mod plant;
pub mod sessions;

/// Why the store failed. The message says what to check.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database could not be opened or reached.
    #[error("cannot open the database {what}: {source}; check database.url in config.toml, that the server runs, or the data directory's permissions")]
    Connect {
        what: String,
        #[source]
        source: sqlx::Error,
    },
    /// The schema could not be brought up to date.
    #[error("cannot apply the database migrations: {0}; the database may have been written by a newer mendcell: back it up and use that version")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A query failed (the database went away, the disk is full …).
    #[error("database error: {0}; check the database server and free disk space")]
    Query(#[from] sqlx::Error),
    /// Someone else changed the job between reading and writing it.
    #[error("job {job_id} is now {actual}, not {expected}; reload it and try again")]
    Conflict {
        job_id: i64,
        expected: String,
        actual: String,
    },
    /// The job id does not exist.
    #[error("no job with id {0}")]
    NoSuchJob(i64),
    /// A stored value cannot be read back.
    #[error("the database holds a value this build cannot read: {0}; was it written by a newer mendcell?")]
    Corrupt(String),
    /// The name is taken.
    #[error("{what} `{name}` already exists; choose another name")]
    Duplicate { what: &'static str, name: String },
}

type Result<T> = std::result::Result<T, StoreError>;

/// One job, with its current state.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct JobRecord {
    pub id: i64,
    pub name: String,
    /// `created`, `running:scan`, `awaiting_approval:machine`, … `printed`.
    #[schema(value_type = String)]
    #[serde(serialize_with = "serialize_display")]
    pub state: State,
    #[schema(value_type = Object)]
    pub parameters: serde_json::Value,
    pub created_by: String,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// The cell that owns the job (`fleet.cell_id`; several cells may share
    /// one PostgreSQL database).
    pub cell_id: String,
}

/// One persisted transition.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct TransitionRecord {
    pub id: i64,
    pub job_id: i64,
    /// Empty for the transition that created the job.
    pub from_state: String,
    pub to_state: String,
    pub event: String,
    /// `user:NAME`, `token:NAME` or `runner`.
    pub who: String,
    /// RFC 3339, UTC.
    pub at: String,
    pub why: String,
    #[schema(value_type = Object)]
    pub parameters: serde_json::Value,
}

/// One stored artifact (the blob lives under `<data_dir>/artifacts`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct ArtifactRecord {
    pub id: i64,
    pub job_id: i64,
    pub transition_id: i64,
    pub kind: String,
    pub name: String,
    pub sha256: String,
    pub size: i64,
    pub content_type: String,
}

/// An API token as listed to admins.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct TokenRecord {
    pub id: i64,
    pub name: String,
    pub role: String,
    pub created_at: String,
}

/// A user that may log in.
#[derive(Debug, Clone, PartialEq)]
pub struct UserRecord {
    pub name: String,
    pub role: String,
    pub password_hash: String,
}

/// What a new transition records besides the states.
#[derive(Debug, Clone)]
pub struct NewTransition<'a> {
    pub event: &'a str,
    pub who: &'a str,
    pub why: &'a str,
    pub parameters: serde_json::Value,
    pub artifacts: &'a [ArtifactRef],
}

fn serialize_display<S: serde::Serializer>(
    v: &State,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    s.collect_str(v)
}

/// Current time as RFC 3339 with milliseconds, UTC.
pub fn now() -> String {
    humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string()
}

#[derive(Debug)]
struct Embedded(&'static [(i64, &'static str, &'static str)]);

impl MigrationSource<'static> for Embedded {
    fn resolve(
        self,
    ) -> BoxFuture<'static, std::result::Result<Vec<Migration>, sqlx::error::BoxDynError>> {
        Box::pin(async move {
            Ok(self
                .0
                .iter()
                .map(|&(version, description, sql)| {
                    Migration::new(
                        version,
                        Cow::Borrowed(description),
                        MigrationType::Simple,
                        Cow::Borrowed(sql),
                        false,
                    )
                })
                .collect())
        })
    }
}

const SQLITE_MIGRATIONS: Embedded = Embedded(&[
    (
        1,
        "jobs",
        include_str!("../../../migrations/sqlite/0001_jobs.sql"),
    ),
    (
        2,
        "plant",
        include_str!("../../../migrations/sqlite/0002_plant.sql"),
    ),
    (
        3,
        "calibration",
        include_str!("../../../migrations/sqlite/0003_calibration.sql"),
    ),
    (
        4,
        "sessions",
        include_str!("../../../migrations/sqlite/0004_sessions.sql"),
    ),
]);
const POSTGRES_MIGRATIONS: Embedded = Embedded(&[
    (
        1,
        "jobs",
        include_str!("../../../migrations/postgres/0001_jobs.sql"),
    ),
    (
        2,
        "plant",
        include_str!("../../../migrations/postgres/0002_plant.sql"),
    ),
    (
        3,
        "calibration",
        include_str!("../../../migrations/postgres/0003_calibration.sql"),
    ),
    (
        4,
        "sessions",
        include_str!("../../../migrations/postgres/0004_sessions.sql"),
    ),
]);

/// The database. Cheap to clone.
#[derive(Clone, Debug)]
pub struct Store {
    pool: AnyPool,
    /// Writes are serialised in-process: SQLite allows one writer, and a
    /// transition's "read current state, insert" must not interleave.
    write: Arc<Mutex<()>>,
    /// This daemon's cell: jobs of other cells in a shared database are
    /// neither read nor written (only listed, by `fleet_jobs`).
    cell: Arc<str>,
}

const JOB_COLUMNS: &str = "j.id, j.name, j.parameters, j.created_by, j.created_at, j.cell_id, \
     (SELECT t.to_state FROM transitions t WHERE t.job_id = j.id ORDER BY t.id DESC LIMIT 1) AS state";

impl Store {
    /// Opens the database named by `url` (`postgres://…`), or when `url` is
    /// empty the SQLite file `mendcell.db` in `data_dir`, and migrates it.
    pub async fn open(url: &str, data_dir: &Path) -> Result<Store> {
        if url.is_empty() {
            let path = data_dir.join("mendcell.db");
            Store::connect(&format!("sqlite://{}?mode=rwc", path.display())).await
        } else {
            Store::connect(url).await
        }
    }

    /// Connects to a `sqlite:` or `postgres:` URL and applies the migrations.
    pub async fn connect(url: &str) -> Result<Store> {
        sqlx::any::install_default_drivers();
        let sqlite = url.starts_with("sqlite:");
        let mut options = AnyPoolOptions::new().max_connections(if sqlite { 4 } else { 8 });
        if sqlite {
            options = options.after_connect(|conn, _meta| {
                Box::pin(async move {
                    conn.execute(
                        "PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL; \
                         PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 10000;",
                    )
                    .await?;
                    Ok(())
                })
            });
        }
        let redacted = redact(url);
        let pool = options
            .connect(url)
            .await
            .map_err(|source| StoreError::Connect {
                what: redacted,
                source,
            })?;
        let migrator = Migrator::new(if sqlite {
            SQLITE_MIGRATIONS
        } else {
            POSTGRES_MIGRATIONS
        })
        .await?;
        migrator.run(&pool).await?;
        Ok(Store {
            pool,
            write: Arc::new(Mutex::new(())),
            cell: Arc::from(""),
        })
    }

    /// The same database, seen as cell `cell_id` (`fleet.cell_id`).
    pub fn with_cell(mut self, cell_id: &str) -> Store {
        self.cell = Arc::from(cell_id);
        self
    }

    /// This store's cell id.
    pub fn cell_id(&self) -> &str {
        &self.cell
    }

    /// Reads a SQLite PRAGMA as text (diagnostics and tests; SQLite only).
    pub async fn pragma(&self, name: &str) -> Result<String> {
        if !name.bytes().all(|b| b.is_ascii_lowercase() || b == b'_') {
            return Err(StoreError::Corrupt(format!(
                "`{name}` is not a PRAGMA name"
            )));
        }
        let row = sqlx::query(&format!("PRAGMA {name}"))
            .fetch_one(&self.pool)
            .await?;
        match row.try_get::<String, _>(0) {
            Ok(text) => Ok(text),
            Err(_) => Ok(row.try_get::<i64, _>(0)?.to_string()),
        }
    }

    /// Closes the pool (waits for connections to be returned).
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// Creates a job and its first transition (`""` → `created`) with the
    /// uploaded nominal model as that transition's artifact.
    pub async fn create_job(
        &self,
        name: &str,
        parameters: &serde_json::Value,
        who: &str,
        nominal: &ArtifactRef,
    ) -> Result<(JobRecord, TransitionRecord)> {
        let _guard = self.write.lock().await;
        let at = now();
        let mut tx = self.pool.begin().await?;
        let (job, transition) = self
            .insert_new_job(&mut tx, name, parameters, who, nominal, &at)
            .await?;
        tx.commit().await?;
        Ok((job, transition))
    }

    /// Records `from` → `to` for a job in one database transaction, with its
    /// artifacts. Fails with [`StoreError::Conflict`] when the job is no
    /// longer in `from`.
    pub async fn record_transition(
        &self,
        job_id: i64,
        from: State,
        to: State,
        new: &NewTransition<'_>,
    ) -> Result<TransitionRecord> {
        let _guard = self.write.lock().await;
        let mut tx = self.pool.begin().await?;
        let current = sqlx::query(
            "SELECT t.to_state AS to_state FROM transitions t JOIN jobs j ON j.id = t.job_id \
             WHERE t.job_id = $1 AND j.cell_id = $2 ORDER BY t.id DESC LIMIT 1",
        )
        .bind(job_id)
        .bind(&*self.cell)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(current) = current else {
            return Err(StoreError::NoSuchJob(job_id));
        };
        let current: String = current.try_get("to_state")?;
        if current != from.to_string() {
            return Err(StoreError::Conflict {
                job_id,
                expected: from.to_string(),
                actual: current,
            });
        }
        let record = insert_transition(&mut tx, job_id, &from.to_string(), to, new, &now()).await?;
        tx.commit().await?;
        Ok(record)
    }

    /// One job, or `None`.
    pub async fn job(&self, id: i64) -> Result<Option<JobRecord>> {
        let row = sqlx::query(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs j WHERE j.id = $1 AND j.cell_id = $2"
        ))
        .bind(id)
        .bind(&*self.cell)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| job_from_row(&r)).transpose()
    }

    /// Jobs, newest first. `state` filters by name (`running`) or full state
    /// (`running:scan`).
    pub async fn list_jobs(
        &self,
        state: Option<&str>,
        limit: i64,
        offset: i64,
    ) -> Result<Vec<JobRecord>> {
        let rows = match state {
            Some(state) => {
                sqlx::query(&format!(
                    "SELECT * FROM (SELECT {JOB_COLUMNS} FROM jobs j WHERE j.cell_id = $5) s \
                     WHERE s.state = $1 OR s.state LIKE $2 ORDER BY s.id DESC LIMIT $3 OFFSET $4"
                ))
                .bind(state)
                .bind(format!("{state}:%"))
                .bind(limit)
                .bind(offset)
                .bind(&*self.cell)
                .fetch_all(&self.pool)
                .await?
            }
            None => {
                sqlx::query(&format!(
                    "SELECT {JOB_COLUMNS} FROM jobs j WHERE j.cell_id = $3 \
                     ORDER BY j.id DESC LIMIT $1 OFFSET $2"
                ))
                .bind(limit)
                .bind(offset)
                .bind(&*self.cell)
                .fetch_all(&self.pool)
                .await?
            }
        };
        rows.iter().map(job_from_row).collect()
    }

    /// Every job whose state name is one of `names`.
    pub async fn jobs_in(&self, names: &[&str]) -> Result<Vec<JobRecord>> {
        let mut all = Vec::new();
        for name in names {
            all.extend(self.list_jobs(Some(name), i64::MAX, 0).await?);
        }
        all.sort_by_key(|j| j.id);
        Ok(all)
    }

    /// A job's transitions, oldest first.
    pub async fn transitions(&self, job_id: i64) -> Result<Vec<TransitionRecord>> {
        let rows = sqlx::query(
            "SELECT id, job_id, from_state, to_state, event, who, at, why, parameters \
             FROM transitions WHERE job_id = $1 ORDER BY id",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(transition_from_row).collect()
    }

    /// A job's artifacts, oldest first.
    pub async fn artifacts(&self, job_id: i64) -> Result<Vec<ArtifactRecord>> {
        let rows = sqlx::query(
            "SELECT id, job_id, transition_id, kind, name, sha256, size, content_type \
             FROM artifacts WHERE job_id = $1 ORDER BY id",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(artifact_from_row).collect()
    }

    /// One artifact of a job, or `None`.
    pub async fn artifact(&self, job_id: i64, artifact_id: i64) -> Result<Option<ArtifactRecord>> {
        let row = sqlx::query(
            "SELECT id, job_id, transition_id, kind, name, sha256, size, content_type \
             FROM artifacts WHERE job_id = $1 AND id = $2 AND cell_id = $3",
        )
        .bind(job_id)
        .bind(artifact_id)
        .bind(&*self.cell)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| artifact_from_row(&r)).transpose()
    }

    /// Adds a user. The password hash is computed by the caller (argon2).
    pub async fn add_user(&self, name: &str, role: &str, password_hash: &str) -> Result<()> {
        let _guard = self.write.lock().await;
        if self.user(name).await?.is_some() {
            return Err(StoreError::Duplicate {
                what: "user",
                name: name.to_owned(),
            });
        }
        sqlx::query(
            "INSERT INTO users (name, role, password_hash, created_at) VALUES ($1, $2, $3, $4)",
        )
        .bind(name)
        .bind(role)
        .bind(password_hash)
        .bind(now())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// A user by name.
    pub async fn user(&self, name: &str) -> Result<Option<UserRecord>> {
        let row = sqlx::query("SELECT name, role, password_hash FROM users WHERE name = $1")
            .bind(name)
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| {
            Ok(UserRecord {
                name: r.try_get("name")?,
                role: r.try_get("role")?,
                password_hash: r.try_get("password_hash")?,
            })
        })
        .transpose()
    }

    /// Stores an API token by its sha256.
    pub async fn add_token(&self, name: &str, role: &str, token_sha256: &str) -> Result<()> {
        let _guard = self.write.lock().await;
        sqlx::query(
            "INSERT INTO tokens (name, role, token_sha256, created_at) VALUES ($1, $2, $3, $4)",
        )
        .bind(name)
        .bind(role)
        .bind(token_sha256)
        .bind(now())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// The (name, role) of the token with this sha256.
    pub async fn token(&self, token_sha256: &str) -> Result<Option<(String, String)>> {
        let row = sqlx::query("SELECT name, role FROM tokens WHERE token_sha256 = $1")
            .bind(token_sha256)
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| Ok((r.try_get("name")?, r.try_get("role")?)))
            .transpose()
    }

    /// Every API token (never its secret: only the hash is stored).
    pub async fn list_tokens(&self) -> Result<Vec<TokenRecord>> {
        let rows = sqlx::query("SELECT id, name, role, created_at FROM tokens ORDER BY id")
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                Ok(TokenRecord {
                    id: r.try_get("id")?,
                    name: r.try_get("name")?,
                    role: r.try_get("role")?,
                    created_at: r.try_get("created_at")?,
                })
            })
            .collect()
    }

    /// Revokes a token; `false` when there was none with this id.
    pub async fn delete_token(&self, id: i64) -> Result<bool> {
        let _guard = self.write.lock().await;
        let done = sqlx::query("DELETE FROM tokens WHERE id = $1")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Every user (name, role, created), without password hashes.
    pub async fn list_users(&self) -> Result<Vec<(String, String, String)>> {
        let rows = sqlx::query("SELECT name, role, created_at FROM users ORDER BY name")
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                Ok((
                    r.try_get("name")?,
                    r.try_get("role")?,
                    r.try_get("created_at")?,
                ))
            })
            .collect()
    }
}

impl Store {
    /// Inserts a job of this cell in `created`, and its creating transition
    /// (the nominal as its artifact), inside `tx`.
    async fn insert_new_job(
        &self,
        tx: &mut sqlx::Transaction<'_, sqlx::Any>,
        name: &str,
        parameters: &serde_json::Value,
        who: &str,
        nominal: &ArtifactRef,
        at: &str,
    ) -> Result<(JobRecord, TransitionRecord)> {
        let row = sqlx::query(
            "INSERT INTO jobs (name, parameters, created_by, created_at, cell_id) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(name)
        .bind(parameters.to_string())
        .bind(who)
        .bind(at)
        .bind(&*self.cell)
        .fetch_one(&mut **tx)
        .await?;
        let job_id: i64 = row.try_get("id")?;
        let transition = insert_transition(
            tx,
            job_id,
            "",
            State::Created,
            &NewTransition {
                event: "create",
                who,
                why: "job created",
                parameters: parameters.clone(),
                artifacts: std::slice::from_ref(nominal),
            },
            at,
        )
        .await?;
        let job = JobRecord {
            id: job_id,
            name: name.to_owned(),
            state: State::Created,
            parameters: parameters.clone(),
            created_by: who.to_owned(),
            created_at: at.to_owned(),
            cell_id: self.cell.to_string(),
        };
        Ok((job, transition))
    }
}

async fn insert_transition(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    job_id: i64,
    from: &str,
    to: State,
    new: &NewTransition<'_>,
    at: &str,
) -> Result<TransitionRecord> {
    let row = sqlx::query(
        "INSERT INTO transitions (job_id, from_state, to_state, event, who, at, why, parameters) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
    )
    .bind(job_id)
    .bind(from)
    .bind(to.to_string())
    .bind(new.event)
    .bind(new.who)
    .bind(at)
    .bind(new.why)
    .bind(new.parameters.to_string())
    .fetch_one(&mut **tx)
    .await?;
    let id: i64 = row.try_get("id")?;
    for a in new.artifacts {
        let size = i64::try_from(a.size)
            .map_err(|_| StoreError::Corrupt(format!("artifact size {} too large", a.size)))?;
        sqlx::query(
            "INSERT INTO artifacts (job_id, transition_id, kind, name, sha256, size, content_type, cell_id) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, (SELECT cell_id FROM jobs WHERE id = $1))",
        )
        .bind(job_id)
        .bind(id)
        .bind(&a.kind)
        .bind(&a.name)
        .bind(&a.sha256)
        .bind(size)
        .bind(&a.content_type)
        .execute(&mut **tx)
        .await?;
    }
    Ok(TransitionRecord {
        id,
        job_id,
        from_state: from.to_owned(),
        to_state: to.to_string(),
        event: new.event.to_owned(),
        who: new.who.to_owned(),
        at: at.to_owned(),
        why: new.why.to_owned(),
        parameters: new.parameters.clone(),
    })
}

fn json(text: &str) -> Result<serde_json::Value> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(format!("parameters JSON: {e}")))
}

fn job_from_row(r: &AnyRow) -> Result<JobRecord> {
    let state: Option<String> = r.try_get("state")?;
    let state = state
        .unwrap_or_default()
        .parse::<State>()
        .map_err(|e| StoreError::Corrupt(e.to_string()))?;
    Ok(JobRecord {
        id: r.try_get("id")?,
        name: r.try_get("name")?,
        state,
        parameters: json(&r.try_get::<String, _>("parameters")?)?,
        created_by: r.try_get("created_by")?,
        created_at: r.try_get("created_at")?,
        cell_id: r.try_get("cell_id")?,
    })
}

fn transition_from_row(r: &AnyRow) -> Result<TransitionRecord> {
    Ok(TransitionRecord {
        id: r.try_get("id")?,
        job_id: r.try_get("job_id")?,
        from_state: r.try_get("from_state")?,
        to_state: r.try_get("to_state")?,
        event: r.try_get("event")?,
        who: r.try_get("who")?,
        at: r.try_get("at")?,
        why: r.try_get("why")?,
        parameters: json(&r.try_get::<String, _>("parameters")?)?,
    })
}

fn artifact_from_row(r: &AnyRow) -> Result<ArtifactRecord> {
    Ok(ArtifactRecord {
        id: r.try_get("id")?,
        job_id: r.try_get("job_id")?,
        transition_id: r.try_get("transition_id")?,
        kind: r.try_get("kind")?,
        name: r.try_get("name")?,
        sha256: r.try_get("sha256")?,
        size: r.try_get("size")?,
        content_type: r.try_get("content_type")?,
    })
}

/// The URL without its password, for error messages.
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let creds = &url[scheme + 3..at];
            match creds.find(':') {
                Some(colon) => format!(
                    "{}{}:***{}",
                    &url[..scheme + 3],
                    &creds[..colon],
                    &url[at..]
                ),
                None => url.to_owned(),
            }
        }
        _ => url.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::redact;

    #[test]
    fn passwords_are_not_shown_in_errors() {
        assert_eq!(
            redact("postgres://u:secret@h:5432/db"),
            "postgres://u:***@h:5432/db"
        );
        assert_eq!(redact("postgres://u@h/db"), "postgres://u@h/db");
    }
}
