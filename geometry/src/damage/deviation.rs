//! Deviation of a re-scan from the surface it should match (thesis §5.2,
//! Fig. 5.14–5.16): after milling the scan is compared with the prepared part
//! Ip, after deposition with the nominal. Signed distances are exact (mesh
//! projection), negative below the surface (material missing).

use rayon::prelude::*;

use super::NominalSurface;
use crate::math::{Isometry3, Point3};

/// Statistics of |deviation| over a re-scan, mm.
#[derive(Debug, Clone, PartialEq)]
pub struct Deviation {
    /// Signed distance of each point (mm, negative = below the surface).
    pub signed_mm: Vec<f64>,
    pub mean_abs_mm: f64,
    pub mean_signed_mm: f64,
    pub p95_abs_mm: f64,
    pub max_abs_mm: f64,
}

/// Points farther than this from the surface are not part of it (fixture,
/// reflections that survived cleaning) and are left out of the statistics.
pub const DEFAULT_IGNORE_BEYOND_MM: f64 = 5.0;

/// Deviation of `points_in_machine` from `surface`, placed in F0 by
/// `machine_from_surface`. Points farther than `ignore_beyond_mm` are
/// reported in `signed_mm` but left out of the statistics. `None` when no
/// point is within that distance.
pub fn deviation(
    points_in_machine: &[Point3],
    surface: &NominalSurface,
    machine_from_surface: &Isometry3,
    ignore_beyond_mm: f64,
) -> Option<Deviation> {
    let surface_from_machine = machine_from_surface.inverse();
    let signed_mm: Vec<f64> = points_in_machine
        .par_iter()
        .map(|p| surface.signed_distance(&(surface_from_machine * p)).0)
        .collect();
    let mut near: Vec<f64> = signed_mm
        .iter()
        .copied()
        .filter(|d| d.is_finite() && d.abs() <= ignore_beyond_mm)
        .collect();
    if near.is_empty() {
        return None;
    }
    let n = near.len() as f64;
    let mean_signed_mm = near.iter().sum::<f64>() / n;
    let mean_abs_mm = near.iter().map(|d| d.abs()).sum::<f64>() / n;
    let mut abs: Vec<f64> = near.drain(..).map(f64::abs).collect();
    abs.sort_by(f64::total_cmp);
    let p95_abs_mm = abs[((abs.len() - 1) as f64 * 0.95).round() as usize];
    let max_abs_mm = abs[abs.len() - 1];
    Some(Deviation {
        signed_mm,
        mean_abs_mm,
        mean_signed_mm,
        p95_abs_mm,
        max_abs_mm,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vector3;
    use crate::mesh::TriMesh;

    fn cube() -> TriMesh {
        let p = |x: f64, y: f64, z: f64| Point3::new(x * 10.0, y * 10.0, z * 10.0);
        let quads = [
            [p(0., 0., 0.), p(0., 1., 0.), p(1., 1., 0.), p(1., 0., 0.)],
            [p(0., 0., 1.), p(1., 0., 1.), p(1., 1., 1.), p(0., 1., 1.)],
            [p(0., 0., 0.), p(1., 0., 0.), p(1., 0., 1.), p(0., 0., 1.)],
            [p(0., 1., 0.), p(0., 1., 1.), p(1., 1., 1.), p(1., 1., 0.)],
            [p(0., 0., 0.), p(0., 0., 1.), p(0., 1., 1.), p(0., 1., 0.)],
            [p(1., 0., 0.), p(1., 1., 0.), p(1., 1., 1.), p(1., 0., 1.)],
        ];
        let soup: Vec<[Point3; 3]> = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        TriMesh::weld(&soup, 0.0).0
    }

    #[test]
    fn top_face_points_report_their_offset_and_far_points_are_ignored() {
        let surface = NominalSurface::new(&cube()).expect("closed cube");
        let shift = Isometry3::translation(100.0, 0.0, 0.0);
        // 20 points 0.1 mm below the top face, one 0.3 mm above, one far away.
        let mut points: Vec<Point3> = (0..20)
            .map(|i| Point3::new(100.0 + 1.0 + i as f64 * 0.4, 5.0, 9.9))
            .collect();
        points.push(Point3::new(105.0, 5.0, 10.3));
        points.push(Point3::new(105.0, 5.0, 30.0));
        let d = deviation(&points, &surface, &shift, 5.0).expect("points near");
        assert_eq!(d.signed_mm.len(), 22);
        assert!((d.signed_mm[0] + 0.1).abs() < 1e-9, "{}", d.signed_mm[0]);
        assert!((d.signed_mm[20] - 0.3).abs() < 1e-9);
        assert!(
            (d.max_abs_mm - 0.3).abs() < 1e-9,
            "far point must be ignored"
        );
        assert!((d.p95_abs_mm - 0.1).abs() < 1e-9 || (d.p95_abs_mm - 0.3).abs() < 1e-9);
        let expected_mean = (20.0 * 0.1 + 0.3) / 21.0;
        assert!((d.mean_abs_mm - expected_mean).abs() < 1e-9);
        assert!(deviation(
            &[Point3::from(Vector3::new(0.0, 0.0, 500.0))],
            &surface,
            &shift,
            5.0
        )
        .is_none());
    }
}
