//! Bad input of each kind gets its own typed error naming the file, where, and
//! what; nothing panics and nothing huge is allocated.

use mend_geometry::io::{self, Location, ReadErrorKind};
use mend_geometry::math::{Point3, Vector3};
use mend_geometry::PointCloud;
use proptest::prelude::*;

fn header(format: &str, n: u64) -> String {
    format!(
        "ply\nformat {format} 1.0\ncomment test\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
}

fn binary_cloud(points: &[[f32; 3]]) -> Vec<u8> {
    let mut bytes = header("binary_little_endian", points.len() as u64).into_bytes();
    for p in points {
        for v in p {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    bytes
}

fn read(bytes: &[u8]) -> Result<io::Ply, io::ReadError> {
    io::read_ply(bytes, Some(bytes.len() as u64), "part.ply")
}

#[test]
fn truncated_binary_body_names_the_byte_where_data_stops() {
    let bytes = binary_cloud(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]);
    let cut = &bytes[..bytes.len() - 5];
    let header_len = header("binary_little_endian", 3).len() as u64;
    // With a known size the claim is rejected before decoding...
    let err = read(cut).unwrap_err();
    assert!(
        matches!(err.kind, ReadErrorKind::ImplausibleSize(_)),
        "{err}"
    );
    assert_eq!(err.location, Location::Byte(header_len));
    // ...and streamed without one, at the chunk that runs out.
    let err = io::read_ply(cut, None, "part.ply").unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Truncated(_)), "{err}");
    let msg = err.to_string();
    assert!(msg.starts_with("part.ply: byte "), "{msg}");
    assert!(msg.contains("truncated"), "{msg}");
}

#[test]
fn ascii_with_fewer_rows_than_declared_names_the_line() {
    let text = format!("{}1 2 3\n4 5 6\n", header("ascii", 3));
    let err = io::read_ply(text.as_bytes(), None, "scan.ply").unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Truncated(_)), "{err}");
    assert_eq!(err.location, Location::Line(10));
    assert!(
        err.to_string()
            .contains("3 vertex rows; the file ends after 2"),
        "{err}"
    );
}

#[test]
fn ascii_row_with_a_missing_or_extra_value_is_rejected() {
    let text = format!("{}1 2 3\n4 5\n", header("ascii", 2));
    let err = io::read_ply(text.as_bytes(), None, "scan.ply").unwrap_err();
    assert_eq!(err.location, Location::Line(10));
    assert!(
        err.to_string().contains("missing value for property 'z'"),
        "{err}"
    );
    let text = format!("{}1 2 3 4\n", header("ascii", 1));
    let err = io::read_ply(text.as_bytes(), None, "scan.ply").unwrap_err();
    assert!(err.to_string().contains("more values"), "{err}");
}

#[test]
fn nan_and_infinite_coordinates_are_rejected_with_their_vertex() {
    let text = format!("{}1 2 3\n4 nan 6\n", header("ascii", 2));
    let err = io::read_ply(text.as_bytes(), None, "scan.ply").unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::NonFinite(_)), "{err}");
    assert_eq!(err.location, Location::Line(10));
    assert!(err.to_string().contains("vertex 1 coordinate y"), "{err}");

    let bytes = binary_cloud(&[[1.0, 2.0, 3.0], [4.0, 5.0, f32::INFINITY]]);
    let err = read(&bytes).unwrap_err();
    let header_len = header("binary_little_endian", 2).len() as u64;
    assert_eq!(err.location, Location::Byte(header_len + 12), "{err}");
    assert!(err.to_string().contains("vertex 1 coordinate z"), "{err}");
}

#[test]
fn empty_cloud_is_a_valid_file_but_not_a_usable_scan() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.ply");
    std::fs::write(&path, header("ascii", 0)).unwrap();
    assert!(io::read_ply_file(&path).unwrap().cloud.is_empty());
    let err = io::read_point_cloud_file(&path).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::EmptyCloud(_)), "{err}");
    assert!(err.to_string().contains("empty.ply"), "{err}");
    let err = io::read_ply_file(&dir.path().join("missing.ply")).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Io(_)), "{err}");
    std::fs::write(&path, b"").unwrap();
    assert!(matches!(
        io::read_ply_file(&path).unwrap_err().kind,
        ReadErrorKind::EmptyFile
    ));
}

#[test]
fn a_two_gigabyte_header_claim_is_refused_before_allocating() {
    let mut bytes = binary_cloud(&[[1.0, 2.0, 3.0]]);
    let text = String::from_utf8_lossy(&bytes).replace("vertex 1\n", "vertex 2000000000\n");
    bytes = text.into_bytes();
    let err = read(&bytes).unwrap_err();
    assert!(
        matches!(err.kind, ReadErrorKind::ImplausibleSize(_)),
        "{err}"
    );
    assert!(err.to_string().contains("2000000000 vertex"), "{err}");
    // Size unknown (a stream): reading must stop at the data, not reserve 24 GB.
    let err = io::read_ply(&bytes[..], None, "pipe").unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Truncated(_)), "{err}");
    // Same for an ascii claim and a list that claims billions of items.
    let text = format!("{}1 2 3\n", header("ascii", 3_000_000_000));
    let err = io::read_ply(text.as_bytes(), Some(text.len() as u64), "a.ply").unwrap_err();
    assert!(
        matches!(err.kind, ReadErrorKind::ImplausibleSize(_)),
        "{err}"
    );
    let mut faces = "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n".as_bytes().to_vec();
    faces.extend_from_slice(&u32::MAX.to_le_bytes());
    let err = read(&faces).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Truncated(_)), "{err}");
}

#[test]
fn header_problems_are_named_by_line() {
    let mut bytes = header("ascii", 1).into_bytes();
    bytes[24] = 0xFF; // inside "comment test" on line 3
    bytes.extend_from_slice(b"1 2 3\n");
    let err = read(&bytes).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::NotText(_)), "{err}");
    assert_eq!(err.location, Location::Line(3));

    let cases: &[(&str, &str)] = &[
        ("plyx\nformat ascii 1.0\nend_header\n", "first line must be 'ply'"),
        ("ply\nformat ascii 2.0\nend_header\n", "unsupported PLY version"),
        ("ply\nformat ascii\nend_header\n", "no version"),
        ("ply\nformat ebcdic 1.0\nend_header\n", "unknown format"),
        ("ply\nelement vertex 1\nend_header\n", "element before the format line"),
        ("ply\nformat ascii 1.0\nproperty float x\nend_header\n", "property before any element"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", "unknown property type"),
        ("ply\nformat ascii 1.0\nelement vertex -1\nend_header\n", "not a non-negative integer"),
        ("ply\nformat ascii 1.0\nelement v 0\nelement v 0\nend_header\n", "declared twice"),
        ("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float x\nend_header\n", "appears twice"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n", "no end_header"),
        ("ply\nformat ascii 1.0\nwhatever\nend_header\n", "unknown header keyword"),
        ("ply\nformat ascii 1.0\nelement face 0\nproperty list float int vertex_indices\nend_header\n", "must be an integer type"),
    ];
    for (text, expected) in cases {
        let err = io::read_ply(text.as_bytes(), Some(text.len() as u64), "h.ply").unwrap_err();
        assert!(err.to_string().contains(expected), "{text:?}: got {err}");
    }
    // A header with no line end anywhere: refused at the 1 MiB cap.
    let blob = vec![b'a'; 3 << 20];
    let mut bytes = b"ply\n".to_vec();
    bytes.extend_from_slice(&blob);
    let err = read(&bytes).unwrap_err();
    assert!(
        matches!(err.kind, ReadErrorKind::ImplausibleSize(_)),
        "{err}"
    );
}

#[test]
fn face_indices_out_of_range_are_rejected() {
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n";
    let err = io::read_ply(text.as_bytes(), None, "m.ply").unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::BadIndex(_)), "{err}");
    assert_eq!(err.location, Location::Line(13));
    assert!(err.to_string().contains("vertex 7"), "{err}");
}

#[test]
fn polygons_are_fan_triangulated() {
    let text = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";
    let ply = io::read_ply(text.as_bytes(), None, "q.ply").unwrap();
    assert_eq!(ply.face_count, 1);
    assert_eq!(ply.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn stl_errors_name_the_problem() {
    // Binary claiming more triangles than present.
    let mut bytes = vec![0u8; 80];
    bytes.extend_from_slice(&3u32.to_le_bytes());
    bytes.extend_from_slice(&[0u8; 100]);
    let err = io::parse_stl(&bytes, "n.stl", 1e-5).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Truncated(_)), "{err}");
    assert!(err.to_string().contains("declares 3 triangles"), "{err}");
    // NaN corner in a binary record.
    let mut bytes = vec![0u8; 80];
    bytes.extend_from_slice(&1u32.to_le_bytes());
    let mut rec = [0u8; 50];
    rec[24..28].copy_from_slice(&f32::NAN.to_le_bytes());
    bytes.extend_from_slice(&rec);
    let err = io::parse_stl(&bytes, "n.stl", 1e-5).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::NonFinite(_)), "{err}");
    assert_eq!(err.location, Location::Byte(84 + 24));
    // Ascii grammar errors name the line.
    let text = "solid x\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n  endloop\n endfacet\nendsolid x\n";
    let err = io::parse_stl(text.as_bytes(), "a.stl", 1e-5).unwrap_err();
    assert_eq!(err.location, Location::Line(6));
    assert!(err.to_string().contains("facet has 2 vertices"), "{err}");
    let text = "solid x\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 zero\n";
    let err = io::parse_stl(text.as_bytes(), "a.stl", 1e-5).unwrap_err();
    assert!(err.to_string().contains("'zero' is not a number"), "{err}");
    let text = "solid x\n";
    let err = io::parse_stl(text.as_bytes(), "a.stl", 1e-5).unwrap_err();
    assert!(err.to_string().contains("no 'endsolid'"), "{err}");
    assert!(matches!(
        io::parse_stl(b"", "e.stl", 0.0).unwrap_err().kind,
        ReadErrorKind::EmptyFile
    ));
    assert!(io::parse_stl(b"abc", "e.stl", 0.0)
        .unwrap_err()
        .to_string()
        .contains("shorter than a binary STL header"));
}

#[test]
fn writer_refuses_what_it_cannot_write_faithfully() {
    let mut cloud = PointCloud::from_points(vec![Point3::new(1e300, 0.0, 0.0)]);
    let mut out = Vec::new();
    let err = io::write_ply(
        &mut out,
        &cloud,
        &[],
        &io::PlyWriteOptions::default(),
        "o.ply",
    )
    .unwrap_err();
    assert!(err.to_string().contains("double coordinates"), "{err}");
    cloud.normals = Some(vec![]);
    let err = io::write_ply(
        &mut out,
        &cloud,
        &[],
        &io::PlyWriteOptions::default(),
        "o.ply",
    )
    .unwrap_err();
    assert!(err.to_string().contains("normals"), "{err}");
    let cloud = PointCloud::from_points(vec![Point3::origin()]);
    let err = io::write_ply(
        &mut out,
        &cloud,
        &[[0, 0, 5]],
        &io::PlyWriteOptions::default(),
        "o.ply",
    )
    .unwrap_err();
    assert!(err.to_string().contains("vertex 5"), "{err}");
}

fn arb_cloud() -> impl Strategy<Value = PointCloud> {
    (1usize..40, any::<bool>(), any::<bool>(), any::<bool>()).prop_flat_map(
        |(n, normals, colors, conf)| {
            let f = -1e4f32..1e4f32;
            (
                proptest::collection::vec((f.clone(), f.clone(), f.clone()), n),
                proptest::collection::vec((-1f32..1f32, -1f32..1f32, -1f32..1f32), n),
                proptest::collection::vec(any::<[u8; 3]>(), n),
                proptest::collection::vec(0f32..1f32, n),
            )
                .prop_map(move |(p, nv, c, q)| PointCloud {
                    points: p
                        .iter()
                        .map(|&(x, y, z)| Point3::new(x.into(), y.into(), z.into()))
                        .collect(),
                    normals: normals.then(|| {
                        nv.iter()
                            .map(|&(x, y, z)| Vector3::new(x.into(), y.into(), z.into()))
                            .collect()
                    }),
                    colors: colors.then(|| c.clone()),
                    alpha: None,
                    confidence: conf.then(|| q.clone()),
                })
        },
    )
}

proptest! {
    #[test]
    fn any_cloud_round_trips_through_every_encoding(cloud in arb_cloud()) {
        for encoding in [io::Encoding::Ascii, io::Encoding::BinaryLittleEndian, io::Encoding::BinaryBigEndian] {
            let options = io::PlyWriteOptions { encoding, ..Default::default() };
            let mut bytes = Vec::new();
            io::write_ply(&mut bytes, &cloud, &[], &options, "p").unwrap();
            let back = read(&bytes).unwrap();
            prop_assert_eq!(&back.cloud, &cloud);
        }
    }

    #[test]
    fn any_bytes_after_a_valid_header_never_panic(body in proptest::collection::vec(any::<u8>(), 0..200)) {
        let mut bytes = "ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\nproperty float y\nproperty short z\nelement face 2\nproperty list uchar uint vertex_indices\nend_header\n".as_bytes().to_vec();
        bytes.extend_from_slice(&body);
        let _ = read(&bytes);
        let _ = io::read_ply(&bytes[..], None, "p");
        let _ = io::parse_stl(&body, "s", 1e-5);
    }
}
