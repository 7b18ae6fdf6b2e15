//! Display data for the dashboard's 3D views: an artifact turned
//! into typed binary buffers a browser hands to WebGL as they are, decimated
//! here on the server so a 150k-point scan is a few MB and no JSON array of
//! numbers is ever parsed.
//!
//! `GET /api/v1/jobs/{id}/artifacts/{artifact_id}/display?max_points=N`
//! answers `application/vnd.mendcell.display`:
//!
//! ```text
//! bytes 0..4    magic "MCD1"
//! bytes 4..8    u32 LE: length H of the JSON header (space-padded to a multiple of 4)
//! bytes 8..8+H  JSON header: kind, counts, bounding box, scalar range, buffers
//! then          the buffers, each at `offset` bytes after the header, 4-byte aligned,
//!               little-endian: f32 (`position` xyz, `scalar`, `rotary` ab), u32 (`index`, `line`)
//! ```
//!
//! - PLY clouds (`merged_scan`, `raw_view`, `damage`, deviation clouds) →
//!   `kind: "points"`: `position` f32×3 in mm, and `scalar` f32 when the
//!   vertex element has the requested property (default `distance_mm`):
//!   the damage heat map. Clouds larger than `max_points` are decimated by
//!   an even stride over the file order (every ⌈n/max⌉-th point is not
//!   what we do: index `⌊i·n/max⌋` keeps exactly `max` points spread over
//!   the whole scan, views included).
//! - STL volumes (`nominal`, `prepared`, `deposit`) → `kind: "mesh"`:
//!   welded `position` f32×3 and `index` u32×3 per triangle.
//! - G-code (`mill_program`, `deposit_program`) → `kind: "polyline"`: the
//!   interpreted moves (`mend_geometry::gcode::parse_program`, arcs flattened
//!   to 0.05 mm chords), `position` f32×3 per vertex (machine X Y Z, mm),
//!   `rotary` f32×2 (A, B in degrees), `rapid` f32 (1 when the segment ending
//!   at the vertex is a rapid), `line` u32 (program line of that segment), so
//!   the page can put the live position on the path from `program_line`; and
//!   the program's lengths and estimated time.
//!
//! Artifacts are content-addressed and never change, so the answer is
//! cacheable for good (ETag = sha256 + options).

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use mend_geometry::gcode::{self, GcodeConfig, MoveKind};
use mend_geometry::io::ply::{Encoding, PlyHeader, PropertyKind, ScalarType};
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::Role;

/// Default and largest `max_points`.
pub const DEFAULT_MAX_POINTS: usize = 150_000;
pub const MAX_MAX_POINTS: usize = 2_000_000;
/// Sagitta of the chords that replace G2/G3 arcs in a toolpath view, mm.
const ARC_CHORD_MM: f64 = 0.05;
/// Rapid rate for the estimated run time, mm/min: a typical gantry rapid;
/// the figure is a lower bound (accelerations ignored) and says so.
const RAPID_MM_PER_MIN: f64 = 5000.0;

/// Query of the display endpoint.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct DisplayQuery {
    /// Most points sent for a cloud (1 to 2 000 000, default 150 000).
    #[param(minimum = 1, maximum = 2_000_000)]
    pub max_points: Option<usize>,
    /// Per-vertex PLY property sent as `scalar` (default: the first of
    /// `distance_mm`, `depth_um`, `deviation_um`, `deviation_mm` the file has).
    #[param(pattern = "^[A-Za-z0-9_]{1,64}$")]
    pub scalar: Option<String>,
}

/// What to produce.
#[derive(Debug, Clone)]
pub struct DisplayOptions {
    pub max_points: usize,
    /// `None`: the first of [`SCALARS`] the cloud has.
    pub scalar: Option<String>,
}

/// Per-point values the pipeline writes, in the order a cloud's heat map
/// prefers them: damage distance, damage depth (extract step, µm), re-scan
/// deviation (verification, µm).
pub const SCALARS: [&str; 4] = ["distance_mm", "depth_um", "deviation_um", "deviation_mm"];

impl Default for DisplayOptions {
    fn default() -> Self {
        DisplayOptions {
            max_points: DEFAULT_MAX_POINTS,
            scalar: None,
        }
    }
}

/// Divisor to millimetres for a property named `…_mm` or `…_um`
/// (a division keeps 1500 µm exactly 1.5 mm).
fn to_mm(name: &str) -> Option<f32> {
    if name.ends_with("_mm") {
        Some(1.0)
    } else if name.ends_with("_um") {
        Some(1000.0)
    } else {
        None
    }
}

/// Why an artifact cannot be displayed.
#[derive(Debug, thiserror::Error)]
pub enum DisplayError {
    /// The artifact is not a 3D format.
    #[error("`{0}` has no 3D view (PLY clouds, STL volumes and G-code programs do); download it instead")]
    NotDisplayable(String),
    /// The stored file does not parse.
    #[error("`{name}` cannot be shown: {detail}")]
    Unreadable { name: String, detail: String },
}

/// One buffer in the body.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct BufferInfo {
    pub name: String,
    /// `f32` or `u32`.
    #[serde(rename = "type")]
    pub ty: String,
    /// Values per item (3 for xyz).
    pub components: usize,
    /// Items.
    pub count: usize,
    /// Bytes after the end of the header.
    pub offset: usize,
}

/// Range of the scalar buffer.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct ScalarInfo {
    /// The PLY property.
    pub name: String,
    /// `mm` when the property name ends in `_mm` or `_um` (µm values are
    /// sent converted to mm).
    pub unit: Option<String>,
    pub min: f32,
    pub max: f32,
}

/// The JSON header of a display answer.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct DisplayHeader {
    /// `points`, `mesh` or `polyline`.
    pub kind: String,
    pub name: String,
    /// Points, vertices or moves in the artifact.
    pub source_count: usize,
    /// Points or vertices sent.
    pub count: usize,
    pub decimated: bool,
    /// Triangles (mesh).
    pub triangles: usize,
    pub bbox_min: [f32; 3],
    pub bbox_max: [f32; 3],
    pub scalar: Option<ScalarInfo>,
    /// Program figures (polyline).
    pub program: Option<ProgramInfo>,
    pub buffers: Vec<BufferInfo>,
}

/// Lengths and time of a toolpath.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct ProgramInfo {
    pub moves: usize,
    pub feed_length_mm: f64,
    pub rapid_length_mm: f64,
    /// Feeds at their rate, rapids at 5000 mm/min, dwells: a lower bound, s.
    pub estimated_time_s: f64,
    /// Last program line.
    pub last_line: usize,
}

/// Builds the body from buffers.
struct Writer {
    header: DisplayHeader,
    body: Vec<u8>,
}

impl Writer {
    fn new(kind: &str, name: &str, source_count: usize) -> Writer {
        Writer {
            header: DisplayHeader {
                kind: kind.into(),
                name: name.into(),
                source_count,
                count: 0,
                decimated: false,
                triangles: 0,
                bbox_min: [0.0; 3],
                bbox_max: [0.0; 3],
                scalar: None,
                program: None,
                buffers: Vec::new(),
            },
            body: Vec::new(),
        }
    }

    fn push_f32(&mut self, name: &str, components: usize, values: &[f32]) {
        self.push(name, "f32", components, values.len() / components.max(1));
        self.body.reserve(values.len() * 4);
        for v in values {
            self.body.extend_from_slice(&v.to_le_bytes());
        }
    }

    fn push_u32(&mut self, name: &str, components: usize, values: &[u32]) {
        self.push(name, "u32", components, values.len() / components.max(1));
        self.body.reserve(values.len() * 4);
        for v in values {
            self.body.extend_from_slice(&v.to_le_bytes());
        }
    }

    fn push(&mut self, name: &str, ty: &str, components: usize, count: usize) {
        self.header.buffers.push(BufferInfo {
            name: name.into(),
            ty: ty.into(),
            components,
            count,
            offset: self.body.len(),
        });
    }

    fn positions(&mut self, xyz: &[f32]) {
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        for p in xyz.chunks_exact(3) {
            for k in 0..3 {
                min[k] = min[k].min(p[k]);
                max[k] = max[k].max(p[k]);
            }
        }
        if xyz.is_empty() {
            min = [0.0; 3];
            max = [0.0; 3];
        }
        self.header.bbox_min = min;
        self.header.bbox_max = max;
        self.header.count = xyz.len() / 3;
        self.push_f32("position", 3, xyz);
    }

    fn finish(self) -> Vec<u8> {
        // Serializing a struct of numbers and strings cannot fail.
        let mut json = serde_json::to_vec(&self.header).unwrap_or_default();
        while !json.len().is_multiple_of(4) {
            json.push(b' ');
        }
        let mut out = Vec::with_capacity(8 + json.len() + self.body.len());
        out.extend_from_slice(b"MCD1");
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&self.body);
        out
    }
}

fn extension(name: &str) -> String {
    name.rsplit_once('.')
        .map(|(_, e)| e.to_ascii_lowercase())
        .unwrap_or_default()
}

/// Turns an artifact's bytes into a display answer. Pure.
pub fn encode(
    name: &str,
    bytes: &[u8],
    weld_tolerance_mm: f64,
    options: &DisplayOptions,
) -> Result<Vec<u8>, DisplayError> {
    let unreadable = |detail: String| DisplayError::Unreadable {
        name: name.to_owned(),
        detail,
    };
    match extension(name).as_str() {
        "ply" => {
            let ply = mend_geometry::io::read_ply(bytes, Some(bytes.len() as u64), name)
                .map_err(|e| unreadable(e.to_string()))?;
            let n = ply.cloud.points.len();
            let keep = options.max_points.clamp(1, MAX_MAX_POINTS).min(n);
            // Evenly spread indices: exactly `keep` of them, first to last.
            let index = |i: usize| ((i as u128 * n as u128) / keep.max(1) as u128) as usize;
            let mut xyz = Vec::with_capacity(keep * 3);
            for i in 0..keep {
                let p = ply.cloud.points[index(i)];
                xyz.extend_from_slice(&[p.x as f32, p.y as f32, p.z as f32]);
            }
            let names: Vec<&str> = match &options.scalar {
                Some(name) => vec![name.as_str()],
                None => SCALARS.to_vec(),
            };
            let mut scalar = None;
            for name in names {
                if let Some(values) =
                    vertex_scalar(bytes, &ply.header, name).map_err(&unreadable)?
                {
                    scalar = Some((name.to_owned(), values));
                    break;
                }
            }
            let mut w = Writer::new("points", name, n);
            w.header.decimated = keep < n;
            w.positions(&xyz);
            if let Some((scalar_name, all)) = scalar {
                let divisor = to_mm(&scalar_name).unwrap_or(1.0);
                let values: Vec<f32> = (0..keep).map(|i| all[index(i)] / divisor).collect();
                let (min, max) = values
                    .iter()
                    .filter(|v| v.is_finite())
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
                        (lo.min(*v), hi.max(*v))
                    });
                let (min, max) = if min <= max { (min, max) } else { (0.0, 0.0) };
                w.header.scalar = Some(ScalarInfo {
                    unit: to_mm(&scalar_name).map(|_| "mm".to_owned()),
                    name: scalar_name,
                    min,
                    max,
                });
                w.push_f32("scalar", 1, &values);
            }
            Ok(w.finish())
        }
        "stl" => {
            let stl = mend_geometry::io::parse_stl(bytes, name, weld_tolerance_mm)
                .map_err(|e| unreadable(e.to_string()))?;
            let mesh = &stl.mesh;
            let xyz: Vec<f32> = mesh
                .vertices
                .iter()
                .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32])
                .collect();
            let index: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
            let mut w = Writer::new("mesh", name, mesh.vertices.len());
            w.header.triangles = mesh.triangles.len();
            w.positions(&xyz);
            w.push_u32("index", 3, &index);
            Ok(w.finish())
        }
        "nc" | "gcode" | "ngc" | "tap" => {
            let text = std::str::from_utf8(bytes)
                .map_err(|e| unreadable(format!("the program is not UTF-8 text: {e}")))?;
            // Work offsets as the program sets them; the daemon's G55–G59
            // table is applied by the motion layer, so a program that relies
            // on it shows in its work coordinates here.
            let program = gcode::parse_program(text, &GcodeConfig::default())
                .map_err(|e| unreadable(e.to_string()))?;
            let moves: Vec<_> = program.moves().copied().collect();
            let flat =
                gcode::flatten_arcs(&moves, ARC_CHORD_MM).map_err(|e| unreadable(e.to_string()))?;
            let stats = program.stats(RAPID_MM_PER_MIN);
            let mut xyz = Vec::with_capacity((flat.len() + 1) * 3);
            let mut ab = Vec::with_capacity((flat.len() + 1) * 2);
            let mut rapid = Vec::with_capacity(flat.len() + 1);
            let mut line = Vec::with_capacity(flat.len() + 1);
            if let Some(first) = flat.first() {
                let s = first.start;
                xyz.extend_from_slice(&[s.x as f32, s.y as f32, s.z as f32]);
                ab.extend_from_slice(&[s.a as f32, s.b as f32]);
                rapid.push(1.0);
                line.push(first.line as u32);
            }
            for m in &flat {
                let e = m.end;
                xyz.extend_from_slice(&[e.x as f32, e.y as f32, e.z as f32]);
                ab.extend_from_slice(&[e.a as f32, e.b as f32]);
                rapid.push(if m.kind == MoveKind::Rapid { 1.0 } else { 0.0 });
                line.push(m.line as u32);
            }
            let mut w = Writer::new("polyline", name, moves.len());
            w.header.program = Some(ProgramInfo {
                moves: stats.moves,
                feed_length_mm: stats.feed_length_mm,
                rapid_length_mm: stats.rapid_length_mm,
                estimated_time_s: stats.estimated_time_s,
                last_line: text.split('\n').count(),
            });
            w.positions(&xyz);
            w.push_f32("rotary", 2, &ab);
            w.push_f32("rapid", 1, &rapid);
            w.push_u32("line", 1, &line);
            Ok(w.finish())
        }
        _ => Err(DisplayError::NotDisplayable(name.to_owned())),
    }
}

fn read_scalar(t: ScalarType, b: &[u8], big_endian: bool) -> f32 {
    macro_rules! num {
        ($ty:ty, $n:expr) => {{
            let mut a = [0u8; $n];
            a.copy_from_slice(&b[..$n]);
            (if big_endian {
                <$ty>::from_be_bytes(a)
            } else {
                <$ty>::from_le_bytes(a)
            }) as f32
        }};
    }
    match t {
        ScalarType::I8 => b[0] as i8 as f32,
        ScalarType::U8 => b[0] as f32,
        ScalarType::I16 => num!(i16, 2),
        ScalarType::U16 => num!(u16, 2),
        ScalarType::I32 => num!(i32, 4),
        ScalarType::U32 => num!(u32, 4),
        ScalarType::F32 => num!(f32, 4),
        ScalarType::F64 => num!(f64, 8),
    }
}

/// One per-vertex scalar property (`None` when the file has none by that
/// name). The geometry reader keeps only the attributes the pipeline uses,
/// so this reads the one extra column itself, from the header the strict
/// reader already checked. Supported: `vertex` is the first element and
/// no list property precedes the column.
fn vertex_scalar(bytes: &[u8], header: &PlyHeader, name: &str) -> Result<Option<Vec<f32>>, String> {
    let Some(first) = header.elements.first() else {
        return Ok(None);
    };
    let Some(column) = first.properties.iter().position(|p| p.name == name) else {
        return Ok(None);
    };
    if first.name != "vertex" {
        return Err(format!(
            "the vertex element must come first in the file to show `{name}`"
        ));
    }
    let mut offset = 0usize;
    for p in &first.properties[..column] {
        match p.kind {
            PropertyKind::Scalar(t) => offset += t.size(),
            PropertyKind::List { .. } => {
                return Err(format!(
                    "list property `{}` comes before `{name}`; write scalar properties first",
                    p.name
                ))
            }
        }
    }
    let PropertyKind::Scalar(ty) = first.properties[column].kind else {
        return Err(format!(
            "`{name}` is a list; it must be one number per point"
        ));
    };
    let n = first.count as usize;
    let body = bytes
        .get(header.header_bytes as usize..)
        .unwrap_or_default();
    let mut out = Vec::with_capacity(n);
    match header.encoding {
        Encoding::Ascii => {
            let text = std::str::from_utf8(body).map_err(|e| format!("not ASCII: {e}"))?;
            let mut lines = text.lines().filter(|l| !l.trim().is_empty());
            for i in 0..n {
                let v = lines
                    .next()
                    .and_then(|l| l.split_ascii_whitespace().nth(column))
                    .and_then(|w| w.parse::<f64>().ok())
                    .ok_or_else(|| format!("vertex {i} has no readable `{name}`"))?;
                out.push(v as f32);
            }
        }
        Encoding::BinaryLittleEndian | Encoding::BinaryBigEndian => {
            let row: usize = first
                .properties
                .iter()
                .map(|p| match p.kind {
                    PropertyKind::Scalar(t) => Some(t.size()),
                    PropertyKind::List { .. } => None,
                })
                .sum::<Option<usize>>()
                .ok_or_else(|| {
                    format!("the vertex element has a list property; `{name}` cannot be located")
                })?;
            let big = header.encoding == Encoding::BinaryBigEndian;
            for i in 0..n {
                let at = i * row + offset;
                let cell = body
                    .get(at..at + ty.size())
                    .ok_or_else(|| format!("the file ends before vertex {i}'s `{name}`"))?;
                out.push(read_scalar(ty, cell, big));
            }
        }
    }
    Ok(Some(out))
}

/// An artifact as display buffers (decimated cloud, indexed mesh, toolpath).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/artifacts/{artifact_id}/display", tag = "jobs",
    params(("id" = i64, Path, description = "job id"),
        ("artifact_id" = i64, Path, description = "artifact id"), DisplayQuery),
    responses((status = 200, description = "`MCD1` + u32 header length + JSON header + little-endian buffers (see server/src/http/display.rs)",
            content_type = "application/vnd.mendcell.display"),
        (status = 304, description = "unchanged (If-None-Match)"),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 422, description = "not a 3D artifact, or it does not parse", body = ErrorBody)))]
pub async fn display_artifact(
    State(state): State<AppState>,
    caller: Caller,
    Path((id, artifact_id)): Path<(String, String)>,
    query: Result<Query<DisplayQuery>, QueryRejection>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    caller.require(Role::Viewer)?;
    let Query(q) = query.map_err(|e| ApiError::invalid(e.body_text()))?;
    let not_found =
        |what: &str, raw: &str| ApiError::not_found(format!("no {what} with id `{raw}`"));
    let job_id: i64 = id.parse().map_err(|_| not_found("job", &id))?;
    let aid: i64 = artifact_id
        .parse()
        .map_err(|_| not_found("artifact", &artifact_id))?;
    let max_points = q.max_points.unwrap_or(DEFAULT_MAX_POINTS);
    if !(1..=MAX_MAX_POINTS).contains(&max_points) {
        return Err(ApiError::invalid(format!(
            "max_points must be 1 to {MAX_MAX_POINTS}, not {max_points}"
        )));
    }
    let scalar = q.scalar;
    if let Some(scalar) = scalar.as_deref().filter(|s| {
        s.is_empty() || s.len() > 64 || !s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_')
    }) {
        return Err(ApiError::invalid(format!(
            "scalar `{scalar}` must be a PLY property name: 1 to 64 letters, digits or '_'"
        )));
    }
    let record = state
        .runner
        .store()
        .artifact(job_id, aid)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("job {job_id} has no artifact {aid}")))?;
    let etag = format!(
        "\"{}-{max_points}-{}\"",
        record.sha256,
        scalar.as_deref().unwrap_or("auto")
    );
    let cache = [
        (
            header::CACHE_CONTROL,
            HeaderValue::from_static("private, max-age=31536000, immutable"),
        ),
        (
            header::ETAG,
            HeaderValue::from_str(&etag).map_err(|e| ApiError::internal(&e))?,
        ),
    ];
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag));
    if fresh {
        return Ok((StatusCode::NOT_MODIFIED, cache).into_response());
    }
    let path = state
        .runner
        .artifacts()
        .path_of(&record.sha256)
        .map_err(|e| ApiError::internal(&e))?;
    let bytes = tokio::fs::read(&path).await.map_err(|e| {
        ApiError::internal(&format!(
            "artifact {aid} is missing from {}: {e}",
            path.display()
        ))
    })?;
    let options = DisplayOptions { max_points, scalar };
    let tol = state.weld_tolerance_mm;
    let name = record.name.clone();
    let body = crate::runner::spawn_blocking_in_span(move || encode(&name, &bytes, tol, &options))
        .await
        .map_err(|e| ApiError::internal(&e))?
        .map_err(|e| ApiError::invalid(e.to_string()))?;
    Ok((
        cache,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/vnd.mendcell.display"),
        )],
        body,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Splits an answer into its header and buffer bytes.
    fn decode(out: &[u8]) -> (DisplayHeader, &[u8]) {
        assert_eq!(&out[..4], b"MCD1");
        let h = u32::from_le_bytes(out[4..8].try_into().unwrap()) as usize;
        assert_eq!(h % 4, 0, "buffers stay 4-byte aligned");
        let header: DisplayHeader = serde_json::from_slice(&out[8..8 + h]).unwrap();
        (header, &out[8 + h..])
    }

    fn f32s(body: &[u8], b: &BufferInfo) -> Vec<f32> {
        let bytes = &body[b.offset..b.offset + b.count * b.components * 4];
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    fn buffer<'a>(h: &'a DisplayHeader, name: &str) -> &'a BufferInfo {
        h.buffers.iter().find(|b| b.name == name).unwrap()
    }

    fn damage_ply(n: usize, binary: bool) -> Vec<u8> {
        let enc = if binary {
            "binary_little_endian"
        } else {
            "ascii"
        };
        let mut out = format!(
            "ply\nformat {enc} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty int region\nproperty float distance_mm\nend_header\n"
        )
        .into_bytes();
        for i in 0..n {
            let (x, d) = (i as f32, i as f32 * 0.01 - 1.0);
            if binary {
                for v in [x, 2.0, 3.0] {
                    out.extend_from_slice(&v.to_le_bytes());
                }
                out.extend_from_slice(&7i32.to_le_bytes());
                out.extend_from_slice(&d.to_le_bytes());
            } else {
                out.extend_from_slice(format!("{x} 2 3 7 {d}\n").as_bytes());
            }
        }
        out
    }

    #[test]
    fn a_large_cloud_is_decimated_evenly_and_keeps_its_distances() {
        for binary in [true, false] {
            let ply = damage_ply(1000, binary);
            let opts = DisplayOptions {
                max_points: 100,
                ..Default::default()
            };
            assert!(opts.scalar.is_none(), "distance_mm is found by default");
            let out = encode("damage.ply", &ply, 1e-5, &opts).unwrap();
            let (h, body) = decode(&out);
            assert_eq!(
                (h.kind.as_str(), h.source_count, h.count),
                ("points", 1000, 100)
            );
            assert!(h.decimated);
            let pos = f32s(body, buffer(&h, "position"));
            let xs: Vec<f32> = pos.chunks(3).map(|p| p[0]).collect();
            assert_eq!(xs[0], 0.0);
            assert_eq!(xs[1], 10.0, "every 10th point of 1000 for 100");
            assert_eq!(xs[99], 990.0, "spread to the end of the scan");
            let d = f32s(body, buffer(&h, "scalar"));
            for (x, d) in xs.iter().zip(&d) {
                assert!(
                    (d - (x * 0.01 - 1.0)).abs() < 1e-5,
                    "distance follows its point"
                );
            }
            let s = h.scalar.unwrap();
            assert_eq!(s.unit.as_deref(), Some("mm"));
            assert!((s.min + 1.0).abs() < 1e-6 && (s.max - 8.9).abs() < 1e-5);
            assert_eq!(h.bbox_max, [990.0, 2.0, 3.0]);
        }
    }

    #[test]
    fn depth_in_micrometres_from_the_extract_step_is_sent_in_millimetres() {
        // As the cell executor writes damage.ply: int region, int depth_um.
        let ply = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty int region\nproperty int depth_um\nend_header\n0 0 0 0 250\n1 0 0 0 1500\n2 0 0 1 40\n";
        let out = encode("damage.ply", ply, 1e-5, &DisplayOptions::default()).unwrap();
        let (h, body) = decode(&out);
        let s = h.scalar.as_ref().unwrap();
        assert_eq!(
            (s.name.as_str(), s.unit.as_deref()),
            ("depth_um", Some("mm"))
        );
        assert_eq!(f32s(body, buffer(&h, "scalar")), vec![0.25, 1.5, 0.04]);
        assert!((s.max - 1.5).abs() < 1e-6 && (s.min - 0.04).abs() < 1e-6);
        let region = DisplayOptions {
            scalar: Some("region".into()),
            ..Default::default()
        };
        let out = encode("damage.ply", ply, 1e-5, &region).unwrap();
        let (h, body) = decode(&out);
        assert_eq!(
            h.scalar.as_ref().unwrap().unit,
            None,
            "a region id has no unit"
        );
        assert_eq!(f32s(body, buffer(&h, "scalar")), vec![0.0, 0.0, 1.0]);
    }

    #[test]
    fn a_small_cloud_is_sent_whole_and_one_without_the_scalar_has_none() {
        let ply = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 2 3\n";
        let out = encode("merged.ply", ply, 1e-5, &DisplayOptions::default()).unwrap();
        let (h, body) = decode(&out);
        assert_eq!(h.count, 2);
        assert!(!h.decimated && h.scalar.is_none());
        assert_eq!(
            f32s(body, buffer(&h, "position")),
            vec![0.0, 0.0, 0.0, 1.0, 2.0, 3.0]
        );
    }

    #[test]
    fn an_stl_becomes_an_indexed_mesh() {
        let stl = "solid t\nfacet normal 0 0 0\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nfacet normal 0 0 0\nouter loop\nvertex 1 0 0\nvertex 1 1 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n";
        let out = encode(
            "prepared.stl",
            stl.as_bytes(),
            1e-5,
            &DisplayOptions::default(),
        )
        .unwrap();
        let (h, body) = decode(&out);
        assert_eq!((h.kind.as_str(), h.count, h.triangles), ("mesh", 4, 2));
        let idx = buffer(&h, "index");
        assert_eq!((idx.ty.as_str(), idx.count, idx.components), ("u32", 2, 3));
        let bytes = &body[idx.offset..idx.offset + 24];
        let max = bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .max()
            .unwrap();
        assert_eq!(max, 3, "indices refer to the 4 welded vertices");
    }

    #[test]
    fn a_program_becomes_a_polyline_with_lines_rapids_and_figures() {
        let nc = "G21 G90\nG0 X0 Y0 Z5\nG1 Z0 F600\nG1 X10\nG2 X20 Y0 I5 J0\nM30\n";
        let out = encode("mill.nc", nc.as_bytes(), 1e-5, &DisplayOptions::default()).unwrap();
        let (h, body) = decode(&out);
        assert_eq!(h.kind, "polyline");
        let p = h.program.as_ref().unwrap();
        assert_eq!(p.moves, 4);
        let half_circle = std::f64::consts::PI * 5.0;
        assert!((p.feed_length_mm - (5.0 + 10.0 + half_circle)).abs() < 1e-6);
        assert!(h.count > 10, "the arc is flattened into chords");
        let rapid = f32s(body, buffer(&h, "rapid"));
        assert_eq!(&rapid[..3], &[1.0, 1.0, 0.0]);
        let pos = f32s(body, buffer(&h, "position"));
        let last = &pos[pos.len() - 3..];
        assert!((last[0] - 20.0).abs() < 1e-4 && last[1].abs() < 1e-4);
        let lines = buffer(&h, "line");
        let first_line =
            u32::from_le_bytes(body[lines.offset..lines.offset + 4].try_into().unwrap());
        assert_eq!(first_line, 2);
    }

    #[test]
    fn other_files_and_broken_ones_get_clear_errors() {
        let e = encode("report.json", b"{}", 1e-5, &DisplayOptions::default()).unwrap_err();
        assert!(e.to_string().contains("download it instead"), "{e}");
        let e = encode(
            "merged.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n",
            1e-5,
            &DisplayOptions::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("merged.ply"), "{e}");
        let mut ply = damage_ply(10, true);
        ply.truncate(ply.len() - 3);
        assert!(encode("damage.ply", &ply, 1e-5, &DisplayOptions::default()).is_err());
    }
}
