//! `mendcell synth`: writes a synthetic scan case (nominal part, simulated
//! views, scan plan and ground truth) for testing the scan-to-damage pipeline.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use mend_geometry::io::{self, PlyWriteOptions, StlFormat};
use mend_geometry::synth::{
    self, default_scan_plan, default_scene, DamageCase, DamageKind, PartKind, PointTruth,
    RemovalSolid, ScannerModel,
};
use serde_json::json;

use crate::scan_plan::{rows_from_isometry, PlanView, ScanPlan};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PartArg {
    Die,
    Bracket,
    Wedge,
    Revolved,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DamageArg {
    Cavity,
    Abrasion,
    Attrition,
    Fracture,
    TwoSites,
    None,
}

#[derive(Debug, Clone, clap::Args)]
pub struct SynthArgs {
    /// Nominal part.
    #[arg(long, value_enum, default_value = "die")]
    pub part: PartArg,
    /// Damage to apply at the part's standard sites.
    #[arg(long, value_enum, default_value = "cavity")]
    pub damage: DamageArg,
    /// Random seed for the scanner noise (same seed, same files).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Simulate full 2064 × 1544 frames instead of 1032 × 772.
    #[arg(long)]
    pub full_frames: bool,
}

impl PartArg {
    fn kind(self) -> PartKind {
        match self {
            PartArg::Die => PartKind::Die,
            PartArg::Bracket => PartKind::Bracket,
            PartArg::Wedge => PartKind::Wedge,
            PartArg::Revolved => PartKind::Revolved,
        }
    }
}

impl DamageArg {
    fn case(self) -> DamageCase {
        match self {
            DamageArg::Cavity => DamageCase::One(DamageKind::Cavity),
            DamageArg::Abrasion => DamageCase::One(DamageKind::Abrasion),
            DamageArg::Attrition => DamageCase::One(DamageKind::Attrition),
            DamageArg::Fracture => DamageCase::One(DamageKind::Fracture),
            DamageArg::TwoSites => DamageCase::TwoSites,
            DamageArg::None => DamageCase::None,
        }
    }
}

/// Grid cell for the truth file's missing volume, mm.
const VOLUME_CELL_MM: f64 = 0.1;

fn point_json(p: &mend_geometry::math::Point3) -> serde_json::Value {
    json!([p.x, p.y, p.z])
}

fn vector_json(v: &mend_geometry::math::Vector3) -> serde_json::Value {
    json!([v.x, v.y, v.z])
}

fn solid_json(s: &RemovalSolid) -> serde_json::Value {
    match s {
        RemovalSolid::Sphere { centre, radius_mm } => {
            json!({"shape": "sphere", "centre": point_json(centre), "radius_mm": radius_mm})
        }
        RemovalSolid::Ellipsoid {
            nominal_from_local,
            semi_axes_mm,
        } => json!({
            "shape": "ellipsoid",
            "nominal_from_local": rows_from_isometry(nominal_from_local),
            "semi_axes_mm": vector_json(semi_axes_mm),
        }),
        RemovalSolid::Capsule { a, b, radius_mm } => json!({
            "shape": "capsule", "a": point_json(a), "b": point_json(b), "radius_mm": radius_mm,
        }),
        RemovalSolid::CutBall {
            centre,
            radius_mm,
            plane_point,
            plane_normal,
        } => json!({
            "shape": "cut_ball",
            "centre": point_json(centre),
            "radius_mm": radius_mm,
            "plane_point": point_json(plane_point),
            "plane_normal": vector_json(plane_normal),
        }),
    }
}

pub fn run(args: &SynthArgs, out: &mut dyn Write) -> anyhow::Result<()> {
    let scanner = if args.full_frames {
        ScannerModel::full_frames()
    } else {
        ScannerModel::default()
    };
    write_case(args, &scanner, out)
}

/// Writes the case with a given scanner (tests use a small one).
pub fn write_case(
    args: &SynthArgs,
    scanner: &ScannerModel,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let dir = &args.out;
    let views_dir = dir.join("views");
    std::fs::create_dir_all(&views_dir)
        .with_context(|| format!("cannot create {}", views_dir.display()))?;
    let part_kind = args.part.kind();
    let case = args.damage.case();
    let part = synth::standard_case(part_kind, case)
        .with_context(|| format!("cannot build the {} case", part_kind.name()))?;
    let missing_volume = part
        .missing_volume_mm3(VOLUME_CELL_MM)
        .context("cannot measure the missing volume")?;
    let scene = default_scene(part);
    let plan = default_scan_plan();
    let views = synth::simulate_views(&scene, scanner, &plan, args.seed)
        .context("cannot simulate the scan")?;

    io::write_stl_file(
        &dir.join("nominal.stl"),
        scene.part.nominal(),
        StlFormat::Binary,
    )?;
    let mut plan_views = Vec::with_capacity(views.len());
    let mut view_truth = Vec::with_capacity(views.len());
    for (i, view) in views.iter().enumerate() {
        let file = format!("views/view_{i:02}.ply");
        let options = PlyWriteOptions {
            comments: vec![
                "mendcell synth: simulated scanner view, scanner frame Fs, mm".to_owned(),
                format!(
                    "table alpha_deg {} beta_deg {}",
                    view.alpha_deg, view.beta_deg
                ),
            ],
            ..PlyWriteOptions::default()
        };
        io::write_ply_file(&dir.join(&file), &view.cloud_in_scanner, &[], &options)?;
        let count = |f: &dyn Fn(&PointTruth) -> bool| view.truth.iter().filter(|t| f(t)).count();
        view_truth.push(json!({
            "file": file,
            "alpha_deg": view.alpha_deg,
            "beta_deg": view.beta_deg,
            "points": view.truth.len(),
            "part": count(&|t| matches!(t, PointTruth::Part { damaged: false })),
            "part_damaged": count(&|t| matches!(t, PointTruth::Part { damaged: true })),
            "plate": count(&|t| matches!(t, PointTruth::Plate)),
            "outlier": count(&|t| matches!(t, PointTruth::Outlier)),
        }));
        plan_views.push(PlanView {
            file,
            alpha_deg: view.alpha_deg,
            beta_deg: view.beta_deg,
        });
    }
    let plan_path = dir.join("plan.json");
    ScanPlan::new(&scene.machine_from_scanner, &scene.table, plan_views).save(&plan_path)?;

    let damages: Vec<serde_json::Value> = scene
        .part
        .damages()
        .iter()
        .map(|d| {
            json!({
                "kind": d.kind.name(),
                "anchor": point_json(&d.anchor),
                "normal": vector_json(&d.normal),
                "size_mm": d.size_mm,
                "solids": d.solids.iter().map(solid_json).collect::<Vec<_>>(),
            })
        })
        .collect();
    let truth = json!({
        "part": part_kind.name(),
        "damage": case.name(),
        "seed": args.seed,
        "frames": "Fn: nominal.stl; Fs: views; F0: machine_from_nominal (table at home)",
        "machine_from_nominal": rows_from_isometry(&scene.machine_from_nominal),
        "plate_half_size_mm": scene.plate_half_size_mm,
        "damages": damages,
        "missing_volume_mm3": missing_volume,
        "missing_volume_cell_mm": VOLUME_CELL_MM,
        "scanner": {
            "columns": scanner.columns,
            "rows": scanner.rows,
            "horizontal_fov_deg": scanner.horizontal_fov_deg,
            "vertical_fov_deg": scanner.vertical_fov_deg,
            "depth_sigma_mm": scanner.depth_sigma_mm,
            "grazing_dropout_start_deg": scanner.grazing_dropout_start_deg,
            "grazing_dropout_end_deg": scanner.grazing_dropout_end_deg,
            "outlier_fraction": scanner.outlier_fraction,
        },
        "views": view_truth,
    });
    let truth_path = dir.join("truth.json");
    let mut text = serde_json::to_string_pretty(&truth).context("cannot encode truth.json")?;
    text.push('\n');
    std::fs::write(&truth_path, text)
        .with_context(|| format!("cannot write {}", truth_path.display()))?;

    let points: usize = views.iter().map(|v| v.truth.len()).sum();
    crate::cli::out_line(
        out,
        &format!(
            "wrote {}: {} {} case, {} views ({points} points), missing volume {missing_volume:.1} mm³",
            display(dir),
            part_kind.name(),
            case.name(),
            views.len(),
        ),
    );
    Ok(())
}

fn display(p: &Path) -> String {
    p.display().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mend_geometry::math::Point3;

    #[test]
    fn synth_case_reads_back_through_plan_and_readers() {
        let dir = tempfile::tempdir().expect("temp dir");
        let args = SynthArgs {
            part: PartArg::Die,
            damage: DamageArg::TwoSites,
            seed: 3,
            out: dir.path().join("case"),
            full_frames: false,
        };
        let scanner = ScannerModel {
            columns: 258,
            rows: 193,
            ..ScannerModel::default()
        };
        let mut log = Vec::new();
        write_case(&args, &scanner, &mut log).expect("synth");
        let plan_path = args.out.join("plan.json");
        let plan = ScanPlan::load(&plan_path).expect("plan reads back");
        assert_eq!(plan.views.len(), default_scan_plan().len());
        let truth: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(args.out.join("truth.json")).expect("truth.json"),
        )
        .expect("truth is JSON");
        assert_eq!(truth["damages"].as_array().map(Vec::len), Some(2));
        assert!(truth["missing_volume_mm3"]
            .as_f64()
            .is_some_and(|v| v > 10.0));
        let rows: [[f64; 4]; 4] =
            serde_json::from_value(truth["machine_from_nominal"].clone()).expect("4×4");
        let machine_from_nominal = crate::scan_plan::isometry_from_rows(&rows).expect("rigid");
        let nominal = io::read_stl_file(&args.out.join("nominal.stl"), 0.0).expect("stl");
        assert!(nominal.mesh.topology().is_watertight());
        let part = mend_geometry::synth::DamagedPart::new(nominal.mesh, vec![]).expect("solid");
        let machine_from_scanner = plan.machine_from_scanner().expect("rigid");
        let table = plan.table();
        let mut near = 0;
        for (i, view) in plan.views.iter().enumerate() {
            let cloud = io::read_point_cloud_file(&plan.view_path(&plan_path, view))
                .expect("view reads back");
            assert!(cloud.normals.is_some() && cloud.colors.is_some());
            assert!(cloud.confidence.is_some());
            assert_eq!(
                truth["views"][i]["points"].as_u64(),
                Some(cloud.len() as u64)
            );
            let nominal_from_scanner = machine_from_nominal.inverse()
                * table.home_from_scanner(&machine_from_scanner, view.alpha_deg, view.beta_deg);
            let colors = cloud.colors.as_ref().expect("colours");
            for (p, c) in cloud.points.iter().zip(colors) {
                // White points are the part: they merge onto the nominal.
                if c[0] > 150 {
                    let q: Point3 = nominal_from_scanner * p;
                    if part.distance_to_nominal_surface(&q) < 1.5 {
                        near += 1;
                    }
                }
            }
        }
        assert!(near > 2000, "{near} part points land on the nominal");
        let text = String::from_utf8(log).expect("utf-8");
        assert!(text.contains("6 views"), "{text}");
    }
}
