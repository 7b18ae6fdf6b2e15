//! A client of a daemon that runs the simulated cell (cell_job.rs,
//! sim_process.rs): REST with one token, waits on job states and the cell
//! status, artifacts as JSON, the generated die as a job.

use std::time::{Duration, Instant};

use mend_geometry::io::{self, StlFormat};
use serde_json::Value;

pub struct CellClient {
    /// host:port of the daemon.
    pub host: String,
    /// http://host:port
    pub base: String,
    pub token: String,
    pub http: reqwest::Client,
}

impl CellClient {
    /// GET `path` as JSON (fails the test on a body that is not JSON).
    pub async fn get(&self, path: &str) -> Value {
        let body = self.text(path).await;
        serde_json::from_str(&body).unwrap_or_else(|e| panic!("GET {path}: {e}: {body}"))
    }
    pub async fn text(&self, path: &str) -> String {
        self.http
            .get(format!("{}{path}", self.base))
            .bearer_auth(&self.token)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }
    pub async fn motion(&self) -> Value {
        self.get("/api/v1/cell/status").await["snapshot"]["motion"].clone()
    }
    /// Waits until the motion state is `want`; returns the motion status.
    pub async fn wait_motion(&self, want: &str, limit: Duration) -> Value {
        let deadline = Instant::now() + limit;
        loop {
            let m = self.motion().await;
            if m["state"] == want {
                return m;
            }
            assert!(Instant::now() < deadline, "motion still {m}, not {want}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    pub async fn post(&self, path: &str) -> (u16, Value) {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(&self.token)
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
    }
    pub async fn wait_state(&self, id: i64, want: &str, limit: Duration) -> Value {
        let deadline = Instant::now() + limit;
        loop {
            let job = self.get(&format!("/api/v1/jobs/{id}")).await;
            let state = job["job"]["state"].as_str().unwrap_or("").to_owned();
            if state == want {
                return job;
            }
            assert!(
                !state.starts_with("failed") && !state.starts_with("aborted"),
                "job {id} is {state} while waiting for {want}: {:#}",
                job["transitions"]
            );
            assert!(
                Instant::now() < deadline,
                "job {id} still {state}, not {want}"
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    pub async fn artifact_json(&self, job: &Value, kind: &str) -> Value {
        let id = job["artifacts"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|a| a["kind"] == kind)
            .map(|a| a["id"].as_i64().unwrap())
            .max()
            .unwrap_or_else(|| panic!("no {kind} artifact"));
        self.get(&format!("/api/v1/jobs/{}/artifacts/{id}", job["job"]["id"]))
            .await
    }
    /// POSTs `body` as JSON: (status, JSON reply or null).
    pub async fn post_json(&self, path: &str, body: &Value) -> (u16, Value) {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(&self.token)
            .json(body)
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
    }
    /// Polls the cell status until `ok(snapshot)`; returns the status.
    pub async fn wait_status(
        &self,
        what: &str,
        limit: Duration,
        ok: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = Instant::now() + limit;
        loop {
            let status = self.get("/api/v1/cell/status").await;
            if ok(&status["snapshot"]) {
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "{what} not seen within {limit:?}: {status:#}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    /// Uploads the generated die as a new job (not started); its id.
    pub async fn create_die_job(&self) -> i64 {
        let mut stl = Vec::new();
        io::write_stl(
            &mut stl,
            &mend_geometry::synth::PartKind::Die.nominal(),
            StlFormat::Binary,
            "die",
        )
        .unwrap();
        let form = reqwest::multipart::Form::new()
            .part(
                "nominal",
                reqwest::multipart::Part::bytes(stl).file_name("die.stl"),
            )
            .text("parameters", "{}");
        let created: Value = self
            .http
            .post(format!("{}/api/v1/jobs", self.base))
            .bearer_auth(&self.token)
            .multipart(form)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        created["job"]["id"]
            .as_i64()
            .unwrap_or_else(|| panic!("a job id: {created}"))
    }
    /// The live feed with this client's token.
    pub async fn ws(&self, topics: &str) -> super::Ws {
        super::connect_ws(&self.host, &self.token, topics).await
    }
}
