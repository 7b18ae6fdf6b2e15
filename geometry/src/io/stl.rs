//! STL reader and writer (ascii and binary), with vertex welding on read.
//!
//! Binary or ascii is decided by size, not by the first word: a binary file is
//! exactly 84 + 50·n bytes, and many CAD exporters start the binary header
//! with "solid" (trimesh's `plate_holes.STL`). A text file starting with
//! "solid" is parsed as ascii; a binary file with a few trailing bytes (less
//! than one record, numpy-stl's `binary_HalfDonut.stl` ends with a stray LF)
//! is accepted and the bytes are reported.

use std::io::{Read, Write};

use super::error::{Location, ReadError, ReadErrorKind, WriteError};
use crate::math::{Point3, Vector3};
use crate::mesh::{TriMesh, WeldStats};

/// Which STL encoding a file used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StlFormat {
    Ascii,
    Binary,
}

/// A decoded STL file.
#[derive(Debug, Clone, PartialEq)]
pub struct Stl {
    pub format: StlFormat,
    /// The welded mesh, in the file's units (millimetres for our parts).
    pub mesh: TriMesh,
    /// Triangles in the file, before welding dropped degenerate ones.
    pub facets: usize,
    pub weld: WeldStats,
    /// Solid names (ascii) or the 80-byte header as text (binary).
    pub names: Vec<String>,
    /// Bytes after the last binary record (fewer than one record).
    pub trailing_bytes: usize,
}

/// Binary STL size for `n` triangles.
fn binary_size(n: u64) -> u64 {
    84 + 50 * n
}

/// Reads an STL file from disk.
pub fn read_stl_file(path: &std::path::Path, weld_tolerance_mm: f64) -> Result<Stl, ReadError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path)
        .map_err(|e| ReadError::new(&name, Location::File, ReadErrorKind::Io(e)))?;
    let size = file
        .metadata()
        .map_err(|e| ReadError::new(&name, Location::File, ReadErrorKind::Io(e)))?
        .len();
    // STL has no streaming structure worth keeping: CAD nominals are a few
    // MB. Refuse to slurp something that cannot be a part model.
    const MAX_STL_BYTES: u64 = 2 << 30;
    if size > MAX_STL_BYTES {
        return Err(ReadError::new(
            &name,
            Location::File,
            ReadErrorKind::ImplausibleSize(format!(
                "{size} bytes is larger than any part model we accept ({MAX_STL_BYTES} bytes); decimate the mesh"
            )),
        ));
    }
    let mut bytes = Vec::with_capacity(size as usize);
    file.take(MAX_STL_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| ReadError::new(&name, Location::File, ReadErrorKind::Io(e)))?;
    parse_stl(&bytes, &name, weld_tolerance_mm)
}

/// Parses STL bytes. `source_name` names the input in errors.
pub fn parse_stl(
    bytes: &[u8],
    source_name: &str,
    weld_tolerance_mm: f64,
) -> Result<Stl, ReadError> {
    let err = |location, kind| ReadError::new(source_name, location, kind);
    if bytes.is_empty() {
        return Err(err(Location::File, ReadErrorKind::EmptyFile));
    }
    let len = bytes.len() as u64;
    let declared = (len >= 84).then(|| {
        u64::from(u32::from_le_bytes([
            bytes[80], bytes[81], bytes[82], bytes[83],
        ]))
    });
    if declared.is_some_and(|n| binary_size(n) == len) {
        return parse_binary(bytes, source_name, weld_tolerance_mm, 0);
    }
    if looks_like_ascii(bytes) {
        return parse_ascii(bytes, source_name, weld_tolerance_mm);
    }
    match declared {
        None => Err(err(
            Location::File,
            ReadErrorKind::Truncated(format!(
                "{len} bytes is shorter than a binary STL header (84 bytes) and the file is not ascii STL"
            )),
        )),
        Some(n) if binary_size(n) < len && len - binary_size(n) < 50 => {
            parse_binary(bytes, source_name, weld_tolerance_mm, (len - binary_size(n)) as usize)
        }
        Some(n) if binary_size(n) > len => Err(err(
            Location::Byte(len),
            ReadErrorKind::Truncated(format!(
                "binary STL declares {n} triangles ({} bytes) but the file has {len} bytes",
                binary_size(n)
            )),
        )),
        Some(n) => Err(err(
            Location::Byte(binary_size(n)),
            ReadErrorKind::Malformed(format!(
                "binary STL declares {n} triangles ({} bytes) but the file has {len} bytes; extra data follows the triangles",
                binary_size(n)
            )),
        )),
    }
}

/// Text that starts with "solid" and has no NUL in its first kilobyte.
fn looks_like_ascii(bytes: &[u8]) -> bool {
    let start = bytes
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .unwrap_or(bytes.len());
    let head = &bytes[start..];
    head.len() >= 5
        && head[..5].eq_ignore_ascii_case(b"solid")
        && !bytes[..bytes.len().min(1024)].contains(&0)
}

fn parse_binary(
    bytes: &[u8],
    source_name: &str,
    tol: f64,
    trailing_bytes: usize,
) -> Result<Stl, ReadError> {
    let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
    let mut soup = Vec::with_capacity(n);
    let f =
        |b: &[u8], at: usize| f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]) as f64;
    for (t, rec) in bytes[84..84 + 50 * n].chunks_exact(50).enumerate() {
        let mut tri = [Point3::origin(); 3];
        for (k, corner) in tri.iter_mut().enumerate() {
            let base = 12 + 12 * k;
            *corner = Point3::new(f(rec, base), f(rec, base + 4), f(rec, base + 8));
            if !corner.coords.iter().all(|c| c.is_finite()) {
                return Err(ReadError::new(
                    source_name,
                    Location::Byte((84 + 50 * t + base) as u64),
                    ReadErrorKind::NonFinite(format!("triangle {t} corner {k}")),
                ));
            }
        }
        soup.push(tri);
    }
    let header = String::from_utf8_lossy(&bytes[..80])
        .trim_end_matches(['\0', ' '])
        .to_owned();
    let (mesh, weld) = TriMesh::weld(&soup, tol);
    Ok(Stl {
        format: StlFormat::Binary,
        mesh,
        facets: n,
        weld,
        names: vec![header],
        trailing_bytes,
    })
}

fn parse_ascii(bytes: &[u8], source_name: &str, tol: f64) -> Result<Stl, ReadError> {
    #[derive(PartialEq, Clone, Copy)]
    enum State {
        Outside,
        InSolid,
        InFacet,
        InLoop(usize),
        LoopDone,
    }
    let mut state = State::Outside;
    let mut soup = Vec::new();
    let mut names = Vec::new();
    let mut tri = [Point3::origin(); 3];
    let mut line_no = 0u64;
    for raw in bytes.split(|&b| b == b'\n') {
        line_no += 1;
        // Solid names may be in any encoding (numpy-stl's Chinese moon); the
        // grammar itself is ASCII, so decode lossily.
        let text = String::from_utf8_lossy(raw);
        let mut words = text.split_ascii_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        let bad = |msg: String| {
            ReadError::new(
                source_name,
                Location::Line(line_no),
                ReadErrorKind::Malformed(msg),
            )
        };
        let kw = keyword.to_ascii_lowercase();
        match (kw.as_str(), state) {
            ("solid", State::Outside) => {
                names.push(text.trim().get(5..).unwrap_or("").trim().to_owned());
                state = State::InSolid;
            }
            ("endsolid", State::InSolid) => state = State::Outside,
            ("facet", State::InSolid) => {
                // The stored normal is ignored: it is often zero or stale, and
                // the winding defines the orientation.
                if words.next().map(str::to_ascii_lowercase).as_deref() != Some("normal") {
                    return Err(bad("expected 'facet normal nx ny nz'".into()));
                }
                for k in 0..3 {
                    let Some(v) = words.next() else {
                        return Err(bad(format!("facet normal has {k} of 3 numbers")));
                    };
                    v.parse::<f32>()
                        .map_err(|_| bad(format!("facet normal value '{v}' is not a number")))?;
                }
                state = State::InFacet;
            }
            ("outer", State::InFacet) => {
                if words.next().map(str::to_ascii_lowercase).as_deref() != Some("loop") {
                    return Err(bad("expected 'outer loop'".into()));
                }
                state = State::InLoop(0);
            }
            ("vertex", State::InLoop(k)) => {
                if k == 3 {
                    return Err(bad(
                        "more than 3 vertices in a facet; only triangles are STL".into(),
                    ));
                }
                let mut c = [0.0f64; 3];
                for (i, slot) in c.iter_mut().enumerate() {
                    let Some(v) = words.next() else {
                        return Err(bad(format!("vertex has {i} of 3 coordinates")));
                    };
                    let value: f32 = v
                        .parse()
                        .map_err(|_| bad(format!("vertex coordinate '{v}' is not a number")))?;
                    if !value.is_finite() {
                        return Err(ReadError::new(
                            source_name,
                            Location::Line(line_no),
                            ReadErrorKind::NonFinite(format!("vertex coordinate '{v}'")),
                        ));
                    }
                    *slot = f64::from(value);
                }
                tri[k] = Point3::new(c[0], c[1], c[2]);
                state = State::InLoop(k + 1);
            }
            ("endloop", State::InLoop(3)) => state = State::LoopDone,
            ("endloop", State::InLoop(k)) => {
                return Err(bad(format!("facet has {k} vertices; a triangle needs 3")))
            }
            ("endfacet", State::LoopDone) => {
                soup.push(tri);
                state = State::InSolid;
            }
            (other, _) => {
                let expected = match state {
                    State::Outside => "'solid'",
                    State::InSolid => "'facet' or 'endsolid'",
                    State::InFacet => "'outer loop'",
                    State::InLoop(_) => "'vertex' or 'endloop'",
                    State::LoopDone => "'endfacet'",
                };
                return Err(bad(format!("unexpected '{other}', expected {expected}")));
            }
        }
    }
    if state != State::Outside {
        return Err(ReadError::new(
            source_name,
            Location::Line(line_no),
            ReadErrorKind::Truncated("the file ends inside a solid (no 'endsolid')".into()),
        ));
    }
    let facets = soup.len();
    let (mesh, weld) = TriMesh::weld(&soup, tol);
    Ok(Stl {
        format: StlFormat::Ascii,
        mesh,
        facets,
        weld,
        names,
        trailing_bytes: 0,
    })
}

/// Writes a binary STL file to disk.
pub fn write_stl_file(
    path: &std::path::Path,
    mesh: &TriMesh,
    format: StlFormat,
) -> Result<(), WriteError> {
    let target = path.display().to_string();
    let file = std::fs::File::create(path).map_err(|source| WriteError::Io {
        target: target.clone(),
        source,
    })?;
    let mut w = std::io::BufWriter::new(file);
    write_stl(&mut w, mesh, format, &target)?;
    w.flush()
        .map_err(|source| WriteError::Io { target, source })
}

/// Writes `mesh` as STL. Every vertex is written with the same f32 bits
/// wherever it appears, so a watertight mesh stays watertight after welding
/// the file back with zero tolerance.
pub fn write_stl<W: Write>(
    mut w: W,
    mesh: &TriMesh,
    format: StlFormat,
    target: &str,
) -> Result<(), WriteError> {
    if !mesh.max_index_ok() {
        return Err(WriteError::Invalid {
            target: target.to_owned(),
            reason: "a triangle refers to a vertex that does not exist".into(),
        });
    }
    if mesh.triangles.len() > u32::MAX as usize {
        return Err(WriteError::Invalid {
            target: target.to_owned(),
            reason: format!(
                "{} triangles exceed binary STL's 32-bit count",
                mesh.triangles.len()
            ),
        });
    }
    let io = |source| WriteError::Io {
        target: target.to_owned(),
        source,
    };
    let as_f32 = |p: &Point3| [p.x as f32, p.y as f32, p.z as f32];
    let normal = |t: usize| -> [f32; 3] {
        let n: Vector3 = mesh.triangle_normal(t);
        [n.x as f32, n.y as f32, n.z as f32]
    };
    match format {
        StlFormat::Binary => {
            let mut header = [0u8; 80];
            let text = b"binary STL written by mendcell";
            header[..text.len()].copy_from_slice(text);
            w.write_all(&header).map_err(io)?;
            w.write_all(&(mesh.triangles.len() as u32).to_le_bytes())
                .map_err(io)?;
            let mut rec = [0u8; 50];
            for t in 0..mesh.triangles.len() {
                let mut values = normal(t).to_vec();
                for c in mesh.corners(t) {
                    values.extend_from_slice(&as_f32(&c));
                }
                for (i, v) in values.iter().enumerate() {
                    rec[i * 4..i * 4 + 4].copy_from_slice(&v.to_le_bytes());
                }
                w.write_all(&rec).map_err(io)?;
            }
        }
        StlFormat::Ascii => {
            writeln!(w, "solid mendcell").map_err(io)?;
            for t in 0..mesh.triangles.len() {
                let n = normal(t);
                writeln!(w, "  facet normal {:e} {:e} {:e}", n[0], n[1], n[2]).map_err(io)?;
                writeln!(w, "    outer loop").map_err(io)?;
                for c in mesh.corners(t) {
                    let c = as_f32(&c);
                    // `{:e}` of an f32 is its shortest exact form.
                    writeln!(w, "      vertex {:e} {:e} {:e}", c[0], c[1], c[2]).map_err(io)?;
                }
                writeln!(w, "    endloop").map_err(io)?;
                writeln!(w, "  endfacet").map_err(io)?;
            }
            writeln!(w, "endsolid mendcell").map_err(io)?;
        }
    }
    Ok(())
}
