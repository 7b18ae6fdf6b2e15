//! `mendcell toolpath`: plan, post and verify the milling and deposition
//! programs offline from the strategy step's volumes, with the same
//! code the daemon and `mendcell repair` run. Writes mill.nc, deposit.nc,
//! verify.json, verify_mill.ply and toolpath_report.json.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use mend_geometry::io::ply::{write_ply_file, PlyWriteOptions};
use mend_geometry::math::Vector3;
use mend_geometry::toolpath::cases::{pocket_case, Face, PocketSpec};
use mend_geometry::toolpath::{plan_and_verify, ToolpathOutput, ToolpathRegion};
use mend_geometry::{PointCloud, TriMesh};

use crate::config::Settings;
use crate::repair_report::{toolpath_json, verify_json};

#[derive(Debug, Args)]
pub struct ToolpathArgs {
    /// The prepared part (STL, F0 with the table at home, mm).
    #[arg(long, value_name = "PREPARED.stl", required_unless_present = "demo")]
    pub prepared: Option<PathBuf>,
    /// One region: ID:A:B:AXx,AXy,AXz:DEPOSIT.stl (table yaw A and pitch B
    /// in degrees, the access axis part→tool at home, the deposit volume as
    /// a closed STL). Repeat for several regions.
    #[arg(
        long = "region",
        value_name = "ID:A:B:AX:FILE",
        required_unless_present = "demo"
    )]
    pub regions: Vec<String>,
    /// The stock: the cleaned scan (PLY, F0 at home, mm).
    #[arg(long, value_name = "STOCK.ply", required_unless_present = "demo")]
    pub stock: Option<PathBuf>,
    /// Output directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Job name for the program comments.
    #[arg(long, default_value = "offline")]
    pub job: String,
    /// Instead of inputs, a generated pocket case: `top` or `side` (a box
    /// with a worn dent and an 18°-flared pocket; the side one needs the
    /// table at B90). Its inputs are written next to the outputs.
    #[arg(long, value_name = "FACE", conflicts_with_all = ["prepared", "regions", "stock"])]
    pub demo: Option<String>,
}

/// Parses `ID:A:B:AXx,AXy,AXz:FILE`.
pub fn parse_region_arg(arg: &str) -> anyhow::Result<(u32, f64, f64, Vector3, PathBuf)> {
    let parts: Vec<&str> = arg.splitn(5, ':').collect();
    let [id, a, b, axis, file] = parts[..] else {
        bail!("--region {arg:?}: expected ID:A:B:AXx,AXy,AXz:DEPOSIT.stl, e.g. 1:0:90:0,1,0:deposit_1.stl");
    };
    let id: u32 = id
        .trim()
        .parse()
        .with_context(|| format!("--region {arg:?}: ID {id:?} is not a whole number"))?;
    let num = |s: &str, what: &str| -> anyhow::Result<f64> {
        let v: f64 = s
            .trim()
            .parse()
            .with_context(|| format!("--region {arg:?}: {what} {s:?} is not a number"))?;
        if !v.is_finite() {
            bail!("--region {arg:?}: {what} must be finite");
        }
        Ok(v)
    };
    let a = num(a, "A (degrees)")?;
    let b = num(b, "B (degrees)")?;
    let ax: Vec<&str> = axis.split(',').collect();
    let [x, y, z] = ax[..] else {
        bail!("--region {arg:?}: the access axis {axis:?} needs three components x,y,z");
    };
    let axis = Vector3::new(num(x, "axis x")?, num(y, "axis y")?, num(z, "axis z")?);
    if axis.norm() < 1e-9 {
        bail!("--region {arg:?}: the access axis is zero");
    }
    Ok((id, a, b, axis, PathBuf::from(file)))
}

fn read_mesh(path: &Path, settings: &Settings) -> anyhow::Result<TriMesh> {
    let stl = mend_geometry::io::stl::read_stl_file(path, settings.io.stl_weld_tolerance_mm)?;
    Ok(stl.mesh)
}

/// Runs `mendcell toolpath`.
pub fn run(args: &ToolpathArgs, settings: &Settings, out: &mut dyn Write) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let (prepared, regions, stock) = if let Some(face) = &args.demo {
        let face = match face.as_str() {
            "top" => Face::Top,
            "side" => Face::Side,
            other => bail!("--demo {other:?}: expected top or side"),
        };
        let case = pocket_case(face, &PocketSpec::default());
        let stl = |name: &str, m: &TriMesh| -> anyhow::Result<()> {
            mend_geometry::io::stl::write_stl_file(
                &args.out.join(name),
                m,
                mend_geometry::io::stl::StlFormat::Binary,
            )?;
            Ok(())
        };
        stl("prepared.stl", &case.prepared)?;
        stl("deposit_1.stl", &case.region.deposit)?;
        write_ply_file(
            &args.out.join("stock.ply"),
            &case.stock,
            &[],
            &PlyWriteOptions::default(),
        )?;
        (case.prepared, vec![case.region], case.stock)
    } else {
        let (Some(prepared), Some(stock)) = (&args.prepared, &args.stock) else {
            bail!("toolpath needs --prepared PREPARED.stl, --stock STOCK.ply and at least one --region, or --demo top|side");
        };
        if args.regions.is_empty() {
            bail!("toolpath needs at least one --region ID:A:B:AXx,AXy,AXz:DEPOSIT.stl");
        }
        // Every argument is checked before any file is read.
        let parsed = args
            .regions
            .iter()
            .map(|a| parse_region_arg(a))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let prepared = read_mesh(prepared, settings)?;
        let mut regions = Vec::new();
        for (id, a_deg, b_deg, access_axis, file) in parsed {
            let deposit = read_mesh(&file, settings)?;
            regions.push(ToolpathRegion {
                id,
                a_deg,
                b_deg,
                access_axis,
                deposit,
            });
        }
        let stock: PointCloud = mend_geometry::io::read_point_cloud_file(stock)?;
        (prepared, regions, stock)
    };
    let cfg = settings.toolpath_config(&args.job);
    let result = plan_and_verify(&prepared, &regions, &stock, &cfg)?;
    write_outputs(&args.out, &result)?;
    let v = &result.verify;
    writeln!(
        out,
        "mill.nc: {} moves, {:.0} mm, est {:.0} s; deposit.nc: {} moves, {:.0} mm, est {:.0} s",
        result.mill.moves,
        result.mill.length_mm,
        result.mill.est_time_s,
        result.deposit.moves,
        result.deposit.length_mm,
        result.deposit.est_time_s
    )?;
    writeln!(
        out,
        "twin: gouge {:.4} mm, leftover {:.4} mm, {} collisions, {} plunges, coverage {:.2} %, overfill {:.1} mm³",
        v.mill.max_gouge_mm,
        v.mill.max_leftover_mm,
        v.mill.collisions,
        v.mill.plunges,
        v.deposit.coverage * 100.0,
        v.deposit.overfill_mm3
    )?;
    let failures = v.failures();
    if !failures.is_empty() {
        bail!(
            "the digital twin refuses these programs ({}); see {}",
            failures.join("; "),
            args.out.join("verify.json").display()
        );
    }
    writeln!(
        out,
        "wrote mill.nc, deposit.nc, verify.json, verify_mill.ply, toolpath_report.json to {}",
        args.out.display()
    )?;
    Ok(())
}

/// mill.nc, deposit.nc, verify.json, toolpath_report.json ([`toolpath_json`])
/// and verify_mill.ply (deviation per point
/// in µm as the int property `deviation_um`).
pub fn write_outputs(dir: &Path, result: &ToolpathOutput) -> anyhow::Result<()> {
    let write = |name: &str, text: &str| -> anyhow::Result<()> {
        std::fs::write(dir.join(name), text)
            .with_context(|| format!("cannot write {}", dir.join(name).display()))
    };
    write("mill.nc", &result.mill_nc)?;
    write("deposit.nc", &result.deposit_nc)?;
    write(
        "verify.json",
        &(serde_json::to_string_pretty(&verify_json(&result.verify))? + "\n"),
    )?;
    write(
        "toolpath_report.json",
        &(serde_json::to_string_pretty(&toolpath_json(result))? + "\n"),
    )?;
    let deviation: Vec<i32> = result
        .verify_deviation_mm
        .iter()
        .map(|d| (d * 1000.0).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32)
        .collect();
    let options = PlyWriteOptions {
        comments: vec!["mendcell verify_mill: simulated machined surface, F0 at home, mm; deviation_um > 0 is material left".to_owned()],
        extra_int_properties: vec![("deviation_um".to_owned(), deviation)],
        ..PlyWriteOptions::default()
    };
    write_ply_file(
        &dir.join("verify_mill.ply"),
        &result.verify_cloud,
        &[],
        &options,
    )?;
    Ok(())
}
