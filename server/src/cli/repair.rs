//! `mendcell merge` and `mendcell repair`: the scan-to-damage sequence
//! offline, with the same configuration and outputs as the daemon's steps.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use mend_geometry::io::{self, PlyWriteOptions};
use mend_geometry::math::Isometry3;
use mend_geometry::pipeline::{scan_to_damage, ScanToDamage, Stage};
use mend_geometry::registration::merge::{MergeBuilder, Merged, View};
use mend_geometry::strategy::{self, RepairPlan};
use mend_geometry::TriMesh;
use serde_json::json;

use crate::config::Settings;
use crate::scan_plan::{rows_from_isometry, ScanPlan};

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
    // One view in memory at a time: six full frames fit in 2 GB (issue 3).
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
    let mut current: Option<(Stage, Instant)> = None;
    let mut stage_times: Vec<(&'static str, f64)> = Vec::new();
    let mut on_stage = |stage: Stage| {
        if let Some((previous, since)) = current.replace((stage, Instant::now())) {
            stage_times.push((previous.name(), since.elapsed().as_secs_f64() * 1e3));
        }
    };
    let result = scan_to_damage(&nominal.mesh, &raw, &config, &mut on_stage);
    if let Some((previous, since)) = current.take() {
        stage_times.push((previous.name(), since.elapsed().as_secs_f64() * 1e3));
    }
    let result = result?;
    timings.extend(stage_times);

    // The cut, the prepared part and the deposit, in F0 (thesis §3.6–3.8).
    let t = Instant::now();
    let machine_from_nominal = result.alignment.machine_from_nominal;
    let nominal_in_machine = TriMesh {
        vertices: nominal
            .mesh
            .vertices
            .iter()
            .map(|p| machine_from_nominal * p)
            .collect(),
        triangles: nominal.mesh.triangles.clone(),
    };
    let regions = strategy::regions_from_damage(&result.clean_scan, &result.damage);
    let plan = strategy::plan(
        &nominal_in_machine,
        &regions,
        &settings.strategy.config(&settings.table),
    )
    .with_context(|| format!("repair strategy for {}", nominal_path.display()))?;
    timings.insert("strategy", t.elapsed().as_secs_f64() * 1e3);

    // Toolpaths and their proof on the cleaned scan (issue 5), as the
    // daemon's prepare step makes them; offline, a refusal is reported,
    // not fatal, so the programs can be inspected.
    let t = Instant::now();
    let toolpath_regions = super::toolpath::toolpath_regions(&plan);
    let toolpaths = mend_geometry::toolpath::plan_and_verify(
        &plan.prepared,
        &toolpath_regions,
        &result.clean_scan,
        &crate::toolpath_settings::toolpath_config(settings, "offline"),
    )
    .with_context(|| format!("toolpaths for {}", nominal_path.display()))?;
    timings.insert("toolpaths", t.elapsed().as_secs_f64() * 1e3);

    let t = Instant::now();
    write_outputs(dir, &result)?;
    write_plan(dir, &plan)?;
    super::toolpath::write_outputs(dir, &toolpaths)?;
    timings.insert("write", t.elapsed().as_secs_f64() * 1e3);
    timings.insert("total", total.elapsed().as_secs_f64() * 1e3);
    let mut report = report_json(&result, &timings);
    report["symmetry"] = json!(mend_geometry::pipeline::nominal_symmetry(&nominal.mesh)
        .map_or_else(|_| "unknown".to_string(), |s| s.name()));
    add_plan(&mut report, &plan);
    let fragment = super::toolpath::report_json(&toolpaths);
    report["toolpaths"] = fragment["toolpaths"].clone();
    report["verification"] = fragment["verification"].clone();
    let report_path = dir.join("report.json");
    std::fs::write(&report_path, serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("cannot write {}", report_path.display()))?;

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
            if plan.checks.all_ok { "pass" } else { "FAIL (see report.json strategy.checks)" }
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

/// One cut as report.json shows it.
fn cut_json(r: &strategy::RegionPlan) -> serde_json::Value {
    json!({
        "id": r.id,
        "merged_ids": r.merged_ids,
        "table": {"a_deg": r.a_deg, "b_deg": r.b_deg},
        "access_axis": [r.access_axis.x, r.access_axis.y, r.access_axis.z],
        "removed_mm3": r.removed_mm3,
        "checks": r.checks,
        "candidates": r.candidates,
    })
}

/// Adds `volumes`, `strategy` and each damage region's cut to report.json.
pub fn add_plan(report: &mut serde_json::Value, plan: &RepairPlan) {
    report["volumes"] = json!(plan.volumes);
    report["strategy"] = json!({
        "cut": plan.cut,
        "checks": plan.checks,
        "nominal_repairs": plan.nominal_repairs,
        "regions": plan.regions.iter().map(cut_json).collect::<Vec<_>>(),
    });
    if let Some(regions) = report["damage"]["regions"].as_array_mut() {
        for entry in regions {
            let Some(id) = entry["id"].as_u64() else {
                continue;
            };
            if let Some(cut) = plan
                .regions
                .iter()
                .find(|r| r.merged_ids.iter().any(|&m| u64::from(m) == id))
            {
                let c = cut_json(cut);
                for key in ["table", "access_axis", "removed_mm3", "checks"] {
                    entry[key] = c[key].clone();
                }
                entry["cut_id"] = json!(cut.id);
            }
        }
    }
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

fn rows(iso: &Isometry3) -> serde_json::Value {
    json!(rows_from_isometry(iso))
}

/// report.json; keys are stable (later steps add to them).
pub fn report_json(
    result: &ScanToDamage,
    timings: &BTreeMap<&'static str, f64>,
) -> serde_json::Value {
    let a = &result.alignment;
    let regions: Vec<serde_json::Value> = result
        .damage
        .regions
        .iter()
        .map(|r| {
            json!({
                "id": r.id,
                "kind": r.kind.name(),
                "points": r.scan_points.len(),
                "gap_fill_points": r.nominal_points.len(),
                "volume_mm3": r.volume_mm3,
                "area_mm2": r.area_mm2,
                "max_depth_mm": r.max_depth_mm,
                "bbox_mm": [[r.bbox.min.x, r.bbox.min.y, r.bbox.min.z], [r.bbox.max.x, r.bbox.max.y, r.bbox.max.z]],
                "mean_nominal_normal": [r.mean_nominal_normal.x, r.mean_nominal_normal.y, r.mean_nominal_normal.z],
            })
        })
        .collect();
    let c = &result.clean_stats;
    json!({
        "machine_from_nominal": rows(&a.machine_from_nominal),
        "alignment": {
            "rms_mm": a.rms_mm,
            "inlier_fraction": a.inlier_fraction,
            "iterations": a.iterations,
            "converged": a.converged,
            "hypotheses": result.first_alignment.hypotheses,
            "first_pass_rms_mm": result.first_alignment.rms_mm,
            // Signed point-to-plane residuals of the final ICP (mm), binned.
            "residuals": a.residuals,
        },
        "clean": {
            "input_points": c.input, "after_crop": c.after_crop, "after_colour": c.after_colour,
            "after_outliers": c.after_outliers, "points": c.kept, "spacing_mm": result.scan_spacing_mm,
        },
        "nominal_samples": result.nominal_samples.len(),
        "damage": {
            "points": result.damage.damaged_count(),
            "scan_density_per_mm2": result.damage.scan_density_per_mm2,
            "damage_density_per_mm2": result.damage.damage_density_per_mm2,
            "regions": regions,
        },
        "timings_ms": timings,
    })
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
