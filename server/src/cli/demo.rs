//! `mendcell demo`: the daemon and the simulated cell together, running one
//! repair job on a bundled part (the generated die with a cavity) end to end,
//! with the dashboard to watch it; `--once` runs the job to `printed` by
//! itself and exits. `--offline` is a tour without the daemon: the
//! file formats, then scan to damage on simulated views.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use mend_geometry::io::{self, PlyWriteOptions, StlFormat};
use mend_geometry::math::{Point3, Vector3};
use mend_geometry::pipeline::scan_to_damage;
use mend_geometry::registration::merge::{merge_views, View};
use mend_geometry::synth;
use mend_geometry::{PointCloud, TriMesh};

use crate::config::Settings;

/// A closed box `size` mm, corner at the origin, outward winding.
pub fn block(size: Vector3) -> TriMesh {
    TriMesh::cuboid(size)
}

/// Points on the top face of the block every `step` mm, as a scanner sees it.
fn top_scan(size: Vector3, step: f64) -> PointCloud {
    let mut cloud = PointCloud {
        normals: Some(Vec::new()),
        colors: Some(Vec::new()),
        confidence: Some(Vec::new()),
        ..Default::default()
    };
    let (nx, ny) = ((size.x / step) as usize, (size.y / step) as usize);
    for i in 0..=nx {
        for j in 0..=ny {
            cloud
                .points
                .push(Point3::new(i as f64 * step, j as f64 * step, size.z));
            if let Some(n) = cloud.normals.as_mut() {
                n.push(Vector3::z());
            }
            if let Some(c) = cloud.colors.as_mut() {
                c.push([235, 235, 230]);
            }
            if let Some(q) = cloud.confidence.as_mut() {
                q.push(1.0);
            }
        }
    }
    cloud
}

/// The offline tour: file formats, then scan to damage on simulated views.
pub fn run_offline(
    dir: Option<&Path>,
    settings: &Settings,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let temp;
    let dir = match dir {
        Some(d) => {
            std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
            d.to_path_buf()
        }
        None => {
            temp = std::env::temp_dir().join(format!("mendcell-demo-{}", std::process::id()));
            std::fs::create_dir_all(&temp)
                .with_context(|| format!("cannot create {}", temp.display()))?;
            temp
        }
    };
    let size = Vector3::new(40.0, 30.0, 20.0);
    let part = block(size);
    let stl_binary = dir.join("block_40x30x20.stl");
    let stl_ascii = dir.join("block_40x30x20_ascii.stl");
    let scan = dir.join("block_top_scan.ply");
    io::write_stl_file(&stl_binary, &part, StlFormat::Binary)?;
    io::write_stl_file(&stl_ascii, &part, StlFormat::Ascii)?;
    io::write_ply_file(
        &scan,
        &top_scan(size, 0.5),
        &[],
        &PlyWriteOptions::default(),
    )?;

    let mut say = |line: &str| super::out_line(out, line);
    say("mendcell demo: strict file formats, then scan to damage on a simulated cell.");
    say(&format!(
        "Wrote a generated part and a simulated top-face scan to {}:",
        dir.display()
    ));
    for path in [&stl_binary, &stl_ascii, &scan] {
        let line = super::inspect::summarize(path, settings.io.stl_weld_tolerance_mm)
            .with_context(|| format!("reading back {}", path.display()))?;
        say(&format!("  {line}"));
    }

    // A worn die on the table, six simulated scanner views, merged, aligned
    // with no initial guess and its damage extracted.
    let case = synth::standard_case(
        synth::PartKind::Die,
        synth::DamageCase::One(synth::DamageKind::Cavity),
    )?;
    let truth_volume = case.missing_volume_mm3(0.2)?;
    let scene = synth::default_scene(case);
    let started = std::time::Instant::now();
    let sims = synth::simulate_views(
        &scene,
        &synth::ScannerModel::default(),
        &synth::default_scan_plan(),
        7,
    )?;
    let views: Vec<View> = sims.into_iter().map(synth::SimView::into_view).collect();
    let raw_points: usize = views.iter().map(|v| v.cloud_in_scanner.len()).sum();
    let merged = merge_views(
        &views,
        &scene.table,
        &scene.machine_from_scanner,
        &settings.merge.config(),
    );
    let result = scan_to_damage(
        scene.part.nominal(),
        &merged.cloud,
        &settings.repair_config(),
        &mut |_| {},
    )?;
    let est = result.alignment.machine_from_nominal;
    let offset = (est.translation.vector - scene.machine_from_nominal.translation.vector).norm();
    say(&format!(
        "Scanned a 40 mm die with a cavity: {} views, {raw_points} raw points, {} after cleaning.",
        views.len(),
        result.clean_scan.len()
    ));
    say(&format!(
        "  aligned with no initial guess: RMS {:.3} mm, {:.1}% inliers, origin {:.4} mm from the true placement",
        result.alignment.rms_mm,
        result.alignment.inlier_fraction * 100.0,
        offset
    ));
    for r in &result.damage.regions {
        say(&format!(
            "  damage region {}: {} points, {:.2} mm deep, about {:.0} mm^3 missing (truth {:.0} mm^3)",
            r.id,
            r.scan_points.len(),
            r.max_depth_mm,
            r.volume_mm3,
            truth_volume
        ));
    }
    say(&format!(
        "  in {:.1} s. Offline: `mendcell synth`, `mendcell merge`, `mendcell repair`.",
        started.elapsed().as_secs_f64()
    ));
    say("The whole repair on the daemon and the simulated cell: `mendcell demo` (or `--once`).");
    Ok(())
}

/// `mendcell demo` arguments.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Directory for the demo's database, artifacts and report (default: a
    /// new temporary directory).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Run the job to `printed`, approving both gates, print the job id and
    /// its report path, and exit (0 when printed, 1 with the reason when not).
    #[arg(long)]
    pub once: bool,
    /// Where the dashboard listens (default: [server] bind). 127.0.0.1:0
    /// picks a free port.
    #[arg(long, value_name = "ADDR:PORT")]
    pub bind: Option<String>,
    /// Simulated machine seconds per wall second (feeds, accelerations and
    /// dwells are real, only faster). Default: [motion] time_scale when
    /// config.toml sets one other than 1, else 20.
    #[arg(long, value_name = "FACTOR")]
    pub time_scale: Option<f64>,
    /// A tour without the daemon: file formats, then scan to damage.
    #[arg(long, conflicts_with = "once")]
    pub offline: bool,
}

/// Default speed of the simulated machine in the demo: a milling and a
/// deposition program in minutes rather than an hour.
const DEMO_TIME_SCALE: f64 = 20.0;

/// Slack for the simulated links in the demo, ms (see `run`).
const DEMO_LINK_TIMEOUT_MS: u64 = 3000;

/// Runs `mendcell demo`.
pub fn run(args: &DemoArgs, settings: &Settings, out: &mut dyn Write) -> anyhow::Result<()> {
    if args.offline {
        return run_offline(args.out.as_deref(), settings, out);
    }
    let dir = match &args.out {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("mendcell-demo-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut settings = settings.clone();
    // The demo's cell is the simulated one, in this process, whatever the
    // config points at.
    settings.motion.kind = mend_cell::motion::settings::MotionKind::Sim;
    settings.torch.kind = mend_cell::torch::TorchKind::Sim;
    settings.scanner.kind = mend_cell::scanner::ScannerKind::Sim;
    settings.server.data_dir = dir.clone();
    if let Some(bind) = &args.bind {
        settings.server.bind = bind.clone();
    }
    settings.motion.time_scale = match args.time_scale {
        Some(f) => f,
        None if settings.motion.time_scale != 1.0 => settings.motion.time_scale,
        None => DEMO_TIME_SCALE,
    };
    // The simulators share this machine's CPUs with the daemon (a real
    // KFLOP and the bridge firmware run on their own clocks): on a busy
    // laptop a status reply or a heartbeat can be late by more than the
    // hardware timeouts, which would fail the demo for no fault of the cell.
    settings.motion.link_timeout_ms = settings.motion.link_timeout_ms.max(DEMO_LINK_TIMEOUT_MS);
    settings.torch.sim_watchdog_ms = settings.torch.sim_watchdog_ms.max(DEMO_LINK_TIMEOUT_MS);
    settings.torch.ack_timeout_ms = settings.torch.ack_timeout_ms.max(DEMO_LINK_TIMEOUT_MS / 2);
    settings.motion.check().map_err(anyhow::Error::msg)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(run_daemon_demo(settings, args.once, &dir, out))
}

/// What the demo's HTTP client needs.
struct Api {
    base: String,
    token: String,
    http: reqwest::Client,
}

impl Api {
    async fn send(&self, request: reqwest::RequestBuilder) -> anyhow::Result<serde_json::Value> {
        let response = request
            .bearer_auth(&self.token)
            .timeout(Duration::from_secs(60))
            .send()
            .await
            .context("the daemon did not answer")?;
        let status = response.status();
        let body: serde_json::Value = response.json().await.unwrap_or(serde_json::Value::Null);
        anyhow::ensure!(
            status.is_success(),
            "the daemon answered {status}: {}",
            body["error"].as_str().unwrap_or(&body.to_string())
        );
        Ok(body)
    }

    async fn get(&self, path: &str) -> anyhow::Result<serde_json::Value> {
        self.send(self.http.get(format!("{}{path}", self.base)))
            .await
    }

    async fn post(&self, path: &str) -> anyhow::Result<serde_json::Value> {
        self.send(self.http.post(format!("{}{path}", self.base)))
            .await
    }

    async fn get_text(&self, path: &str) -> anyhow::Result<String> {
        let response = self
            .http
            .get(format!("{}{path}", self.base))
            .bearer_auth(&self.token)
            .timeout(Duration::from_secs(60))
            .send()
            .await
            .context("the daemon did not answer")?;
        let status = response.status();
        let text = response.text().await.context("reading the answer")?;
        anyhow::ensure!(status.is_success(), "GET {path} answered {status}: {text}");
        Ok(text)
    }
}

/// The dashboard login the demo creates.
struct Login {
    user: String,
    password: String,
}

/// The last transition's reason, for a job that failed.
fn last_reason(job: &serde_json::Value) -> String {
    job["transitions"]
        .as_array()
        .and_then(|t| t.last())
        .and_then(|t| t["why"].as_str())
        .filter(|w| !w.is_empty())
        .unwrap_or("no reason recorded")
        .to_owned()
}

async fn run_daemon_demo(
    settings: Settings,
    once: bool,
    dir: &Path,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    use crate::auth::{hash_password, new_secret, Role};
    let time_scale = settings.motion.time_scale;
    let app = super::serve::start_daemon(settings).await?;
    let (token, token_hash) = new_secret()?;
    let runner = app.runner();
    let store = runner.store();
    store
        .add_token("demo", Role::Operator.as_str(), &token_hash)
        .await?;
    // A dashboard login for this demo's database only.
    let login = Login {
        user: "demo".into(),
        password: new_secret()?.0,
    };
    store
        .add_user(
            &login.user,
            Role::Operator.as_str(),
            &hash_password(&login.password)?,
        )
        .await?;
    let port = app.port();
    let ip = match app.addr().ip() {
        ip if ip.is_unspecified() => std::net::IpAddr::from([127, 0, 0, 1]),
        ip => ip,
    };
    let base = format!("http://{}", std::net::SocketAddr::new(ip, port));
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until_stopped(async {
        let _ = stopped.await;
    }));
    let api = Api {
        base: base.clone(),
        token: token.clone(),
        http: reqwest::Client::new(),
    };
    let shutdown = crate::app::shutdown_signal();
    tokio::pin!(shutdown);
    let (result, signalled) = tokio::select! {
        r = drive_job(&api, &login, once, dir, time_scale, out) => (r, false),
        () = &mut shutdown => (Err(anyhow::anyhow!("stopped by a signal before the job ended")), true),
    };
    // Without `--once` the demo is a dashboard to look at: a job that
    // failed is the case a technician most wants to see there, so the
    // daemon stays up whatever the job's end (a signal still stops it).
    if !once && !signalled {
        let line = match &result {
            Ok(()) => "The dashboard stays up; Ctrl-C or SIGTERM stops the demo.".to_owned(),
            Err(e) => format!(
                "The job did not finish ({e:#}); the dashboard stays up to show why. Ctrl-C or SIGTERM stops the demo."
            ),
        };
        let _ = super::out_line(out, &line);
        let _ = out.flush();
        shutdown.await;
    }
    let _ = stop.send(());
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::warn!("the demo daemon stopped with an error: {e}"),
        Err(e) => tracing::warn!("the demo daemon task failed: {e}"),
    }
    result
}

/// Resets the cell, starts a job on the bundled die and follows it (and
/// approves its gates when `approve`) to its end.
async fn drive_job(
    api: &Api,
    login: &Login,
    approve: bool,
    dir: &Path,
    time_scale: f64,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let mut say = |line: &str| {
        let _ = super::out_line(out, line);
        let _ = out.flush();
    };
    say(&format!(
        "mendcell demo: the daemon and a simulated cell (motion at {time_scale}x real time), data in {}",
        dir.display()
    ));
    say(&format!(
        "  dashboard: {}/  log in as {} / {}",
        api.base, login.user, login.password
    ));
    say(&format!("  API token (operator): {}", api.token));

    // After a start the cell is latched; the demo is its operator.
    api.post("/api/v1/cell/reset")
        .await
        .context("resetting the simulated cell")?;
    let die = synth::PartKind::Die.nominal();
    let mut stl = Vec::new();
    io::write_stl(&mut stl, &die, StlFormat::Binary, "die")?;
    let form = reqwest::multipart::Form::new()
        .part(
            "nominal",
            reqwest::multipart::Part::bytes(stl).file_name("demo_die.stl"),
        )
        .text("parameters", "{}");
    let created = api
        .send(
            api.http
                .post(format!("{}/api/v1/jobs", api.base))
                .multipart(form),
        )
        .await
        .context("creating the job")?;
    let id = created["job"]["id"]
        .as_i64()
        .context("the daemon's answer to POST /api/v1/jobs has no job id")?;
    api.post(&format!("/api/v1/jobs/{id}/start"))
        .await
        .with_context(|| format!("starting job {id}"))?;
    say(&format!(
        "  job {id}: a generated 40 mm die with a cavity; follow it at {}/#/jobs/{id}",
        api.base
    ));

    let started = std::time::Instant::now();
    let mut last_state = String::new();
    loop {
        let job = api.get(&format!("/api/v1/jobs/{id}")).await?;
        let state = job["job"]["state"].as_str().unwrap_or("").to_owned();
        if state != last_state {
            say(&format!(
                "  {:>6.1} s  {state}",
                started.elapsed().as_secs_f64()
            ));
            last_state = state.clone();
            if state.starts_with("awaiting_approval") {
                if approve {
                    api.post(&format!("/api/v1/jobs/{id}/approve"))
                        .await
                        .with_context(|| format!("approving job {id} at {state}"))?;
                } else {
                    say(&format!(
                        "           approve it on the dashboard (or POST /api/v1/jobs/{id}/approve)"
                    ));
                }
            }
        }
        if state == "printed" {
            let json = api.get_text(&format!("/api/v1/jobs/{id}/report")).await?;
            let html = api
                .get_text(&format!("/api/v1/jobs/{id}/report?format=html"))
                .await?;
            let json_path = dir.join(format!("job-{id}-report.json"));
            let html_path = dir.join(format!("job-{id}-report.html"));
            std::fs::write(&json_path, json)
                .with_context(|| format!("cannot write {}", json_path.display()))?;
            std::fs::write(&html_path, html)
                .with_context(|| format!("cannot write {}", html_path.display()))?;
            say(&format!(
                "job {id} printed in {:.0} s; report: {} (and {})",
                started.elapsed().as_secs_f64(),
                json_path.display(),
                html_path.display()
            ));
            return Ok(());
        }
        if state.starts_with("failed") || state.starts_with("aborted") {
            anyhow::bail!("job {id} ended {state}: {}", last_reason(&job));
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_block_is_closed_with_the_right_volume() {
        let mesh = block(Vector3::new(40.0, 30.0, 20.0));
        assert!(mesh.topology().is_watertight());
        assert!((mesh.signed_volume() - 24000.0).abs() < 1e-6);
    }
}
