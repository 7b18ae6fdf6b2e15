//! One function per job step. Each reads its inputs from the job's artifacts,
//! does its work (hardware through [`CellOps`], geometry on the blocking
//! pool) and returns the artifacts it made.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{anyhow, bail, Context};
use mend_geometry::cloud::filter::point_spacing;
use mend_geometry::cloud::sampling::sample_with_spacing;
use mend_geometry::cloud::{PointCloud, PointIndex};
use mend_geometry::damage::{self, deviation::deviation, NominalSurface};
use mend_geometry::io::{self, PlyWriteOptions, StlFormat};
use mend_geometry::pipeline::{self, ScanToDamage, Stage};
use mend_geometry::registration::merge::{merge_views, View};
use mend_geometry::registration::Alignment;
use mend_geometry::repair::{self, PrepareStage, RepairError};
use mend_geometry::TriMesh;
use serde::Deserialize;
use serde_json::json;

use crate::config::Settings;
use crate::runner::{spawn_blocking_in_span, NewArtifact, StepContext, StepOutput};
use crate::scan_plan::{isometry_from_rows, rows_from_isometry, PlanView, ScanPlan};
use crate::store::ArtifactRecord;
use mend_cell::{CellOps, ProgramKind, SimHint};

/// The newest artifact of `kind`.
fn latest<'a>(ctx: &'a StepContext, kind: &str) -> anyhow::Result<&'a ArtifactRecord> {
    ctx.inputs
        .iter()
        .filter(|a| a.kind == kind)
        .max_by_key(|a| a.id)
        .ok_or_else(|| anyhow!("the job has no `{kind}` artifact; run the earlier steps first"))
}

async fn read(ctx: &StepContext, record: &ArtifactRecord) -> anyhow::Result<Vec<u8>> {
    let store = ctx.artifacts.clone();
    let sha = record.sha256.clone();
    spawn_blocking_in_span(move || store.read(&sha))
        .await
        .context("artifact reader stopped")?
        .with_context(|| format!("cannot read artifact {} ({})", record.id, record.name))
}

fn cloud_from_ply(bytes: &[u8], name: &str) -> anyhow::Result<PointCloud> {
    let ply = io::read_ply(bytes, Some(bytes.len() as u64), name)?;
    if ply.missing_z || ply.cloud.is_empty() {
        bail!("{name} holds no 3-D points");
    }
    Ok(ply.cloud)
}

fn mesh_from_stl(bytes: &[u8], name: &str, settings: &Settings) -> anyhow::Result<TriMesh> {
    Ok(io::parse_stl(bytes, name, settings.io.stl_weld_tolerance_mm)?.mesh)
}

async fn load_cloud(ctx: &StepContext, kind: &str) -> anyhow::Result<PointCloud> {
    let record = latest(ctx, kind)?;
    let bytes = read(ctx, record).await?;
    let name = record.name.clone();
    spawn_blocking_in_span(move || cloud_from_ply(&bytes, &name)).await?
}

async fn load_mesh(ctx: &StepContext, kind: &str, settings: &Settings) -> anyhow::Result<TriMesh> {
    let record = latest(ctx, kind)?;
    let bytes = read(ctx, record).await?;
    let name = record.name.clone();
    let settings = settings.clone();
    spawn_blocking_in_span(move || mesh_from_stl(&bytes, &name, &settings)).await?
}

async fn load_json(ctx: &StepContext, kind: &str) -> anyhow::Result<serde_json::Value> {
    let record = latest(ctx, kind)?;
    let bytes = read(ctx, record).await?;
    serde_json::from_slice(&bytes).with_context(|| format!("{} is not valid JSON", record.name))
}

fn ply_bytes(
    cloud: &PointCloud,
    comment: &str,
    extra_int_properties: Vec<(String, Vec<i32>)>,
) -> anyhow::Result<Vec<u8>> {
    let options = PlyWriteOptions {
        comments: vec![comment.to_owned()],
        extra_int_properties,
        ..PlyWriteOptions::default()
    };
    let mut bytes = Vec::new();
    io::write_ply(&mut bytes, cloud, &[], &options, "<artifact>")?;
    Ok(bytes)
}

pub(crate) fn stl_bytes(mesh: &TriMesh, name: &str) -> anyhow::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    io::write_stl(&mut bytes, mesh, StlFormat::Binary, name)?;
    Ok(bytes)
}

fn artifact(kind: &str, name: &str, bytes: Vec<u8>) -> NewArtifact {
    NewArtifact {
        kind: kind.into(),
        name: name.into(),
        bytes,
    }
}

fn json_artifact(kind: &str, name: &str, value: &serde_json::Value) -> anyhow::Result<NewArtifact> {
    Ok(artifact(kind, name, serde_json::to_vec_pretty(value)?))
}

/// Takes every view of the scan plan; returns the merged cloud in F0, the
/// plan (with the calibration used) and the raw views as artifacts.
async fn take_views(
    ctx: &StepContext,
    settings: &Settings,
    cell: &dyn CellOps,
    kind: &str,
    prefix: &str,
) -> anyhow::Result<(PointCloud, Vec<NewArtifact>)> {
    let views_deg = &settings.job.scan_views_deg;
    let calibration = cell.calibration();
    let mut artifacts = Vec::new();
    let mut views = Vec::new();
    let mut plan_views = Vec::new();
    for (i, [a, b]) in views_deg.iter().enumerate() {
        ctx.progress(
            &format!("view {} of {}", i + 1, views_deg.len()),
            i as f64 / (views_deg.len() as f64 + 1.0),
        );
        let raw = cell
            .scan_at(*a, *b)
            .await
            .with_context(|| format!("view {} at a = {a}°, b = {b}°", i + 1))?;
        let name = format!("{prefix}_{i:02}.ply");
        let bytes = raw.ply;
        let cloud = {
            let (bytes, name) = (bytes.clone(), name.clone());
            spawn_blocking_in_span(move || cloud_from_ply(&bytes, &name)).await??
        };
        artifacts.push(artifact(kind, &name, bytes));
        plan_views.push(PlanView {
            file: name,
            alpha_deg: *a,
            beta_deg: *b,
        });
        views.push(View {
            alpha_deg: *a,
            beta_deg: *b,
            cloud_in_scanner: cloud,
        });
    }
    ctx.progress(
        "merge",
        views_deg.len() as f64 / (views_deg.len() as f64 + 1.0),
    );
    let merge_config = settings.merge.config();
    let (m, table) = (calibration.machine_from_scanner, calibration.table);
    let merged = spawn_blocking_in_span(move || merge_views(&views, &table, &m, &merge_config))
        .await
        .context("merge stopped")?;
    let t = &calibration.table;
    let plan = ScanPlan {
        machine_from_scanner: rows_from_isometry(&calibration.machine_from_scanner),
        t_alpha: t.yaw_axis_point.coords.into(),
        t_beta: t.pitch_axis_point.coords.into(),
        yaw_axis: t.yaw_axis_direction.into(),
        pitch_axis: t.pitch_axis_direction.into(),
        views: plan_views,
    };
    let mut plan_json = serde_json::to_value(&plan)?;
    plan_json["calibration_version"] = json!(calibration.version);
    artifacts.push(json_artifact(
        "scan_plan",
        &format!("{prefix}_plan.json"),
        &plan_json,
    )?);
    Ok((merged.cloud, artifacts))
}

/// `scan`: clamp (sim: load the part), take every view, merge into F0.
pub async fn scan(
    ctx: &StepContext,
    settings: &Settings,
    cell: &dyn CellOps,
) -> anyhow::Result<StepOutput> {
    let nominal = load_mesh(ctx, "nominal", settings).await?;
    cell.sim_hint(SimHint::PartLoaded { nominal });
    let (merged, mut artifacts) = take_views(ctx, settings, cell, "raw_view", "view").await?;
    let bytes = spawn_blocking_in_span(move || {
        ply_bytes(
            &merged,
            "mendcell scan: merged views, machine frame F0, table at home, mm",
            vec![],
        )
    })
    .await??;
    artifacts.push(artifact("merged_scan", "merged.ply", bytes));
    ctx.progress("done", 1.0);
    Ok(StepOutput { artifacts })
}

fn stage_fraction(stage: Stage) -> f64 {
    match stage {
        Stage::Clean => 0.0,
        Stage::Sample => 0.2,
        Stage::Align => 0.4,
        Stage::Extract => 0.7,
        Stage::Realign => 0.8,
    }
}

fn alignment_json(a: &Alignment) -> serde_json::Value {
    json!({
        "machine_from_nominal": rows_from_isometry(&a.machine_from_nominal),
        "rms_mm": a.rms_mm,
        "inlier_fraction": a.inlier_fraction,
        "iterations": a.iterations,
        "converged": a.converged,
        "hypotheses": a.hypotheses,
        // The dashboard's residual histogram: signed point-to-plane
        // residuals (mm) of the final ICP correspondences, inliers and
        // outliers of the Tukey kernel counted apart.
        "residuals": a.residuals,
    })
}

fn alignment_from_json(v: &serde_json::Value) -> anyhow::Result<Alignment> {
    let rows: [[f64; 4]; 4] = serde_json::from_value(v["machine_from_nominal"].clone())
        .context("alignment.json has no 4×4 machine_from_nominal")?;
    let machine_from_nominal =
        isometry_from_rows(&rows).map_err(|e| anyhow!("alignment.json: {e}"))?;
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    Ok(Alignment {
        machine_from_nominal,
        rms_mm: f("rms_mm"),
        inlier_fraction: f("inlier_fraction"),
        iterations: v["iterations"].as_u64().unwrap_or(0) as usize,
        converged: v["converged"].as_bool().unwrap_or(false),
        hypotheses: v["hypotheses"].as_u64().unwrap_or(0) as usize,
        // An alignment.json from before the histogram reads as empty.
        residuals: serde_json::from_value(v["residuals"].clone()).unwrap_or_default(),
    })
}

/// `align`: clean the merged scan, sample the nominal, align it with no
/// initial guess, then again without the damaged points.
pub async fn align(ctx: &StepContext, settings: &Settings) -> anyhow::Result<StepOutput> {
    let nominal = load_mesh(ctx, "nominal", settings).await?;
    let merged = load_cloud(ctx, "merged_scan").await?;
    let config = settings.repair_config();
    let progress = ctx.clone();
    let started = Instant::now();
    let result = spawn_blocking_in_span(move || {
        let mut on_stage = |stage: Stage| progress.progress(stage.name(), stage_fraction(stage));
        pipeline::scan_to_damage(&nominal, &merged, &config, &mut on_stage)
    })
    .await
    .context("alignment stopped")??;
    let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
    let c = &result.clean_stats;
    let summary = json!({
        "final": alignment_json(&result.alignment),
        "first_pass": alignment_json(&result.first_alignment),
        "clean": {
            "input_points": c.input, "after_crop": c.after_crop, "after_colour": c.after_colour,
            "after_outliers": c.after_outliers, "points": c.kept,
        },
        "scan_spacing_mm": result.scan_spacing_mm,
        "elapsed_ms": elapsed_ms,
    });
    let clean = result.clean_scan;
    let bytes = spawn_blocking_in_span(move || {
        ply_bytes(&clean, "mendcell align: cleaned scan, F0, mm", vec![])
    })
    .await??;
    ctx.progress("done", 1.0);
    Ok(StepOutput {
        artifacts: vec![
            artifact("clean_scan", "scan_clean.ply", bytes),
            json_artifact("alignment", "alignment.json", &summary)?,
        ],
    })
}

/// `extract`: the damage of the cleaned scan against the aligned nominal.
pub async fn extract(ctx: &StepContext, settings: &Settings) -> anyhow::Result<StepOutput> {
    let nominal = load_mesh(ctx, "nominal", settings).await?;
    let clean_scan = load_cloud(ctx, "clean_scan").await?;
    let summary = load_json(ctx, "alignment").await?;
    let alignment = alignment_from_json(&summary["final"])?;
    let first_alignment = alignment_from_json(&summary["first_pass"])?;
    let config = settings.repair_config();
    let progress = ctx.clone();
    let clean_summary = summary["clean"].clone();
    let result = spawn_blocking_in_span(move || -> anyhow::Result<(ScanToDamage, Vec<u8>)> {
        progress.progress("sample", 0.1);
        let index = PointIndex::new(&clean_scan.points);
        let spacing = point_spacing(&clean_scan.points, &index).unwrap_or(0.5);
        let samples = sample_with_spacing(
            &nominal,
            spacing * config.sampling.spacing_factor,
            config.sampling.max_points,
            config.sampling.seed,
        );
        let surface = NominalSurface::new(&nominal)?;
        progress.progress("extract", 0.5);
        let damage = damage::extract(
            &clean_scan,
            &surface,
            &alignment.machine_from_nominal,
            &samples,
            &config.damage,
        );
        let c = &clean_summary;
        let u = |k: &str| c[k].as_u64().unwrap_or(0) as usize;
        let result = ScanToDamage {
            clean_source: Vec::new(),
            clean_stats: pipeline::CleanStats {
                input: u("input_points"),
                after_crop: u("after_crop"),
                after_colour: u("after_colour"),
                after_outliers: u("after_outliers"),
                kept: u("points"),
            },
            clean_scan,
            nominal_samples: samples,
            alignment,
            first_alignment,
            damage,
            scan_spacing_mm: spacing,
        };
        let damage_ply = damage_cloud(&result)?;
        Ok((result, damage_ply))
    })
    .await
    .context("extraction stopped")??;
    let (result, damage_ply) = result;
    let mut timings = BTreeMap::new();
    if let Some(ms) = summary["elapsed_ms"].as_f64() {
        timings.insert("align", ms);
    }
    let report = crate::repair_report::report_json(&result, &timings);
    // What the strategy needs of each region: its points (as indices into
    // the stored clean scan) and the nominal's mean outward normal over it.
    let regions: Vec<serde_json::Value> = result
        .damage
        .regions
        .iter()
        .map(|r| {
            let n = r.mean_nominal_normal;
            json!({"id": r.id, "mean_outward_normal": [n.x, n.y, n.z], "clean_indices": r.scan_points})
        })
        .collect();
    ctx.progress("done", 1.0);
    Ok(StepOutput {
        artifacts: vec![
            artifact("damage", "damage.ply", damage_ply),
            json_artifact(
                "damage_regions",
                "damage_regions.json",
                &json!({"regions": regions}),
            )?,
            json_artifact("report", "report.json", &report)?,
        ],
    })
}

/// The damaged points with their region id and depth (µm below nominal).
fn damage_cloud(result: &ScanToDamage) -> anyhow::Result<Vec<u8>> {
    let damaged = result.damaged_points();
    ply_bytes(
        &damaged.cloud,
        "mendcell extract: damaged points, F0, mm; region = damage region id; depth_um = depth below nominal in micrometres",
        vec![
            ("region".into(), damaged.region),
            ("depth_um".into(), damaged.depth_um),
        ],
    )
}

#[derive(Deserialize)]
struct StoredRegion {
    id: u32,
    mean_outward_normal: [f64; 3],
    clean_indices: Vec<usize>,
}

#[derive(Deserialize)]
struct StoredRegions {
    regions: Vec<StoredRegion>,
}

/// `prepare`: the cut, the prepared part and the deposit volume (thesis
/// §3.6–3.8), then both programs, proved on the digital twin.
pub async fn prepare(ctx: &StepContext, settings: &Settings) -> anyhow::Result<StepOutput> {
    let nominal = load_mesh(ctx, "nominal", settings).await?;
    let clean_scan = load_cloud(ctx, "clean_scan").await?;
    let summary = load_json(ctx, "alignment").await?;
    let machine_from_nominal = alignment_from_json(&summary["final"])?.machine_from_nominal;
    let stored: StoredRegions = serde_json::from_value(load_json(ctx, "damage_regions").await?)
        .context("damage_regions.json is not what the extract step writes")?;
    let mut report = load_json(ctx, "report").await?;
    if stored.regions.is_empty() {
        bail!("the extraction found no damage; there is nothing to repair (abort the job)");
    }
    // The job's own parameters (tool, clearance angle, layers, beads…)
    // replace config.toml's for this job's cut and programs.
    let settings = &super::parameters::job_settings(settings, &ctx.parameters).map_err(|e| {
        anyhow!("the job's parameters cannot be used: {e}; abort this job and create it again with valid parameters")
    })?;
    let config = settings.strategy.config(&settings.table);
    let toolpath_config = settings.toolpath_config(&format!("job-{}", ctx.job_id));
    let progress = ctx.clone();
    let made = spawn_blocking_in_span(move || -> anyhow::Result<(Vec<NewArtifact>, serde_json::Value)> {
        let nominal_f0 = repair::nominal_in_machine(&nominal, &machine_from_nominal);
        let regions: Vec<mend_geometry::strategy::RegionInput> = stored
            .regions
            .iter()
            .map(|r| mend_geometry::strategy::RegionInput {
                id: r.id,
                points_in_machine: r
                    .clean_indices
                    .iter()
                    .filter_map(|&i| clean_scan.points.get(i).copied())
                    .collect(),
                mean_outward_normal: mend_geometry::math::Vector3::from(r.mean_outward_normal),
            })
            .collect();
        let mut timing: Option<(PrepareStage, Instant)> = None;
        let mut stage_ms: BTreeMap<&'static str, f64> = BTreeMap::new();
        let mut on_stage = |stage: PrepareStage| {
            progress.progress(
                stage.name(),
                match stage {
                    PrepareStage::Strategy => 0.1,
                    PrepareStage::Toolpaths => 0.5,
                },
            );
            if let Some((previous, since)) = timing.replace((stage, Instant::now())) {
                stage_ms.insert(previous.name(), since.elapsed().as_secs_f64() * 1e3);
            }
        };
        // The same pipeline as `mendcell repair`: a plan that fails its
        // own checks is refused before any program exists.
        let prepared = repair::prepare(
            &nominal_f0,
            &regions,
            &clean_scan,
            &config,
            &toolpath_config,
            &mut on_stage,
        );
        if let Some((previous, since)) = timing.take() {
            stage_ms.insert(previous.name(), since.elapsed().as_secs_f64() * 1e3);
        }
        let repair::Prepared { plan, toolpaths } = match prepared {
            Ok(p) => p,
            Err(RepairError::PlanRefused { reason, .. }) => bail!(
                "the repair plan fails its checks, so no program was made: {reason}; \
                 abort this job, or change [strategy] or the job's parameters and create it again"
            ),
            Err(e) => return Err(e.into()),
        };
        crate::repair_report::add_plan(&mut report, &plan);
        let mut artifacts = vec![
            artifact("prepared", "prepared.stl", stl_bytes(&plan.prepared, "prepared.stl")?),
            artifact("deposit", "deposit.stl", stl_bytes(&plan.deposit, "deposit.stl")?),
        ];
        for r in &plan.regions {
            let name = format!("deposit_region_{}.stl", r.id);
            artifacts.push(artifact("deposit_region", &name, stl_bytes(&r.deposit, &name)?));
        }
        // The twin proves the programs before anything moves: a program it
        // refuses never reaches the cell.
        let failures = toolpaths.verify.failures();
        if !failures.is_empty() {
            bail!(
                "the digital twin refuses the programs: {}; check [toolpath] in config.toml",
                failures.join("; ")
            );
        }
        let fragment = crate::repair_report::toolpath_json(&toolpaths);
        report["toolpaths"] = fragment["toolpaths"].clone();
        report["verification"] = fragment["verification"].clone();
        artifacts.push(artifact("mill_program", "mill.nc", toolpaths.mill_nc.clone().into_bytes()));
        artifacts.push(artifact(
            "deposit_program",
            "deposit.nc",
            toolpaths.deposit_nc.clone().into_bytes(),
        ));
        artifacts.push(json_artifact("verify", "verify.json", &crate::repair_report::verify_json(&toolpaths.verify))?);
        let deviation: Vec<i32> = toolpaths
            .verify_deviation_mm
            .iter()
            .map(|d| (d * 1000.0).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32)
            .collect();
        artifacts.push(artifact(
            "verify_cloud",
            "verify_mill.ply",
            ply_bytes(
                &toolpaths.verify_cloud,
                "mendcell verify_mill: simulated machined surface, F0 at home, mm; deviation_um > 0 is material left",
                vec![("deviation_um".into(), deviation)],
            )?,
        ));
        for (stage, ms) in stage_ms {
            report["timings_ms"][stage] = json!(ms);
        }
        Ok((artifacts, report))
    })
    .await
    .context("prepare stopped")??;
    let (mut artifacts, report) = made;
    artifacts.push(json_artifact("report", "report.json", &report)?);
    ctx.progress("done", 1.0);
    Ok(StepOutput { artifacts })
}

/// Re-scans the part and compares it with `reference_in_machine`.
async fn rescan_and_compare(
    ctx: &StepContext,
    settings: &Settings,
    cell: &dyn CellOps,
    which: &str,
    reference_in_machine: TriMesh,
    p95_tolerance_mm: f64,
) -> anyhow::Result<(Vec<NewArtifact>, bool, String)> {
    let (merged, mut artifacts) = take_views(
        ctx,
        settings,
        cell,
        &format!("rescan_{which}"),
        &format!("rescan_{which}"),
    )
    .await?;
    let clean_config = settings.repair_config().clean;
    let smoothing_mm = settings.repair_config().damage.smoothing_radius_mm;
    let outcome = spawn_blocking_in_span(move || -> anyhow::Result<_> {
        let (clean, _, _) = pipeline::clean(&merged, &clean_config)?;
        let surface = NominalSurface::new(&reference_in_machine)?;
        let identity = mend_geometry::math::Isometry3::identity();
        let d = deviation(
            &clean.points,
            &surface,
            &identity,
            smoothing_mm,
            damage::deviation::DEFAULT_IGNORE_BEYOND_MM,
        )
        .ok_or_else(|| anyhow!("the re-scan has no point within 5 mm of the expected part; check the part and the scanner"))?;
        let microns: Vec<i32> = d
            .smoothed_mm
            .iter()
            .map(|v| (v * 1000.0).round().clamp(-1e9, 1e9) as i32)
            .collect();
        let ply = ply_bytes(
            &clean,
            "mendcell re-scan deviation: F0, mm; deviation_um = signed distance to the expected surface, averaged over [damage] smoothing_radius_mm, in micrometres (negative = material missing)",
            vec![("deviation_um".into(), microns)],
        )?;
        Ok((d, ply))
    })
    .await
    .context("deviation stopped")??;
    let (d, ply) = outcome;
    let pass = d.p95_abs_mm <= p95_tolerance_mm;
    let report = json!({
        "against": if which == "machined" { "prepared part (Ip)" } else { "nominal" },
        "points": d.signed_mm.len(),
        "mean_abs_mm": d.mean_abs_mm,
        "mean_signed_mm": d.mean_signed_mm,
        "p95_abs_mm": d.p95_abs_mm,
        "max_abs_mm": d.max_abs_mm,
        "p95_tolerance_mm": p95_tolerance_mm,
        "pass": pass,
    });
    artifacts.push(json_artifact(
        &format!("deviation_{which}"),
        &format!("deviation_{which}.json"),
        &report,
    )?);
    artifacts.push(artifact(
        &format!("deviation_{which}_cloud"),
        &format!("deviation_{which}.ply"),
        ply,
    ));
    let summary = format!(
        "re-scan after {which}: p95 |deviation| {:.3} mm (tolerance {p95_tolerance_mm} mm), max {:.3} mm",
        d.p95_abs_mm, d.max_abs_mm
    );
    Ok((artifacts, pass, summary))
}

async fn run_named_program(
    ctx: &StepContext,
    settings: &Settings,
    cell: &dyn CellOps,
    kind_name: &str,
    kind: ProgramKind,
) -> anyhow::Result<()> {
    let record = latest(ctx, kind_name)?;
    let bytes = read(ctx, record).await?;
    let text =
        String::from_utf8(bytes).with_context(|| format!("{} is not UTF-8 text", record.name))?;
    let _ = settings;
    let config = mend_geometry::gcode::GcodeConfig::default();
    // Vetted here so a bad program fails before anything moves; the cell
    // parses it again from the machine's position when it runs.
    mend_geometry::gcode::parse_program(&text, &config)
        .map_err(|e| anyhow!("{}: {e}", record.name))?;
    ctx.progress("program", 0.0);
    let name = format!("job-{}/{}", ctx.job_id, record.name);
    cell.run_program(ctx.job_id, name, text, kind)
        .await
        .with_context(|| format!("running {}", record.name))?;
    Ok(())
}

/// `machine`: run the milling program, then re-scan against Ip.
pub async fn machine(
    ctx: &StepContext,
    settings: &Settings,
    cell: &dyn CellOps,
) -> anyhow::Result<StepOutput> {
    run_named_program(ctx, settings, cell, "mill_program", ProgramKind::Mill).await?;
    let prepared = load_mesh(ctx, "prepared", settings).await?;
    cell.sim_hint(SimHint::Machined {
        prepared_in_machine: prepared.clone(),
    });
    let (artifacts, pass, summary) = rescan_and_compare(
        ctx,
        settings,
        cell,
        "machined",
        prepared,
        settings.job.machined_p95_tolerance_mm,
    )
    .await?;
    if !pass && settings.job.fail_out_of_tolerance {
        bail!("{summary}: out of tolerance; inspect deviation_machined.ply, then retry or abort");
    }
    ctx.progress(&summary, 1.0);
    Ok(StepOutput { artifacts })
}

/// `print`: run the deposition program, then re-scan against the nominal.
pub async fn print(
    ctx: &StepContext,
    settings: &Settings,
    cell: &dyn CellOps,
) -> anyhow::Result<StepOutput> {
    run_named_program(ctx, settings, cell, "deposit_program", ProgramKind::Deposit).await?;
    let nominal = load_mesh(ctx, "nominal", settings).await?;
    let summary = load_json(ctx, "alignment").await?;
    let machine_from_nominal = alignment_from_json(&summary["final"])?.machine_from_nominal;
    let mut repaired = nominal;
    for v in &mut repaired.vertices {
        *v = machine_from_nominal * *v;
    }
    cell.sim_hint(SimHint::Printed {
        repaired_in_machine: repaired.clone(),
    });
    let (artifacts, pass, summary) = rescan_and_compare(
        ctx,
        settings,
        cell,
        "printed",
        repaired,
        settings.job.printed_p95_tolerance_mm,
    )
    .await?;
    if !pass && settings.job.fail_out_of_tolerance {
        bail!("{summary}: out of tolerance; inspect deviation_printed.ply, then retry or abort");
    }
    ctx.progress(&summary, 1.0);
    Ok(StepOutput { artifacts })
}
