//! The store against SQLite always, and against PostgreSQL when
//! MENDCELL_TEST_POSTGRES_URL is set (each test in its own schema).

mod common;

use mendcell::jobs::state::{ArtifactRef, State, Step};
use mendcell::store::{NewTransition, Store, StoreError};

fn artifact(name: &str, sha: char) -> ArtifactRef {
    ArtifactRef {
        kind: "report".into(),
        name: name.into(),
        sha256: sha.to_string().repeat(64),
        size: 12,
        content_type: "application/json".into(),
    }
}

/// A store per backend: SQLite in `dir`, plus PostgreSQL in a fresh schema.
async fn stores(dir: &std::path::Path, test: &str) -> Vec<(&'static str, Store)> {
    let mut stores = vec![("sqlite", Store::open("", dir).await.unwrap())];
    let schema = format!(
        "t_{test}_{}_{}",
        std::process::id(),
        dir.file_name()
            .unwrap()
            .to_string_lossy()
            .to_lowercase()
            .replace(|c: char| !c.is_ascii_alphanumeric(), "")
    );
    if let Some(url) = common::fresh_postgres_schema(&schema, "the store tests").await {
        stores.push(("postgres", Store::connect(&url).await.unwrap()));
    }
    stores
}

#[tokio::test]
async fn jobs_and_transitions_are_appended_and_read_back() {
    let dir = tempfile::tempdir().unwrap();
    for (backend, store) in stores(dir.path(), "jobs").await {
        let params = serde_json::json!({"tolerance_mm": 0.2});
        let (job, first) = store
            .create_job(
                "blade 7",
                &params,
                "token:mes",
                &artifact("nominal.stl", 'a'),
            )
            .await
            .unwrap();
        assert_eq!(job.state, State::Created, "{backend}");
        assert_eq!(
            (first.from_state.as_str(), first.to_state.as_str()),
            ("", "created")
        );
        let t = store
            .record_transition(
                job.id,
                State::Created,
                State::Running(Step::Scan),
                &NewTransition {
                    event: "start",
                    who: "user:ana",
                    why: "go",
                    parameters: serde_json::json!({}),
                    artifacts: &[],
                },
            )
            .await
            .unwrap();
        let produced = [artifact("scan.json", 'b'), artifact("view_1.json", 'c')];
        store
            .record_transition(
                job.id,
                State::Running(Step::Scan),
                State::Scanned,
                &NewTransition {
                    event: "step_succeeded",
                    who: "runner",
                    why: "ok",
                    parameters: serde_json::json!({}),
                    artifacts: &produced,
                },
            )
            .await
            .unwrap();
        // A stale writer that still believes the job is created is refused.
        let err = store
            .record_transition(
                job.id,
                State::Created,
                State::Aborted,
                &NewTransition {
                    event: "abort",
                    who: "x",
                    why: "",
                    parameters: serde_json::json!({}),
                    artifacts: &[],
                },
            )
            .await
            .unwrap_err();
        assert!(
            matches!(err, StoreError::Conflict { .. }),
            "{backend}: {err}"
        );
        assert!(matches!(
            store
                .record_transition(
                    9999,
                    State::Created,
                    State::Aborted,
                    &NewTransition {
                        event: "abort",
                        who: "x",
                        why: "",
                        parameters: serde_json::json!({}),
                        artifacts: &[]
                    }
                )
                .await,
            Err(StoreError::NoSuchJob(9999))
        ));

        let read = store.job(job.id).await.unwrap().unwrap();
        assert_eq!(read.state, State::Scanned, "{backend}");
        assert_eq!(read.parameters, params);
        let transitions = store.transitions(job.id).await.unwrap();
        let states: Vec<&str> = transitions.iter().map(|t| t.to_state.as_str()).collect();
        assert_eq!(states, ["created", "running:scan", "scanned"], "{backend}");
        assert_eq!(transitions[1], t);
        let artifacts = store.artifacts(job.id).await.unwrap();
        let names: Vec<&str> = artifacts.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(
            names,
            ["nominal.stl", "scan.json", "view_1.json"],
            "{backend}"
        );
        assert_eq!(artifacts[1].transition_id, transitions[2].id);
        assert_eq!(
            store
                .artifact(job.id, artifacts[2].id)
                .await
                .unwrap()
                .as_ref(),
            Some(&artifacts[2])
        );
        assert_eq!(
            store.artifact(job.id + 1, artifacts[2].id).await.unwrap(),
            None
        );

        let (other, _) = store
            .create_job(
                "other",
                &serde_json::json!({}),
                "x",
                &artifact("nominal.stl", 'a'),
            )
            .await
            .unwrap();
        let by = |s: &'static str| {
            let store = store.clone();
            async move {
                store
                    .list_jobs(Some(s), 100, 0)
                    .await
                    .unwrap()
                    .iter()
                    .map(|j| j.id)
                    .collect::<Vec<_>>()
            }
        };
        assert_eq!(by("scanned").await, [job.id], "{backend}");
        assert_eq!(by("created").await, [other.id], "{backend}");
        assert_eq!(by("running").await, Vec::<i64>::new());
        let all = store.list_jobs(None, 100, 0).await.unwrap();
        assert_eq!(
            all.iter().map(|j| j.id).collect::<Vec<_>>(),
            [other.id, job.id]
        );
        assert_eq!(store.list_jobs(None, 1, 1).await.unwrap()[0].id, job.id);
        store.close().await;
    }
}

#[tokio::test]
async fn users_tokens_and_sessions_are_found_by_hash() {
    let dir = tempfile::tempdir().unwrap();
    for (backend, store) in stores(dir.path(), "auth").await {
        store
            .add_user("ana", "operator", "$argon2id$fake")
            .await
            .unwrap();
        let dup = store.add_user("ana", "admin", "x").await.unwrap_err();
        assert!(
            matches!(dup, StoreError::Duplicate { .. }),
            "{backend}: {dup}"
        );
        let user = store.user("ana").await.unwrap().unwrap();
        assert_eq!(
            (user.role.as_str(), user.password_hash.as_str()),
            ("operator", "$argon2id$fake")
        );
        assert_eq!(store.user("bob").await.unwrap(), None);
        store
            .add_token("mes", "viewer", &"f".repeat(64))
            .await
            .unwrap();
        assert_eq!(
            store.token(&"f".repeat(64)).await.unwrap(),
            Some(("mes".into(), "viewer".into()))
        );
        assert_eq!(store.token(&"e".repeat(64)).await.unwrap(), None);
        store
            .add_session(&"d".repeat(64), "ana", 1_000)
            .await
            .unwrap();
        let expiry = mendcell::store::sessions::SessionExpiry {
            idle_s: 60,
            max_s: 600,
        };
        assert_eq!(
            store.session(&"d".repeat(64), 1_030, expiry).await.unwrap(),
            Some(("ana".into(), "operator".into()))
        );
        store.close().await;
    }
}

#[tokio::test]
async fn sqlite_runs_in_wal_mode_and_survives_reopening() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open("", dir.path()).await.unwrap();
    let (job, _) = store
        .create_job(
            "j",
            &serde_json::json!({}),
            "x",
            &artifact("nominal.stl", 'a'),
        )
        .await
        .unwrap();
    store.close().await;
    assert!(dir.path().join("mendcell.db").is_file());
    let store = Store::open("", dir.path()).await.unwrap();
    assert_eq!(
        store.job(job.id).await.unwrap().unwrap().state,
        State::Created
    );
    assert_eq!(store.pragma("journal_mode").await.unwrap(), "wal");
    assert_eq!(store.pragma("synchronous").await.unwrap(), "2", "FULL");
    store.close().await;
}
