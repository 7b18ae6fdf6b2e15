//! A daemon whose steps make artifacts shaped like the real pipeline's, fast
//! and without hardware, for the dashboard's browser test (issue #8) and for
//! looking at the dashboard's views: `cargo run -p mendcell --example
//! dashboard_fixture -- --data-dir DIR [--bind ADDR] [--points N]`.
//!
//! It is not the pipeline: the "scan" is the uploaded nominal sampled
//! (N points, default 150 000: the load-time case), a spherical dent
//! pressed into its top face, moved by a known `machine_from_nominal` and
//! given 0.02 mm of noise; the damage is the dent with its depth as
//! `depth_um` (as the cell executor writes it); the prepared and deposit volumes are boxes around it; the
//! toolpaths are rasters over it. Every file is in the format and under the
//! artifact kind the real steps use, so every view of the job page has data.
//! The machine and print steps "run" their program: they publish a
//! `cell_status` snapshot per move (position, program line, spindle or arc)
//! as the cell does, and the e-stop stops them with the arc off.

use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use futures_util::future::BoxFuture;
use mend_cell::{AxesPosition, CellSnapshot, MotionState};
use mend_geometry::io::{PlyWriteOptions, StlFormat};
use mend_geometry::math::{Matrix4, Point3, Vector3};
use mend_geometry::{PointCloud, TriMesh};
use mendcell::app::{shutdown_signal, Application};
use mendcell::events::CellEvent;
use mendcell::jobs::Step;
use mendcell::runner::Runner;
use mendcell::runner::{NewArtifact, StepError};
use mendcell::runner::{StepContext, StepExecutor, StepOutput};
use mendcell::Settings;

struct Fixture {
    points: usize,
    /// Set once the daemon is built (the runner needs the executor first).
    runner: Arc<OnceLock<Runner>>,
    stopped: Arc<AtomicBool>,
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// The simulated cell at rest (after a program, or after the e-stop).
fn idle(estop: bool, at: AxesPosition) -> CellSnapshot {
    let mut s = CellSnapshot {
        kind: "sim".into(),
        estop,
        time_ms: now_ms(),
        ..CellSnapshot::default()
    };
    s.motion.connected = true;
    s.motion.state = MotionState::Idle;
    s.motion.position = at;
    s.torch.connected = true;
    s.scanner.connected = true;
    s
}

/// "Runs" the step's program: one snapshot per move, 80 ms apart (600 ms
/// when depositing).
async fn run_program(
    ctx: &StepContext,
    runner: Option<&Runner>,
    stopped: &AtomicBool,
) -> Result<(), StepError> {
    let (kind, deposit) = if ctx.step == Step::Machine {
        ("mill_program", false)
    } else {
        ("deposit_program", true)
    };
    let Some(a) = ctx.inputs.iter().rev().find(|a| a.kind == kind) else {
        return Err(StepError(format!("the job has no {kind}")));
    };
    let path = ctx
        .artifacts
        .path_of(&a.sha256)
        .map_err(|e| StepError(e.to_string()))?;
    let text = std::fs::read_to_string(&path).map_err(|e| StepError(e.to_string()))?;
    let program = mend_geometry::gcode::parse_program(&text, &Default::default())
        .map_err(|e| StepError(e.to_string()))?;
    let moves: Vec<_> = program.moves().copied().collect();
    let mut at = AxesPosition::default();
    for (i, m) in moves.iter().enumerate() {
        if stopped.load(Ordering::SeqCst) {
            return Err(StepError("stopped by e-stop".into()));
        }
        at = AxesPosition {
            x: m.end.x,
            y: m.end.y,
            z: m.end.z,
            a: m.end.a,
            b: m.end.b,
        };
        let mut s = idle(false, at);
        s.motion.state = MotionState::Running;
        s.motion.program_line = Some(m.line as u64);
        s.motion.feed_mm_per_min = m.feed_mm_per_min.unwrap_or(5000.0);
        s.program = Some(format!("job-{}/{}", ctx.job_id, a.name));
        s.job_id = Some(ctx.job_id);
        if deposit {
            s.deposition_armed = true;
            s.clearance_unit = mend_cell::ClearanceUnit::Down;
            s.torch.pilot = true;
            s.torch.powder = true;
            s.torch.arc = m.feed_mm_per_min.is_some();
            s.torch.current_code = 20;
            s.torch.current_a = 20.0;
            s.torch.gas_code = 12;
            s.torch.gas_l_per_min = 1.2;
        } else {
            s.motion.spindle_rpm = 8000.0;
        }
        if let Some(r) = runner {
            r.announce(CellEvent::CellStatus { snapshot: s });
        }
        ctx.progress("running the program", i as f64 / moves.len().max(1) as f64);
        // Deposition is slower, so a test can look at the cell mid-program
        // and press e-stop before it ends: at 200 ms a move the program
        // was over before a loaded CI box got to the e-stop.
        tokio::time::sleep(Duration::from_millis(if deposit { 600 } else { 80 })).await;
    }
    if let Some(r) = runner {
        r.announce(CellEvent::CellStatus {
            snapshot: idle(false, at),
        });
    }
    Ok(())
}

/// Where the part sits on the table: 30° about Z, then moved.
fn machine_from_nominal() -> Matrix4 {
    let (s, c) = (PI / 6.0).sin_cos();
    Matrix4::new(
        c, -s, 0.0, 100.0, s, c, 0.0, 50.0, 0.0, 0.0, 1.0, 20.0, 0.0, 0.0, 0.0, 1.0,
    )
}

fn apply(m: &Matrix4, p: &Point3) -> Point3 {
    m.transform_point(p)
}

/// Deterministic noise in [-1, 1] (xorshift).
struct Noise(u64);
impl Noise {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

struct Dent {
    center: Point3,
    radius: f64,
    depth: f64,
}

impl Dent {
    fn of(mesh: &TriMesh) -> Dent {
        let (mut lo, mut hi) = (
            Point3::new(f64::MAX, f64::MAX, f64::MAX),
            Point3::new(f64::MIN, f64::MIN, f64::MIN),
        );
        for p in &mesh.vertices {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let size = (hi - lo).norm();
        Dent {
            center: Point3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, hi.z),
            radius: size * 0.15,
            depth: size * 0.03,
        }
    }
    /// How far a top-face point is pressed in, mm (0 outside the dent).
    fn depth_at(&self, p: &Point3) -> f64 {
        let r2 = (p.x - self.center.x).powi(2) + (p.y - self.center.y).powi(2);
        if (p.z - self.center.z).abs() < 1e-6 && r2 < self.radius.powi(2) {
            self.depth * (1.0 - r2 / self.radius.powi(2))
        } else {
            0.0
        }
    }
}

fn read_nominal(ctx: &StepContext) -> Result<TriMesh, StepError> {
    let a = ctx
        .inputs
        .iter()
        .find(|a| a.kind == "nominal")
        .ok_or_else(|| StepError("the job has no nominal".into()))?;
    let path = ctx
        .artifacts
        .path_of(&a.sha256)
        .map_err(|e| StepError(e.to_string()))?;
    let bytes = std::fs::read(&path).map_err(|e| StepError(e.to_string()))?;
    mend_geometry::io::parse_stl(&bytes, &a.name, 1e-5)
        .map(|s| s.mesh)
        .map_err(|e| StepError(e.to_string()))
}

fn boxed(lo: Point3, hi: Point3) -> TriMesh {
    let v = |i: usize| {
        Point3::new(
            if i & 1 == 0 { lo.x } else { hi.x },
            if i & 2 == 0 { lo.y } else { hi.y },
            if i & 4 == 0 { lo.z } else { hi.z },
        )
    };
    TriMesh {
        vertices: (0..8).map(v).collect(),
        triangles: vec![
            [0, 2, 1],
            [1, 2, 3],
            [4, 5, 6],
            [5, 7, 6],
            [0, 1, 4],
            [1, 5, 4],
            [2, 6, 3],
            [3, 6, 7],
            [0, 4, 2],
            [2, 4, 6],
            [1, 3, 5],
            [3, 7, 5],
        ],
    }
}

fn stl(mesh: &TriMesh) -> Vec<u8> {
    let mut out = Vec::new();
    let _ = mend_geometry::io::write_stl(&mut out, mesh, StlFormat::Binary, "fixture.stl");
    out
}

fn raster(lo: Point3, hi: Point3, zs: &[f64], step: f64, feed: f64, deposit: bool) -> String {
    let mut g = String::from("(mendcell dashboard fixture)\nG21 G90 G17\n");
    g.push_str(if deposit {
        "G59\nM106\nM104\nM102 P20\n"
    } else {
        "G55\nM3 S8000\n"
    });
    for &z in zs {
        let _ = writeln!(g, "G0 X{:.3} Y{:.3} Z{:.3}", lo.x, lo.y, z + 5.0);
        let _ = writeln!(g, "G1 Z{z:.3} F{feed:.0}");
        if deposit {
            g.push_str("M100\n");
        }
        let mut y = lo.y;
        let mut forward = true;
        while y <= hi.y + 1e-9 {
            let x = if forward { hi.x } else { lo.x };
            let _ = writeln!(g, "G1 X{x:.3} Y{y:.3}");
            y += step;
            if y <= hi.y + 1e-9 {
                let _ = writeln!(g, "G1 Y{y:.3}");
            }
            forward = !forward;
        }
        if deposit {
            g.push_str("M101\n");
        }
        let _ = writeln!(g, "G0 Z{:.3}", z + 5.0);
    }
    g.push_str(if deposit {
        "M105\nM107\nM30\n"
    } else {
        "M5\nM30\n"
    });
    g
}

fn art(kind: &str, name: &str, bytes: Vec<u8>) -> NewArtifact {
    NewArtifact {
        kind: kind.into(),
        name: name.into(),
        bytes,
    }
}

fn make(step: Step, ctx: &StepContext, points: usize) -> Result<Vec<NewArtifact>, StepError> {
    let nominal = read_nominal(ctx)?;
    let dent = Dent::of(&nominal);
    let m = machine_from_nominal();
    let mut noise = Noise(0x9e37_79b9_7f4a_7c15 ^ ctx.job_id as u64);
    let (dlo, dhi) = {
        let r = dent.radius;
        let c = dent.center;
        (
            apply(&m, &Point3::new(c.x - r, c.y - r, c.z - dent.depth)),
            apply(&m, &Point3::new(c.x + r, c.y + r, c.z)),
        )
    };
    let (lo, hi) = (dlo.inf(&dhi), dlo.sup(&dhi));
    Ok(match step {
        Step::Scan => {
            let sample = mend_geometry::cloud::sampling::sample_uniform(&nominal, points, 7);
            let pts: Vec<Point3> = sample
                .points
                .iter()
                .map(|p| {
                    let pressed =
                        Point3::new(p.x, p.y, p.z - dent.depth_at(p) + 0.02 * noise.next());
                    apply(&m, &pressed)
                })
                .collect();
            let cloud = PointCloud {
                points: pts,
                normals: None,
                colors: None,
                alpha: None,
                confidence: None,
            };
            let mut ply = Vec::new();
            mend_geometry::io::write_ply(
                &mut ply,
                &cloud,
                &[],
                &PlyWriteOptions::default(),
                "merged.ply",
            )
            .map_err(|e| StepError(e.to_string()))?;
            vec![art("merged_scan", "merged.ply", ply)]
        }
        Step::Align => {
            // Residuals as ICP leaves them: scan noise about the surface,
            // the dent's points far below it (outliers of the kernel), a
            // few stray points without a correspondence.
            let residuals: Vec<Option<f64>> = (0..4000)
                .map(|i| match i % 100 {
                    0..=2 => Some(-dent.depth * (0.3 + 0.2 * (noise.next() + 1.0))),
                    3 => None,
                    _ => Some((noise.next() + noise.next() + noise.next()) * 0.012),
                })
                .collect();
            let histogram =
                mend_geometry::registration::ResidualHistogram::from_residuals(residuals, 0.06);
            let rows: Vec<Vec<f64>> = (0..4)
                .map(|r| (0..4).map(|c| m[(r, c)]).collect())
                .collect();
            let removed = PI * dent.radius.powi(2) * dent.depth / 2.0;
            // The layout of `mendcell repair`'s report.json.
            let report = serde_json::json!({
                "machine_from_nominal": rows,
                "alignment": { "rms_mm": 0.012, "inlier_fraction": 0.97, "iterations": 23, "converged": true, "residuals": histogram },
                "damage": { "regions": [{ "id": 0, "volume_mm3": removed, "max_depth_mm": dent.depth }] },
                "volumes": { "prepared_mm3": removed * 1.8, "deposit_mm3": removed * 2.1 },
            });
            vec![art(
                "report",
                "report.json",
                serde_json::to_vec_pretty(&report).unwrap_or_default(),
            )]
        }
        Step::Extract => {
            let sample = mend_geometry::cloud::sampling::sample_uniform(&nominal, points / 4, 11);
            let mut body = String::new();
            let mut n = 0;
            for p in &sample.points {
                let d = dent.depth_at(p);
                if d > 0.0 {
                    let q = apply(&m, &Point3::new(p.x, p.y, p.z - d));
                    let um = (d * 1000.0).round() as i32;
                    let _ = writeln!(body, "{:.4} {:.4} {:.4} 0 {um}", q.x, q.y, q.z);
                    n += 1;
                }
            }
            let ply = format!("ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty int region\nproperty int depth_um\nend_header\n{body}");
            vec![art("damage", "damage.ply", ply.into_bytes())]
        }
        Step::Prepare => {
            let margin = Vector3::new(1.0, 1.0, 0.0);
            let prepared = boxed(lo - margin, hi + margin);
            let deposit = boxed(lo - margin, hi + margin + Vector3::new(0.0, 0.0, 0.5));
            let layers = ((hi.z - lo.z + 0.5) / 0.8).ceil().max(1.0) as usize;
            let zs_mill: Vec<f64> = (0..3)
                .map(|i| hi.z - (i + 1) as f64 * (hi.z - lo.z) / 3.0)
                .collect();
            let zs_dep: Vec<f64> = (0..layers).map(|i| lo.z + i as f64 * 0.8).collect();
            vec![
                art("prepared", "prepared.stl", stl(&prepared)),
                art("deposit", "deposit.stl", stl(&deposit)),
                art(
                    "mill_program",
                    "mill.nc",
                    raster(lo - margin, hi + margin, &zs_mill, 2.0, 600.0, false).into_bytes(),
                ),
                art(
                    "deposit_program",
                    "deposit.nc",
                    raster(lo - margin, hi + margin, &zs_dep, 3.0, 300.0, true).into_bytes(),
                ),
            ]
        }
        Step::Machine | Step::Print => {
            let kind = if step == Step::Machine {
                "deviation_machined"
            } else {
                "deviation_printed"
            };
            // As the cell executor's re-scan: a JSON summary and a cloud
            // with `deviation_um` per point.
            let v = serde_json::json!({ "against": "fixture", "mean_abs_mm": 0.031, "p95_abs_mm": 0.082, "max_abs_mm": 0.14, "p95_tolerance_mm": 0.2, "pass": true });
            let sample = mend_geometry::cloud::sampling::sample_uniform(&nominal, points / 5, 13);
            let mut body = String::new();
            for p in &sample.points {
                let q = apply(&m, p);
                let um = (noise.next() * 80.0).round() as i32;
                let _ = writeln!(body, "{:.4} {:.4} {:.4} {um}", q.x, q.y, q.z);
            }
            let n = sample.points.len();
            let ply = format!("ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty int deviation_um\nend_header\n{body}");
            vec![
                art(
                    kind,
                    &format!("{kind}.json"),
                    serde_json::to_vec_pretty(&v).unwrap_or_default(),
                ),
                art(
                    &format!("{kind}_cloud"),
                    &format!("{kind}.ply"),
                    ply.into_bytes(),
                ),
            ]
        }
    })
}

impl StepExecutor for Fixture {
    fn run(&self, ctx: StepContext) -> BoxFuture<'static, Result<StepOutput, StepError>> {
        let points = self.points;
        let runner = self.runner.clone();
        let stopped = self.stopped.clone();
        Box::pin(async move {
            if matches!(ctx.step, Step::Machine | Step::Print) {
                stopped.store(false, Ordering::SeqCst);
                run_program(&ctx, runner.get(), &stopped).await?;
            }
            for (i, stage) in ["reading inputs", "computing", "writing"]
                .iter()
                .enumerate()
            {
                ctx.progress(stage, i as f64 / 3.0);
                tokio::time::sleep(Duration::from_millis(300)).await;
            }
            let step = ctx.step;
            let c = ctx.clone();
            let artifacts = tokio::task::spawn_blocking(move || make(step, &c, points))
                .await
                .map_err(|e| StepError(e.to_string()))??;
            ctx.progress("done", 1.0);
            Ok(StepOutput { artifacts })
        })
    }
    fn stop_hardware(&self) -> BoxFuture<'static, ()> {
        self.stopped.store(true, Ordering::SeqCst);
        if let Some(r) = self.runner.get() {
            r.announce(CellEvent::CellStatus {
                snapshot: idle(true, AxesPosition::default()),
            });
        }
        Box::pin(async {})
    }
}

fn main() -> anyhow::Result<()> {
    let mut settings = Settings::default();
    settings.server.bind = "127.0.0.1:0".into();
    let mut points = 150_000;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || {
            args.next()
                .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))
        };
        match a.as_str() {
            "--bind" => settings.server.bind = value()?,
            "--data-dir" => settings.server.data_dir = PathBuf::from(value()?),
            "--points" => points = value()?.parse()?,
            other => anyhow::bail!("unknown argument {other}; use --bind, --data-dir, --points"),
        }
    }
    tokio::runtime::Runtime::new()?.block_on(async {
        let runner = Arc::new(OnceLock::new());
        let fixture = Fixture {
            points,
            runner: runner.clone(),
            stopped: Arc::new(AtomicBool::new(false)),
        };
        let app = Application::build(settings, Arc::new(fixture)).await?;
        let _ = runner.set(app.runner());
        println!("mendcell listening on http://{}", app.addr());
        app.run_until_stopped(shutdown_signal()).await?;
        Ok(())
    })
}
