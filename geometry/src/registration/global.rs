//! Alignment of the nominal onto the scan with no initial guess (thesis
//! §3.4, in-situ: the scan stays put, the result is `machine_from_nominal`).
//!
//! The part sits on the plate at any yaw, tilted up to ~10°, on any of its
//! sides (its CAD z need not be the table's), the face on the plate unseen
//! and up to 15% of what is seen damaged. Hypotheses: every yaw step about
//! the machine z axis for each of the six rests (which CAD axis points
//! down) plus the four proper rotations that
//! map the nominal's principal axes onto the scan's; each is scouted by a
//! few iterations of coarse ICP on a voxel-thinned scan, the best few
//! distinct ones carried to the end of the coarse stage, and every one of
//! those that the coarse voxel cannot tell from the best (trimmed residual
//! and inlier share) is scouted at the medium voxel, where the best wins
//! and is refined to the end.
//! ICP moves the scan onto samples of the nominal (whose normals are exact,
//! from the CAD faces) and the result is inverted; the scan itself is never
//! moved.

use nalgebra::{Matrix3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion};
use rayon::prelude::*;

use super::icp::{
    icp_point_to_plane, icp_point_to_plane_with_residuals, IcpConfig, IcpResult, ResidualHistogram,
    Target,
};
use crate::cloud::filter::voxel_downsample;
use crate::cloud::{PointCloud, PointIndex};
use crate::math::{Isometry3, Point3, Vector3};

/// Alignment settings (config.toml `[align]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignConfig {
    /// Voxel for the hypothesis search (mm).
    pub coarse_voxel_mm: f64,
    /// Voxel for the intermediate refinement (mm).
    pub medium_voxel_mm: f64,
    /// Yaw hypotheses: 360° / this.
    pub yaw_steps: usize,
    /// An alignment whose inlier RMS is above this is refused (mm).
    pub max_rms_mm: f64,
    /// An alignment with fewer inliers than this share is refused.
    pub min_inlier_fraction: f64,
    /// Final ICP.
    pub icp: IcpConfig,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            coarse_voxel_mm: 3.0,
            medium_voxel_mm: 1.0,
            yaw_steps: 24,
            max_rms_mm: 0.6,
            min_inlier_fraction: 0.6,
            // A micrometre per step is far below what the scan resolves
            // (the placement bar is 30 µm); tighter, the steps only hover
            // in the noise until max_iterations.
            icp: IcpConfig {
                translation_tolerance_mm: 1e-4,
                rotation_tolerance_rad: 1e-6,
                ..IcpConfig::default()
            },
        }
    }
}

/// The nominal placed in the machine frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Alignment {
    pub machine_from_nominal: Isometry3,
    pub rms_mm: f64,
    pub inlier_fraction: f64,
    pub iterations: usize,
    pub converged: bool,
    pub hypotheses: usize,
    /// The point-to-plane residuals of the last ICP's final
    /// correspondences (scan points against the nominal samples).
    pub residuals: ResidualHistogram,
}

/// Why a scan could not be aligned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignError {
    #[error("only {points} scan points to align (need at least {needed}); check the scan and the cleaning settings")]
    TooFewPoints { points: usize, needed: usize },
    #[error("the nominal has no sampled surface points with normals; check the STL")]
    EmptyNominal,
    #[error(
        "the scan does not match the nominal: best alignment has RMS {rms_mm:.3} mm (limit {max_rms_mm} mm) \
         and {inlier_percent:.1}% inliers (need {min_percent:.0}%); check that the right part and nominal \
         are loaded, the scan covers the part, and the cleaning kept the part"
    )]
    NoMatch {
        rms_mm: f64,
        max_rms_mm: f64,
        inlier_percent: f64,
        min_percent: f64,
    },
}

fn principal_axes(points: &[Point3]) -> (Point3, Matrix3<f64>) {
    let n = points.len().max(1) as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - c;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov / n);
    // Columns sorted by decreasing eigenvalue.
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = Matrix3::zeros();
    for (k, &i) in order.iter().enumerate() {
        axes.set_column(k, &eig.eigenvectors.column(i));
    }
    if axes.determinant() < 0.0 {
        let flipped = -axes.column(2);
        axes.set_column(2, &flipped);
    }
    (Point3::from(c), axes)
}

fn centroid(points: &[Point3]) -> Point3 {
    Point3::from(
        points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len().max(1) as f64,
    )
}

/// The six ways a part can rest on the plate: which of its own axes points
/// down. With the yaw steps about the machine z axis they cover every
/// clamping within the ICP basin of one of them (a tilt on shims up to
/// ~10°), whatever side of the CAD frame is down.
fn rest_rotations() -> [UnitQuaternion<f64>; 6] {
    use std::f64::consts::{FRAC_PI_2, PI};
    [
        UnitQuaternion::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -FRAC_PI_2),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -FRAC_PI_2),
    ]
}

/// Candidate `nominal_from_machine` poses.
fn hypotheses(scan: &[Point3], nominal: &PointCloud, yaw_steps: usize) -> Vec<Isometry3> {
    let normals = nominal.normals.as_deref().unwrap_or(&[]);
    let scan_centre = centroid(scan);
    let mut out = Vec::new();
    for rest in rest_rotations() {
        // The nominal's seen side in this rest: everything but the face
        // towards the plate.
        let visible: Vec<Point3> = nominal
            .points
            .iter()
            .zip(normals)
            .filter(|(_, n)| (rest * *n).z > -0.5)
            .map(|(p, _)| *p)
            .collect();
        let nominal_centre = centroid(if visible.is_empty() {
            &nominal.points
        } else {
            &visible
        });
        // machine_from_nominal = T(scan_centre) R T(-nominal_centre); we need its inverse.
        let pose = |r: UnitQuaternion<f64>| {
            let machine_from_nominal = Translation3::from(scan_centre.coords)
                * r
                * Translation3::from(-nominal_centre.coords);
            machine_from_nominal.inverse()
        };
        for k in 0..yaw_steps.max(1) {
            let yaw = std::f64::consts::TAU * k as f64 / yaw_steps.max(1) as f64;
            out.push(pose(
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * rest,
            ));
        }
    }
    // The principal-axes poses centre the nominal's upright seen side, as
    // the scan's centroid is of what was seen.
    let upright: Vec<Point3> = nominal
        .points
        .iter()
        .zip(normals)
        .filter(|(_, n)| n.z > -0.5)
        .map(|(p, _)| *p)
        .collect();
    let nominal_centre = centroid(if upright.is_empty() {
        &nominal.points
    } else {
        &upright
    });
    let pose = |r: UnitQuaternion<f64>| {
        let machine_from_nominal =
            Translation3::from(scan_centre.coords) * r * Translation3::from(-nominal_centre.coords);
        machine_from_nominal.inverse()
    };
    let (_, scan_axes) = principal_axes(scan);
    let (_, nominal_axes) = principal_axes(&nominal.points);
    for signs in [
        [1.0, 1.0, 1.0],
        [-1.0, -1.0, 1.0],
        [-1.0, 1.0, -1.0],
        [1.0, -1.0, -1.0],
    ] {
        let flip = Matrix3::from_diagonal(&Vector3::new(signs[0], signs[1], signs[2]));
        let r = scan_axes * flip * nominal_axes.transpose();
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        out.push(pose(q));
    }
    out
}

/// The fewest scan points an alignment is attempted with.
const MIN_POINTS: usize = 100;

fn enough_points(points: usize) -> Result<(), AlignError> {
    if points < MIN_POINTS {
        return Err(AlignError::TooFewPoints {
            points,
            needed: MIN_POINTS,
        });
    }
    Ok(())
}

/// The nominal samples' normals, one per sample, or why they cannot be used.
fn nominal_normals(nominal: &PointCloud) -> Result<&[Vector3], AlignError> {
    nominal
        .normals
        .as_deref()
        .filter(|n| n.len() == nominal.len() && !n.is_empty())
        .ok_or(AlignError::EmptyNominal)
}

/// Trimmed score of an ICP result: lower is better.
fn score(result: &IcpResult) -> f64 {
    if result.inlier_fraction <= 0.0 {
        return f64::INFINITY;
    }
    result.rms_mm / result.inlier_fraction.powi(2)
}

/// Hypotheses scouted for this many coarse ICP iterations before the
/// weaker ones are dropped.
const SCOUT_ITERATIONS: usize = 6;
/// Distinct hypotheses refined to the end of the coarse stage. A part whose
/// outline repeats every 45° (the pyvista nut's octagon) has eight basins
/// that score alike after scouting, the true one among the worst of them:
/// all eight must go on for the medium stage to choose.
const KEEP_HYPOTHESES: usize = 8;

/// The global step: the hypotheses, each scouted by a few iterations of
/// coarse ICP on the voxel-thinned scan against `coarse_target` (the
/// nominal's surface at about the coarse voxel's density), the
/// [`KEEP_HYPOTHESES`] best distinct ones by trimmed score carried to the
/// end of the coarse stage, then those within [`COARSE_TIE_FACTOR`] of the
/// best scouted on the medium-thinned scan against `medium_target` for
/// [`MEDIUM_SCOUT_ITERATIONS`], and the best of those refined to the end. Both targets are in Fn with unit normals; they
/// need not be the final samples (uniform samples do, and cost nothing).
/// Returns the medium-stage result, checked against the RMS and inlier
/// limits.
pub fn search(
    scan: &[Point3],
    coarse_target: &PointCloud,
    medium_target: &PointCloud,
    config: &AlignConfig,
) -> Result<Alignment, AlignError> {
    enough_points(scan.len())?;
    let coarse_index = PointIndex::new(&coarse_target.points);
    let coarse_target_view = Target {
        points: &coarse_target.points,
        normals: nominal_normals(coarse_target)?,
        index: &coarse_index,
    };
    let scan_cloud = PointCloud::from_points(scan.to_vec());
    let (coarse, medium) = rayon::join(
        || voxel_downsample(&scan_cloud, config.coarse_voxel_mm).points,
        || voxel_downsample(&scan_cloud, config.medium_voxel_mm).points,
    );

    let coarse_icp = IcpConfig {
        max_correspondence_mm: 15.0,
        tukey_scale_mm: 6.0,
        min_scale_mm: 1.0,
        max_iterations: 25,
        translation_tolerance_mm: 1e-3,
        rotation_tolerance_rad: 1e-5,
        ..config.icp
    };
    let scout_icp = IcpConfig {
        max_iterations: SCOUT_ITERATIONS,
        ..coarse_icp
    };
    let candidates = hypotheses(scan, coarse_target, config.yaw_steps);
    let tried = candidates.len();
    let mut scouted: Vec<IcpResult> = candidates
        .into_par_iter()
        .map(|start| icp_point_to_plane(&coarse, &coarse_target_view, start, &scout_icp))
        .collect();
    // Several starts fall into one basin; keep the best few distinct ones.
    scouted.sort_by(|a, b| score(a).total_cmp(&score(b)));
    let mut scouted = distinct_poses(scouted, SCOUT_SAME_POSE_MM, SCOUT_SAME_POSE_DEG);
    scouted.truncate(KEEP_HYPOTHESES);
    let rest_icp = IcpConfig {
        max_iterations: coarse_icp.max_iterations.saturating_sub(SCOUT_ITERATIONS),
        ..coarse_icp
    };
    let coarse_results: Vec<IcpResult> = scouted
        .into_par_iter()
        .map(|scout| {
            if scout.converged {
                return scout;
            }
            let mut r = icp_point_to_plane(
                &coarse,
                &coarse_target_view,
                scout.target_from_source,
                &rest_icp,
            );
            r.iterations += scout.iterations;
            r
        })
        .collect();
    let finalists = coarse_ties(coarse_results);
    if finalists.is_empty() {
        return Err(AlignError::EmptyNominal);
    }

    let medium_index = PointIndex::new(&medium_target.points);
    let medium_target_view = Target {
        points: &medium_target.points,
        normals: nominal_normals(medium_target)?,
        index: &medium_index,
    };
    let medium_icp = IcpConfig {
        max_correspondence_mm: 4.0,
        tukey_scale_mm: 2.0,
        min_scale_mm: 0.5,
        max_iterations: 30,
        translation_tolerance_mm: 1e-3,
        rotation_tolerance_rad: 1e-5,
        ..config.icp
    };
    // With several finalists, each is scouted for a few medium iterations
    // and only the best goes on: a tie that the coarse voxel could not break
    // is broken within these (the nut's finalists converge in 5–6 and rank
    // the same after 4 as after 30), while a part whose finalists differ by
    // its own symmetry (the revolved part, up to 8 turned copies of one
    // placement) never converges in yaw, and refining every copy to the
    // iteration limit tripled the search's time for nothing.
    let (start, coarse_iterations, scout_iterations) = if finalists.len() == 1 {
        let only = &finalists[0];
        (only.target_from_source, only.iterations, 0)
    } else {
        let medium_scout_icp = IcpConfig {
            max_iterations: MEDIUM_SCOUT_ITERATIONS,
            ..medium_icp
        };
        let (scout, coarse_iterations) = finalists
            .into_par_iter()
            .map(|coarse_result| {
                let scout = icp_point_to_plane(
                    &medium,
                    &medium_target_view,
                    coarse_result.target_from_source,
                    &medium_scout_icp,
                );
                (scout, coarse_result.iterations)
            })
            .min_by(|a, b| score(&a.0).total_cmp(&score(&b.0)))
            .ok_or(AlignError::EmptyNominal)?;
        (
            scout.target_from_source,
            coarse_iterations,
            scout.iterations,
        )
    };
    let rest_medium_icp = IcpConfig {
        // At least one pass, for the residuals of the pose it ends on.
        max_iterations: medium_icp
            .max_iterations
            .saturating_sub(scout_iterations)
            .max(1),
        ..medium_icp
    };
    let (mut mid, residuals) =
        icp_point_to_plane_with_residuals(&medium, &medium_target_view, start, &rest_medium_icp);
    mid.iterations += scout_iterations;
    finish(mid, residuals, coarse_iterations, tried, config)
}

/// Coarse results scoring within this factor of the best cannot be told
/// apart at the coarse voxel: they go on to the medium stage, which decides.
/// A near-symmetric part needs it: the pyvista nut's octagonal outline
/// repeats every 45° but its coarsely faceted bore does not. Its eight
/// turned poses score within 4% of each other at 3 mm voxels (the true one
/// 6th), and the one taken before this was 90° off: 0.017 mm from the true
/// surface on average, yet with every thread facet 5–15° off the scanned one
/// and up to ~0.2 mm away, which the extraction reads as damage (4 false
/// regions). At the 1 mm voxel the true pose scores best (0.199 against
/// 0.200–0.202).
const COARSE_TIE_FACTOR: f64 = 1.25;
/// Medium-voxel iterations each of several finalists gets before all but
/// the best are dropped.
const MEDIUM_SCOUT_ITERATIONS: usize = 6;
/// Converged coarse results closer than this to a better one are the same
/// basin (mm, degrees): refining both would find the same pose twice.
const SAME_POSE_MM: f64 = 0.5;
const SAME_POSE_DEG: f64 = 0.5;
/// The same for scouts, which have moved only a few iterations: looser.
const SCOUT_SAME_POSE_MM: f64 = 2.0;
const SCOUT_SAME_POSE_DEG: f64 = 2.0;

/// `sorted` (best first) without the results within `mm` and `deg` of a
/// better one.
fn distinct_poses(sorted: Vec<IcpResult>, mm: f64, deg: f64) -> Vec<IcpResult> {
    let mut kept: Vec<IcpResult> = Vec::new();
    for r in sorted {
        let same = kept.iter().any(|k| {
            let diff = k.target_from_source.inverse() * r.target_from_source;
            diff.translation.vector.norm() < mm && diff.rotation.angle().to_degrees() < deg
        });
        if !same {
            kept.push(r);
        }
    }
    kept
}

/// The coarse results worth a medium-stage refinement, best first: those
/// tied with the best, one per distinct pose.
fn coarse_ties(mut results: Vec<IcpResult>) -> Vec<IcpResult> {
    results.sort_by(|a, b| score(a).total_cmp(&score(b)));
    let Some(best) = results.first().map(score).filter(|s| s.is_finite()) else {
        return results.into_iter().take(1).collect();
    };
    let tied: Vec<IcpResult> = results
        .into_iter()
        .take_while(|r| score(r) <= COARSE_TIE_FACTOR * best)
        .collect();
    distinct_poses(tied, SAME_POSE_MM, SAME_POSE_DEG)
}

/// Places the nominal in the machine frame from scratch: [`search`] with the
/// samples themselves as the medium target and their coarse-voxel thinning
/// as the coarse one, then point-to-plane ICP on every scan point.
pub fn align(
    scan: &[Point3],
    nominal: &PointCloud,
    config: &AlignConfig,
) -> Result<Alignment, AlignError> {
    enough_points(scan.len())?;
    let normals = nominal_normals(nominal)?;
    let coarse_target = voxel_downsample(nominal, config.coarse_voxel_mm / 2.0);
    let global = search(scan, &coarse_target, nominal, config)?;
    let index = PointIndex::new(&nominal.points);
    let target = Target {
        points: &nominal.points,
        normals,
        index: &index,
    };
    let (fine, residuals) = icp_point_to_plane_with_residuals(
        scan,
        &target,
        global.machine_from_nominal.inverse(),
        &config.icp,
    );
    finish(
        fine,
        residuals,
        global.iterations,
        global.hypotheses,
        config,
    )
}

/// Every this-many-th point is used for the first pass of [`refine`].
const SPARSE_STRIDE: usize = 4;

/// Refines a known alignment using only the scan points flagged in `use_point`
/// (the second pass, with the damaged points left out): coarse to fine,
/// first on every [`SPARSE_STRIDE`]th of them (tolerances ten times
/// looser), then on all of them.
pub fn refine(
    scan: &[Point3],
    use_point: &[bool],
    nominal: &PointCloud,
    machine_from_nominal: &Isometry3,
    config: &AlignConfig,
) -> Result<Alignment, AlignError> {
    let kept: Vec<Point3> = scan
        .iter()
        .zip(use_point)
        .filter(|(_, &u)| u)
        .map(|(p, _)| *p)
        .collect();
    enough_points(kept.len())?;
    let normals = nominal_normals(nominal)?;
    let index = PointIndex::new(&nominal.points);
    let target = Target {
        points: &nominal.points,
        normals,
        index: &index,
    };
    let mut start = machine_from_nominal.inverse();
    let mut iterations = 0;
    let sparse: Vec<Point3> = kept.iter().step_by(SPARSE_STRIDE).copied().collect();
    if sparse.len() >= MIN_POINTS {
        let loose = IcpConfig {
            translation_tolerance_mm: 10.0 * config.icp.translation_tolerance_mm,
            rotation_tolerance_rad: 10.0 * config.icp.rotation_tolerance_rad,
            ..config.icp
        };
        let first = icp_point_to_plane(&sparse, &target, start, &loose);
        start = first.target_from_source;
        iterations = first.iterations;
    }
    let (fine, residuals) = icp_point_to_plane_with_residuals(&kept, &target, start, &config.icp);
    finish(fine, residuals, iterations, 0, config)
}

fn finish(
    fine: IcpResult,
    residuals: ResidualHistogram,
    earlier_iterations: usize,
    tried: usize,
    config: &AlignConfig,
) -> Result<Alignment, AlignError> {
    if fine.rms_mm.is_nan()
        || fine.rms_mm > config.max_rms_mm
        || fine.inlier_fraction < config.min_inlier_fraction
    {
        return Err(AlignError::NoMatch {
            rms_mm: fine.rms_mm,
            max_rms_mm: config.max_rms_mm,
            inlier_percent: fine.inlier_fraction * 100.0,
            min_percent: config.min_inlier_fraction * 100.0,
        });
    }
    Ok(Alignment {
        machine_from_nominal: fine.target_from_source.inverse(),
        rms_mm: fine.rms_mm,
        inlier_fraction: fine.inlier_fraction,
        iterations: earlier_iterations + fine.iterations,
        converged: fine.converged,
        hypotheses: tried,
        residuals,
    })
}
