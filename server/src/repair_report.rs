//! report.json: what the repair pipeline writes, the same for `mendcell
//! repair` and the daemon's job steps. Keys are stable: dashboards, the
//! job report and plant systems read them.

use std::collections::BTreeMap;

use mend_geometry::math::Isometry3;
use mend_geometry::pipeline::ScanToDamage;
use mend_geometry::strategy::{self, RepairPlan};
use mend_geometry::toolpath::ToolpathOutput;
use serde_json::json;

use crate::scan_plan::rows_from_isometry;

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

/// The toolpath fragment of report.json (also `toolpath_report.json`): `{"toolpaths": {"mill": {"file", "moves", "length_mm",
/// "est_time_s"}, "deposit": {...}}, "verification": verify.json}`.
pub fn toolpath_json(result: &ToolpathOutput) -> serde_json::Value {
    let program = |file: &str, s: &mend_geometry::toolpath::ProgramSummary| {
        serde_json::json!({
            "file": file,
            "moves": s.moves,
            "length_mm": s.length_mm,
            "est_time_s": s.est_time_s,
        })
    };
    serde_json::json!({
        "toolpaths": {
            "mill": program("mill.nc", &result.mill),
            "deposit": program("deposit.nc", &result.deposit),
        },
        "verification": verify_json(&result.verify),
    })
}

/// verify.json: the twin's figures, plus `"pass"` and the `"failures"`
/// against the twin's bars (empty when it passed), so a reader needs no
/// copy of the bars.
pub fn verify_json(verify: &mend_geometry::toolpath::VerifyReport) -> serde_json::Value {
    let failures = verify.failures();
    let mut value = serde_json::to_value(verify).unwrap_or(serde_json::Value::Null);
    if let Some(map) = value.as_object_mut() {
        map.insert("pass".into(), failures.is_empty().into());
        map.insert("failures".into(), failures.into());
    }
    value
}
