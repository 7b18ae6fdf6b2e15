//! Cell calibration routines (thesis §3.2.2, DESIGN.md "Frames").
//!
//! - [`machine_from_scanner_from_plate`]: where the scanner is, from the
//!   fixture plate's origin and four corners as the scanner sees them and
//!   as they are in the machine frame F0. The thesis builds the rotation
//!   with Rodrigues' formula from the plate's edges; with five
//!   correspondences the least-squares rigid fit (Kabsch / Horn, by SVD) is
//!   the same rotation when the measurements are exact and the best one
//!   when they are not, so that is what is solved here.
//! - [`axis_from_three_positions`]: a table axis from one point seen at
//!   three angles of that axis (yaw a ∈ {0°, 45°, 135°} in the thesis): the
//!   point runs on a circle about the axis, whose centre is a point on the
//!   axis and whose normal is its direction (circle through three points,
//!   thesis eq. 3.3).
//! - [`TableKinematics`] is assembled from the two axes.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

use crate::kinematics::TableKinematics;
use crate::math::{Isometry3, Point3, Vector3};

/// Why a calibration cannot be computed from the measurements given.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("the plate points are (nearly) collinear or coincident: measure the plate origin and its four corners")]
    DegeneratePlate,
    #[error("the plate points disagree with the plate by {rms_mm:.3} mm RMS after the best rigid fit (more than {limit_mm} mm): check which measured point is which corner")]
    PlateMismatch { rms_mm: f64, limit_mm: f64 },
    #[error("the fit puts the scanner below the plate: the corners were given in mirrored order (clockwise instead of counter-clockwise, or the other way round)")]
    ScannerBelowPlate,
    #[error("the three positions are (nearly) on one line: a point on the axis itself, or the same angle measured twice; use a point {min_radius_mm} mm or more off the axis")]
    DegenerateCircle { min_radius_mm: f64 },
    #[error("the three positions are {measured_deg:.2}° and {measured2_deg:.2}° apart about the fitted axis, but the table turned {expected_deg:.2}° and {expected2_deg:.2}°: a wrong angle, or a point that moved on the table")]
    AngleMismatch {
        measured_deg: f64,
        measured2_deg: f64,
        expected_deg: f64,
        expected2_deg: f64,
    },
    #[error("a measurement is not finite")]
    NotFinite,
}

/// Largest RMS misfit of the plate points accepted, mm: a swapped corner is
/// tens of millimetres off, scanner noise a fraction of one.
pub const PLATE_MISFIT_LIMIT_MM: f64 = 2.0;

/// The axis points must be at least this far from the axis, mm.
pub const MIN_RADIUS_MM: f64 = 5.0;

/// Largest disagreement between the turned and the measured angles, degrees.
pub const ANGLE_TOLERANCE_DEG: f64 = 1.0;

/// `machine_from_scanner` from the plate's origin and four corners: the
/// same five points measured by the scanner (`in_scanner`) and known in F0
/// (`in_machine`), in the same order.
pub fn machine_from_scanner_from_plate(
    in_scanner: &[Point3; 5],
    in_machine: &[Point3; 5],
) -> Result<Isometry3, CalibrationError> {
    if in_scanner
        .iter()
        .chain(in_machine)
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(CalibrationError::NotFinite);
    }
    let centroid = |ps: &[Point3; 5]| -> Point3 {
        Point3::from(ps.iter().map(|p| p.coords).sum::<Vector3>() / 5.0)
    };
    let (cs, cm) = (centroid(in_scanner), centroid(in_machine));
    // Each set must span a plane (two clearly non-zero spreads), or the
    // rotation about the line they lie on is free.
    let spans_a_plane = |ps: &[Point3; 5], c: &Point3| {
        let mut cov = Matrix3::zeros();
        for p in ps {
            cov += (p - c) * (p - c).transpose();
        }
        let mut sv: Vec<f64> = cov.singular_values().iter().copied().collect();
        sv.sort_by(|a, b| b.total_cmp(a));
        sv[0] > 1.0 && sv[1] > 1e-6 * sv[0]
    };
    if !spans_a_plane(in_scanner, &cs) || !spans_a_plane(in_machine, &cm) {
        return Err(CalibrationError::DegeneratePlate);
    }
    // Cross-covariance H = Σ (s − s̄)(m − m̄)ᵀ; R = V · diag(1, 1, det) · Uᵀ.
    let mut h = Matrix3::zeros();
    for (s, m) in in_scanner.iter().zip(in_machine) {
        h += (s - cs) * (m - cm).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(CalibrationError::DegeneratePlate);
    };
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let rotation = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation =
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation));
    let translation = cm.coords - rotation * cs.coords;
    let machine_from_scanner = Isometry3::from_parts(translation.into(), rotation);
    let rms_mm = (in_scanner
        .iter()
        .zip(in_machine)
        .map(|(s, m)| (machine_from_scanner * s - m).norm_squared())
        .sum::<f64>()
        / 5.0)
        .sqrt();
    if rms_mm > PLATE_MISFIT_LIMIT_MM {
        return Err(CalibrationError::PlateMismatch {
            rms_mm,
            limit_mm: PLATE_MISFIT_LIMIT_MM,
        });
    }
    // Five points on a plane fit a plate turned over as well as the real
    // one (a mirrored corner order): the scanner looks down on the plate
    // (+z of F0), so its origin must be above it.
    if machine_from_scanner.translation.vector.z <= cm.z {
        return Err(CalibrationError::ScannerBelowPlate);
    }
    Ok(machine_from_scanner)
}

/// A table axis from one point fixed to the table, seen at three angles of
/// that axis (`angles_deg`, increasing, e.g. 0°, 45°, 135°): a point on the
/// axis (the circle's centre) and its direction, oriented so that turning
/// the axis by a positive angle turns the point the right-hand way about it
/// (the sense [`TableKinematics::posed_from_home`] uses).
pub fn axis_from_three_positions(
    positions: &[Point3; 3],
    angles_deg: [f64; 3],
) -> Result<(Point3, Vector3), CalibrationError> {
    if positions
        .iter()
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
        || angles_deg.iter().any(|a| !a.is_finite())
    {
        return Err(CalibrationError::NotFinite);
    }
    let [p0, p1, p2] = *positions;
    // Circumcentre of the triangle (eq. 3.3): with a = p0 − p2, b = p1 − p2,
    // c = p2 + ((|a|² b − |b|² a) × (a × b)) / (2 |a × b|²).
    let a = p0 - p2;
    let b = p1 - p2;
    let axb = a.cross(&b);
    let area2 = axb.norm_squared();
    let degenerate = CalibrationError::DegenerateCircle {
        min_radius_mm: MIN_RADIUS_MM,
    };
    if area2 < 1e-12 {
        return Err(degenerate);
    }
    let centre = p2 + (a.norm_squared() * b - b.norm_squared() * a).cross(&axb) / (2.0 * area2);
    if (p0 - centre).norm() < MIN_RADIUS_MM {
        return Err(degenerate);
    }
    // The normal of the plane the point turns in, signed by the turning
    // sense: increasing angles run counter-clockwise about +normal.
    let mut direction = (p1 - p0).cross(&(p2 - p1)).normalize();
    let increasing = angles_deg[1] > angles_deg[0];
    if !increasing {
        direction = -direction;
    }
    let turned = |from: &Point3, to: &Point3| -> f64 {
        let (u, w) = (from - centre, to - centre);
        u.cross(&w).dot(&direction).atan2(u.dot(&w)).to_degrees()
    };
    let (m1, m2) = (turned(&p0, &p1), turned(&p1, &p2));
    let (e1, e2) = (angles_deg[1] - angles_deg[0], angles_deg[2] - angles_deg[1]);
    if (m1 - e1).abs() > ANGLE_TOLERANCE_DEG || (m2 - e2).abs() > ANGLE_TOLERANCE_DEG {
        return Err(CalibrationError::AngleMismatch {
            measured_deg: m1,
            measured2_deg: m2,
            expected_deg: e1,
            expected2_deg: e2,
        });
    }
    Ok((centre, direction))
}

/// The table from its two measured axes.
pub fn table_from_axes(yaw: (Point3, Vector3), pitch: (Point3, Vector3)) -> TableKinematics {
    TableKinematics {
        yaw_axis_point: yaw.0,
        yaw_axis_direction: yaw.1.normalize(),
        pitch_axis_point: pitch.0,
        pitch_axis_direction: pitch.1.normalize(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plate_in_machine() -> [Point3; 5] {
        // Origin at the plate centre, corners of a 300 mm plate.
        [
            Point3::new(150.0, 150.0, 0.0),
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(300.0, 0.0, 0.0),
            Point3::new(300.0, 300.0, 0.0),
            Point3::new(0.0, 300.0, 0.0),
        ]
    }

    #[test]
    fn the_scanner_pose_comes_back_from_the_plate() {
        let truth = Isometry3::new(
            Vector3::new(120.0, -380.0, 520.0),
            Vector3::new(2.2, 0.3, -0.4),
        );
        let machine = plate_in_machine();
        let scanner_from_machine = truth.inverse();
        // Scanner noise of a few tenths of a millimetre per point.
        let noise = [
            Vector3::new(0.2, -0.1, 0.0),
            Vector3::new(-0.1, 0.2, 0.1),
            Vector3::new(0.0, -0.2, 0.2),
            Vector3::new(0.1, 0.1, -0.2),
            Vector3::new(-0.2, 0.0, -0.1),
        ];
        let seen: [Point3; 5] =
            std::array::from_fn(|i| scanner_from_machine * machine[i] + noise[i]);
        let fitted = machine_from_scanner_from_plate(&seen, &machine).expect("fits");
        let error = (fitted.inverse() * truth).rotation.angle().to_degrees();
        assert!(error < 0.1, "rotation off by {error}°");
        let centre = Point3::new(150.0, 150.0, 30.0);
        let off = (fitted * (scanner_from_machine * centre) - centre).norm();
        assert!(off < 0.3, "the plate centre lands {off} mm off");
    }

    #[test]
    fn a_swapped_corner_or_a_line_of_points_is_refused() {
        let machine = plate_in_machine();
        let scanner_from_machine =
            Isometry3::new(Vector3::new(-150.0, -150.0, -500.0), Vector3::zeros());
        let mut seen = machine.map(|p| scanner_from_machine * p);
        seen.swap(1, 2);
        assert!(matches!(
            machine_from_scanner_from_plate(&seen, &machine),
            Err(CalibrationError::PlateMismatch { .. })
        ));
        // Corners 1 and 3 swapped is the plate turned over about a diagonal:
        // a rigid fit, with the scanner under the table.
        let mut mirrored = machine.map(|p| scanner_from_machine * p);
        mirrored.swap(1, 3);
        assert_eq!(
            machine_from_scanner_from_plate(&mirrored, &machine),
            Err(CalibrationError::ScannerBelowPlate)
        );
        let line: [Point3; 5] = std::array::from_fn(|i| Point3::new(i as f64 * 10.0, 0.0, 0.0));
        assert_eq!(
            machine_from_scanner_from_plate(&line, &line),
            Err(CalibrationError::DegeneratePlate)
        );
    }

    #[test]
    fn the_yaw_and_pitch_axes_come_back_from_three_positions() {
        // A table whose axes are neither where nor as the defaults are.
        let truth = TableKinematics {
            yaw_axis_point: Point3::new(152.0, 147.5, -3.0),
            yaw_axis_direction: Vector3::new(0.01, -0.02, 1.0).normalize(),
            pitch_axis_point: Point3::new(150.5, 149.0, -40.0),
            pitch_axis_direction: Vector3::new(1.0, 0.015, 0.0).normalize(),
        };
        let marker = Point3::new(190.0, 160.0, 12.0);
        let angles = [0.0, 45.0, 135.0];
        let yaw_positions = angles.map(|a| truth.posed_from_home(a, 0.0) * marker);
        let (point, direction) = axis_from_three_positions(&yaw_positions, angles).expect("yaw");
        assert!(
            direction.dot(&truth.yaw_axis_direction) > 1.0 - 1e-9,
            "{direction}"
        );
        // The centre lies on the true axis.
        let off = (point - truth.yaw_axis_point)
            .cross(&truth.yaw_axis_direction)
            .norm();
        assert!(off < 1e-6, "centre {off} mm off the yaw axis");

        let pitch_angles = [-30.0, 0.0, 30.0];
        let pitch_positions = pitch_angles.map(|b| truth.posed_from_home(0.0, b) * marker);
        let (point, direction) =
            axis_from_three_positions(&pitch_positions, pitch_angles).expect("pitch");
        assert!(
            direction.dot(&truth.pitch_axis_direction) > 1.0 - 1e-9,
            "{direction}"
        );
        let off = (point - truth.pitch_axis_point)
            .cross(&truth.pitch_axis_direction)
            .norm();
        assert!(off < 1e-6, "centre {off} mm off the pitch axis");

        let table = table_from_axes(
            axis_from_three_positions(&yaw_positions, angles).unwrap(),
            (point, direction),
        );
        let p = Point3::new(170.0, 130.0, 25.0);
        let (a, b) = (75.0, -20.0);
        assert!((table.posed_from_home(a, b) * p - truth.posed_from_home(a, b) * p).norm() < 1e-6);
    }

    #[test]
    fn wrong_angles_and_points_on_the_axis_are_refused() {
        let table = TableKinematics::default();
        let marker = Point3::new(190.0, 160.0, 12.0);
        let positions = [0.0, 45.0, 135.0].map(|a| table.posed_from_home(a, 0.0) * marker);
        assert!(matches!(
            axis_from_three_positions(&positions, [0.0, 90.0, 135.0]),
            Err(CalibrationError::AngleMismatch { .. })
        ));
        let on_axis = Point3::new(150.0, 150.0, 10.0);
        let positions = [0.0, 45.0, 135.0].map(|a| table.posed_from_home(a, 0.0) * on_axis);
        assert!(matches!(
            axis_from_three_positions(&positions, [0.0, 45.0, 135.0]),
            Err(CalibrationError::DegenerateCircle { .. })
        ));
    }
}
