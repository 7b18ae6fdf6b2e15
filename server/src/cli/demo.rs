//! `mendcell demo`: what this build can do, shown on a generated part.

use std::io::Write;
use std::path::Path;

use anyhow::Context;
use mend_geometry::io::{self, PlyWriteOptions, StlFormat};
use mend_geometry::math::{Point3, Vector3};
use mend_geometry::pipeline::scan_to_damage;
use mend_geometry::registration::merge::{merge_views, View};
use mend_geometry::synth;
use mend_geometry::{PointCloud, TriMesh};

use crate::config::Settings;

/// A closed box `size` mm, corner at the origin, outward winding.
pub fn block(size: Vector3) -> TriMesh {
    let p = |x: f64, y: f64, z: f64| Point3::new(x * size.x, y * size.y, z * size.z);
    let quads = [
        [p(0., 0., 0.), p(0., 1., 0.), p(1., 1., 0.), p(1., 0., 0.)],
        [p(0., 0., 1.), p(1., 0., 1.), p(1., 1., 1.), p(0., 1., 1.)],
        [p(0., 0., 0.), p(1., 0., 0.), p(1., 0., 1.), p(0., 0., 1.)],
        [p(0., 1., 0.), p(0., 1., 1.), p(1., 1., 1.), p(1., 1., 0.)],
        [p(0., 0., 0.), p(0., 0., 1.), p(0., 1., 1.), p(0., 1., 0.)],
        [p(1., 0., 0.), p(1., 1., 0.), p(1., 1., 1.), p(1., 0., 1.)],
    ];
    let soup: Vec<[Point3; 3]> = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect();
    TriMesh::weld(&soup, 0.0).0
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

pub fn run(dir: Option<&Path>, settings: &Settings, out: &mut dyn Write) -> anyhow::Result<()> {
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
    let views: Vec<View> = sims
        .into_iter()
        .map(|s| View {
            alpha_deg: s.alpha_deg,
            beta_deg: s.beta_deg,
            cloud_in_scanner: s.cloud_in_scanner,
        })
        .collect();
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
    say("Not in this build yet: repair strategy (#4), toolpaths (#5), hardware and the simulated");
    say("cell behind the daemon (#7), the dashboard (#8), plant integration (#9).");
    Ok(())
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
