//! Point-to-plane ICP with a robust kernel (Chen & Medioni 1992; linearised
//! as in Low 2004, "Linear least-squares optimization for point-to-plane
//! ICP", eq. 6–8), weights from Tukey's biweight by iteratively reweighted
//! least squares (Zhang 1994 style robust ICP; the kernel and its adaptive
//! scale as in KISS-ICP, Vizzo et al. 2023, eq. 4). Correspondences are the
//! nearest target points (kiddo).

use nalgebra::{Matrix6, Translation3, UnitQuaternion, Vector6};
use rayon::prelude::*;

use crate::cloud::PointIndex;
use crate::math::{Isometry3, Point3, Vector3};

/// A target surface: points with unit normals and their index.
pub struct Target<'a> {
    pub points: &'a [Point3],
    pub normals: &'a [Vector3],
    pub index: &'a PointIndex,
}

/// ICP settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpConfig {
    /// Correspondences farther apart than this (mm) are ignored.
    pub max_correspondence_mm: f64,
    /// Tukey scale c (mm): residuals beyond it get zero weight. When
    /// `adaptive_scale` is set, c = 4.685 × the robust residual spread,
    /// clamped to [min_scale_mm, this].
    pub tukey_scale_mm: f64,
    pub adaptive_scale: bool,
    pub min_scale_mm: f64,
    pub max_iterations: usize,
    /// Stop when an update moves the source by less than this (mm, rad).
    pub translation_tolerance_mm: f64,
    pub rotation_tolerance_rad: f64,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            max_correspondence_mm: 5.0,
            tukey_scale_mm: 2.0,
            adaptive_scale: true,
            min_scale_mm: 0.3,
            max_iterations: 60,
            translation_tolerance_mm: 1e-5,
            rotation_tolerance_rad: 1e-7,
        }
    }
}

/// What ICP found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    pub target_from_source: Isometry3,
    /// RMS point-to-plane residual of the inliers (mm).
    pub rms_mm: f64,
    /// Share of source points with a non-zero robust weight.
    pub inlier_fraction: f64,
    pub iterations: usize,
    pub converged: bool,
    /// The final Tukey scale (mm).
    pub scale_mm: f64,
}

pub(crate) fn tukey_weight(r: f64, c: f64) -> f64 {
    let u = r / c;
    if u.abs() >= 1.0 {
        0.0
    } else {
        let a = 1.0 - u * u;
        a * a
    }
}

/// One correspondence: (source point moved, target point, target normal).
fn correspondences(
    source: &[Point3],
    target: &Target,
    pose: &Isometry3,
    max_d: f64,
) -> Vec<Option<(Point3, f64, Vector3)>> {
    source
        .par_iter()
        .map(|p| {
            let moved = pose * p;
            let (j, d) = target.index.nearest(&moved)?;
            if d > max_d {
                return None;
            }
            let n = target.normals[j];
            Some((moved, (moved - target.points[j]).dot(&n), n))
        })
        .collect()
}

/// Aligns `source` onto `target` starting from `initial` (target_from_source).
pub fn icp_point_to_plane(
    source: &[Point3],
    target: &Target,
    initial: Isometry3,
    config: &IcpConfig,
) -> IcpResult {
    let mut pose = initial;
    let mut scale = config.tukey_scale_mm;
    let mut iterations = 0;
    let mut converged = false;
    for _ in 0..config.max_iterations {
        iterations += 1;
        let pairs = correspondences(source, target, &pose, config.max_correspondence_mm);
        if config.adaptive_scale {
            // 1.4826 × median |r| estimates σ for Gaussian noise; 4.685σ is
            // Tukey's 95%-efficiency constant.
            let mut abs: Vec<f64> = pairs.iter().flatten().map(|&(_, r, _)| r.abs()).collect();
            if abs.len() >= 6 {
                let mid = abs.len() / 2;
                abs.select_nth_unstable_by(mid, f64::total_cmp);
                let sigma = 1.4826 * abs[mid];
                scale = (4.685 * sigma).clamp(config.min_scale_mm, config.tukey_scale_mm);
            }
        }
        // Normal equations of the linearised residual r + [p×n; n]·ξ.
        let (ata, atb) = pairs
            .par_iter()
            .flatten()
            .fold(
                || (Matrix6::zeros(), Vector6::zeros()),
                |(mut ata, mut atb), &(p, r, n)| {
                    let w = tukey_weight(r, scale);
                    if w > 0.0 {
                        let c = p.coords.cross(&n);
                        let j = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
                        ata += w * j * j.transpose();
                        atb -= w * r * j;
                    }
                    (ata, atb)
                },
            )
            .reduce(
                || (Matrix6::zeros(), Vector6::zeros()),
                |a, b| (a.0 + b.0, a.1 + b.1),
            );
        let Some(xi) = ata.cholesky().map(|ch| ch.solve(&atb)) else {
            break; // Degenerate (too few or planar-only correspondences).
        };
        let rotation = Vector3::new(xi[0], xi[1], xi[2]);
        let translation = Vector3::new(xi[3], xi[4], xi[5]);
        let update = Isometry3::from_parts(
            Translation3::from(translation),
            UnitQuaternion::from_scaled_axis(rotation),
        );
        pose = update * pose;
        if rotation.norm() < config.rotation_tolerance_rad
            && translation.norm() < config.translation_tolerance_mm
        {
            converged = true;
            break;
        }
    }
    let pairs = correspondences(source, target, &pose, config.max_correspondence_mm);
    let (sum_sq, inliers) = pairs
        .iter()
        .flatten()
        .filter(|&&(_, r, _)| tukey_weight(r, scale) > 0.0)
        .fold((0.0, 0usize), |(s, k), &(_, r, _)| (s + r * r, k + 1));
    IcpResult {
        target_from_source: pose,
        rms_mm: if inliers > 0 {
            (sum_sq / inliers as f64).sqrt()
        } else {
            f64::INFINITY
        },
        inlier_fraction: if source.is_empty() {
            0.0
        } else {
            inliers as f64 / source.len() as f64
        },
        iterations,
        converged,
        scale_mm: scale,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points and outward normals on the five visible faces of a 30×20×10 box.
    pub(crate) fn box_surface(step: f64) -> (Vec<Point3>, Vec<Vector3>) {
        let (sx, sy, sz) = (30.0, 20.0, 10.0);
        let mut p = Vec::new();
        let mut n = Vec::new();
        let steps = |len: f64| (0..=(len / step) as usize).map(move |i| i as f64 * step);
        for x in steps(sx) {
            for y in steps(sy) {
                p.push(Point3::new(x, y, sz));
                n.push(Vector3::z());
            }
            for z in steps(sz) {
                p.push(Point3::new(x, 0.0, z));
                n.push(-Vector3::y());
                p.push(Point3::new(x, sy, z));
                n.push(Vector3::y());
            }
        }
        for y in steps(sy) {
            for z in steps(sz) {
                p.push(Point3::new(0.0, y, z));
                n.push(-Vector3::x());
                p.push(Point3::new(sx, y, z));
                n.push(Vector3::x());
            }
        }
        (p, n)
    }

    #[test]
    fn recovers_a_known_pose_and_ignores_a_dent() {
        let (points, normals) = box_surface(0.5);
        let index = PointIndex::new(&points);
        let target = Target {
            points: &points,
            normals: &normals,
            index: &index,
        };
        let truth = Isometry3::new(
            Vector3::new(1.2, -0.8, 0.5),
            Vector3::new(0.02, -0.03, 0.05),
        );
        // Source: the same surface seen from the moved pose, with a 2 mm dent on top.
        let source: Vec<Point3> = points
            .iter()
            .map(|p| {
                let mut q = *p;
                if (q.z - 10.0).abs() < 1e-9 && (q - Point3::new(15.0, 10.0, 10.0)).norm() < 4.0 {
                    q.z -= 2.0;
                }
                truth.inverse() * q
            })
            .collect();
        let result = icp_point_to_plane(
            &source,
            &target,
            Isometry3::identity(),
            &IcpConfig::default(),
        );
        assert!(result.converged, "{result:?}");
        let err = result.target_from_source * truth.inverse();
        assert!(err.translation.vector.norm() < 1e-6, "{err:?}");
        assert!(err.rotation.angle() < 1e-7);
        assert!(
            result.inlier_fraction > 0.95 && result.inlier_fraction < 1.0,
            "the dent is an outlier: {result:?}"
        );
    }
}
