//! File formats: PLY (scans, clouds, meshes) and STL (nominal CAD, volumes).
//!
//! Readers are strict: every defect gives a [`ReadError`] that names the
//! file, the byte or line, and what is wrong. None of them panics on any input
//! (fuzzed: see `fuzz/`).

pub mod error;
pub mod ply;
pub mod stl;

pub use error::{Location, ReadError, ReadErrorKind, WriteError};
pub use ply::{
    read_ply, read_ply_file, write_ply, write_ply_file, CoordinateType, Encoding, Ply,
    PlyWriteOptions,
};
pub use stl::{parse_stl, read_stl_file, write_stl, write_stl_file, Stl, StlFormat};

use std::path::Path;

/// Default STL weld tolerance in mm (config key `io.stl_weld_tolerance_mm`).
pub const DEFAULT_WELD_TOLERANCE_MM: f64 = 1e-5;

/// Reads a scan or cloud for the pipeline: a PLY with at least one 3-D point.
/// (An empty PLY is a valid file, and `inspect` shows it; a scan step cannot
/// use one.)
pub fn read_point_cloud_file(path: &Path) -> Result<crate::PointCloud, ReadError> {
    let ply = read_ply_file(path)?;
    let name = path.display().to_string();
    if ply.missing_z {
        return Err(ReadError::new(
            &name,
            Location::File,
            ReadErrorKind::Malformed(
                "the vertex element has no z property; a scan needs 3-D points".into(),
            ),
        ));
    }
    if ply.cloud.is_empty() {
        return Err(ReadError::new(
            &name,
            Location::File,
            ReadErrorKind::EmptyCloud("the file holds 0 vertices".into()),
        ));
    }
    Ok(ply.cloud)
}

/// A file of either format.
#[derive(Debug, Clone, PartialEq)]
pub enum MeshFile {
    Ply(Ply),
    Stl(Stl),
}

/// Which reader a file needs: PLY files start with the magic line `ply`,
/// anything else is tried as STL (which has no magic of its own).
pub fn sniff_is_ply(head: &[u8]) -> bool {
    head.starts_with(b"ply\n") || head.starts_with(b"ply\r\n")
}

/// Loads a PLY or STL file, choosing the reader from its first bytes.
pub fn read_any_file(path: &Path, weld_tolerance_mm: f64) -> Result<MeshFile, ReadError> {
    let name = path.display().to_string();
    let mut head = [0u8; 5];
    let n = {
        use std::io::Read;
        let mut f = std::fs::File::open(path)
            .map_err(|e| ReadError::new(&name, Location::File, ReadErrorKind::Io(e)))?;
        let mut filled = 0;
        loop {
            match f.read(&mut head[filled..]) {
                Ok(0) => break filled,
                Ok(k) => {
                    filled += k;
                    if filled == head.len() {
                        break filled;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(ReadError::new(&name, Location::File, ReadErrorKind::Io(e))),
            }
        }
    };
    let ext_is_ply = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("ply"));
    if sniff_is_ply(&head[..n])
        || (ext_is_ply && n < 4)
        || (ext_is_ply && !head[..n].starts_with(b"solid"))
    {
        read_ply_file(path).map(MeshFile::Ply)
    } else {
        read_stl_file(path, weld_tolerance_mm).map(MeshFile::Stl)
    }
}
