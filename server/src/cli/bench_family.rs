//! `mendcell bench family --cases N --seed S`: the scan-to-damage sequence
//! `mendcell repair` runs (clean, sample, align, extract, with config.toml's
//! settings) over a seeded family of cases it was not tuned on
//! (`mend_geometry::synth::family`): the synthetic parts and the closed real
//! meshes in the shared data (trimesh CAD exports, the pyvista nut, the
//! Stanford bunny with its holes closed), any clamping, every damage kind.
//! One row per case and a summary against the bars.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use mend_geometry::io::{self, MeshFile};
use mend_geometry::mesh::TriMesh;
use mend_geometry::pipeline::scan_to_damage;
use mend_geometry::synth::family::{
    bars, builtin_parts, family_case, prepare_real_part, FamilyPart, FamilyScore,
};

use crate::config::Settings;

#[derive(Debug, Clone, clap::Args)]
pub struct FamilyArgs {
    /// How many cases (indices 0..N of the family).
    #[arg(long, default_value_t = 40)]
    pub cases: usize,
    /// The family's seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The shared data folder holding meshes/ (default: MENDCELL_SHARED_DATA,
    /// else ../shared/data); without it only the synthetic parts are drawn.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Exit with status 1 when any case misses a bar.
    #[arg(long)]
    pub strict: bool,
}

/// The real meshes the family draws, with whether each is symmetric
/// (revolved or n-fold, so any equivalent pose is right).
const REAL_MESHES: &[(&str, &str, bool)] = &[
    ("angle_block", "meshes/trimesh_cad/angle_block.STL", false),
    ("idler_riser", "meshes/trimesh_cad/idler_riser.STL", false),
    (
        "octagonal_pocket",
        "meshes/trimesh_cad/octagonal_pocket.stl",
        true,
    ),
    ("nut", "meshes/pyvista/nut.ply", true),
    ("bunny", "meshes/stanford_bunny/bun_zipper.ply", false),
];

fn read_mesh(path: &Path) -> anyhow::Result<TriMesh> {
    Ok(
        match io::read_any_file(path, io::DEFAULT_WELD_TOLERANCE_MM)
            .with_context(|| format!("cannot read {}", path.display()))?
        {
            MeshFile::Stl(stl) => stl.mesh,
            MeshFile::Ply(ply) => TriMesh {
                vertices: ply.cloud.points,
                triangles: ply.triangles,
            },
        },
    )
}

/// The synthetic parts and every real mesh that reads and closes; the ones
/// left out are named on `out`.
pub fn family_parts(data: Option<&Path>, out: &mut dyn Write) -> anyhow::Result<Vec<FamilyPart>> {
    let mut parts = builtin_parts();
    let Some(data) = data else {
        writeln!(out, "no shared data folder: synthetic parts only")?;
        return Ok(parts);
    };
    for &(name, rel, symmetric) in REAL_MESHES {
        let path = data.join(rel);
        match read_mesh(&path).and_then(|m| Ok(prepare_real_part(name, m, symmetric)?)) {
            Ok(p) => parts.push(p),
            Err(e) => writeln!(out, "left out {}: {e:#}", path.display())?,
        }
    }
    Ok(parts)
}

fn default_data() -> Option<PathBuf> {
    let dir = std::env::var_os("MENDCELL_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/data"));
    dir.is_dir().then_some(dir)
}

pub fn run(args: &FamilyArgs, settings: &Settings, out: &mut dyn Write) -> anyhow::Result<()> {
    if args.cases == 0 {
        bail!("--cases must be at least 1");
    }
    let data = args.data.clone().or_else(default_data);
    if let Some(d) = &args.data {
        if !d.is_dir() {
            bail!(
                "--data {} is not a folder; pass the shared data folder holding meshes/",
                d.display()
            );
        }
    }
    let parts = family_parts(data.as_deref(), out)?;
    let config = settings.repair_config();
    writeln!(
        out,
        "{:<58} {:>7} {:>6} {:>8} {:>7} {:>6} {:>6} {:>4} {:>4} {:>13}  missed bars",
        "case",
        "points",
        "time_s",
        "surf_mm",
        "rot_deg",
        "recall",
        "prec",
        "reg",
        "fals",
        "vol_mm3 f/t"
    )?;
    let mut scores: Vec<(String, Option<FamilyScore>, f64)> = Vec::new();
    let mut failed = 0usize;
    for index in 0..args.cases {
        let case = family_case(args.seed, index, &parts)
            .with_context(|| format!("family case {index} of seed {}", args.seed))?;
        let scan = case.merged_scan().context("simulating the scan")?;
        let start = Instant::now();
        let result = scan_to_damage(case.nominal(), &scan.cloud, &config, &mut |_| {});
        let seconds = start.elapsed().as_secs_f64();
        match result {
            Ok(result) => {
                let score = case.score(&scan, &result);
                let missed = score.missed_bars();
                if !missed.is_empty() {
                    failed += 1;
                }
                writeln!(
                    out,
                    "{:<58} {:>7} {:>6.2} {:>8.4} {:>7.3}{} {:>6.3} {:>6.3} {:>4} {:>4} {:>6.0}/{:<6.0}  {}",
                    case.name,
                    result.clean_scan.len(),
                    seconds,
                    score.surface_error_mm,
                    score.rotation_error_deg,
                    if case.symmetric { "s" } else { " " },
                    score.recall,
                    score.precision,
                    score.regions,
                    score.false_regions,
                    score.found_volume_mm3,
                    score.true_volume_mm3,
                    if missed.is_empty() { "-".to_string() } else { missed.join("; ") }
                )?;
                scores.push((case.name.clone(), Some(score), seconds));
            }
            Err(e) => {
                failed += 1;
                writeln!(out, "{:<58} refused after {seconds:.2} s: {e}", case.name)?;
                scores.push((case.name.clone(), None, seconds));
            }
        }
    }
    summary(&scores, failed, out)?;
    if args.strict && failed > 0 {
        bail!("{failed} of {} cases missed a bar", scores.len());
    }
    Ok(())
}

fn summary(
    scores: &[(String, Option<FamilyScore>, f64)],
    failed: usize,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let done: Vec<&FamilyScore> = scores.iter().filter_map(|s| s.1.as_ref()).collect();
    let refused = scores.len() - done.len();
    let max = |f: &dyn Fn(&FamilyScore) -> f64| done.iter().map(|s| f(s)).fold(0.0, f64::max);
    let times: Vec<f64> = scores.iter().map(|s| s.2).collect();
    let damaged: Vec<&&FamilyScore> = done.iter().filter(|s| s.true_volume_mm3 > 0.0).collect();
    let within = damaged
        .iter()
        .filter(|s| {
            let r = s.found_volume_mm3 / s.true_volume_mm3;
            (1.0 - bars::VOLUME_TOLERANCE..=1.0 + bars::VOLUME_TOLERANCE).contains(&r)
        })
        .count();
    writeln!(
        out,
        "summary: {} cases, {} met every bar, {failed} missed one, {refused} refused",
        scores.len(),
        scores.len() - failed
    )?;
    writeln!(
        out,
        "  time {:.2}–{:.2} s (mean {:.2}); surface error max {:.4} mm (bar {}); rotation error max {:.3}° on parts without symmetry (bar {})",
        times.iter().copied().fold(f64::INFINITY, f64::min),
        times.iter().copied().fold(0.0, f64::max),
        times.iter().sum::<f64>() / times.len().max(1) as f64,
        max(&|s| s.surface_error_mm),
        bars::SURFACE_ERROR_MM,
        done.iter()
            .filter(|s| !s.symmetric)
            .map(|s| s.rotation_error_deg)
            .fold(0.0, f64::max),
        bars::ROTATION_ERROR_DEG
    )?;
    writeln!(
        out,
        "  recall min {:.3} (bar {}), precision min {:.3} (bar {}) on damaged cases; false regions {}; sites missed {}; missing volume within ±{:.0} % on {within} of {} damaged cases",
        damaged.iter().map(|s| s.recall).fold(1.0, f64::min),
        bars::RECALL,
        damaged.iter().map(|s| s.precision).fold(1.0, f64::min),
        bars::PRECISION,
        done.iter().map(|s| s.false_regions).sum::<usize>(),
        done.iter().map(|s| s.missed_sites).sum::<usize>(),
        100.0 * bars::VOLUME_TOLERANCE,
        damaged.len()
    )?;
    Ok(())
}
