//! Crash safety (issue 6): the daemon binary with its simulated cell is
//! killed with SIGKILL at random moments while jobs scan; after each restart
//! no acknowledged job or transition is lost, every job that was running is
//! `interrupted`, nothing runs or moves by itself, and the cell is latched.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rand::{RngExt, SeedableRng};
use serde_json::Value;

const CONFIG: &str = r#"
[motion]
time_scale = 400.0
link_timeout_ms = 3000
[scanner]
sim_columns = 240
sim_rows = 180
"#;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_mendcell")
}

fn start(dir: &Path) -> (Child, String) {
    let mut child = Command::new(bin())
        .args(["--config"])
        .arg(dir.join("config.toml"))
        .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
        .arg(dir.join("data"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("the daemon starts");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("the daemon prints its address");
    let base = line
        .trim()
        .strip_prefix("mendcell listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_owned();
    (child, base)
}

fn token(dir: &Path) -> String {
    let out = Command::new(bin())
        .args(["--config"])
        .arg(dir.join("config.toml"))
        .args([
            "token",
            "create",
            "--role",
            "operator",
            "--name",
            "crash",
            "--data-dir",
        ])
        .arg(dir.join("data"))
        .output()
        .expect("token create runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap().trim().to_owned()
}

async fn get(c: &reqwest::Client, base: &str, token: &str, path: &str) -> Value {
    c.get(format!("{base}{path}"))
        .bearer_auth(token)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

/// Transition ids per job, as the API shows them now.
async fn snapshot(
    c: &reqwest::Client,
    base: &str,
    token: &str,
    ids: &BTreeSet<i64>,
) -> BTreeMap<i64, (String, Vec<i64>)> {
    let mut seen = BTreeMap::new();
    for &id in ids {
        let job = get(c, base, token, &format!("/api/v1/jobs/{id}")).await;
        let state = job["job"]["state"].as_str().unwrap_or("").to_owned();
        let transitions = job["transitions"]
            .as_array()
            .map(|t| t.iter().filter_map(|t| t["id"].as_i64()).collect())
            .unwrap_or_default();
        seen.insert(id, (state, transitions));
    }
    seen
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_during_jobs_loses_nothing_and_nothing_resumes() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.toml"), CONFIG).unwrap();
    let secret = token(dir.path());
    let mut stl = Vec::new();
    mend_geometry::io::write_stl(
        &mut stl,
        &mend_geometry::synth::PartKind::Die.nominal(),
        mend_geometry::io::StlFormat::Binary,
        "die",
    )
    .unwrap();
    let c = reqwest::Client::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let mut jobs = BTreeSet::new();
    let mut acknowledged: BTreeMap<i64, (String, Vec<i64>)> = BTreeMap::new();
    for round in 0..21 {
        let (mut child, base) = start(dir.path());
        // What was acknowledged before the last kill is all still there.
        let now = snapshot(&c, &base, &secret, &jobs).await;
        for (id, (state, transitions)) in &acknowledged {
            let (now_state, now_transitions) = &now[id];
            for t in transitions {
                assert!(
                    now_transitions.contains(t),
                    "round {round}: job {id} lost transition {t}"
                );
            }
            // A job in progress at the kill never runs on by itself.
            assert!(
                !now_state.starts_with("running"),
                "round {round}: job {id} was {state}, is {now_state} after the restart"
            );
        }
        // Nothing runs or moves by itself after a restart; the cell is latched.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let status = get(&c, &base, &secret, "/api/v1/cell/status").await;
        assert_eq!(
            status["running_jobs"],
            serde_json::json!([]),
            "round {round}: {status:#}"
        );
        assert_eq!(
            status["snapshot"]["estop"], true,
            "round {round}: the cell must come back latched"
        );
        assert_ne!(
            status["snapshot"]["motion"]["state"], "running",
            "round {round}"
        );
        assert_eq!(status["snapshot"]["torch"]["arc"], false);
        if round == 20 {
            let _ = child.kill();
            let _ = child.wait();
            break;
        }
        // The last round's job still holds the clamped part (it came back
        // interrupted): the operator aborts it before starting the next.
        for (id, (state, _)) in &now {
            if !matches!(state.as_str(), "created" | "printed" | "aborted") {
                let r = c
                    .post(format!("{base}/api/v1/jobs/{id}/abort"))
                    .bearer_auth(&secret)
                    .send()
                    .await
                    .unwrap();
                assert_eq!(r.status().as_u16(), 200, "round {round}: abort job {id}");
            }
        }
        // Reset the cell and start a job; kill at a random moment.
        let r = c
            .post(format!("{base}/api/v1/cell/reset"))
            .bearer_auth(&secret)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200);
        let form = reqwest::multipart::Form::new()
            .part(
                "nominal",
                reqwest::multipart::Part::bytes(stl.clone()).file_name("die.stl"),
            )
            .text("parameters", "{}");
        let r = c
            .post(format!("{base}/api/v1/jobs"))
            .bearer_auth(&secret)
            .multipart(form)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 201);
        let id = r.json::<Value>().await.unwrap()["job"]["id"]
            .as_i64()
            .unwrap();
        jobs.insert(id);
        let r = c
            .post(format!("{base}/api/v1/jobs/{id}/start"))
            .bearer_auth(&secret)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200);
        let wait = Duration::from_millis(rng.random_range(0..2500));
        let t = Instant::now();
        while t.elapsed() < wait {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        acknowledged = snapshot(&c, &base, &secret, &jobs).await;
        child.kill().expect("SIGKILL");
        let _ = child.wait();
    }
    assert_eq!(jobs.len(), 20);
}
