//! Deviation of a re-scan from the surface it should match (thesis §5.2,
//! Fig. 5.14–5.16): after milling the scan is compared with the prepared part
//! Ip, after deposition with the nominal. Signed distances are exact (mesh
//! projection), negative below the surface (material missing). The
//! statistics are of the deviation averaged over a small neighbourhood (as
//! the damage extraction smooths depth, thesis §3.5): a structured-light
//! scan has ~0.3 mm of depth noise per point, and the question is whether
//! the surface is where it should be, not how noisy one point is.

use rayon::prelude::*;

use super::NominalSurface;
use crate::cloud::PointIndex;
use crate::math::{Isometry3, Point3};

/// Statistics of |deviation| over a re-scan, mm.
#[derive(Debug, Clone, PartialEq)]
pub struct Deviation {
    /// Signed distance of each point (mm, negative = below the surface).
    pub signed_mm: Vec<f64>,
    /// The same averaged over the point's neighbours within the smoothing
    /// radius (mm); the statistics below are of these.
    pub smoothed_mm: Vec<f64>,
    pub mean_abs_mm: f64,
    pub mean_signed_mm: f64,
    pub p95_abs_mm: f64,
    pub max_abs_mm: f64,
}

/// Points farther than this from the surface are not part of it (fixture,
/// reflections that survived cleaning) and are left out of the statistics.
pub const DEFAULT_IGNORE_BEYOND_MM: f64 = 5.0;

/// Deviation of `points_in_machine` from `surface`, placed in F0 by
/// `machine_from_surface`, averaged over `smoothing_radius_mm` (0: per
/// point). Points farther than `ignore_beyond_mm` are reported in
/// `signed_mm` but left out of the averages and the statistics. `None` when
/// no point is within that distance.
pub fn deviation(
    points_in_machine: &[Point3],
    surface: &NominalSurface,
    machine_from_surface: &Isometry3,
    smoothing_radius_mm: f64,
    ignore_beyond_mm: f64,
) -> Option<Deviation> {
    let surface_from_machine = machine_from_surface.inverse();
    let signed_mm: Vec<f64> = points_in_machine
        .par_iter()
        .map(|p| surface.signed_distance(&(surface_from_machine * p)).0)
        .collect();
    let usable = |d: f64| d.is_finite() && d.abs() <= ignore_beyond_mm;
    let smoothed_mm: Vec<f64> = if smoothing_radius_mm > 0.0 {
        let index = PointIndex::new(points_in_machine);
        points_in_machine
            .par_iter()
            .zip(signed_mm.par_iter())
            .map(|(p, &own)| {
                if !usable(own) {
                    return own;
                }
                let (sum, n) = index
                    .within(p, smoothing_radius_mm)
                    .into_iter()
                    .map(|j| signed_mm[j])
                    .filter(|&d| usable(d))
                    .fold((0.0, 0usize), |(s, n), d| (s + d, n + 1));
                if n > 0 {
                    sum / n as f64
                } else {
                    own
                }
            })
            .collect()
    } else {
        signed_mm.clone()
    };
    let mut near: Vec<f64> = smoothed_mm
        .iter()
        .zip(&signed_mm)
        .filter(|(_, &own)| usable(own))
        .map(|(&s, _)| s)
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
        smoothed_mm,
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
        TriMesh::cuboid(Vector3::new(10.0, 10.0, 10.0))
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
        let d = deviation(&points, &surface, &shift, 0.0, 5.0).expect("points near");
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
            0.0,
            5.0
        )
        .is_none());
    }

    #[test]
    fn smoothing_sees_through_point_noise_to_a_real_offset() {
        use rand::{RngExt, SeedableRng};
        let surface = NominalSurface::new(&cube()).expect("closed cube");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // The top face 0.2 mm too low, scanned with ±0.5 mm uniform noise.
        let mut points = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let noise: f64 = rng.random_range(-0.5..0.5);
                points.push(Point3::new(
                    1.0 + i as f64 * 0.2,
                    1.0 + j as f64 * 0.2,
                    10.0 - 0.2 + noise,
                ));
            }
        }
        let raw = deviation(&points, &surface, &Isometry3::identity(), 0.0, 5.0).unwrap();
        let smooth = deviation(&points, &surface, &Isometry3::identity(), 1.0, 5.0).unwrap();
        assert!(
            raw.p95_abs_mm > 0.5,
            "per point the noise dominates: {}",
            raw.p95_abs_mm
        );
        assert!(
            (smooth.mean_signed_mm + 0.2).abs() < 0.03,
            "{}",
            smooth.mean_signed_mm
        );
        assert!(
            smooth.p95_abs_mm < 0.35 && smooth.p95_abs_mm < 0.7 * raw.p95_abs_mm,
            "smoothed p95 {}",
            smooth.p95_abs_mm
        );
    }
}
