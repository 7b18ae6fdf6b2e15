//! PLY (Stanford polygon format) reader and writer.
//!
//! Reads ascii, binary_little_endian and binary_big_endian; float, double or
//! integer coordinates; optional normals, colour (uchar or float, with or
//! without alpha) and confidence/quality; triangulates polygon faces; skips
//! every other property and element (lists included) while still checking
//! them. Strict: a truncated body, a wrong count, a bad index, NaN or infinite
//! coordinates, an implausible header claim or a damaged header each give a
//! [`ReadError`] naming the file, the byte or line, and the problem.
//!
//! Why our own decoder rather than ply-rs-bw: measured on this 2-core machine
//! on a 3.2M-point binary frame with normals, colour and confidence, ply-rs-bw
//! 4.0.1 took 8.5 s and 4.6 GB peak with its default element, 1.5 s with a
//! typed `PropertyAccess` element; the bar is 0.4 s and 1.5x the decoded
//! arrays. This reader decodes fixed-size records straight from 1 MiB chunks.

use std::io::{BufRead, BufReader, Read, Write};

use super::error::{Location, ReadError, ReadErrorKind, WriteError};
use crate::cloud::PointCloud;
use crate::math::{Point3, Vector3};

/// Headers longer than this are not PLY headers (real ones are a few hundred
/// bytes; the Cyberware range scans with their obj_info lines under 2 KiB).
const MAX_HEADER_BYTES: u64 = 1 << 20;
/// Bytes decoded per read of a fixed-size binary element.
const CHUNK_BYTES: usize = 1 << 20;

/// How the body of a PLY file is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

impl Encoding {
    pub fn keyword(self) -> &'static str {
        match self {
            Encoding::Ascii => "ascii",
            Encoding::BinaryLittleEndian => "binary_little_endian",
            Encoding::BinaryBigEndian => "binary_big_endian",
        }
    }
}

/// A PLY scalar type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ScalarType {
    fn parse(word: &str) -> Option<ScalarType> {
        Some(match word {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }

    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ScalarType::I8 => "char",
            ScalarType::U8 => "uchar",
            ScalarType::I16 => "short",
            ScalarType::U16 => "ushort",
            ScalarType::I32 => "int",
            ScalarType::U32 => "uint",
            ScalarType::F32 => "float",
            ScalarType::F64 => "double",
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, ScalarType::F32 | ScalarType::F64)
    }

    /// Inclusive range of an integer type.
    fn int_range(self) -> (i64, i64) {
        match self {
            ScalarType::I8 => (i8::MIN.into(), i8::MAX.into()),
            ScalarType::U8 => (0, u8::MAX.into()),
            ScalarType::I16 => (i16::MIN.into(), i16::MAX.into()),
            ScalarType::U16 => (0, u16::MAX.into()),
            ScalarType::I32 => (i32::MIN.into(), i32::MAX.into()),
            ScalarType::U32 => (0, u32::MAX.into()),
            ScalarType::F32 | ScalarType::F64 => (i64::MIN, i64::MAX),
        }
    }

    /// Decodes one value; `bytes` holds exactly `self.size()` bytes.
    #[inline(always)]
    fn decode(self, bytes: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:literal) => {{
                let mut raw = [0u8; $n];
                raw.copy_from_slice(&bytes[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(raw) as f64
                } else {
                    <$t>::from_le_bytes(raw) as f64
                }
            }};
        }
        match self {
            ScalarType::I8 => bytes[0] as i8 as f64,
            ScalarType::U8 => bytes[0] as f64,
            ScalarType::I16 => num!(i16, 2),
            ScalarType::U16 => num!(u16, 2),
            ScalarType::I32 => num!(i32, 4),
            ScalarType::U32 => num!(u32, 4),
            ScalarType::F32 => num!(f32, 4),
            ScalarType::F64 => num!(f64, 8),
        }
    }
}

/// A property's type: one scalar, or a list with its count and item types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PropertyKind {
    Scalar(ScalarType),
    List { count: ScalarType, item: ScalarType },
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PropertyDef {
    pub name: String,
    pub kind: PropertyKind,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ElementDef {
    pub name: String,
    pub count: u64,
    pub properties: Vec<PropertyDef>,
}

impl ElementDef {
    /// Bytes per row when no property is a list.
    fn fixed_row_size(&self) -> Option<usize> {
        self.properties
            .iter()
            .try_fold(0usize, |acc, p| match p.kind {
                PropertyKind::Scalar(t) => Some(acc + t.size()),
                PropertyKind::List { .. } => None,
            })
    }

    /// The fewest bytes a binary row can take (every list empty).
    fn min_binary_row_size(&self) -> u64 {
        self.properties
            .iter()
            .map(|p| match p.kind {
                PropertyKind::Scalar(t) => t.size() as u64,
                PropertyKind::List { count, .. } => count.size() as u64,
            })
            .sum()
    }

    fn property(&self, name: &str) -> Option<&PropertyDef> {
        self.properties.iter().find(|p| p.name == name)
    }
}

/// Everything the header says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlyHeader {
    pub encoding: Encoding,
    pub comments: Vec<String>,
    pub obj_info: Vec<String>,
    pub elements: Vec<ElementDef>,
    /// Length of the header in bytes, `end_header` line included.
    pub header_bytes: u64,
}

impl PlyHeader {
    pub fn element(&self, name: &str) -> Option<&ElementDef> {
        self.elements.iter().find(|e| e.name == name)
    }
}

/// Coordinate precision on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CoordinateType {
    #[default]
    F32,
    F64,
}

/// A decoded PLY file.
#[derive(Debug, Clone, PartialEq)]
pub struct Ply {
    pub header: PlyHeader,
    /// The `vertex` element with the attributes we use.
    pub cloud: PointCloud,
    /// The `face` element, polygons fan-triangulated.
    pub triangles: Vec<[u32; 3]>,
    /// Polygons in the `face` element before triangulation.
    pub face_count: u64,
    /// The precision that keeps these coordinates exact when written back.
    pub coordinate_type: CoordinateType,
    /// The vertex element has x and y but no z (2-D data); z was read as 0.
    pub missing_z: bool,
    /// Non-blank bytes after the last declared row, ignored. Non-zero means
    /// the header's counts and the body disagree: worth a warning.
    pub trailing_bytes: u64,
}

/// How to write a PLY file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlyWriteOptions {
    pub encoding: Encoding,
    pub coordinate_type: CoordinateType,
    pub comments: Vec<String>,
    /// Extra per-vertex `int` properties written after the standard ones
    /// (e.g. `region` on a damage cloud): name and one value per vertex.
    pub extra_int_properties: Vec<(String, Vec<i32>)>,
}

impl Default for PlyWriteOptions {
    fn default() -> Self {
        PlyWriteOptions {
            encoding: Encoding::BinaryLittleEndian,
            coordinate_type: CoordinateType::F32,
            comments: vec!["written by mendcell".to_owned()],
            extra_int_properties: Vec::new(),
        }
    }
}

// ---------------------------------------------------------------- reading

/// Where each vertex property goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    X,
    Y,
    Z,
    Nx,
    Ny,
    Nz,
    Red,
    Green,
    Blue,
    Alpha,
    Confidence,
    Skip,
}

const TARGET_SLOTS: usize = 11;

impl Target {
    fn slot(self) -> usize {
        self as usize
    }
}

/// Which attributes the vertex element carries and where each property goes.
struct VertexPlan {
    targets: Vec<Target>,
    types: Vec<PropertyKind>,
    has_normals: bool,
    has_colors: bool,
    has_alpha: bool,
    has_confidence: bool,
    missing_z: bool,
    color_float: [bool; 4],
}

impl VertexPlan {
    fn new(element: &ElementDef, source: &str) -> Result<VertexPlan, ReadError> {
        let find = |names: &[&str]| -> Option<usize> {
            element
                .properties
                .iter()
                .position(|p| names.contains(&p.name.as_str()))
        };
        let scalar_at = |index: Option<usize>| -> Result<Option<usize>, ReadError> {
            match index {
                Some(i) => match element.properties[i].kind {
                    PropertyKind::Scalar(_) => Ok(Some(i)),
                    PropertyKind::List { .. } => Err(ReadError::new(
                        source,
                        Location::File,
                        ReadErrorKind::Malformed(format!(
                            "vertex property '{}' is a list; it must be a single number",
                            element.properties[i].name
                        )),
                    )),
                },
                None => Ok(None),
            }
        };
        let x = scalar_at(find(&["x"]))?;
        let y = scalar_at(find(&["y"]))?;
        let z = scalar_at(find(&["z"]))?;
        let (Some(x), Some(y)) = (x, y) else {
            return Err(ReadError::new(
                source,
                Location::File,
                ReadErrorKind::Malformed(
                    "the vertex element has no x or no y property; this is not point data".into(),
                ),
            ));
        };
        let normals = [
            scalar_at(find(&["nx", "normal_x"]))?,
            scalar_at(find(&["ny", "normal_y"]))?,
            scalar_at(find(&["nz", "normal_z"]))?,
        ];
        let colors = [
            scalar_at(find(&["red", "r", "diffuse_red"]))?,
            scalar_at(find(&["green", "g", "diffuse_green"]))?,
            scalar_at(find(&["blue", "b", "diffuse_blue"]))?,
        ];
        let alpha = scalar_at(find(&["alpha", "a", "diffuse_alpha"]))?;
        let confidence = scalar_at(find(&["confidence", "quality"]))?;

        let mut targets = vec![Target::Skip; element.properties.len()];
        targets[x] = Target::X;
        targets[y] = Target::Y;
        if let Some(z) = z {
            targets[z] = Target::Z;
        }
        let has_normals = normals.iter().all(Option::is_some);
        if let [Some(nx), Some(ny), Some(nz)] = normals {
            targets[nx] = Target::Nx;
            targets[ny] = Target::Ny;
            targets[nz] = Target::Nz;
        }
        let has_colors = colors.iter().all(Option::is_some);
        let mut color_float = [false; 4];
        let is_float = |i: usize| {
            matches!(
                element.properties[i].kind,
                PropertyKind::Scalar(ScalarType::F32 | ScalarType::F64)
            )
        };
        if let [Some(r), Some(g), Some(b)] = colors {
            targets[r] = Target::Red;
            targets[g] = Target::Green;
            targets[b] = Target::Blue;
            color_float[0] = is_float(r);
            color_float[1] = is_float(g);
            color_float[2] = is_float(b);
        }
        let has_alpha = has_colors && alpha.is_some();
        if let (true, Some(a)) = (has_alpha, alpha) {
            targets[a] = Target::Alpha;
            color_float[3] = is_float(a);
        }
        if let Some(c) = confidence {
            targets[c] = Target::Confidence;
        }
        Ok(VertexPlan {
            targets,
            types: element.properties.iter().map(|p| p.kind).collect(),
            has_normals,
            has_colors,
            has_alpha,
            has_confidence: confidence.is_some(),
            missing_z: z.is_none(),
            color_float,
        })
    }
}

/// Accumulates decoded vertices.
struct VertexSink {
    plan_has: (bool, bool, bool, bool),
    color_float: [bool; 4],
    cloud: PointCloud,
}

impl VertexSink {
    fn new(plan: &VertexPlan, reserve: usize) -> Self {
        let cloud = PointCloud {
            points: Vec::with_capacity(reserve),
            normals: plan.has_normals.then(|| Vec::with_capacity(reserve)),
            colors: plan.has_colors.then(|| Vec::with_capacity(reserve)),
            alpha: plan.has_alpha.then(|| Vec::with_capacity(reserve)),
            confidence: plan.has_confidence.then(|| Vec::with_capacity(reserve)),
        };
        VertexSink {
            plan_has: (
                plan.has_normals,
                plan.has_colors,
                plan.has_alpha,
                plan.has_confidence,
            ),
            color_float: plan.color_float,
            cloud,
        }
    }

    fn color_byte(value: f64, is_float: bool) -> u8 {
        // Float colours are 0..1 by convention; integer colours 0..255.
        let v = if is_float { value * 255.0 } else { value };
        if v.is_nan() {
            0
        } else {
            v.round().clamp(0.0, 255.0) as u8
        }
    }

    /// Stores one vertex; returns the name of a non-finite coordinate if any.
    #[inline(always)]
    fn push(&mut self, slots: &[f64; TARGET_SLOTS]) -> Result<(), &'static str> {
        const NAMES: [&str; 6] = ["x", "y", "z", "nx", "ny", "nz"];
        let check = if self.plan_has.0 { 6 } else { 3 };
        for (i, name) in NAMES.iter().enumerate().take(check) {
            if !slots[i].is_finite() {
                return Err(name);
            }
        }
        self.cloud
            .points
            .push(Point3::new(slots[0], slots[1], slots[2]));
        if let Some(n) = &mut self.cloud.normals {
            n.push(Vector3::new(slots[3], slots[4], slots[5]));
        }
        if let Some(c) = &mut self.cloud.colors {
            c.push([
                Self::color_byte(slots[6], self.color_float[0]),
                Self::color_byte(slots[7], self.color_float[1]),
                Self::color_byte(slots[8], self.color_float[2]),
            ]);
        }
        if let Some(a) = &mut self.cloud.alpha {
            a.push(Self::color_byte(slots[9], self.color_float[3]));
        }
        if let Some(q) = &mut self.cloud.confidence {
            q.push(slots[10] as f32);
        }
        Ok(())
    }
}

/// A byte reader that knows its offset in the file, for error locations.
struct Cursor<R> {
    inner: BufReader<R>,
    offset: u64,
    line: u64,
    source: String,
    size: Option<u64>,
}

impl<R: Read> Cursor<R> {
    fn err(&self, location: Location, kind: ReadErrorKind) -> ReadError {
        ReadError::new(&self.source, location, kind)
    }

    fn read_exact(&mut self, buf: &mut [u8], what: &dyn Fn() -> String) -> Result<(), ReadError> {
        match self.inner.read_exact(buf) {
            Ok(()) => {
                self.offset += buf.len() as u64;
                Ok(())
            }
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Err(self.err(
                Location::Byte(self.offset),
                ReadErrorKind::Truncated(what()),
            )),
            Err(e) => Err(self.err(Location::Byte(self.offset), ReadErrorKind::Io(e))),
        }
    }

    /// One line without its LF (and CR); `None` at end of file.
    fn read_line(&mut self, limit: u64, buf: &mut Vec<u8>) -> Result<Option<()>, ReadError> {
        buf.clear();
        let n = (&mut self.inner)
            .take(limit)
            .read_until(b'\n', buf)
            .map_err(|e| self.err(Location::Line(self.line + 1), ReadErrorKind::Io(e)))?;
        if n == 0 {
            return Ok(None);
        }
        self.offset += n as u64;
        self.line += 1;
        if buf.last() == Some(&b'\n') {
            buf.pop();
        } else if n as u64 == limit {
            return Err(self.err(
                Location::Line(self.line),
                ReadErrorKind::ImplausibleSize(format!(
                    "line longer than {limit} bytes; this is not a PLY header"
                )),
            ));
        }
        if buf.last() == Some(&b'\r') {
            buf.pop();
        }
        Ok(Some(()))
    }

    /// Bytes left after the current offset, when the size is known.
    fn remaining(&self) -> Option<u64> {
        self.size.map(|s| s.saturating_sub(self.offset))
    }
}

fn parse_header<R: Read>(cur: &mut Cursor<R>) -> Result<PlyHeader, ReadError> {
    let malformed = |cur: &Cursor<R>, msg: String| {
        cur.err(Location::Line(cur.line), ReadErrorKind::Malformed(msg))
    };
    let mut line = Vec::new();
    let mut encoding = None;
    let mut comments = Vec::new();
    let mut obj_info = Vec::new();
    let mut elements: Vec<ElementDef> = Vec::new();
    loop {
        let limit = MAX_HEADER_BYTES.saturating_sub(cur.offset).max(1);
        if cur.offset >= MAX_HEADER_BYTES {
            return Err(cur.err(
                Location::Byte(cur.offset),
                ReadErrorKind::ImplausibleSize(format!(
                    "no end_header within the first {MAX_HEADER_BYTES} bytes"
                )),
            ));
        }
        if cur.read_line(limit, &mut line)?.is_none() {
            if cur.line == 0 {
                return Err(cur.err(Location::File, ReadErrorKind::EmptyFile));
            }
            return Err(cur.err(
                Location::Line(cur.line),
                ReadErrorKind::Truncated("the header has no end_header line".into()),
            ));
        }
        let text = match std::str::from_utf8(&line) {
            Ok(t) => t,
            Err(e) => {
                return Err(cur.err(
                    Location::Line(cur.line),
                    ReadErrorKind::NotText(format!(
                        "header line has a non-UTF-8 byte at column {}",
                        e.valid_up_to() + 1
                    )),
                ))
            }
        };
        if text.contains('\0') {
            return Err(cur.err(
                Location::Line(cur.line),
                ReadErrorKind::NotText("header line contains a NUL byte".into()),
            ));
        }
        if cur.line == 1 {
            if text.trim_end() != "ply" {
                return Err(malformed(
                    cur,
                    "the first line must be 'ply'; this is not a PLY file".into(),
                ));
            }
            continue;
        }
        let mut words = text.split_ascii_whitespace();
        let keyword = words.next().unwrap_or("");
        match keyword {
            "" => continue,
            "comment" => comments.push(rest_after(text, "comment")),
            "obj_info" => obj_info.push(rest_after(text, "obj_info")),
            "format" => {
                if encoding.is_some() {
                    return Err(malformed(cur, "a second format line".into()));
                }
                let kind = words.next().unwrap_or("");
                let version = words.next();
                encoding = Some(match kind {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::BinaryLittleEndian,
                    "binary_big_endian" => Encoding::BinaryBigEndian,
                    other => {
                        return Err(malformed(
                            cur,
                            format!("unknown format '{other}'; expected ascii, binary_little_endian or binary_big_endian"),
                        ))
                    }
                });
                match version {
                    Some("1.0") | Some("1") => {}
                    Some(v) => {
                        return Err(malformed(
                            cur,
                            format!("unsupported PLY version '{v}'; only 1.0 exists"),
                        ))
                    }
                    None => {
                        return Err(malformed(
                            cur,
                            "the format line has no version (expected '1.0')".into(),
                        ))
                    }
                }
                if words.next().is_some() {
                    return Err(malformed(cur, "extra words on the format line".into()));
                }
            }
            "element" => {
                if encoding.is_none() {
                    return Err(malformed(cur, "element before the format line".into()));
                }
                let (Some(name), Some(count), None) = (words.next(), words.next(), words.next())
                else {
                    return Err(malformed(cur, "expected 'element <name> <count>'".into()));
                };
                let count: u64 = count.parse().map_err(|_| {
                    malformed(
                        cur,
                        format!("element '{name}' count '{count}' is not a non-negative integer"),
                    )
                })?;
                if elements.iter().any(|e| e.name == name) {
                    return Err(malformed(
                        cur,
                        format!("element '{name}' is declared twice"),
                    ));
                }
                elements.push(ElementDef {
                    name: name.to_owned(),
                    count,
                    properties: Vec::new(),
                });
            }
            "property" => {
                let Some(element) = elements.last_mut() else {
                    return Err(malformed(cur, "property before any element".into()));
                };
                let first = words.next().unwrap_or("");
                let (kind, name) = if first == "list" {
                    let (Some(count), Some(item), Some(name)) =
                        (words.next(), words.next(), words.next())
                    else {
                        return Err(malformed(
                            cur,
                            "expected 'property list <count type> <item type> <name>'".into(),
                        ));
                    };
                    let Some(count_ty) = ScalarType::parse(count) else {
                        return Err(malformed(cur, format!("unknown list count type '{count}'")));
                    };
                    if !count_ty.is_integer() {
                        return Err(malformed(
                            cur,
                            format!("list count type '{count}' must be an integer type"),
                        ));
                    }
                    let Some(item_ty) = ScalarType::parse(item) else {
                        return Err(malformed(cur, format!("unknown list item type '{item}'")));
                    };
                    (
                        PropertyKind::List {
                            count: count_ty,
                            item: item_ty,
                        },
                        name,
                    )
                } else {
                    let Some(name) = words.next() else {
                        return Err(malformed(cur, "expected 'property <type> <name>'".into()));
                    };
                    let Some(ty) = ScalarType::parse(first) else {
                        return Err(malformed(cur, format!("unknown property type '{first}'")));
                    };
                    (PropertyKind::Scalar(ty), name)
                };
                if words.next().is_some() {
                    return Err(malformed(cur, "extra words after the property name".into()));
                }
                if element.property(name).is_some() {
                    return Err(malformed(
                        cur,
                        format!(
                            "property '{name}' appears twice in element '{}'",
                            element.name
                        ),
                    ));
                }
                element.properties.push(PropertyDef {
                    name: name.to_owned(),
                    kind,
                });
            }
            "end_header" => break,
            other => return Err(malformed(cur, format!("unknown header keyword '{other}'"))),
        }
    }
    let Some(encoding) = encoding else {
        return Err(cur.err(
            Location::Line(cur.line),
            ReadErrorKind::Malformed("the header has no format line".into()),
        ));
    };
    for e in &elements {
        if e.properties.is_empty() && e.count > 0 {
            return Err(cur.err(
                Location::File,
                ReadErrorKind::Malformed(format!(
                    "element '{}' has {} rows but no properties",
                    e.name, e.count
                )),
            ));
        }
    }
    Ok(PlyHeader {
        encoding,
        comments,
        obj_info,
        elements,
        header_bytes: cur.offset,
    })
}

fn rest_after(text: &str, keyword: &str) -> String {
    text.trim_start()
        .strip_prefix(keyword)
        .unwrap_or("")
        .strip_prefix([' ', '\t'])
        .unwrap_or("")
        .to_owned()
}

/// Rejects counts the file cannot hold before anything is allocated.
fn check_claims<R: Read>(cur: &Cursor<R>, header: &PlyHeader) -> Result<(), ReadError> {
    let Some(remaining) = cur.remaining() else {
        return Ok(());
    };
    let mut needed: u64 = 0;
    for e in &header.elements {
        let row = match header.encoding {
            // The shortest ascii row is one digit and a line end.
            Encoding::Ascii => 1,
            _ => e.min_binary_row_size(),
        };
        needed = needed.saturating_add(e.count.saturating_mul(row));
    }
    // The last ascii row may lack its line end.
    let needed_with_slack = if header.encoding == Encoding::Ascii {
        needed.saturating_sub(1)
    } else {
        needed
    };
    if needed_with_slack > remaining {
        let claims: Vec<String> = header
            .elements
            .iter()
            .map(|e| format!("{} {}", e.count, e.name))
            .collect();
        return Err(cur.err(
            Location::Byte(cur.offset),
            ReadErrorKind::ImplausibleSize(format!(
                "the header declares {} which need at least {needed} bytes, but only {remaining} bytes follow the header; the file is truncated or its counts are wrong",
                claims.join(", ")
            )),
        ));
    }
    Ok(())
}

/// Reads a PLY file from disk.
pub fn read_ply_file(path: &std::path::Path) -> Result<Ply, ReadError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path)
        .map_err(|e| ReadError::new(&name, Location::File, ReadErrorKind::Io(e)))?;
    let size = file
        .metadata()
        .map_err(|e| ReadError::new(&name, Location::File, ReadErrorKind::Io(e)))?
        .len();
    read_ply(file, Some(size), &name)
}

/// Reads a PLY file from any byte source. `size`, when known, lets the reader
/// reject impossible header counts before allocating; `source_name` names the
/// input in errors.
pub fn read_ply<R: Read>(
    reader: R,
    size: Option<u64>,
    source_name: &str,
) -> Result<Ply, ReadError> {
    let mut cur = Cursor {
        inner: BufReader::with_capacity(
            CHUNK_BYTES.min(size.unwrap_or(u64::MAX) as usize).max(64),
            reader,
        ),
        offset: 0,
        line: 0,
        source: source_name.to_owned(),
        size,
    };
    let header = parse_header(&mut cur)?;
    check_claims(&cur, &header)?;

    let vertex_element = header.element("vertex");
    let plan = vertex_element
        .map(|e| VertexPlan::new(e, source_name))
        .transpose()?;
    let vertex_count = vertex_element.map_or(0, |e| e.count);
    let mut body = Body {
        header: &header,
        plan: plan.as_ref(),
        vertex_count,
        vertices: None,
        triangles: Vec::new(),
        face_count: 0,
        trailing_bytes: 0,
    };
    match header.encoding {
        Encoding::Ascii => body.read_ascii(&mut cur)?,
        Encoding::BinaryLittleEndian => body.read_binary(&mut cur, false)?,
        Encoding::BinaryBigEndian => body.read_binary(&mut cur, true)?,
    }
    let cloud = body.vertices.take().map(|s| s.cloud).unwrap_or_default();
    let triangles = std::mem::take(&mut body.triangles);
    let face_count = body.face_count;
    let trailing_bytes = body.trailing_bytes;

    // Double precision on write when any coordinate or normal needs it to
    // stay exact (doubles, and 32-bit integers beyond f32's 24-bit mantissa).
    let needs_f64 = vertex_element.is_some_and(|e| {
        e.properties.iter().any(|p| {
            [
                "x", "y", "z", "nx", "ny", "nz", "normal_x", "normal_y", "normal_z",
            ]
            .contains(&p.name.as_str())
                && matches!(
                    p.kind,
                    PropertyKind::Scalar(ScalarType::F64 | ScalarType::I32 | ScalarType::U32)
                )
        })
    });
    let coordinate_type = if needs_f64 {
        CoordinateType::F64
    } else {
        CoordinateType::F32
    };
    let missing_z = plan.as_ref().is_some_and(|p| p.missing_z);
    Ok(Ply {
        header,
        cloud,
        triangles,
        face_count,
        coordinate_type,
        missing_z,
        trailing_bytes,
    })
}

/// Decoding state for the body.
struct Body<'h> {
    header: &'h PlyHeader,
    plan: Option<&'h VertexPlan>,
    vertex_count: u64,
    vertices: Option<VertexSink>,
    triangles: Vec<[u32; 3]>,
    face_count: u64,
    trailing_bytes: u64,
}

/// The list property holding a face's vertex indices.
fn face_index_property(element: &ElementDef) -> Option<usize> {
    element.properties.iter().position(|p| {
        matches!(p.kind, PropertyKind::List { .. })
            && (p.name == "vertex_indices" || p.name == "vertex_index")
    })
}

impl Body<'_> {
    /// Capacity to reserve: never more than the remaining bytes could hold.
    fn reserve_for<R: Read>(cur: &Cursor<R>, count: u64, min_row: u64) -> usize {
        let bound = cur.remaining().map_or(1 << 16, |r| r / min_row.max(1));
        count.min(bound).min(usize::MAX as u64) as usize
    }

    /// Fan-triangulates one polygon and validates its indices.
    fn push_face(&mut self, indices: &[f64], face: u64) -> Result<(), String> {
        if indices.len() < 3 {
            return Err(format!(
                "face {face} has {} vertex indices; a face needs at least 3",
                indices.len()
            ));
        }
        let mut idx = Vec::with_capacity(indices.len());
        for &v in indices {
            if v < 0.0 || v >= self.vertex_count as f64 || v.fract() != 0.0 {
                return Err(format!(
                    "face {face} refers to vertex {v}, but there are only {} vertices",
                    self.vertex_count
                ));
            }
            idx.push(v as u32);
        }
        for k in 1..idx.len() - 1 {
            self.triangles.push([idx[0], idx[k], idx[k + 1]]);
        }
        self.face_count += 1;
        Ok(())
    }

    fn read_binary<R: Read>(
        &mut self,
        cur: &mut Cursor<R>,
        big_endian: bool,
    ) -> Result<(), ReadError> {
        let header = self.header;
        for element in &header.elements {
            let is_vertex = element.name == "vertex";
            let is_face = element.name == "face";
            let face_prop = if is_face {
                face_index_property(element)
            } else {
                None
            };
            if is_vertex {
                let reserve = Self::reserve_for(cur, element.count, element.min_binary_row_size());
                self.vertices = self.plan.map(|p| VertexSink::new(p, reserve));
            } else if face_prop.is_some() {
                let reserve = Self::reserve_for(cur, element.count, element.min_binary_row_size());
                self.triangles.reserve(reserve);
            }
            match (element.fixed_row_size(), is_vertex) {
                (Some(row), true) => self.read_fixed_vertices(cur, element, row, big_endian)?,
                (Some(row), false) => skip_bytes(cur, element, row)?,
                (None, _) => self.read_variable_rows(cur, element, face_prop, big_endian)?,
            }
        }
        // Bytes after the last element are not ours to interpret (ply-rs and
        // trimesh ignore them too); count them so `inspect` can warn.
        self.trailing_bytes = std::io::copy(&mut cur.inner, &mut std::io::sink())
            .map_err(|e| cur.err(Location::Byte(cur.offset), ReadErrorKind::Io(e)))?;
        Ok(())
    }

    /// The fast path: fixed-size vertex records decoded from large chunks.
    fn read_fixed_vertices<R: Read>(
        &mut self,
        cur: &mut Cursor<R>,
        element: &ElementDef,
        row: usize,
        big_endian: bool,
    ) -> Result<(), ReadError> {
        let (Some(plan), Some(sink)) = (self.plan, self.vertices.as_mut()) else {
            return Ok(());
        };
        let layout: Vec<(usize, ScalarType, usize)> = {
            let mut offset = 0;
            let mut v = Vec::new();
            for (target, kind) in plan.targets.iter().zip(&plan.types) {
                if let PropertyKind::Scalar(t) = *kind {
                    if *target != Target::Skip {
                        v.push((offset, t, target.slot()));
                    }
                    offset += t.size();
                }
            }
            v
        };
        let rows_per_chunk = (CHUNK_BYTES / row.max(1)).max(1);
        let mut buf = vec![
            0u8;
            rows_per_chunk
                .saturating_mul(row)
                .min((element.count as usize).saturating_mul(row),)
        ];
        let mut done: u64 = 0;
        while done < element.count {
            let rows = (element.count - done).min(rows_per_chunk as u64) as usize;
            let chunk = &mut buf[..rows * row];
            let chunk_start = cur.offset;
            cur.read_exact(chunk, &|| {
                format!(
                    "the header declares {} vertices of {row} bytes; the data stops inside vertex {}",
                    element.count,
                    done
                )
            })?;
            let mut slots = [0.0f64; TARGET_SLOTS];
            for (r, record) in chunk.chunks_exact(row).enumerate() {
                for &(offset, ty, slot) in &layout {
                    slots[slot] = ty.decode(&record[offset..], big_endian);
                }
                if let Err(name) = sink.push(&slots) {
                    let index = done + r as u64;
                    return Err(cur.err(
                        Location::Byte(chunk_start + (r * row) as u64),
                        ReadErrorKind::NonFinite(format!("vertex {index} coordinate {name}")),
                    ));
                }
            }
            done += rows as u64;
        }
        Ok(())
    }

    /// Rows with lists: property by property.
    fn read_variable_rows<R: Read>(
        &mut self,
        cur: &mut Cursor<R>,
        element: &ElementDef,
        face_prop: Option<usize>,
        big_endian: bool,
    ) -> Result<(), ReadError> {
        let is_vertex = element.name == "vertex";
        let mut scratch = [0u8; 8];
        let mut list = Vec::new();
        let mut slots = [0.0f64; TARGET_SLOTS];
        for row in 0..element.count {
            let row_start = cur.offset;
            for (p, prop) in element.properties.iter().enumerate() {
                let what = || {
                    format!(
                        "the data stops inside {} {row} of {} (property '{}')",
                        element.name, element.count, prop.name
                    )
                };
                match prop.kind {
                    PropertyKind::Scalar(t) => {
                        cur.read_exact(&mut scratch[..t.size()], &what)?;
                        if is_vertex {
                            if let Some(plan) = self.plan {
                                let target = plan.targets[p];
                                if target != Target::Skip {
                                    slots[target.slot()] = t.decode(&scratch, big_endian);
                                }
                            }
                        }
                    }
                    PropertyKind::List { count, item } => {
                        let at = cur.offset;
                        cur.read_exact(&mut scratch[..count.size()], &what)?;
                        let n = count.decode(&scratch, big_endian);
                        if n < 0.0 {
                            return Err(cur.err(
                                Location::Byte(at),
                                ReadErrorKind::Malformed(format!(
                                    "{} {row}: list '{}' has a negative length {n}",
                                    element.name, prop.name
                                )),
                            ));
                        }
                        let n = n as u64;
                        if let Some(rem) = cur.remaining() {
                            if n.saturating_mul(item.size() as u64) > rem {
                                return Err(cur.err(
                                    Location::Byte(at),
                                    ReadErrorKind::Truncated(format!(
                                        "{} {row}: list '{}' claims {n} items but only {rem} bytes remain",
                                        element.name, prop.name
                                    )),
                                ));
                            }
                        }
                        let keep = face_prop == Some(p);
                        list.clear();
                        for _ in 0..n {
                            cur.read_exact(&mut scratch[..item.size()], &what)?;
                            if keep {
                                list.push(item.decode(&scratch, big_endian));
                            }
                        }
                        if keep {
                            if let Err(msg) = self.push_face(&list, row) {
                                return Err(cur
                                    .err(Location::Byte(row_start), ReadErrorKind::BadIndex(msg)));
                            }
                        }
                    }
                }
            }
            if is_vertex {
                if let Some(sink) = self.vertices.as_mut() {
                    if let Err(name) = sink.push(&slots) {
                        return Err(cur.err(
                            Location::Byte(row_start),
                            ReadErrorKind::NonFinite(format!("vertex {row} coordinate {name}")),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    fn read_ascii<R: Read>(&mut self, cur: &mut Cursor<R>) -> Result<(), ReadError> {
        let header = self.header;
        let mut line = Vec::new();
        let mut list = Vec::new();
        let mut slots = [0.0f64; TARGET_SLOTS];
        // No line of a body is longer than this; stops a binary blob read as text.
        const MAX_LINE: u64 = 1 << 24;
        for element in &header.elements {
            let is_vertex = element.name == "vertex";
            let face_prop = if element.name == "face" {
                face_index_property(element)
            } else {
                None
            };
            if is_vertex {
                let reserve = Self::reserve_for(cur, element.count, 2);
                self.vertices = self.plan.map(|p| VertexSink::new(p, reserve));
            }
            // Trailing list properties may be absent on a line (they are then
            // empty): Blender wrote such files (assimp issue 623).
            let optional_from = element
                .properties
                .iter()
                .rposition(|p| !matches!(p.kind, PropertyKind::List { .. }))
                .map_or(0, |i| i + 1);
            for row in 0..element.count {
                // Blank lines between rows carry nothing; skip them.
                let text = loop {
                    if cur.read_line(MAX_LINE, &mut line)?.is_none() {
                        return Err(cur.err(
                            Location::Line(cur.line),
                            ReadErrorKind::Truncated(format!(
                                "the header declares {} {} rows; the file ends after {row}",
                                element.count, element.name
                            )),
                        ));
                    }
                    let text = std::str::from_utf8(&line).map_err(|e| {
                        cur.err(
                            Location::Line(cur.line),
                            ReadErrorKind::NotText(format!(
                                "byte {} of this line is not UTF-8 in an ascii PLY body",
                                e.valid_up_to() + 1
                            )),
                        )
                    })?;
                    if !text.trim().is_empty() {
                        break text;
                    }
                };
                let line_no = cur.line;
                let at = |msg: String| {
                    ReadError::new(
                        &cur.source,
                        Location::Line(line_no),
                        ReadErrorKind::Malformed(msg),
                    )
                };
                let mut tokens = text.split_ascii_whitespace();
                for (p, prop) in element.properties.iter().enumerate() {
                    match prop.kind {
                        PropertyKind::Scalar(t) => {
                            let Some(tok) = tokens.next() else {
                                return Err(at(format!(
                                    "{} {row}: missing value for property '{}' ({} expected on this line)",
                                    element.name, prop.name, element.properties.len()
                                )));
                            };
                            let v = parse_ascii_value(tok, t).map_err(|m| {
                                at(format!(
                                    "{} {row} property '{}': {m}",
                                    element.name, prop.name
                                ))
                            })?;
                            if is_vertex {
                                if let Some(plan) = self.plan {
                                    let target = plan.targets[p];
                                    if target != Target::Skip {
                                        slots[target.slot()] = v;
                                    }
                                }
                            }
                        }
                        PropertyKind::List { count, item } => {
                            let Some(tok) = tokens.next() else {
                                if p >= optional_from {
                                    if face_prop == Some(p) {
                                        return Err(at(format!(
                                            "{} {row}: missing vertex index list",
                                            element.name
                                        )));
                                    }
                                    continue;
                                }
                                return Err(at(format!(
                                    "{} {row}: missing length of list '{}'",
                                    element.name, prop.name
                                )));
                            };
                            let n = parse_ascii_value(tok, count).map_err(|m| {
                                at(format!(
                                    "{} {row} list '{}' length: {m}",
                                    element.name, prop.name
                                ))
                            })?;
                            if n < 0.0 {
                                return Err(at(format!(
                                    "{} {row}: list '{}' has a negative length",
                                    element.name, prop.name
                                )));
                            }
                            list.clear();
                            for k in 0..n as u64 {
                                let Some(tok) = tokens.next() else {
                                    return Err(at(format!(
                                        "{} {row}: list '{}' declares {n} items but the line has only {k}",
                                        element.name, prop.name
                                    )));
                                };
                                let v = parse_ascii_value(tok, item).map_err(|m| {
                                    at(format!(
                                        "{} {row} list '{}' item {k}: {m}",
                                        element.name, prop.name
                                    ))
                                })?;
                                if face_prop == Some(p) {
                                    list.push(v);
                                }
                            }
                            if face_prop == Some(p) {
                                self.push_face(&list, row).map_err(|m| {
                                    ReadError::new(
                                        &cur.source,
                                        Location::Line(line_no),
                                        ReadErrorKind::BadIndex(m),
                                    )
                                })?;
                            }
                        }
                    }
                }
                if tokens.next().is_some() {
                    return Err(at(format!(
                        "{} {row}: more values on the line than the header declares",
                        element.name
                    )));
                }
                if is_vertex {
                    if let Some(sink) = self.vertices.as_mut() {
                        if let Err(name) = sink.push(&slots) {
                            return Err(ReadError::new(
                                &cur.source,
                                Location::Line(line_no),
                                ReadErrorKind::NonFinite(format!("vertex {row} coordinate {name}")),
                            ));
                        }
                    }
                }
            }
        }
        // Rows beyond the declared counts are ignored, as ply-rs and trimesh
        // do (their test files have them), but counted so `inspect` can warn.
        while cur.read_line(MAX_LINE, &mut line)?.is_some() {
            if !line.iter().all(|b| b.is_ascii_whitespace()) {
                self.trailing_bytes += line.len() as u64;
            }
        }
        Ok(())
    }
}

fn parse_ascii_value(tok: &str, ty: ScalarType) -> Result<f64, String> {
    if ty.is_integer() {
        let v: i64 = tok
            .parse()
            .map_err(|_| format!("'{tok}' is not an integer ({} expected)", ty.name()))?;
        let (lo, hi) = ty.int_range();
        if v < lo || v > hi {
            return Err(format!("{v} is out of range for {}", ty.name()));
        }
        Ok(v as f64)
    } else if ty == ScalarType::F32 {
        // Parse as f32 so ascii and binary files of one mesh decode identically.
        tok.parse::<f32>()
            .map(f64::from)
            .map_err(|_| format!("'{tok}' is not a number"))
    } else {
        tok.parse::<f64>()
            .map_err(|_| format!("'{tok}' is not a number"))
    }
}

fn skip_bytes<R: Read>(
    cur: &mut Cursor<R>,
    element: &ElementDef,
    row: usize,
) -> Result<(), ReadError> {
    let total = element.count.saturating_mul(row as u64);
    let copied = std::io::copy(&mut (&mut cur.inner).take(total), &mut std::io::sink())
        .map_err(|e| cur.err(Location::Byte(cur.offset), ReadErrorKind::Io(e)))?;
    cur.offset += copied;
    if copied < total {
        return Err(cur.err(
            Location::Byte(cur.offset),
            ReadErrorKind::Truncated(format!(
                "element '{}' needs {total} bytes; the file ends after {copied}",
                element.name
            )),
        ));
    }
    Ok(())
}

// ---------------------------------------------------------------- writing

/// Writes a PLY file to disk (through a buffered writer).
pub fn write_ply_file(
    path: &std::path::Path,
    cloud: &PointCloud,
    triangles: &[[u32; 3]],
    options: &PlyWriteOptions,
) -> Result<(), WriteError> {
    let target = path.display().to_string();
    let file = std::fs::File::create(path).map_err(|source| WriteError::Io {
        target: target.clone(),
        source,
    })?;
    let mut w = std::io::BufWriter::with_capacity(CHUNK_BYTES, file);
    write_ply(&mut w, cloud, triangles, options, &target)?;
    w.flush()
        .map_err(|source| WriteError::Io { target, source })
}

/// Writes `cloud` (and `triangles`, when not empty, as the face element).
pub fn write_ply<W: Write>(
    mut w: W,
    cloud: &PointCloud,
    triangles: &[[u32; 3]],
    options: &PlyWriteOptions,
    target: &str,
) -> Result<(), WriteError> {
    let invalid = |reason: String| WriteError::Invalid {
        target: target.to_owned(),
        reason,
    };
    cloud.validate().map_err(|e| invalid(e.to_string()))?;
    let n = cloud.len();
    if n > i32::MAX as usize {
        return Err(invalid(format!("{n} vertices do not fit PLY int indices")));
    }
    for (name, values) in &options.extra_int_properties {
        if values.len() != n {
            return Err(invalid(format!(
                "extra property '{name}' has {} values for {n} vertices",
                values.len()
            )));
        }
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(invalid(format!(
                "extra property name '{name}' must be letters, digits or '_'"
            )));
        }
    }
    if let Some(bad) = triangles.iter().flatten().find(|&&i| i as usize >= n) {
        return Err(invalid(format!("a triangle refers to vertex {bad} of {n}")));
    }
    if options.coordinate_type == CoordinateType::F32 {
        let too_big = |v: f64| !(v as f32).is_finite();
        let bad_point = cloud
            .points
            .iter()
            .position(|p| p.iter().any(|&v| too_big(v)));
        let bad_normal = cloud
            .normals
            .as_ref()
            .and_then(|n| n.iter().position(|v| v.iter().any(|&c| too_big(c))));
        if let Some(i) = bad_point.or(bad_normal) {
            return Err(invalid(format!(
                "point {i} does not fit a float (f32) coordinate; write with double coordinates"
            )));
        }
    }
    let io = |source: std::io::Error| WriteError::Io {
        target: target.to_owned(),
        source,
    };
    let coord = match options.coordinate_type {
        CoordinateType::F32 => "float",
        CoordinateType::F64 => "double",
    };
    let mut head = String::new();
    head.push_str("ply\n");
    head.push_str(&format!("format {} 1.0\n", options.encoding.keyword()));
    for c in &options.comments {
        // A newline inside a comment would end the header line early.
        head.push_str(&format!("comment {}\n", c.replace(['\n', '\r'], " ")));
    }
    head.push_str(&format!("element vertex {n}\n"));
    for axis in ["x", "y", "z"] {
        head.push_str(&format!("property {coord} {axis}\n"));
    }
    if cloud.normals.is_some() {
        for axis in ["nx", "ny", "nz"] {
            head.push_str(&format!("property {coord} {axis}\n"));
        }
    }
    if cloud.colors.is_some() {
        head.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
        if cloud.alpha.is_some() {
            head.push_str("property uchar alpha\n");
        }
    }
    if cloud.confidence.is_some() {
        head.push_str("property float confidence\n");
    }
    for (name, _) in &options.extra_int_properties {
        head.push_str(&format!("property int {name}\n"));
    }
    if !triangles.is_empty() {
        head.push_str(&format!(
            "element face {}\nproperty list uchar int vertex_indices\n",
            triangles.len()
        ));
    }
    head.push_str("end_header\n");
    w.write_all(head.as_bytes()).map_err(io)?;

    let alpha = cloud.alpha.as_deref().filter(|_| cloud.colors.is_some());
    match options.encoding {
        Encoding::Ascii => {
            let mut line = String::with_capacity(128);
            use std::fmt::Write as _;
            let f = options.coordinate_type;
            let num = |line: &mut String, v: f64| {
                // Shortest text that parses back to the same value.
                let _ = match f {
                    CoordinateType::F32 => write!(line, "{}", v as f32),
                    CoordinateType::F64 => write!(line, "{v}"),
                };
            };
            for i in 0..n {
                line.clear();
                let p = cloud.points[i];
                num(&mut line, p.x);
                line.push(' ');
                num(&mut line, p.y);
                line.push(' ');
                num(&mut line, p.z);
                if let Some(normals) = &cloud.normals {
                    for &c in normals[i].iter() {
                        line.push(' ');
                        num(&mut line, c);
                    }
                }
                if let Some(colors) = &cloud.colors {
                    let c = colors[i];
                    let _ = write!(line, " {} {} {}", c[0], c[1], c[2]);
                    if let Some(a) = alpha {
                        let _ = write!(line, " {}", a[i]);
                    }
                }
                if let Some(q) = &cloud.confidence {
                    let _ = write!(line, " {}", q[i]);
                }
                for (_, values) in &options.extra_int_properties {
                    let _ = write!(line, " {}", values[i]);
                }
                line.push('\n');
                w.write_all(line.as_bytes()).map_err(io)?;
            }
            for t in triangles {
                line.clear();
                let _ = writeln!(line, "3 {} {} {}", t[0], t[1], t[2]);
                w.write_all(line.as_bytes()).map_err(io)?;
            }
        }
        Encoding::BinaryLittleEndian | Encoding::BinaryBigEndian => {
            let be = options.encoding == Encoding::BinaryBigEndian;
            let mut buf: Vec<u8> = Vec::with_capacity(CHUNK_BYTES + 256);
            macro_rules! put {
                ($v:expr) => {
                    if be {
                        buf.extend_from_slice(&$v.to_be_bytes())
                    } else {
                        buf.extend_from_slice(&$v.to_le_bytes())
                    }
                };
            }
            let f64_coords = options.coordinate_type == CoordinateType::F64;
            for i in 0..n {
                let p = cloud.points[i];
                if f64_coords {
                    put!(p.x);
                    put!(p.y);
                    put!(p.z);
                } else {
                    put!(p.x as f32);
                    put!(p.y as f32);
                    put!(p.z as f32);
                }
                if let Some(normals) = &cloud.normals {
                    let v = normals[i];
                    if f64_coords {
                        put!(v.x);
                        put!(v.y);
                        put!(v.z);
                    } else {
                        put!(v.x as f32);
                        put!(v.y as f32);
                        put!(v.z as f32);
                    }
                }
                if let Some(colors) = &cloud.colors {
                    buf.extend_from_slice(&colors[i]);
                    if let Some(a) = alpha {
                        buf.push(a[i]);
                    }
                }
                if let Some(q) = &cloud.confidence {
                    put!(q[i]);
                }
                for (_, values) in &options.extra_int_properties {
                    put!(values[i]);
                }
                if buf.len() >= CHUNK_BYTES {
                    w.write_all(&buf).map_err(io)?;
                    buf.clear();
                }
            }
            for t in triangles {
                buf.push(3);
                for &i in t {
                    put!(i as i32);
                }
                if buf.len() >= CHUNK_BYTES {
                    w.write_all(&buf).map_err(io)?;
                    buf.clear();
                }
            }
            w.write_all(&buf).map_err(io)?;
        }
    }
    Ok(())
}
