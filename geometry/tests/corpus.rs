//! Every public file in ../shared/data (meshes, scans and format edge cases
//! written by other projects) loads, or is rejected with an error when its
//! upstream says it must fail; and everything that loads round-trips.

use std::path::{Path, PathBuf};

use mend_geometry::io::{self, CoordinateType, Encoding, MeshFile, PlyWriteOptions, StlFormat};

/// Files whose upstream test suites say a reader must reject them.
const MUST_FAIL: &[&str] = &[
    "ply_cases/assimp/invalid_crash-30d6d0f7.ply",
    "ply_cases/assimp/invalid_empty.ply",
    "ply_cases/assimp/payload_JVN42386607",
    "ply_cases/ply-rs/single_elements_err_ascii.ply",
];

use mendcell_test_support::shared_data;

fn corpus_files(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                if !path.ends_with("gcode") {
                    stack.push(path);
                }
                continue;
            }
            let name = path.file_name().unwrap().to_string_lossy().to_lowercase();
            let ext_ok = name.ends_with(".ply") || name.ends_with(".stl");
            let in_ply_cases = path.strip_prefix(root).unwrap().starts_with("ply_cases");
            if ext_ok || (in_ply_cases && !name.contains("readme")) {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

fn rel(root: &Path, p: &Path) -> String {
    p.strip_prefix(root)
        .unwrap()
        .to_string_lossy()
        .replace('\\', "/")
}

#[test]
fn every_shared_file_loads_or_is_rejected_as_upstream_says() {
    let Some(root) = shared_data() else { return };
    let files = corpus_files(&root);
    assert!(
        files.len() > 80,
        "expected the whole corpus, found {} files",
        files.len()
    );
    let mut failures = Vec::new();
    for path in &files {
        let name = rel(&root, path);
        let result = io::read_any_file(path, io::DEFAULT_WELD_TOLERANCE_MM);
        let must_fail = MUST_FAIL.contains(&name.as_str());
        match (result, must_fail) {
            (Ok(_), false) => {}
            (Err(e), true) => {
                let msg = e.to_string();
                assert!(
                    msg.contains(&path.display().to_string()),
                    "error must name the file: {msg}"
                );
            }
            (Ok(_), true) => failures.push(format!("{name}: loaded but must be rejected")),
            (Err(e), false) => failures.push(format!("{name}: {e}")),
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

fn ply_round_trip(ply: &io::Ply, encoding: Encoding, coordinate_type: CoordinateType, name: &str) {
    let options = PlyWriteOptions {
        encoding,
        coordinate_type,
        comments: vec!["round trip".into()],
        ..PlyWriteOptions::default()
    };
    let mut bytes = Vec::new();
    io::write_ply(&mut bytes, &ply.cloud, &ply.triangles, &options, name).unwrap();
    let again = io::read_ply(&bytes[..], Some(bytes.len() as u64), name)
        .unwrap_or_else(|e| panic!("{name} re-read as {encoding:?}: {e}"));
    assert!(
        again.cloud == ply.cloud,
        "{name}: cloud differs after {encoding:?} round trip"
    );
    assert!(
        again.triangles == ply.triangles,
        "{name}: faces differ after {encoding:?} round trip"
    );
}

#[test]
fn everything_that_loads_round_trips_to_identical_geometry() {
    let Some(root) = shared_data() else { return };
    let mut checked = 0;
    for path in corpus_files(&root) {
        let name = rel(&root, &path);
        if MUST_FAIL.contains(&name.as_str()) {
            continue;
        }
        match io::read_any_file(&path, io::DEFAULT_WELD_TOLERANCE_MM).unwrap() {
            MeshFile::Ply(ply) => {
                // Its own encoding and precision, then each of the others.
                ply_round_trip(&ply, ply.header.encoding, ply.coordinate_type, &name);
                for enc in [
                    Encoding::Ascii,
                    Encoding::BinaryLittleEndian,
                    Encoding::BinaryBigEndian,
                ] {
                    ply_round_trip(&ply, enc, ply.coordinate_type, &name);
                }
            }
            MeshFile::Stl(stl) => {
                for format in [StlFormat::Binary, StlFormat::Ascii] {
                    let mut bytes = Vec::new();
                    io::write_stl(&mut bytes, &stl.mesh, format, &name).unwrap();
                    let again = io::parse_stl(&bytes, &name, 0.0).unwrap();
                    assert_eq!(again.format, format);
                    assert!(
                        again.mesh == stl.mesh,
                        "{name}: mesh differs after {format:?} round trip"
                    );
                    assert_eq!(again.mesh.topology(), stl.mesh.topology(), "{name}");
                }
            }
        }
        checked += 1;
    }
    assert!(checked > 70, "round-tripped only {checked} files");
}

#[test]
fn jply_ascii_and_both_binaries_decode_identically() {
    let Some(root) = shared_data() else { return };
    let dir = root.join("ply_cases/jply");
    let load = |f: &str| io::read_ply_file(&dir.join(f)).unwrap();
    let ascii = load("simple.ply");
    let le = load("simple-littleendian.ply");
    let be = load("simple-bigendian.ply");
    assert_eq!(ascii.header.encoding, Encoding::Ascii);
    assert_eq!(le.header.encoding, Encoding::BinaryLittleEndian);
    assert_eq!(be.header.encoding, Encoding::BinaryBigEndian);
    assert!(!ascii.cloud.is_empty() && !ascii.triangles.is_empty());
    assert_eq!(ascii.cloud, le.cloud);
    assert_eq!(ascii.cloud, be.cloud);
    assert_eq!(ascii.triangles, le.triangles);
    assert_eq!(ascii.triangles, be.triangles);
}

#[test]
fn pdal_double_coordinates_keep_their_precision() {
    let Some(root) = shared_data() else { return };
    let ply = io::read_ply_file(&root.join("ply_cases/pdal/issue_2421_float64.ply")).unwrap();
    assert_eq!(ply.coordinate_type, CoordinateType::F64);
    assert_eq!(ply.cloud.points[0].z, 1234567890.12345);
    assert_eq!(ply.cloud.points[0].y, 12345.6789);
}

#[test]
fn binary_stl_whose_header_starts_with_solid_is_read_as_binary() {
    let Some(root) = shared_data() else { return };
    let path = root.join("meshes/trimesh_cad/plate_holes.STL");
    assert!(std::fs::read(&path).unwrap().starts_with(b"solid"));
    let stl = io::read_stl_file(&path, io::DEFAULT_WELD_TOLERANCE_MM).unwrap();
    assert_eq!(stl.format, StlFormat::Binary);
    assert!(
        stl.mesh.topology().is_watertight(),
        "{:?}",
        stl.mesh.topology()
    );
    assert!(stl.mesh.signed_volume() > 0.0);
}

#[test]
fn ascii_and_binary_stl_of_one_part_weld_to_the_same_closed_mesh() {
    let Some(root) = shared_data() else { return };
    let dir = root.join("stl_cases/numpy-stl");
    let a = io::read_stl_file(&dir.join("ascii_Cube.stl"), 1e-5).unwrap();
    let b = io::read_stl_file(&dir.join("binary_Cube.stl"), 1e-5).unwrap();
    assert_eq!((a.format, b.format), (StlFormat::Ascii, StlFormat::Binary));
    assert_eq!(a.mesh.vertices.len(), 8);
    assert_eq!(a.mesh, b.mesh);
    assert!(a.mesh.topology().is_watertight());
}

#[test]
fn welding_closes_cad_exports_that_are_open_bit_for_bit() {
    // SolidWorks ascii exports round the same corner differently in
    // neighbouring facets: exact matching leaves slits, the default
    // tolerance (1e-5 mm) closes them without merging real features.
    let Some(root) = shared_data() else { return };
    for f in ["idler_riser.STL", "angle_block.STL", "octagonal_pocket.stl"] {
        let path = root.join("meshes/trimesh_cad").join(f);
        let exact = io::read_stl_file(&path, 0.0).unwrap();
        assert!(
            exact.mesh.topology().boundary_edges > 0,
            "{f}: {:?}",
            exact.mesh.topology()
        );
        let welded = io::read_stl_file(&path, io::DEFAULT_WELD_TOLERANCE_MM).unwrap();
        assert!(
            welded.mesh.topology().is_watertight(),
            "{f}: {:?}",
            welded.mesh.topology()
        );
        assert!(
            welded.mesh.signed_volume() > 0.0,
            "{f}: outward normals give a positive volume"
        );
    }
    // A real non-manifold edge (trimesh's shared.STL) stays visible.
    let shared = io::read_stl_file(
        &root.join("stl_cases/trimesh/shared.STL"),
        io::DEFAULT_WELD_TOLERANCE_MM,
    )
    .unwrap();
    assert_eq!(shared.mesh.topology().non_manifold_edges, 1);
}

#[test]
fn range_scan_reads_points_and_skips_the_range_grid() {
    let Some(root) = shared_data() else { return };
    let ply = io::read_ply_file(&root.join("scans/stanford_bunny_range/bun000.ply")).unwrap();
    assert_eq!(ply.cloud.len(), 40256);
    assert_eq!(ply.header.element("range_grid").unwrap().count, 204800);
    assert!(ply.triangles.is_empty());
    assert!(ply
        .header
        .obj_info
        .iter()
        .any(|l| l.starts_with("num_cols 512")));
}

#[test]
fn structured_light_like_cloud_has_normals_and_colours() {
    let Some(root) = shared_data() else { return };
    let ply = io::read_ply_file(&root.join("ply_cases/assimp/pond.0.ply")).unwrap();
    assert_eq!(ply.cloud.len(), 70051);
    assert_eq!(ply.cloud.normals.as_ref().unwrap().len(), 70051);
    assert_eq!(ply.cloud.colors.as_ref().unwrap().len(), 70051);
}
