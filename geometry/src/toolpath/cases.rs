//! Generated toolpath cases with known answers, for tests, benches and the
//! offline CLI: a box with a worn dent in one face, the prepared part (the box
//! minus a tool-accessible pocket whose walls flare 18° from the access axis)
//! and the deposit volume (the pocket's frustum up to the nominal face), all
//! closed meshes built directly, plus the stock as scan-like points.

use crate::math::{Isometry3, Point3, Vector3};
use crate::mesh::TriMesh;
use crate::PointCloud;

use super::ToolpathRegion;

/// Which face the pocket is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Face {
    /// +z at home: no table move.
    Top,
    /// +y at home: table pitch b = 90° turns it up.
    Side,
}

/// A pocket case and its analytic figures.
#[derive(Debug, Clone)]
pub struct PocketCase {
    pub prepared: TriMesh,
    pub stock: PointCloud,
    pub region: ToolpathRegion,
    /// The pocket frustum's volume (the 64-gon's), mm³.
    pub pocket_volume_mm3: f64,
    /// Volume of the dent the scan shows inside the pocket, mm³.
    pub dent_volume_mm3: f64,
}

/// Sizes of a pocket case, mm.
#[derive(Debug, Clone, Copy)]
pub struct PocketSpec {
    pub floor_radius_mm: f64,
    pub depth_mm: f64,
    pub wall_flare_deg: f64,
    pub dent_radius_mm: f64,
    pub dent_depth_mm: f64,
    pub scan_spacing_mm: f64,
}

impl Default for PocketSpec {
    fn default() -> Self {
        PocketSpec {
            floor_radius_mm: 6.0,
            depth_mm: 3.0,
            wall_flare_deg: 18.0,
            dent_radius_mm: 4.0,
            dent_depth_mm: 1.5,
            scan_spacing_mm: 0.2,
        }
    }
}

const N: usize = 64;

/// A 40 × 40 × 20 mm box centred on the table axes (150, 150) with the pocket
/// in `face`.
pub fn pocket_case(face: Face, spec: &PocketSpec) -> PocketCase {
    let (w, h) = (40.0, 20.0);
    let (x0, y0) = (150.0 - w / 2.0, 150.0 - w / 2.0);
    let (x1, y1) = (x0 + w, y0 + w);
    let (cx, cy) = (150.0, 150.0);
    let rf = spec.floor_radius_mm;
    let rt = rf + spec.depth_mm * spec.wall_flare_deg.to_radians().tan();
    let zf = h - spec.depth_mm;
    let angle = |k: usize| {
        std::f64::consts::FRAC_PI_4 + 2.0 * std::f64::consts::PI * (k % N) as f64 / N as f64
    };
    let ring = |r: f64, z: f64| -> Vec<Point3> {
        (0..N)
            .map(|k| Point3::new(cx + r * angle(k).cos(), cy + r * angle(k).sin(), z))
            .collect()
    };
    let top = ring(rt, h);
    let floor = ring(rf, zf);
    // Points where rays from the centre meet the square (corners at k = 0, 16, 32, 48).
    let square: Vec<Point3> = (0..N)
        .map(|k| {
            let (c, s) = (angle(k).cos(), angle(k).sin());
            let t = (w / 2.0) / c.abs().max(s.abs());
            Point3::new(cx + t * c, cy + t * s, h)
        })
        .collect();
    let mut soup: Vec<[Point3; 3]> = Vec::new();
    for k in 0..N {
        let k1 = (k + 1) % N;
        // Top face around the pocket (+z).
        soup.push([square[k], square[k1], top[k1]]);
        soup.push([square[k], top[k1], top[k]]);
        // Pocket wall, facing the pocket's axis.
        soup.push([top[k], top[k1], floor[k1]]);
        soup.push([top[k], floor[k1], floor[k]]);
        // Pocket floor (+z).
        soup.push([Point3::new(cx, cy, zf), floor[k], floor[k1]]);
    }
    // Box sides: corner k=16s to 16(s+1), fanned from the bottom corner.
    for s in 0..4 {
        let (ka, kb) = (16 * s, 16 * (s + 1));
        let base = |k: usize| {
            let p = square[k % N];
            Point3::new(p.x, p.y, 0.0)
        };
        let poly: Vec<Point3> = [base(ka), base(kb)]
            .into_iter()
            .chain((ka..=kb).rev().map(|k| square[k % N]))
            .collect();
        for k in 1..poly.len() - 1 {
            soup.push([poly[0], poly[k], poly[k + 1]]);
        }
    }
    let c = [
        Point3::new(x1, y1, 0.0),
        Point3::new(x0, y1, 0.0),
        Point3::new(x0, y0, 0.0),
        Point3::new(x1, y0, 0.0),
    ];
    soup.push([c[0], c[2], c[1]]);
    soup.push([c[0], c[3], c[2]]);
    let (prepared, _) = TriMesh::weld(&soup, 0.0);

    let mut dsoup = Vec::new();
    for k in 0..N {
        let k1 = (k + 1) % N;
        dsoup.push([Point3::new(cx, cy, h), top[k], top[k1]]);
        dsoup.push([top[k], floor[k], floor[k1]]);
        dsoup.push([top[k], floor[k1], top[k1]]);
        dsoup.push([Point3::new(cx, cy, zf), floor[k1], floor[k]]);
    }
    let (deposit, _) = TriMesh::weld(&dsoup, 0.0);
    let pocket_volume_mm3 = deposit.signed_volume();

    // The worn part as scanned: the top face with a spherical-cap-like dent
    // z = h - d (1 - (ρ/r)²) in the middle of the pocket's footprint.
    let mut points = Vec::new();
    let n = (w / spec.scan_spacing_mm).round() as usize;
    for j in 0..=n {
        for i in 0..=n {
            let (x, y) = (
                x0 + i as f64 * spec.scan_spacing_mm,
                y0 + j as f64 * spec.scan_spacing_mm,
            );
            let rho = (x - cx).hypot(y - cy);
            let dent = if rho < spec.dent_radius_mm {
                spec.dent_depth_mm * (1.0 - (rho / spec.dent_radius_mm).powi(2))
            } else {
                0.0
            };
            points.push(Point3::new(x, y, h - dent));
        }
    }
    let dent_volume_mm3 =
        std::f64::consts::PI * spec.dent_depth_mm * spec.dent_radius_mm.powi(2) / 2.0;

    // The side case: the same part turned so the pocket faces +y.
    let (home_from_local, axis, a_deg, b_deg) = match face {
        Face::Top => (Isometry3::identity(), Vector3::z(), 0.0, 0.0),
        Face::Side => (
            crate::kinematics::rotation_about_line(
                &Point3::new(150.0, 150.0, h / 2.0),
                &Vector3::x(),
                -90.0,
            ),
            Vector3::y(),
            0.0,
            90.0,
        ),
    };
    let map_mesh = |m: TriMesh| TriMesh {
        vertices: m.vertices.iter().map(|p| home_from_local * p).collect(),
        triangles: m.triangles,
    };
    let stock = PointCloud::from_points(points.iter().map(|p| home_from_local * p).collect());
    PocketCase {
        prepared: map_mesh(prepared),
        stock,
        region: ToolpathRegion {
            id: 1,
            a_deg,
            b_deg,
            access_axis: axis,
            deposit: map_mesh(deposit),
        },
        pocket_volume_mm3,
        dent_volume_mm3,
    }
}
