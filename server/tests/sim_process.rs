//! `mendcell sim` as its own process, with the daemon pointed at it exactly
//! as at hardware: the KFLOP driver on the simulator's pty (`[motion] kind =
//! "kflop"`), the PTA bridge driver on the bridge simulator's pty (`[torch]
//! kind = "bridge"`), the shim client at the simulated shim's URL
//! (`[scanner] kind = "http"`, `sim_world = true`).
//!
//! Killing the simulator mid-program is a pulled cable on every device at
//! once: the daemon must latch the cell with the arc off and motion stopped
//! within 300 ms (issue #7, "Faults"), fail the job with the reason, and
//! reconnect when the simulator comes back on the same paths and port.

mod common;

use common::cell::CellClient;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mendcell::auth::{new_secret, Role};
use mendcell::Settings;
use serde_json::Value;

const SNIPPET_BEGIN: &str = "# --- config.toml for the daemon ---";
const SNIPPET_END: &str = "# --- end ---";

/// The simulator's own config: time-scaled motion; frames (~0.6 mm
/// sampling) and a cavity (5 mm) as in cell_job.rs, the smallest that still
/// give the damage step a region.
const SIM_CONFIG: &str = "[motion]\ntime_scale = 400.0\n\n\
     [scanner]\nsim_columns = 960\nsim_rows = 720\n\n\
     [sim]\ndamage_size_mm = 5.0\n";

/// A running `mendcell sim`; killed when dropped.
struct SimProcess {
    child: Child,
    /// The config.toml keys it printed.
    snippet: String,
}

impl Drop for SimProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn_sim(config: &Path, dir: &Path, scanner_bind: &str) -> SimProcess {
    let mut child = Command::new(env!("CARGO_BIN_EXE_mendcell"))
        .arg("--config")
        .arg(config)
        .arg("sim")
        .arg("--dir")
        .arg(dir)
        .args(["--scanner-bind", scanner_bind])
        // A loaded 2-core CI box can hold the heartbeat back past 300 ms
        // (the simulator shares the daemon's CPUs, unlike the firmware);
        // the watchdog itself is tested in torch_cell.rs.
        .args(["--bridge-watchdog-ms", "3000"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start mendcell sim");
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { return };
            if tx.send(line).is_err() {
                return;
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut snippet = String::new();
    let mut inside = false;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let line = rx
            .recv_timeout(left)
            .expect("mendcell sim printed its config snippet within 60 s");
        if line == SNIPPET_BEGIN {
            inside = true;
        } else if line == SNIPPET_END {
            break;
        } else if inside {
            snippet.push_str(&line);
            snippet.push('\n');
        }
    }
    SimProcess { child, snippet }
}

/// The daemon's settings: the simulator's snippet plus fast test values.
fn daemon_settings(snippet: &str, data_dir: &Path) -> Settings {
    let mut table: toml::Table = snippet.parse().expect("the snippet is TOML");
    let mut set = |section: &str, key: &str, value: toml::Value| {
        table
            .entry(section)
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .expect("a table")
            .insert(key.to_owned(), value);
    };
    set("server", "bind", "127.0.0.1:0".into());
    set(
        "server",
        "data_dir",
        data_dir.to_string_lossy().into_owned().into(),
    );
    set("server", "max_upload_mb", 16.into());
    // As cell_job.rs: a loaded 2-core box can stall a reply past the
    // defaults. Link loss is still seen at once (the pty closes).
    set("motion", "link_timeout_ms", 3000.into());
    set("torch", "ack_timeout_ms", 2000.into());
    set("torch", "pre_flow_s", 0.05.into());
    set("torch", "post_flow_s", 0.05.into());
    // Reconnect quickly after the simulator comes back.
    set("motion", "reconnect_ms", 200.into());
    set("scanner", "health_interval_ms", 200.into());
    Settings::from_toml(&table.to_string(), Path::new("daemon.toml"))
        .expect("the snippet and the test keys make a valid config")
}

/// Uploads the generated die and starts a job on it; its id.
async fn start_job(c: &CellClient) -> i64 {
    let id = c.create_die_job().await;
    let (code, body) = c.post(&format!("/api/v1/jobs/{id}/start")).await;
    assert_eq!(code, 200, "{body}");
    id
}

fn all_connected(s: &Value) -> bool {
    s["motion"]["connected"] == true
        && s["torch"]["connected"] == true
        && s["scanner"]["connected"] == true
}

/// Waits for the cell to latch after the simulator was killed at
/// `killed_ms`: within 300 ms, the arc off, the torch saying why it is down.
/// The latched snapshot.
async fn wait_latched(c: &CellClient, what: &str, killed_ms: u64) -> Value {
    let latched = c
        .wait_status(what, Duration::from_secs(10), |s| {
            s["estop"] == true && s["torch"]["connected"] == false
        })
        .await;
    let snap = latched["snapshot"].clone();
    let reaction_ms = snap["time_ms"].as_u64().unwrap().saturating_sub(killed_ms);
    eprintln!("{what}: {reaction_ms} ms after the kill");
    assert!(
        reaction_ms <= 300,
        "latched {reaction_ms} ms after the kill: {snap:#}"
    );
    assert_eq!(snap["torch"]["arc"], false, "{snap:#}");
    assert!(
        snap["torch"]["fault"]
            .as_str()
            .is_some_and(|f| !f.is_empty()),
        "the torch says why it is down: {snap:#}"
    );
    snap
}

/// Waits up to 30 s for job `id` to fail; asserts it failed as `want`
/// (`failed:scan`, …) and returns the reason of its last transition.
async fn wait_failed(c: &CellClient, id: i64, want: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(30);
    let job = loop {
        let job = c.get(&format!("/api/v1/jobs/{id}")).await;
        let state = job["job"]["state"].as_str().unwrap_or("").to_owned();
        if state.starts_with("failed") {
            break job;
        }
        assert!(
            Instant::now() < deadline,
            "job {id} did not fail: it is {state}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(job["job"]["state"], want, "{:#}", job["transitions"]);
    let why = job["transitions"].as_array().unwrap().last().unwrap()["why"]
        .as_str()
        .unwrap()
        .to_owned();
    assert!(!why.is_empty(), "the failure has a reason");
    eprintln!("job {id} {want}: {why}");
    why
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemon_runs_on_mendcell_sim_and_a_killed_simulator_latches_the_cell() {
    let dir = tempfile::tempdir().unwrap();
    let sim_config = dir.path().join("sim.toml");
    std::fs::write(&sim_config, SIM_CONFIG).unwrap();
    let links = dir.path().join("links");
    let sim = spawn_sim(&sim_config, &links, "127.0.0.1:0");
    let settings = daemon_settings(&sim.snippet, &dir.path().join("data"));
    assert_eq!(
        settings.torch.device,
        links.join("pta_bridge").to_string_lossy()
    );
    let scanner_url = settings.scanner.url.clone();

    let app = mendcell::cli::serve::start_daemon(settings).await.unwrap();
    let (token, hash) = new_secret().unwrap();
    app.runner()
        .store()
        .add_token("test", Role::Operator.as_str(), &hash)
        .await
        .unwrap();
    let c = CellClient {
        host: format!("127.0.0.1:{}", app.port()),
        base: format!("http://127.0.0.1:{}", app.port()),
        token,
        http: reqwest::Client::new(),
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until_stopped(async {
        let _ = stopped.await;
    }));

    // Every device of the other process answers through its real driver.
    let status = c
        .wait_status(
            "all three devices connected",
            Duration::from_secs(30),
            all_connected,
        )
        .await;
    // Every device is a simulator in another process, and the snapshot
    // says so: ptys for the serial devices, `mendcell sim`'s shim.
    assert_eq!(
        status["hardware"], "sim-process",
        "no device is in-process, all are simulated: {status:#}"
    );
    let devices = &status["snapshot"]["devices"];
    assert_eq!(devices["motion"]["link"], "pty", "{devices:#}");
    assert_eq!(devices["torch"]["link"], "pty", "{devices:#}");
    assert_eq!(devices["scanner"]["link"], "http", "{devices:#}");
    assert_eq!(devices["scanner"]["simulated"], true, "{devices:#}");
    assert_eq!(status["snapshot"]["scanner"]["device"], "PhoXi-sim");
    let (code, body) = c.post("/api/v1/cell/reset").await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(body["snapshot"]["estop"], false);

    // Job 1: pull every cable at once while a scan program runs.
    let first = start_job(&c).await;
    c.wait_status("a scan program running", Duration::from_secs(120), |s| {
        s["program"].as_str().is_some()
    })
    .await;
    let killed_ms = now_ms();
    drop(sim);
    wait_latched(&c, "the cell latched after the kill", killed_ms).await;
    let motion_down = c
        .wait_status("motion stopped", Duration::from_secs(5), |s| {
            s["motion"]["state"] != "running"
        })
        .await;
    assert_eq!(
        motion_down["snapshot"]["motion"]["connected"], false,
        "{motion_down:#}"
    );
    wait_failed(&c, first, "failed:scan").await;

    // The simulator comes back on the same links and port: the daemon
    // reconnects by itself, and an operator reset re-arms the cell.
    let port = scanner_url.rsplit(':').next().unwrap();
    let sim = spawn_sim(&sim_config, &links, &format!("127.0.0.1:{port}"));
    c.wait_status(
        "the devices reconnected",
        Duration::from_secs(30),
        all_connected,
    )
    .await;
    let (code, body) = c.post("/api/v1/cell/reset").await;
    assert_eq!(code, 200, "{body}");

    // Job 2 scans the worn copy the simulator clamped from the job's own
    // nominal (PUT /sim/part) at the angles its KFLOP simulator reached,
    // and the daemon finds the one cavity in it.
    // The failed job still holds the clamped part: the operator aborts it
    // to free the cell for the next one.
    let (code, body) = c.post(&format!("/api/v1/jobs/{first}/abort")).await;
    assert_eq!(code, 200, "{body}");
    let second = start_job(&c).await;
    let deadline = Instant::now() + Duration::from_secs(600);
    let job = loop {
        let job = c.get(&format!("/api/v1/jobs/{second}")).await;
        let state = job["job"]["state"].as_str().unwrap_or("").to_owned();
        assert!(
            !["failed:scan", "failed:align", "failed:extract"].contains(&state.as_str()),
            "{state}: {:#}",
            job["transitions"]
        );
        if job["artifacts"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["kind"] == "report")
        {
            break job;
        }
        assert!(
            Instant::now() < deadline,
            "no damage report after 600 s; job is {state}"
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    let plan = c.artifact_json(&job, "scan_plan").await;
    assert_eq!(plan["calibration_version"], "sim-default", "{plan:#}");
    let report = c.artifact_json(&job, "report").await;
    assert_eq!(
        report["damage"]["regions"].as_array().unwrap().len(),
        1,
        "one cavity: {:#}",
        report["damage"]
    );

    // Job 2 goes on: milled, re-scanned, and then every cable is pulled
    // while its deposition program runs. The job fails at `print` with the
    // reason, the cell latches with the arc off, and when the simulator is
    // back nothing resumes: the job stays failed, no program runs.
    c.wait_state(
        second,
        "awaiting_approval:machine",
        Duration::from_secs(120),
    )
    .await;
    let (code, body) = c.post(&format!("/api/v1/jobs/{second}/approve")).await;
    assert_eq!(code, 200, "{body}");
    c.wait_state(second, "awaiting_approval:print", Duration::from_secs(600))
        .await;
    let (code, body) = c.post(&format!("/api/v1/jobs/{second}/approve")).await;
    assert_eq!(code, 200, "{body}");
    let depositing = c
        .wait_status(
            "the arc burning in the deposition program",
            Duration::from_secs(120),
            |s| {
                s["torch"]["arc"] == true
                    && s["program"]
                        .as_str()
                        .is_some_and(|p| p.starts_with(&format!("job-{second}/deposit")))
            },
        )
        .await;
    let killed_ms = now_ms();
    drop(sim);
    eprintln!(
        "sim killed mid-deposition at line {}, arc {}, pilot {}",
        depositing["snapshot"]["motion"]["program_line"],
        depositing["snapshot"]["torch"]["arc"],
        depositing["snapshot"]["torch"]["pilot"]
    );
    wait_latched(
        &c,
        "the cell latched after the kill mid-deposition",
        killed_ms,
    )
    .await;
    let why = wait_failed(&c, second, "failed:print").await;
    assert!(
        why.contains("deposit") && (why.contains("link") || why.contains("connected")),
        "the failure names the program and the lost link: {why}"
    );
    let sim = spawn_sim(&sim_config, &links, &format!("127.0.0.1:{port}"));
    let back = c
        .wait_status(
            "the devices reconnected after the kill mid-deposition",
            Duration::from_secs(30),
            all_connected,
        )
        .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let still = c.get("/api/v1/cell/status").await;
    let s = &still["snapshot"];
    assert_eq!(s["estop"], true, "latched until an operator resets: {s:#}");
    assert_eq!(s["program"], Value::Null, "no program runs: {s:#}");
    assert_eq!(s["torch"]["arc"], false, "{s:#}");
    assert_eq!(s["torch"]["pilot"], false, "{s:#}");
    assert_eq!(
        s["motion"]["position"], back["snapshot"]["motion"]["position"],
        "no axis moved after the reconnect"
    );
    let job = c.get(&format!("/api/v1/jobs/{second}")).await;
    assert_eq!(
        job["job"]["state"], "failed:print",
        "the job waits for an operator: {:#}",
        job["transitions"]
    );
    drop(sim);
    let _ = stop.send(());
    server.await.unwrap().unwrap();
}

/// `mendcell demo --once` on fast simulated-cell settings: the job on the
/// bundled die runs to `printed` with the gates approved by the demo, which
/// prints the dashboard URL, a login, the job id and the report it wrote.
#[test]
fn demo_once_runs_the_bundled_job_to_printed() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("fast.toml");
    std::fs::write(
        &config,
        "[motion]\ntime_scale = 400.0\nlink_timeout_ms = 3000\n\n\
         [torch]\nsim_watchdog_ms = 3000\nack_timeout_ms = 2000\npre_flow_s = 0.05\npost_flow_s = 0.05\n\n\
         [toolpath.deposit]\ninterlayer_dwell_s = 0.5\n\n\
         [scanner]\nsim_columns = 960\nsim_rows = 720\n\n\
         [sim]\ndamage_size_mm = 5.0\n",
    )
    .unwrap();
    let out_dir = dir.path().join("demo");
    let out = Command::new(env!("CARGO_BIN_EXE_mendcell"))
        .arg("--config")
        .arg(&config)
        .args(["demo", "--once", "--bind", "127.0.0.1:0", "--out"])
        .arg(&out_dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(stdout.contains("dashboard: http://127.0.0.1:"), "{stdout}");
    assert!(stdout.contains("log in as demo / mc_"), "{stdout}");
    let line = stdout
        .lines()
        .find(|l| l.starts_with("job ") && l.contains(" printed in "))
        .unwrap_or_else(|| panic!("no 'job N printed' line: {stdout}"));
    let id: i64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    let report_path = out_dir.join(format!("job-{id}-report.json"));
    assert!(line.contains(&report_path.display().to_string()), "{line}");
    let report: Value =
        serde_json::from_slice(&std::fs::read(&report_path).unwrap()).expect("the report is JSON");
    assert_eq!(report["job"]["id"], id, "{report:#}");
    assert_eq!(report["job"]["state"], "printed", "{report:#}");
    assert!(
        !report["validation"].as_array().unwrap().is_empty(),
        "the report has its validation table: {report:#}"
    );
    assert!(out_dir.join(format!("job-{id}-report.html")).is_file());
}

/// Killing `mendcell sim` while a deposition program burns the arc: the
/// daemon's cell (the same `CellRuntime` the daemon builds, pointed at the
/// simulator's ptys and shim) must turn the arc off first and then stop
/// motion, both within 300 ms of the kill (issue #7, "Faults"), fail the
/// program with the reason, reconnect when the simulator comes back, and
/// stay latched: nothing resumes or re-arms by itself.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_mendcell_sim_mid_deposition_turns_the_arc_off_before_motion_stops_and_stays_latched(
) {
    use mend_cell::cell::ProgramKind;
    use mend_cell::runtime::CellRuntime;
    use mend_cell::{CellSnapshot, MotionState};

    let dir = tempfile::tempdir().unwrap();
    let sim_config = dir.path().join("sim.toml");
    // Real time: the pass below takes seconds, so the kill lands mid-pass.
    std::fs::write(&sim_config, "[motion]\ntime_scale = 1.0\n").unwrap();
    let links = dir.path().join("links");
    let sim = spawn_sim(&sim_config, &links, "127.0.0.1:0");
    let settings = daemon_settings(&sim.snippet, &dir.path().join("data"));
    let scanner_url = settings.scanner.url.clone();
    let runtime = std::sync::Arc::new(
        CellRuntime::start(
            &settings.cell_sections(),
            mend_cell::events::EventSink::none(),
            &dir.path().join("run"),
        )
        .await
        .expect("the daemon's cell starts on mendcell sim"),
    );
    let cell = runtime.cell().clone();
    let mut snapshots = runtime.snapshot();
    let base = runtime.snapshot();
    let wait_for = |what: &'static str, limit: Duration, ok: fn(&CellSnapshot) -> bool| {
        let mut rx = base.clone();
        async move {
            let deadline = tokio::time::Instant::now() + limit;
            loop {
                if ok(&rx.borrow_and_update()) {
                    return rx.borrow().clone();
                }
                match tokio::time::timeout_at(deadline, rx.changed()).await {
                    Ok(Ok(())) => {}
                    _ => panic!("{what} not seen within {limit:?}: {:#?}", *rx.borrow()),
                }
            }
        }
    };
    let connected =
        |s: &CellSnapshot| s.motion.connected && s.torch.connected && s.scanner.connected;
    let snap = wait_for("all devices connected", Duration::from_secs(30), connected).await;
    assert_eq!(snap.kind, "sim-process", "{:#?}", snap.devices);
    cell.reset("test").await.expect("reset");

    // Gas, pilot, arc, then a 40 mm pass at 5 mm/s.
    let program =
        "G21 G90\nM102 P20\nM103 P20\nM106\nM104\nM100\nG1 X40 F300\nM101\nM105\nM107\nM30\n";
    let run = {
        let cell = cell.clone();
        tokio::spawn(async move {
            cell.run_program("deposit-test", Some(1), program, ProgramKind::Deposit)
                .await
        })
    };
    wait_for(
        "the arc burning in the pass",
        Duration::from_secs(30),
        |s| s.torch.arc && s.motion.state == MotionState::Running,
    )
    .await;
    let before = cell.safe_state_log().len();
    let killed = std::time::Instant::now();
    drop(sim);

    let result = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .expect("the program ends after the kill")
        .unwrap();
    let why = result.expect_err("the program fails").to_string();
    eprintln!("program failed: {why}");
    assert!(
        why.contains("link") || why.contains("connected"),
        "the failure names the lost link: {why}"
    );
    let log = cell.safe_state_log();
    let first = log
        .get(before)
        .unwrap_or_else(|| panic!("no safe state ran after the kill: {log:#?}"));
    let step = |what: &str| {
        first
            .steps
            .iter()
            .find(|s| s.what == what)
            .unwrap_or_else(|| panic!("no {what} step: {first:#?}"))
    };
    let (arc, motion) = (step("arc off"), step("motion stop"));
    let ms = |t: std::time::Instant| t.duration_since(killed).as_secs_f64() * 1e3;
    eprintln!(
        "safe state after the kill ({}): arc off {:.0}–{:.0} ms, motion stop {:.0}–{:.0} ms",
        first.why,
        ms(arc.started),
        ms(arc.finished),
        ms(motion.started),
        ms(motion.finished)
    );
    assert!(
        arc.finished <= motion.started,
        "arc off strictly before motion stop: {first:#?}"
    );
    assert!(
        ms(motion.finished) <= 300.0,
        "arc off and motion stopped within 300 ms of the kill: {first:#?}"
    );
    let after = snapshots.borrow_and_update().clone();
    assert!(after.estop, "latched: {after:#?}");
    assert_ne!(after.motion.state, MotionState::Running, "{after:#?}");

    // The simulator comes back on the same links and port: the drivers
    // reopen them by themselves; the new bridge boots with every relay off.
    let port = scanner_url.rsplit(':').next().unwrap();
    let sim = spawn_sim(&sim_config, &links, &format!("127.0.0.1:{port}"));
    let back = wait_for(
        "the devices reconnected",
        Duration::from_secs(30),
        connected,
    )
    .await;
    // Nothing resumes: still latched, no program, the arc off, the axes
    // standing still.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let still = snapshots.borrow_and_update().clone();
    assert!(
        still.estop,
        "still latched until an operator resets: {still:#?}"
    );
    assert_eq!(still.program, None, "{still:#?}");
    assert!(!still.torch.arc && !still.torch.pilot, "{still:#?}");
    assert_eq!(still.motion.state, MotionState::Idle, "{still:#?}");
    assert_eq!(still.motion.position, back.motion.position, "no axis moved");
    // A deposition program is refused until then.
    let refused = cell
        .run_program("deposit-again", Some(1), program, ProgramKind::Deposit)
        .await
        .expect_err("refused while latched")
        .to_string();
    assert!(refused.contains("latched"), "{refused}");
    cell.reset("test")
        .await
        .expect("an operator re-arms the cell");
    drop(sim);
}
