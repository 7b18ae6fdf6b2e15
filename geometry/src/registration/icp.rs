//! Point-to-plane ICP with a robust kernel (Chen & Medioni 1992; linearised
//! as in Low 2004, "Linear least-squares optimization for point-to-plane
//! ICP", eq. 6–8), weights from Tukey's biweight by iteratively reweighted
//! least squares (Zhang 1994 style robust ICP; the kernel and its adaptive
//! scale as in KISS-ICP, Vizzo et al. 2023, eq. 4). Correspondences are the
//! nearest target points (kiddo).

use nalgebra::{Matrix6, Translation3, UnitQuaternion, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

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

/// The point-to-plane residuals of an ICP's final correspondences, binned
/// for people to look at (the dashboard's residual histogram). A residual is
/// signed along the target's normal, in mm: positive where the source point
/// lies outside the target surface, negative inside it (a damaged scan point
/// sits below the nominal). Bins span ±[`HISTOGRAM_SPAN`] × the final Tukey
/// scale, so the kernel's cut-off falls on a bin edge and every bin holds
/// either inliers (non-zero weight) or outliers (zero weight).
///
/// `Default` is the empty histogram (no bins): an alignment stored before
/// the histogram existed reads back with it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ResidualHistogram {
    /// Lower edge of the first bin (mm).
    pub min_mm: f64,
    /// Width of every bin (mm).
    pub bin_width_mm: f64,
    /// Per bin: correspondences with a non-zero Tukey weight.
    pub inliers: Vec<u64>,
    /// Per bin: correspondences the kernel gave zero weight (|r| ≥ scale).
    pub outliers: Vec<u64>,
    /// Outlier correspondences below the first bin / above the last.
    pub below: u64,
    pub above: u64,
    /// Source points with no target point within `max_correspondence_mm`.
    pub unmatched: u64,
    /// The Tukey scale that separates inliers from outliers (mm).
    pub scale_mm: f64,
}

/// The histogram spans ± this many Tukey scales.
pub const HISTOGRAM_SPAN: f64 = 2.0;
/// Bins per Tukey scale (the cut-off at ±scale is a bin edge).
const BINS_PER_SCALE: usize = 10;

impl ResidualHistogram {
    /// Bins signed residuals (mm; `None`: a point with no correspondence)
    /// around a Tukey scale `scale_mm`.
    pub fn from_residuals(
        residuals: impl IntoIterator<Item = Option<f64>>,
        scale_mm: f64,
    ) -> ResidualHistogram {
        let half_bins = (HISTOGRAM_SPAN * BINS_PER_SCALE as f64) as usize;
        let bin_width_mm = scale_mm / BINS_PER_SCALE as f64;
        let mut h = ResidualHistogram {
            min_mm: -(half_bins as f64) * bin_width_mm,
            bin_width_mm,
            inliers: vec![0; 2 * half_bins],
            outliers: vec![0; 2 * half_bins],
            below: 0,
            above: 0,
            unmatched: 0,
            scale_mm,
        };
        for residual in residuals {
            let Some(r) = residual else {
                h.unmatched += 1;
                continue;
            };
            let bin = ((r - h.min_mm) / bin_width_mm).floor();
            // A NaN (no scale to bin by) counts below, as far out as can be.
            if bin.is_nan() || bin < 0.0 {
                h.below += 1;
            } else if bin >= h.inliers.len() as f64 {
                h.above += 1;
            } else if tukey_weight(r, scale_mm) > 0.0 {
                h.inliers[bin as usize] += 1;
            } else {
                h.outliers[bin as usize] += 1;
            }
        }
        h
    }

    /// Correspondences counted (matched points), inliers and outliers.
    pub fn matched(&self) -> u64 {
        self.inliers.iter().chain(&self.outliers).sum::<u64>() + self.below + self.above
    }
}

/// Aligns `source` onto `target` starting from `initial` (target_from_source).
pub fn icp_point_to_plane(
    source: &[Point3],
    target: &Target,
    initial: Isometry3,
    config: &IcpConfig,
) -> IcpResult {
    run(source, target, initial, config).0
}

/// [`icp_point_to_plane`], with the residuals of its final correspondences.
pub fn icp_point_to_plane_with_residuals(
    source: &[Point3],
    target: &Target,
    initial: Isometry3,
    config: &IcpConfig,
) -> (IcpResult, ResidualHistogram) {
    let (result, pairs) = run(source, target, initial, config);
    let histogram = ResidualHistogram::from_residuals(
        pairs.iter().map(|p| p.map(|(_, r, _)| r)),
        result.scale_mm,
    );
    (result, histogram)
}

type Pairs = Vec<Option<(Point3, f64, Vector3)>>;

/// The ICP loop; also returns the final correspondences.
fn run(
    source: &[Point3],
    target: &Target,
    initial: Isometry3,
    config: &IcpConfig,
) -> (IcpResult, Pairs) {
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
    let result = IcpResult {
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
    };
    (result, pairs)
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

    #[test]
    fn the_residual_histogram_counts_every_point_and_puts_a_dent_among_the_outliers_below() {
        let (points, normals) = box_surface(0.5);
        let index = PointIndex::new(&points);
        let target = Target {
            points: &points,
            normals: &normals,
            index: &index,
        };
        // A 1 mm dent in the top face, a 0.01 mm ripple elsewhere, and one
        // point 50 mm away that no target point is near.
        let mut dented = 0;
        let mut source: Vec<Point3> = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut q = *p + normals[i] * (0.01 * ((i % 3) as f64 - 1.0));
                if (p.z - 10.0).abs() < 1e-9 && (p - Point3::new(15.0, 10.0, 10.0)).norm() < 4.0 {
                    q.z = p.z - 1.0;
                    dented += 1;
                }
                q
            })
            .collect();
        source.push(Point3::new(15.0, 10.0, 60.0));
        let (result, h) = icp_point_to_plane_with_residuals(
            &source,
            &target,
            Isometry3::identity(),
            &IcpConfig::default(),
        );
        assert_eq!(h.inliers.len(), h.outliers.len());
        assert_eq!(h.unmatched, 1, "the far point has no correspondence");
        assert_eq!(h.matched() + h.unmatched, source.len() as u64);
        let inliers: u64 = h.inliers.iter().sum();
        let expected = (result.inlier_fraction * source.len() as f64).round() as u64;
        assert_eq!(inliers, expected, "{h:?}");
        // The dent lies 1 mm inside the nominal: far beyond the adaptive
        // scale (the ripple is 0.01 mm), so rejected, on the negative side.
        assert!(h.scale_mm < 0.5, "{h:?}");
        let centre = |i: usize| h.min_mm + (i as f64 + 0.5) * h.bin_width_mm;
        let outliers_below: u64 = h.below
            + (0..h.outliers.len())
                .filter(|&i| centre(i) < 0.0)
                .map(|i| h.outliers[i])
                .sum::<u64>();
        assert!(outliers_below >= dented, "{dented} dented points, {h:?}");
        // Every inlier bin lies within the kernel's cut-off.
        for (i, &n) in h.inliers.iter().enumerate() {
            if n > 0 {
                assert!(centre(i).abs() < h.scale_mm, "inliers in bin {i}: {h:?}");
            }
        }
        assert!((h.min_mm + HISTOGRAM_SPAN * h.scale_mm).abs() < 1e-12);
    }
}
