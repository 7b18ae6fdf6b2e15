//! The cell's calibration as the daemon keeps it (issue #7; thesis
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
use mend_geometry::math::Point3;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::executor::Calibration;
use crate::scan_plan::{isometry_from_rows, rows_from_isometry};
use crate::store::calibration::CalibrationRecord;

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

/// The calibration a stored record holds; `Err` says what is unreadable.
pub fn from_record(record: &CalibrationRecord) -> Result<Calibration, String> {
    let stored: Stored = serde_json::from_value(record.data.clone())
        .map_err(|e| format!("calibration {} cannot be read: {e}", record.version))?;
    let machine_from_scanner = isometry_from_rows(&stored.machine_from_scanner)
        .map_err(|e| format!("calibration {}: {e}", record.version))?;
    let unit = |v: [f64; 3]| {
        v.iter().all(|x| x.is_finite()) && v.iter().map(|x| x * x).sum::<f64>() > 1e-12
    };
    if !unit(stored.yaw_axis) || !unit(stored.pitch_axis) {
        return Err(format!(
            "calibration {}: an axis direction is zero",
            record.version
        ));
    }
    Ok(Calibration {
        machine_from_scanner,
        table: TableKinematics::from_axes(
            stored.t_alpha,
            stored.yaw_axis,
            stored.t_beta,
            stored.pitch_axis,
        ),
        version: record.version.clone(),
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
