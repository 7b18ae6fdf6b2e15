//! `mendcell inspect FILE…`: one line per file.

use std::io::Write;
use std::path::{Path, PathBuf};

use mend_geometry::io::{self, MeshFile, ReadError};
use mend_geometry::math::Aabb;
use mend_geometry::TriMesh;

use crate::config::Settings;

/// Summarises every file; returns whether all of them loaded.
pub fn run(files: &[PathBuf], settings: &Settings, out: &mut dyn Write) -> bool {
    let mut all_ok = true;
    for path in files {
        let line = match summarize(path, settings.io.stl_weld_tolerance_mm) {
            Ok(summary) => summary,
            Err(e) => {
                all_ok = false;
                format!("error: {e}")
            }
        };
        if !super::out_line(out, &line) {
            break;
        }
    }
    all_ok
}

/// The one-line summary of a PLY or STL file, or the reader's error.
pub fn summarize(path: &Path, weld_tolerance_mm: f64) -> Result<String, ReadError> {
    let name = path.display();
    Ok(match io::read_any_file(path, weld_tolerance_mm)? {
        MeshFile::Ply(ply) => {
            let elements: Vec<String> = ply
                .header
                .elements
                .iter()
                .map(|e| {
                    let props: Vec<&str> = e.properties.iter().map(|p| p.name.as_str()).collect();
                    format!("{} {} ({})", e.name, e.count, props.join(" "))
                })
                .collect();
            let elements = if elements.is_empty() {
                "no elements".to_owned()
            } else {
                elements.join(", ")
            };
            let mut line = format!(
                "{name}: PLY {} | {elements} | {}",
                ply.header.encoding.keyword(),
                bbox_text(ply.cloud.bounding_box())
            );
            if !ply.triangles.is_empty() {
                let mesh = TriMesh {
                    vertices: ply.cloud.points.clone(),
                    triangles: ply.triangles.clone(),
                };
                line.push_str(&format!(
                    " | {} faces, {} triangles, {}",
                    ply.face_count,
                    ply.triangles.len(),
                    mesh_text(&mesh)
                ));
            }
            if ply.cloud.is_empty() {
                line.push_str(" | warning: no vertices");
            }
            if ply.missing_z {
                line.push_str(" | warning: no z property, z read as 0");
            }
            if ply.trailing_bytes > 0 {
                line.push_str(&format!(
                    " | warning: {} bytes after the declared rows ignored (header counts disagree with the body)",
                    ply.trailing_bytes
                ));
            }
            line
        }
        MeshFile::Stl(stl) => {
            let format = match stl.format {
                io::StlFormat::Ascii => "ascii",
                io::StlFormat::Binary => "binary",
            };
            let mut line = format!(
                "{name}: STL {format} | {} facets welded to {} vertices, {} triangles | {} | {}",
                stl.facets,
                stl.mesh.vertices.len(),
                stl.mesh.triangles.len(),
                bbox_text(stl.mesh.bounding_box()),
                mesh_text(&stl.mesh)
            );
            if stl.weld.degenerate_dropped > 0 {
                line.push_str(&format!(
                    " | {} degenerate triangles dropped",
                    stl.weld.degenerate_dropped
                ));
            }
            if stl.trailing_bytes > 0 {
                line.push_str(&format!(
                    " | warning: {} trailing bytes ignored",
                    stl.trailing_bytes
                ));
            }
            line
        }
    })
}

fn bbox_text(aabb: Option<Aabb>) -> String {
    match aabb {
        None => "bbox: empty".to_owned(),
        Some(b) => {
            let e = b.extent();
            format!(
                "bbox [{}, {}, {}] to [{}, {}, {}] mm, size {} x {} x {} mm",
                num(b.min.x),
                num(b.min.y),
                num(b.min.z),
                num(b.max.x),
                num(b.max.y),
                num(b.max.z),
                num(e.x),
                num(e.y),
                num(e.z)
            )
        }
    }
}

/// Four significant digits, without trailing noise.
fn num(v: f64) -> String {
    // Rounding noise around zero (-1e-17) prints as 0, not -0.000000000000.
    if v.abs() < 1e-9 {
        return "0".to_owned();
    }
    let digits = (4 - 1 - v.abs().log10().floor() as i32).clamp(0, 12) as usize;
    format!("{v:.digits$}")
}

fn mesh_text(mesh: &TriMesh) -> String {
    let topo = mesh.topology();
    if topo.is_watertight() {
        format!("watertight, volume {} mm^3", num(mesh.signed_volume()))
    } else {
        let mut problems = Vec::new();
        if topo.boundary_edges > 0 {
            problems.push(format!("{} boundary edges", topo.boundary_edges));
        }
        if topo.non_manifold_edges > 0 {
            problems.push(format!("{} non-manifold edges", topo.non_manifold_edges));
        }
        if topo.misoriented_edges > 0 {
            problems.push(format!(
                "{} inconsistently wound edges",
                topo.misoriented_edges
            ));
        }
        if topo.degenerate_triangles > 0 {
            problems.push(format!(
                "{} degenerate triangles",
                topo.degenerate_triangles
            ));
        }
        format!("not watertight ({}), no volume", problems.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::num;

    #[test]
    fn numbers_keep_four_significant_digits() {
        assert_eq!(num(1234.5678), "1235");
        assert_eq!(num(12.345678), "12.35");
        assert_eq!(num(-0.00123456), "-0.001235");
        assert_eq!(num(0.0), "0");
        assert_eq!(num(-1e-17), "0");
    }
}
