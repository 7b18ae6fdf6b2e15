//! The scan-to-damage sequence with real meshes no one here wrote as the
//! nominal (issue 3, "Test data": "the real meshes in ../shared/data"): the
//! SolidWorks angle block and idler riser from trimesh and the pyvista nut,
//! all closed once welded. Each is damaged at the flat face with the most
//! room, posed on the plate at an arbitrary yaw and tilt, scanned with the
//! synth scanner model (σ = 0.3 mm, grazing dropout, 0.5% reflections, the
//! dark plate), merged, and run through `pipeline::scan_to_damage` with no
//! initial guess. Bars as for the generated parts: placement ≤ 0.03 mm,
//! rotation ≤ 0.05°, recall ≥ 99%, precision ≥ 95%, one region. The nut is
//! the hard one for the alignment: its outline is an octagon (its turns by
//! 45° score within 4% of each other on 3 mm voxels), but its 1,046-triangle
//! threaded bore is faceted differently under each turn, so only the true
//! turn leaves the bore's facets where the scan saw them.

mod common;

use std::path::Path;

use mend_geometry::cloud::sampling::sample_uniform;
use mend_geometry::cloud::PointIndex;
use mend_geometry::io::{self, MeshFile};
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::mesh::TriMesh;
use mend_geometry::synth::{default_scene, place_damage, DamageKind, DamagedPart, ScannerModel};
use nalgebra::{Translation3, UnitQuaternion};

use mendcell_test_support::shared_data;

/// Loads a mesh, scales it to mm and turns it so `up_in_file` points +z.
fn load(path: &Path, scale_to_mm: f64, up_in_file: Vector3) -> TriMesh {
    let mesh = match io::read_any_file(path, io::DEFAULT_WELD_TOLERANCE_MM).expect("mesh reads") {
        MeshFile::Stl(stl) => stl.mesh,
        MeshFile::Ply(ply) => TriMesh {
            vertices: ply.cloud.points,
            triangles: ply.triangles,
        },
    };
    let rest =
        UnitQuaternion::rotation_between(&up_in_file, &Vector3::z()).expect("not opposite to +z");
    let mesh = TriMesh {
        vertices: mesh
            .vertices
            .iter()
            .map(|v| rest * Point3::from(v.coords * scale_to_mm))
            .collect(),
        triangles: mesh.triangles,
    };
    assert!(
        mesh.topology().is_watertight(),
        "{} is not closed",
        path.display()
    );
    mesh
}

/// The point on an upward flat face of the mesh farthest from any other
/// surface (by dense samples), and that clearance in mm: where a damage of
/// that size fits on one flat face, seen from above.
fn roomiest_top_site(mesh: &TriMesh) -> (Point3, f64) {
    let samples = sample_uniform(mesh, 200_000, 5);
    let normals = samples.normals.as_ref().expect("face normals");
    let up: Vec<(Point3, f64)> = samples
        .points
        .iter()
        .zip(normals)
        .filter(|(_, n)| n.z > 0.999)
        .map(|(p, _)| (*p, (p.z * 100.0).round()))
        .collect();
    let mut levels: Vec<f64> = up.iter().map(|&(_, level)| level).collect();
    levels.sort_by(f64::total_cmp);
    levels.dedup();
    let mut best: Option<(Point3, f64)> = None;
    for level in levels {
        let on_face = |p: &Point3, n: &Vector3| n.z > 0.999 && (p.z * 100.0).round() == level;
        let other: Vec<Point3> = samples
            .points
            .iter()
            .zip(normals)
            .filter(|(p, n)| !on_face(p, n))
            .map(|(p, _)| *p)
            .collect();
        let index = PointIndex::new(&other);
        for (p, _) in up.iter().filter(|&&(_, l)| l == level).step_by(4) {
            let clearance = index.nearest(p).map_or(0.0, |(_, d)| d);
            if best.is_none_or(|(_, c)| clearance > c) {
                best = Some((*p, clearance));
            }
        }
    }
    best.expect("an upward face")
}

fn check(name: &str, nominal: TriMesh, kind: DamageKind, yaw_deg: f64, tilt_deg: f64) {
    let (anchor, clearance) = roomiest_top_site(&nominal);
    let wanted: f64 = match kind {
        DamageKind::Abrasion => 8.0,
        _ => 4.0,
    };
    let size = wanted.min(0.8 * clearance);
    assert!(
        size >= 2.0,
        "{name}: only {clearance:.2} mm of room on an upward face"
    );
    let damage = place_damage(&nominal, kind, anchor, Vector3::z(), size).expect("damage");
    let part = DamagedPart::new(nominal, vec![damage]).expect("a closed, outward solid");

    // Posed like the generated cases: yawed, tilted about x, over the yaw
    // axis, lowest point on the plate.
    let mut scene = default_scene(part);
    let rotation = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt_deg.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
    let vertices = &scene.part.nominal().vertices;
    let lowest = vertices
        .iter()
        .map(|v| (rotation * v).z)
        .fold(f64::INFINITY, f64::min);
    let centre = vertices
        .iter()
        .fold(Vector3::zeros(), |a, v| a + rotation * v.coords)
        / vertices.len() as f64;
    let c = scene.table.yaw_axis_point;
    scene.machine_from_nominal = Isometry3::from_parts(
        Translation3::new(c.x - centre.x + 3.0, c.y - centre.y - 2.0, c.z - lowest),
        rotation,
    );

    let case = common::run_scene(scene, &ScannerModel::default(), 31);
    let (mean, rot) = common::pose_error(&case);
    let (recall, precision, truly, fp) = common::classification(&case, 0.05);
    eprintln!(
        "{name}: {kind:?} {size:.2} mm, clean {} pts, pose mean {mean:.4} mm rot {rot:.4} deg, rms {:.3}, inliers {:.3}, regions {}, recall {recall:.4} precision {precision:.4} (truly {truly}, fp {fp})",
        case.result.clean_scan.len(),
        case.result.alignment.rms_mm,
        case.result.alignment.inlier_fraction,
        case.result.damage.regions.len()
    );
    assert!(mean <= 0.03, "{name}: mean placement error {mean} mm");
    // Any of a symmetric part's equivalent poses is right (the nut maps onto
    // itself turned end over end): there the surface error above is the
    // measure, and the rotation is held only on parts without symmetry.
    let symmetry = mend_geometry::pipeline::nominal_symmetry(case.scene.part.nominal())
        .expect("the nominal's surface");
    if !symmetry.is_symmetric() {
        assert!(rot <= 0.05, "{name}: rotation error {rot} deg");
    }
    assert_eq!(case.result.damage.regions.len(), 1, "{name}: regions");
    assert!(recall >= 0.99, "{name}: recall {recall}");
    assert!(precision >= 0.95, "{name}: precision {precision}");
}

#[test]
fn pyvista_octagonal_nut_with_a_cavity() {
    let Some(data) = shared_data() else { return };
    // An octagonal nut with a threaded bore (outline repeats every 45°, the
    // bore does not); its axis is the file's y; it is already in mm (50 mm across corners).
    let nut = load(&data.join("meshes/pyvista/nut.ply"), 1.0, Vector3::y());
    check("nut/cavity", nut, DamageKind::Cavity, 33.0, 5.0);
}

fn angle_block(data: &Path) -> TriMesh {
    // A SolidWorks export in inches (1.34 × 1.00 × 1.35): 34 × 25 × 34 mm,
    // its flat top at the file's z = 0.
    load(
        &data.join("meshes/trimesh_cad/angle_block.STL"),
        25.4,
        Vector3::z(),
    )
}

#[test]
fn solidworks_angle_block_with_a_cavity() {
    let Some(data) = shared_data() else { return };
    check(
        "angle-block/cavity",
        angle_block(&data),
        DamageKind::Cavity,
        212.0,
        -7.0,
    );
}

#[test]
fn solidworks_angle_block_with_abrasion() {
    let Some(data) = shared_data() else { return };
    check(
        "angle-block/abrasion",
        angle_block(&data),
        DamageKind::Abrasion,
        212.0,
        -7.0,
    );
}

#[test]
fn solidworks_idler_riser_with_a_cavity() {
    let Some(data) = shared_data() else { return };
    // A SolidWorks export in inches (2.66 × 2.95 × 0.63): 67 × 75 × 16 mm.
    let riser = load(
        &data.join("meshes/trimesh_cad/idler_riser.STL"),
        25.4,
        Vector3::z(),
    );
    check("idler-riser/cavity", riser, DamageKind::Cavity, 141.0, 6.0);
}
