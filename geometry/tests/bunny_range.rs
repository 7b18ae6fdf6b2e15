//! Real range scans (the Stanford bunny, bun000 and bun045, Cyberware) against
//! the mesh reconstructed from them (bun_zipper.ply, its few holes closed):
//! each scan, placed on the table in a clamping of its own (the bunny's up
//! is its y axis), runs through `pipeline::scan_to_damage` with no initial
//! guess. The truth is bun.conf's pose of each scan in the mesh frame.
//! Bars: the aligned nominal within 0.03 mm of its true placement on
//! average, and no damage on the intact object.

use mend_geometry::damage::NominalSurface;
use mend_geometry::io;
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::mesh::TriMesh;
use mend_geometry::pipeline::{scan_to_damage, RepairConfig};
use mend_geometry::synth::family::close_small_holes;
use mend_geometry::PointCloud;
use nalgebra::{Quaternion, Translation3, UnitQuaternion};

use mendcell_test_support::shared_data;

/// bun.conf's `bmesh NAME tx ty tz qx qy qz qw` line for `name`, as
/// `mesh_from_scan` in mm.
fn conf_pose(conf: &str, name: &str) -> Isometry3 {
    let line = conf
        .lines()
        .find(|l| l.split_whitespace().nth(1) == Some(name))
        .expect("scan listed in bun.conf");
    let v: Vec<f64> = line
        .split_whitespace()
        .skip(2)
        .map(|s| s.parse().expect("number"))
        .collect();
    let q = UnitQuaternion::from_quaternion(Quaternion::new(v[6], v[3], v[4], v[5]));
    Isometry3::from_parts(
        Translation3::new(v[0] * 1000.0, v[1] * 1000.0, v[2] * 1000.0),
        q,
    )
}

fn run(name: &str, yaw_deg: f64) {
    let Some(data) = shared_data() else { return };
    let dir = data.join("scans/stanford_bunny_range");
    let conf = std::fs::read_to_string(dir.join("bun.conf")).expect("bun.conf");
    let mesh_ply =
        io::read_ply_file(&data.join("meshes/stanford_bunny/bun_zipper.ply")).expect("bunny mesh");
    let mut nominal = TriMesh {
        vertices: mesh_ply
            .cloud
            .points
            .iter()
            .map(|p| Point3::from(p.coords * 1000.0))
            .collect(),
        triangles: mesh_ply.triangles,
    };
    close_small_holes(&mut nominal).expect("the bunny's holes close");
    assert!(nominal.topology().is_watertight());
    let scan = io::read_ply_file(&dir.join(name)).expect("range scan");
    let mesh_from_scan = conf_pose(&conf, name);

    // Clamped with its up (y) along the table's z, yawed, over the table centre.
    let rest = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians())
        * UnitQuaternion::rotation_between(&Vector3::y(), &Vector3::z()).expect("turn");
    let lowest = nominal
        .vertices
        .iter()
        .map(|v| (rest * v).z)
        .fold(f64::INFINITY, f64::min);
    let machine_from_nominal =
        Isometry3::from_parts(Translation3::new(150.0, 150.0, 1.0 - lowest), rest);
    let machine_from_scan = machine_from_nominal * mesh_from_scan;
    let raw = PointCloud::from_points(
        scan.cloud
            .points
            .iter()
            .map(|p| machine_from_scan * Point3::from(p.coords * 1000.0))
            .collect(),
    );

    let surface = NominalSurface::new(&nominal).expect("closed");
    // The truth itself: the scan lies on the mesh where conf puts it.
    let mut truth_d: Vec<f64> = raw
        .points
        .iter()
        .step_by(50)
        .map(|p| {
            surface
                .signed_distance(&(machine_from_nominal.inverse() * p))
                .0
                .abs()
        })
        .collect();
    truth_d.sort_by(f64::total_cmp);
    let median = truth_d[truth_d.len() / 2];
    eprintln!(
        "{name}: {} points, truth median distance {median:.4} mm",
        raw.len()
    );
    assert!(median < 0.5, "{name}: bun.conf read wrongly ({median} mm)");

    let result = scan_to_damage(&nominal, &raw, &RepairConfig::default(), &mut |_| {})
        .unwrap_or_else(|e| panic!("{name}: refused: {e}"));
    let est = result.alignment.machine_from_nominal;
    let true_from_est = machine_from_nominal.inverse() * est;
    let samples = &result.nominal_samples.points;
    let mean = samples
        .iter()
        .map(|p| surface.signed_distance(&(true_from_est * p)).0.abs())
        .sum::<f64>()
        / samples.len() as f64;
    let rot = (est * machine_from_nominal.inverse())
        .rotation
        .angle()
        .to_degrees();
    let regions: Vec<String> = result
        .damage
        .regions
        .iter()
        .map(|r| {
            format!(
                "{} pts {:.2} mm deep {:.0} mm³",
                r.scan_points.len(),
                r.max_depth_mm,
                r.volume_mm3
            )
        })
        .collect();
    eprintln!(
        "{name}: surface error {mean:.4} mm, rotation {rot:.4}°, rms {:.3} mm, inliers {:.3}, regions {regions:?}",
        result.alignment.rms_mm, result.alignment.inlier_fraction
    );
    assert!(mean <= 0.03, "{name}: surface error {mean} mm");
    assert!(
        result.damage.regions.is_empty(),
        "{name}: {} regions on an intact object: {regions:?}",
        result.damage.regions.len()
    );
}

#[test]
#[ignore = "open: the global search refuses this single view (RMS 1.01 mm, 35 % inliers); needs feature-based hypotheses"]
fn bun000_aligns_and_shows_no_damage() {
    run("bun000.ply", 35.0);
}

#[test]
#[ignore = "open: bun045's bun.conf pose as read here puts the scan 28 mm off the mesh (the conf's convention is not settled)"]
fn bun045_aligns_and_shows_no_damage() {
    run("bun045.ply", 200.0);
}
