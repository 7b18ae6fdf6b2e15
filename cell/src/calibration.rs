//! The cell's calibration as the daemon keeps it (thesis
//! §3.2.2): computed from measurements by the routines of
//! `mend_geometry::calibration`, stored in the database with a version
//! (`cal-1`, `cal-2`, …; the newest is in use), and recorded with every scan
//! merged with it (the scan plan's `calibration_version`).
//!
//! The measurements: the fixture plate's origin and four corners as the
//! scanner sees them and where they are in F0 (→ `machine_from_scanner`),
//! and one point on the table seen by the scanner at three yaw angles and
//! at three pitch angles (→ the two axes, mapped into F0 with that
//! `machine_from_scanner`).

use mend_geometry::calibration::{
    axis_from_three_positions, machine_from_scanner_from_plate, table_from_axes, CalibrationError,
};
use mend_geometry::kinematics::TableKinematics;
use mend_geometry::math::{Isometry3, Matrix4, Point3, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::port::Calibration;

fn yaw_angles() -> [f64; 3] {
    [0.0, 45.0, 135.0]
}

fn pitch_angles() -> [f64; 3] {
    [-30.0, 0.0, 30.0]
}

/// `POST /api/v1/cell/calibration`: what the calibration routines take.
/// Millimetres and degrees.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationMeasurements {
    /// The plate's origin, then its four corners, as the scanner saw them
    /// (scanner frame).
    pub plate_in_scanner: [[f64; 3]; 5],
    /// The same five points in F0 (from the fixture drawing).
    pub plate_in_machine: [[f64; 3]; 5],
    /// One point on the table, seen by the scanner with the table at the
    /// three `yaw_angles_deg` (pitch 0).
    pub yaw_positions_in_scanner: [[f64; 3]; 3],
    /// Default 0°, 45°, 135° (the thesis's).
    #[serde(default = "yaw_angles")]
    pub yaw_angles_deg: [f64; 3],
    /// One point on the table, seen at the three `pitch_angles_deg` (yaw 0).
    pub pitch_positions_in_scanner: [[f64; 3]; 3],
    /// Default −30°, 0°, 30°.
    #[serde(default = "pitch_angles")]
    pub pitch_angles_deg: [f64; 3],
}

/// Why measurements make no calibration, naming which part.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeasurementError {
    #[error("plate: {0}")]
    Plate(CalibrationError),
    #[error("yaw axis: {0}")]
    Yaw(CalibrationError),
    #[error("pitch axis: {0}")]
    Pitch(CalibrationError),
}

impl CalibrationMeasurements {
    /// Runs the routines; the values to store (JSON, with the measurements).
    pub fn compute(&self) -> Result<serde_json::Value, MeasurementError> {
        let points =
            |ps: &[[f64; 3]]| -> Vec<Point3> { ps.iter().map(|p| Point3::from(*p)).collect() };
        let five =
            |ps: &[[f64; 3]; 5]| -> [Point3; 5] { std::array::from_fn(|i| Point3::from(ps[i])) };
        let machine_from_scanner = machine_from_scanner_from_plate(
            &five(&self.plate_in_scanner),
            &five(&self.plate_in_machine),
        )
        .map_err(MeasurementError::Plate)?;
        let in_machine = |ps: &[[f64; 3]; 3]| -> [Point3; 3] {
            let v = points(ps);
            std::array::from_fn(|i| machine_from_scanner * v[i])
        };
        let yaw = axis_from_three_positions(
            &in_machine(&self.yaw_positions_in_scanner),
            self.yaw_angles_deg,
        )
        .map_err(MeasurementError::Yaw)?;
        let pitch = axis_from_three_positions(
            &in_machine(&self.pitch_positions_in_scanner),
            self.pitch_angles_deg,
        )
        .map_err(MeasurementError::Pitch)?;
        let table = table_from_axes(yaw, pitch);
        Ok(json!({
            "machine_from_scanner": rows_from_isometry(&machine_from_scanner),
            "t_alpha": <[f64; 3]>::from(table.yaw_axis_point.coords),
            "yaw_axis": <[f64; 3]>::from(table.yaw_axis_direction),
            "t_beta": <[f64; 3]>::from(table.pitch_axis_point.coords),
            "pitch_axis": <[f64; 3]>::from(table.pitch_axis_direction),
            "measurements": self,
        }))
    }
}

#[derive(Deserialize)]
struct Stored {
    machine_from_scanner: [[f64; 4]; 4],
    t_alpha: [f64; 3],
    yaw_axis: [f64; 3],
    t_beta: [f64; 3],
    pitch_axis: [f64; 3],
}

/// The calibration stored as `version` with the values [`CalibrationMeasurements::compute`]
/// made (`data`); `Err` says what is unreadable. The daemon keeps them in
/// its database; the cell only reads the values.
pub fn from_stored(version: &str, data: &serde_json::Value) -> Result<Calibration, String> {
    let stored: Stored = serde_json::from_value(data.clone())
        .map_err(|e| format!("calibration {version} cannot be read: {e}"))?;
    let machine_from_scanner = isometry_from_rows(&stored.machine_from_scanner)
        .map_err(|e| format!("calibration {version}: {e}"))?;
    let unit = |v: [f64; 3]| {
        v.iter().all(|x| x.is_finite()) && v.iter().map(|x| x * x).sum::<f64>() > 1e-12
    };
    if !unit(stored.yaw_axis) || !unit(stored.pitch_axis) {
        return Err(format!("calibration {version}: an axis direction is zero"));
    }
    Ok(Calibration {
        machine_from_scanner,
        table: TableKinematics::from_axes(
            stored.t_alpha,
            stored.yaw_axis,
            stored.t_beta,
            stored.pitch_axis,
        ),
        version: version.to_owned(),
    })
}

/// The calibration in use, as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CalibrationView {
    /// `cal-N` (stored), `sim-default` (the simulator's own) or
    /// `uncalibrated` (none stored yet: `[table]` and the default scanner
    /// pose).
    pub version: String,
    pub machine_from_scanner: [[f64; 4]; 4],
    pub t_alpha: [f64; 3],
    pub yaw_axis: [f64; 3],
    pub t_beta: [f64; 3],
    pub pitch_axis: [f64; 3],
}

impl From<&Calibration> for CalibrationView {
    fn from(c: &Calibration) -> Self {
        CalibrationView {
            version: c.version.clone(),
            machine_from_scanner: rows_from_isometry(&c.machine_from_scanner),
            t_alpha: c.table.yaw_axis_point.coords.into(),
            yaw_axis: c.table.yaw_axis_direction.into(),
            t_beta: c.table.pitch_axis_point.coords.into(),
            pitch_axis: c.table.pitch_axis_direction.into(),
        }
    }
}

/// How far a rotation may be from orthonormal and still be taken as rigid.
const RIGID_TOLERANCE: f64 = 1e-6;

/// The rigid transform in a row-major 4×4, or why it is not one.
pub fn isometry_from_rows(rows: &[[f64; 4]; 4]) -> Result<Isometry3, String> {
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Err("the matrix has a non-finite entry".into());
    }
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    let last = m.row(3);
    if (last - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)).amax() > RIGID_TOLERANCE {
        return Err(format!(
            "the last row is {:?}; a rigid transform's is [0, 0, 0, 1]",
            rows[3]
        ));
    }
    let r: nalgebra::Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let err = (r.transpose() * r - nalgebra::Matrix3::identity()).amax();
    if err > RIGID_TOLERANCE || r.determinant() < 0.0 {
        return Err(format!(
            "the rotation part is not orthonormal with determinant +1 (off by {err:.2e}); \
             re-run the scanner calibration"
        ));
    }
    let rotation = nalgebra::UnitQuaternion::from_rotation_matrix(
        &nalgebra::Rotation3::from_matrix_unchecked(r),
    );
    let t = Vector3::new(rows[0][3], rows[1][3], rows[2][3]);
    Ok(Isometry3::from_parts(t.into(), rotation))
}

/// A row-major 4×4 of a rigid transform.
pub fn rows_from_isometry(iso: &Isometry3) -> [[f64; 4]; 4] {
    let m = iso.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}
