//! `mendcell bench merge`: the merge benchmark (six full
//! 2064 × 1544 frames, 3.2 M points each, merged in ≤ 10 s within ≤ 2 GB).
//!
//! It writes the frames once (a simulated die on a fixture plate large
//! enough that every ray returns a point, so each frame has the full 3.2 M),
//! then runs `mendcell merge` on them in a child process, so the figures are
//! the command a user runs: read six PLY files, merge, write merged.ply.
//! Peak memory is the child's maximum resident set (getrusage
//! RUSAGE_CHILDREN), which the generation in this process does not touch.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use mend_geometry::io::{self, PlyWriteOptions};
use mend_geometry::synth::{
    self, default_scan_plan, default_scene, DamageCase, DamageKind, PartKind, ScannerModel,
};

use crate::scan_plan::{PlanView, ScanPlan};

/// The merge's goals: six full frames in 10 s within 2 GB.
const GOAL_SECONDS: f64 = 10.0;
const GOAL_PEAK_MB: f64 = 2048.0;

#[derive(Debug, Clone, clap::Args)]
pub struct MergeArgs {
    /// Where to write (and on later runs reuse) the frames; default: a
    /// new temporary directory, removed afterwards.
    #[arg(long, value_name = "DIR")]
    pub dir: Option<PathBuf>,
    /// Image columns per frame (full PhoXi frame: 2064).
    #[arg(long, default_value_t = 2064)]
    pub columns: usize,
    /// Image rows per frame (full PhoXi frame: 1544).
    #[arg(long, default_value_t = 1544)]
    pub rows: usize,
    /// Also refine the views against each other (multi-view ICP).
    #[arg(long)]
    pub refine: bool,
}

pub fn run(args: &MergeArgs, config: Option<&Path>, out: &mut dyn Write) -> anyhow::Result<()> {
    let MergeArgs {
        dir,
        columns,
        rows,
        refine,
    } = args;
    let temp;
    let dir = match dir {
        Some(d) => d.clone(),
        None => {
            temp = tempfile::tempdir().context("cannot create a temporary directory")?;
            temp.path().to_path_buf()
        }
    };
    let plan_path = dir.join("plan.json");
    let scanner = ScannerModel {
        columns: *columns,
        rows: *rows,
        ..ScannerModel::default()
    };
    let frames =
        if ScanPlan::load(&plan_path).is_ok_and(|p| p.views.len() == default_scan_plan().len()) {
            crate::cli::out_line(out, &format!("reusing the frames in {}", dir.display()));
            "frames reused".to_owned()
        } else {
            write_frames(&dir, &scanner, out)?;
            format!("frames of {columns} × {rows}")
        };

    let exe = std::env::current_exe().context("cannot find the mendcell executable")?;
    let merged = dir.join("merged.ply");
    let mut cmd = std::process::Command::new(exe);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    cmd.arg("merge")
        .arg("--plan")
        .arg(&plan_path)
        .arg("--out")
        .arg(&merged);
    if *refine {
        cmd.arg("--refine");
    }
    let start = Instant::now();
    let output = cmd.output().context("cannot run mendcell merge")?;
    let seconds = start.elapsed().as_secs_f64();
    if !output.status.success() {
        bail!(
            "mendcell merge failed ({}): {}",
            output.status,
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let peak_mb = children_peak_rss_mb();
    let text = String::from_utf8_lossy(&output.stdout);
    for line in text.lines() {
        crate::cli::out_line(out, &format!("  merge: {line}"));
    }
    let peak = peak_mb.map_or("unknown (no getrusage here)".to_owned(), |mb| {
        format!("{mb:.0} MB")
    });
    crate::cli::out_line(
        out,
        &format!(
            "bench merge{}: {} views ({frames}): {seconds:.2} s wall, peak RSS {peak} \
             (goal ≤ {GOAL_SECONDS} s, ≤ {GOAL_PEAK_MB} MB): {}",
            if *refine { " --refine" } else { "" },
            default_scan_plan().len(),
            match peak_mb {
                Some(mb) if seconds <= GOAL_SECONDS && mb <= GOAL_PEAK_MB => "met",
                Some(_) => "NOT met",
                None if seconds <= GOAL_SECONDS => "time met",
                None => "NOT met",
            }
        ),
    );
    Ok(())
}

/// Simulates and writes the frames one at a time, with plan.json.
fn write_frames(dir: &Path, scanner: &ScannerModel, out: &mut dyn Write) -> anyhow::Result<()> {
    let views_dir = dir.join("views");
    std::fs::create_dir_all(&views_dir)
        .with_context(|| format!("cannot create {}", views_dir.display()))?;
    let part = synth::standard_case(PartKind::Die, DamageCase::One(DamageKind::Cavity))
        .context("cannot build the die case")?;
    let mut scene = default_scene(part);
    // A plate wider than the field of view: every ray returns a point.
    scene.plate_half_size_mm = 5000.0;
    let mut plan_views = Vec::new();
    for (i, (a, b)) in default_scan_plan().into_iter().enumerate() {
        let view = synth::simulate_view(&scene, scanner, a, b, 0xbe9c + i as u64)
            .context("cannot simulate a frame")?;
        let file = format!("views/view_{i:02}.ply");
        io::write_ply_file(
            &dir.join(&file),
            &view.cloud_in_scanner,
            &[],
            &PlyWriteOptions {
                comments: vec!["mendcell bench merge: simulated full frame, Fs, mm".to_owned()],
                ..PlyWriteOptions::default()
            },
        )?;
        crate::cli::out_line(
            out,
            &format!("wrote {file}: {} points", view.cloud_in_scanner.len()),
        );
        plan_views.push(PlanView {
            file,
            alpha_deg: a,
            beta_deg: b,
        });
    }
    ScanPlan::new(&scene.machine_from_scanner, &scene.table, plan_views)
        .save(&dir.join("plan.json"))?;
    Ok(())
}

/// The largest resident set of any waited-for child, MB.
#[cfg(unix)]
fn children_peak_rss_mb() -> Option<f64> {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes a rusage into the pointer it is given.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, usage.as_mut_ptr()) };
    if rc != 0 {
        return None;
    }
    // SAFETY: rc == 0, so the struct was filled in.
    let usage = unsafe { usage.assume_init() };
    // ru_maxrss is in kilobytes on Linux (bytes on macOS).
    let kb = usage.ru_maxrss as f64;
    Some(if cfg!(target_os = "macos") {
        kb / 1048576.0
    } else {
        kb / 1024.0
    })
}

#[cfg(not(unix))]
fn children_peak_rss_mb() -> Option<f64> {
    None
}
