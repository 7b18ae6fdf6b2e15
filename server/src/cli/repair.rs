//! `mendcell merge` and `mendcell repair`: the scan-to-damage sequence
//! offline, with the same configuration and outputs as the daemon's steps.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use mend_geometry::io::{self, PlyWriteOptions};
use mend_geometry::pipeline::{scan_to_damage, ScanToDamage, Stage};
use mend_geometry::registration::merge::{MergeBuilder, Merged, View};
use mend_geometry::repair::{self, PrepareStage, RepairError};
use mend_geometry::strategy::{self, RepairPlan};

use crate::config::Settings;
use crate::repair_report;
use crate::scan_plan::ScanPlan;

/// Reads every view of a plan and merges them into F0.
pub fn merge_plan(plan_path: &Path, settings: &Settings, refine: bool) -> anyhow::Result<Merged> {
    let plan = ScanPlan::load(plan_path)?;
    let machine_from_scanner = plan.machine_from_scanner().map_err(|e| {
        anyhow::anyhow!(
            "scan plan {}: machine_from_scanner: {e}",
            plan_path.display()
        )
    })?;
    let mut config = settings.merge.config();
    config.refine |= refine;
    let table = plan.table();
    // One view in memory at a time: six full frames fit in 2 GB.
    let mut builder = MergeBuilder::new(&table, &machine_from_scanner, &config);
    for v in &plan.views {
        let path = plan.view_path(plan_path, v);
        let cloud = io::read_point_cloud_file(&path)?;
        builder.push(View {
            alpha_deg: v.alpha_deg,
            beta_deg: v.beta_deg,
            cloud_in_scanner: cloud,
        });
    }
    Ok(builder.finish())
}

/// `mendcell merge --plan plan.json --out merged.ply [--refine]`.
pub fn run_merge(
    plan: &Path,
    out_path: &Path,
    refine: bool,
    settings: &Settings,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let start = Instant::now();
    let merged = merge_plan(plan, settings, refine)?;
    let options = PlyWriteOptions {
        comments: vec![format!(
            "mendcell merge of {}: machine frame F0, table at home, mm",
            plan.display()
        )],
        ..PlyWriteOptions::default()
    };
    io::write_ply_file(out_path, &merged.cloud, &[], &options)?;
    super::out_line(
        out,
        &format!(
            "{}: {} points from {} views in {:.2} s",
            out_path.display(),
            merged.cloud.len(),
            merged.view_ranges.len(),
            start.elapsed().as_secs_f64()
        ),
    );
    for (i, (mm, deg)) in merged.corrections.iter().enumerate() {
        if refine || settings.merge.refine {
            super::out_line(
                out,
                &format!("  view {i}: refinement moved it {mm:.3} mm / {deg:.4} deg"),
            );
        }
    }
    Ok(())
}

/// Where the raw scan comes from.
pub enum ScanSource<'a> {
    Merged(&'a Path),
    Plan(&'a Path),
}

/// `mendcell repair --nominal PART.stl --scan SCAN.ply --out DIR`.
pub fn run_repair(
    nominal_path: &Path,
    scan: ScanSource,
    dir: &Path,
    settings: &Settings,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let total = Instant::now();
    let mut timings: BTreeMap<&'static str, f64> = BTreeMap::new();
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create output directory {}", dir.display()))?;

    let t = Instant::now();
    let nominal = io::read_stl_file(nominal_path, settings.io.stl_weld_tolerance_mm)?;
    let topology = nominal.mesh.topology();
    if !topology.is_watertight() {
        bail!(
            "{}: the nominal is not a closed, consistently oriented mesh ({} boundary, {} non-manifold, {} misoriented edges); \
             repair it in CAD or raise io.stl_weld_tolerance_mm if it only has slits",
            nominal_path.display(),
            topology.boundary_edges,
            topology.non_manifold_edges,
            topology.misoriented_edges
        );
    }
    let raw = match scan {
        ScanSource::Merged(path) => io::read_point_cloud_file(path)?,
        ScanSource::Plan(plan) => {
            let t = Instant::now();
            let merged = merge_plan(plan, settings, false)?;
            timings.insert("merge", t.elapsed().as_secs_f64() * 1e3);
            merged.cloud
        }
    };
    timings.insert(
        "read",
        t.elapsed().as_secs_f64() * 1e3 - timings.get("merge").copied().unwrap_or(0.0),
    );

    let config = settings.repair_config();
    let mut current: Option<(&'static str, Instant)> = None;
    let mut stage_times: Vec<(&'static str, f64)> = Vec::new();
    let mut on_stage = |stage: &'static str| {
        if let Some((previous, since)) = current.replace((stage, Instant::now())) {
            stage_times.push((previous, since.elapsed().as_secs_f64() * 1e3));
        }
    };
    let result = scan_to_damage(&nominal.mesh, &raw, &config, &mut |s: Stage| {
        on_stage(s.name())
    })?;

    // The cut, its checks, the programs and their proof (thesis §3.6–3.8),
    // as the daemon's prepare step makes them: a plan that fails its own
    // checks is refused before any program exists; offline, a twin that
    // refuses the programs is reported, not fatal, so they can be inspected.
    let nominal_in_machine =
        repair::nominal_in_machine(&nominal.mesh, &result.alignment.machine_from_nominal);
    let regions = strategy::regions_from_damage(&result.clean_scan, &result.damage);
    let prepared = repair::prepare(
        &nominal_in_machine,
        &regions,
        &result.clean_scan,
        &settings.strategy.config(&settings.table),
        &settings.toolpath_config("offline"),
        &mut |s: PrepareStage| on_stage(s.name()),
    );
    on_stage("write");
    write_outputs(dir, &result)?;
    let report_path = dir.join("report.json");
    let write_report = |report: &serde_json::Value| -> anyhow::Result<()> {
        std::fs::write(&report_path, serde_json::to_vec_pretty(report)?)
            .with_context(|| format!("cannot write {}", report_path.display()))
    };
    let prepared = match prepared {
        Ok(p) => p,
        Err(RepairError::PlanRefused { reason, plan }) => {
            write_plan(dir, &plan)?;
            if let Some((previous, since)) = current.take() {
                stage_times.push((previous, since.elapsed().as_secs_f64() * 1e3));
            }
            timings.extend(stage_times);
            timings.insert("total", total.elapsed().as_secs_f64() * 1e3);
            let mut report = repair_report::report_json(&result, &timings);
            repair_report::add_plan(&mut report, &plan);
            write_report(&report)?;
            bail!(
                "{}: the repair plan fails its checks, so no program was made: {reason}; see {} (strategy.checks)",
                nominal_path.display(),
                report_path.display()
            );
        }
        Err(e) => {
            return Err(
                anyhow::Error::new(e).context(format!("repair of {}", nominal_path.display()))
            )
        }
    };
    let (plan, toolpaths) = (&prepared.plan, &prepared.toolpaths);
    write_plan(dir, plan)?;
    super::toolpath::write_outputs(dir, toolpaths)?;
    if let Some((previous, since)) = current.take() {
        stage_times.push((previous, since.elapsed().as_secs_f64() * 1e3));
    }
    timings.extend(stage_times);
    timings.insert("total", total.elapsed().as_secs_f64() * 1e3);
    let mut report = repair_report::report_json(&result, &timings);
    report["symmetry"] =
        serde_json::json!(mend_geometry::pipeline::nominal_symmetry(&nominal.mesh)
            .map_or_else(|_| "unknown".to_string(), |s| s.name()));
    repair_report::add_plan(&mut report, plan);
    let fragment = repair_report::toolpath_json(toolpaths);
    report["toolpaths"] = fragment["toolpaths"].clone();
    report["verification"] = fragment["verification"].clone();
    write_report(&report)?;

    let a = &result.alignment;
    super::out_line(
        out,
        &format!(
            "aligned: RMS {:.3} mm, {:.1}% inliers, {} iterations; {} damage regions, {} damaged points; {:.2} s",
            a.rms_mm,
            a.inlier_fraction * 100.0,
            a.iterations,
            result.damage.regions.len(),
            result.damage.damaged_count(),
            total.elapsed().as_secs_f64()
        ),
    );
    let failures = toolpaths.verify.failures();
    super::out_line(
        out,
        &format!(
            "toolpaths: mill.nc {} moves, deposit.nc {} moves; digital twin {}",
            toolpaths.mill.moves,
            toolpaths.deposit.moves,
            if failures.is_empty() {
                "passed".to_owned()
            } else {
                format!("refuses them: {}", failures.join("; "))
            }
        ),
    );
    let v = &plan.volumes;
    super::out_line(
        out,
        &format!(
            "strategy: {} cut(s), deposit {:.1} mm³, prepared {:.1} mm³ of {:.1} mm³ nominal; checks {}",
            plan.regions.len(),
            v.deposit_mm3,
            v.prepared_mm3,
            v.nominal_mm3,
            "pass"
        ),
    );
    super::out_line(out, &format!("wrote {}", report_path.display()));
    Ok(())
}

/// `prepared.stl`, `deposit.stl` and `deposit_region_<id>.stl` (F0, table at home).
fn write_plan(dir: &Path, plan: &RepairPlan) -> anyhow::Result<()> {
    io::write_stl_file(
        &dir.join("prepared.stl"),
        &plan.prepared,
        io::StlFormat::Binary,
    )?;
    io::write_stl_file(
        &dir.join("deposit.stl"),
        &plan.deposit,
        io::StlFormat::Binary,
    )?;
    for r in &plan.regions {
        io::write_stl_file(
            &dir.join(format!("deposit_region_{}.stl", r.id)),
            &r.deposit,
            io::StlFormat::Binary,
        )?;
    }
    Ok(())
}

fn write_outputs(dir: &Path, result: &ScanToDamage) -> anyhow::Result<()> {
    let clean_options = PlyWriteOptions {
        comments: vec!["mendcell repair: cleaned scan, machine frame F0, mm".into()],
        ..PlyWriteOptions::default()
    };
    io::write_ply_file(
        &dir.join("scan_clean.ply"),
        &result.clean_scan,
        &[],
        &clean_options,
    )?;
    let damaged = result.damaged_points();
    let damage_options = PlyWriteOptions {
        comments: vec!["mendcell repair: damaged points, F0, mm; region = damage region id; depth_um = depth below nominal in micrometres".into()],
        extra_int_properties: vec![
            ("region".into(), damaged.region),
            ("depth_um".into(), damaged.depth_um),
        ],
        ..PlyWriteOptions::default()
    };
    io::write_ply_file(
        &dir.join("damage.ply"),
        &damaged.cloud,
        &[],
        &damage_options,
    )?;
    Ok(())
}

/// Arguments of `repair` after clap: exactly one scan source.
pub fn repair_from_args(
    nominal: Option<PathBuf>,
    scan: Option<PathBuf>,
    plan: Option<PathBuf>,
    dir: Option<PathBuf>,
    settings: &Settings,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let (Some(nominal), Some(dir)) = (nominal, dir) else {
        bail!("repair needs --nominal PART.stl, --out DIR and either --scan SCAN.ply or --plan plan.json");
    };
    let source = match (&scan, &plan) {
        (Some(s), None) => ScanSource::Merged(s),
        (None, Some(p)) => ScanSource::Plan(p),
        _ => bail!("give exactly one of --scan SCAN.ply (a merged scan in F0) or --plan plan.json (raw views)"),
    };
    run_repair(&nominal, source, &dir, settings, out)
}
