//! Rotary-table kinematics (thesis eq. 3.1–3.3, DESIGN.md "Frames").
//!
//! The table yaws by `a` about the yaw axis (through `t_alpha`, vertical at
//! home) and pitches by `b` about the pitch axis (through `t_beta`). The pitch
//! cradle carries the yaw platter, so a pose is "yaw first, then pitch":
//! `posed_from_home(a, b) = pitch(b) * yaw(a)`, both rotations about fixed
//! axes of F0 given at home. A point fixed to the part moves from
//! `point_at_home` to `posed_from_home(a, b) * point_at_home`; a view scanned
//! at (a, b) is merged back to the home pose with the inverse:
//! `point_in_machine = posed_from_home(a, b)^-1 * machine_from_scanner * point_in_scanner`.

use nalgebra::{Translation3, Unit, UnitQuaternion};

use crate::math::{Isometry3, Point3, Vector3};

/// Where the table's two axes are, in the machine frame F0 (mm), table at home.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableKinematics {
    /// A point on the yaw (A) axis: `t_alpha` in the thesis.
    pub yaw_axis_point: Point3,
    /// Direction of the yaw axis at home (unit; +z for a level table).
    pub yaw_axis_direction: Vector3,
    /// A point on the pitch (B) axis: `t_beta` in the thesis.
    pub pitch_axis_point: Point3,
    /// Direction of the pitch axis (unit; +x by default).
    pub pitch_axis_direction: Vector3,
}

impl Default for TableKinematics {
    fn default() -> Self {
        TableKinematics {
            yaw_axis_point: Point3::new(150.0, 150.0, 0.0),
            yaw_axis_direction: Vector3::z(),
            pitch_axis_point: Point3::new(150.0, 150.0, 0.0),
            pitch_axis_direction: Vector3::x(),
        }
    }
}

/// Rotation by `angle_deg` about the line through `point` along `direction`.
pub fn rotation_about_line(point: &Point3, direction: &Vector3, angle_deg: f64) -> Isometry3 {
    let axis = Unit::new_normalize(*direction);
    let rotation = UnitQuaternion::from_axis_angle(&axis, angle_deg.to_radians());
    // x -> R (x - p) + p
    let to_origin = Isometry3::from_parts(
        Translation3::from(-point.coords),
        UnitQuaternion::identity(),
    );
    let back = Isometry3::from_parts(Translation3::from(point.coords), UnitQuaternion::identity());
    back * Isometry3::from_parts(Translation3::identity(), rotation) * to_origin
}

impl TableKinematics {
    /// From the calibration as stored (config.toml `[table]`, plan.json):
    /// axis points in mm and axis directions (normalised here).
    pub fn from_axes(
        t_alpha: [f64; 3],
        yaw_axis: [f64; 3],
        t_beta: [f64; 3],
        pitch_axis: [f64; 3],
    ) -> TableKinematics {
        TableKinematics {
            yaw_axis_point: Point3::from(t_alpha),
            yaw_axis_direction: Vector3::from(yaw_axis).normalize(),
            pitch_axis_point: Point3::from(t_beta),
            pitch_axis_direction: Vector3::from(pitch_axis).normalize(),
        }
    }

    /// The rigid motion of the table from home to yaw `a_deg`, pitch `b_deg`.
    pub fn posed_from_home(&self, a_deg: f64, b_deg: f64) -> Isometry3 {
        let yaw = rotation_about_line(&self.yaw_axis_point, &self.yaw_axis_direction, a_deg);
        let pitch = rotation_about_line(&self.pitch_axis_point, &self.pitch_axis_direction, b_deg);
        pitch * yaw
    }

    /// Maps a point seen by the scanner with the table at (a, b) to the
    /// machine frame with the table at home.
    pub fn home_from_scanner(
        &self,
        machine_from_scanner: &Isometry3,
        a_deg: f64,
        b_deg: f64,
    ) -> Isometry3 {
        self.posed_from_home(a_deg, b_deg).inverse() * machine_from_scanner
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_turns_about_its_axis_and_pitch_tilts_the_platter() {
        let k = TableKinematics::default();
        // A point 10 mm from the yaw axis along +x goes to +y after 90° yaw.
        let p = Point3::new(160.0, 150.0, 5.0);
        let q = k.posed_from_home(90.0, 0.0) * p;
        assert!((q - Point3::new(150.0, 160.0, 5.0)).norm() < 1e-9, "{q}");
        // Pitch 90° about +x through (150,150,0): +z goes to -y.
        let top = Point3::new(150.0, 150.0, 10.0);
        let q = k.posed_from_home(0.0, 90.0) * top;
        assert!((q - Point3::new(150.0, 140.0, 0.0)).norm() < 1e-9, "{q}");
        // Points on both axes never move.
        let on_axes = Point3::new(150.0, 150.0, 0.0);
        assert!((k.posed_from_home(37.0, -52.0) * on_axes - on_axes).norm() < 1e-9);
    }

    #[test]
    fn merging_undoes_the_table_motion() {
        let k = TableKinematics::default();
        let machine_from_scanner = Isometry3::new(
            Vector3::new(100.0, -50.0, 600.0),
            Vector3::new(3.0, 0.1, 0.2),
        );
        let point_at_home = Point3::new(170.0, 140.0, 25.0);
        let (a, b) = (135.0, 30.0);
        let point_posed = k.posed_from_home(a, b) * point_at_home;
        let point_in_scanner = machine_from_scanner.inverse() * point_posed;
        let merged = k.home_from_scanner(&machine_from_scanner, a, b) * point_in_scanner;
        assert!((merged - point_at_home).norm() < 1e-9);
    }
}
