//! `mendcell inspect` over real public files: the summaries say what the
//! files are.

use mendcell::cli::inspect;
use mendcell::Settings;

#[test]
fn inspect_summarises_real_cad_scans_and_meshes() {
    let Some(root) = mendcell_e2e::shared_data() else {
        return;
    };
    let files = [
        "meshes/trimesh_cad/plate_holes.STL",
        "meshes/trimesh_cad/idler_riser.STL",
        "ply_cases/assimp/pond.0.ply",
        "scans/stanford_bunny_range/bun045.ply",
        "meshes/pyvista/nut.ply",
        "ply_cases/assimp/payload_JVN42386607",
    ]
    .map(|f| root.join(f));
    let mut out = Vec::new();
    let all_ok = inspect::run(&files, &Settings::default(), &mut out);
    assert!(!all_ok, "the JVN payload must fail");
    let text = String::from_utf8(out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 6, "{text}");
    // Binary STL whose header starts with "solid", closed CAD part in inches*25.4.
    assert!(
        lines[0].contains("STL binary") && lines[0].contains("watertight, volume 767362 mm^3"),
        "{}",
        lines[0]
    );
    // A CAD export whose slits only welding closes.
    assert!(
        lines[1].contains("STL binary") && lines[1].contains("| watertight, volume"),
        "{}",
        lines[1]
    );
    assert!(
        lines[2].contains("vertex 70051 (x y z nx ny nz diffuse_red"),
        "{}",
        lines[2]
    );
    assert!(
        lines[3].contains("PLY ascii") && lines[3].contains("range_grid 204800"),
        "{}",
        lines[3]
    );
    assert!(
        lines[4].contains("PLY binary_little_endian") && lines[4].contains("1046 triangles"),
        "{}",
        lines[4]
    );
    assert!(
        lines[5].starts_with("error: ")
            && lines[5].contains("line 2: the format line has no version"),
        "{}",
        lines[5]
    );
}
