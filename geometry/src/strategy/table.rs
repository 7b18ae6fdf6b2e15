//! Table angles ↔ tool direction (3+2 machining with the rotary table).
//!
//! The spindle is fixed along the machine's +z; the table turns the part
//! under it. With the table at (a, b) a direction `d` fixed to the part
//! (given at home) points along `R(a, b)·d`, `R = pitch(b)·yaw(a)`
//! ([`TableKinematics::posed_from_home`], thesis eq. 3.1–3.3). The tool
//! reaches along `d` when `R(a, b)·d = +z`, so the access axis of (a, b) is
//! `d = R(a, b)⁻¹·z`.

use crate::kinematics::TableKinematics;
use crate::math::Vector3;

/// The access axis (F0, table at home, part → tool) of table angles (a, b).
pub fn axis_for_angles(table: &TableKinematics, a_deg: f64, b_deg: f64) -> Vector3 {
    table.posed_from_home(a_deg, b_deg).rotation.inverse() * Vector3::z()
}

/// Table angles that point the tool along `axis`, with the pitch within
/// `(min_deg, max_deg)`; `None` when no pitch in range reaches it.
///
/// With yaw axis `w` and pitch axis `u` (unit), `d = yaw(−a)·pitch(−b)·z`.
/// Yaw leaves `w·d` unchanged, so the pitch solves the scalar equation
/// `w·pitch(−b)·z = w·d`, which by Rodrigues' formula is
/// `A cos b + B sin b + C = w·d`; the yaw is then the angle about `w`
/// between `pitch(−b)·z` and `d`. Works for calibrated, non-orthogonal axes.
pub fn angles_for_axis(
    table: &TableKinematics,
    axis: &Vector3,
    (min_deg, max_deg): (f64, f64),
) -> Option<(f64, f64)> {
    let d = axis.try_normalize(1e-12)?;
    let w = table.yaw_axis_direction.try_normalize(1e-12)?;
    let u = table.pitch_axis_direction.try_normalize(1e-12)?;
    let z = Vector3::z();
    let a_coef = w.dot(&z) - u.dot(&z) * w.dot(&u);
    let b_coef = -w.dot(&u.cross(&z));
    let c_coef = u.dot(&z) * w.dot(&u);
    let rho = a_coef.hypot(b_coef);
    if rho < 1e-12 {
        return None;
    }
    let cos = (w.dot(&d) - c_coef) / rho;
    if cos.abs() > 1.0 + 1e-9 {
        return None;
    }
    let phi = b_coef.atan2(a_coef);
    let delta = cos.clamp(-1.0, 1.0).acos();
    let tolerance = 1e-9;
    let mut pitches: Vec<f64> = [phi + delta, phi - delta]
        .iter()
        .map(|b| wrap_deg(b.to_degrees()))
        .filter(|b| *b >= min_deg - tolerance && *b <= max_deg + tolerance)
        .collect();
    pitches.sort_by(|x, y| x.abs().total_cmp(&y.abs()));
    for b in pitches {
        let b = b.clamp(min_deg, max_deg);
        let rotation_b = nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_unchecked(u),
            -b.to_radians(),
        );
        let v = rotation_b * z;
        let v_perp = v - w * w.dot(&v);
        let d_perp = d - w * w.dot(&d);
        let a = if v_perp.norm() < 1e-9 || d_perp.norm() < 1e-9 {
            0.0
        } else {
            // yaw(−a)·v = d about w.
            let theta = w.dot(&v_perp.cross(&d_perp)).atan2(v_perp.dot(&d_perp));
            wrap_deg(-theta.to_degrees())
        };
        let reached = axis_for_angles(table, a, b);
        if reached.angle(&d) < 1e-6 {
            return Some((a, b));
        }
    }
    None
}

/// An angle in (−180°, 180°].
fn wrap_deg(deg: f64) -> f64 {
    let mut x = deg % 360.0;
    if x <= -180.0 {
        x += 360.0;
    } else if x > 180.0 {
        x -= 360.0;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn home_points_the_tool_along_z() {
        let k = TableKinematics::default();
        assert!((axis_for_angles(&k, 0.0, 0.0) - Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn angles_for_an_axis_point_the_tool_along_it() {
        let k = TableKinematics::default();
        for d in [
            Vector3::new(-1.0, 0.0, 0.0),
            Vector3::new(0.3, -0.8, 0.2),
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.1, 0.1, 1.0),
        ] {
            let (a, b) = angles_for_axis(&k, &d, (-90.0, 90.0)).expect("reachable");
            assert!(
                axis_for_angles(&k, a, b).angle(&d.normalize()) < 1e-9,
                "{d}"
            );
            assert!((-90.0..=90.0).contains(&b));
            // Posing the table turns the axis onto the spindle.
            let up = k.posed_from_home(a, b).rotation * d.normalize();
            assert!((up - Vector3::z()).norm() < 1e-9);
        }
    }

    #[test]
    fn a_downward_axis_is_out_of_pitch_range() {
        let k = TableKinematics::default();
        assert_eq!(
            angles_for_axis(&k, &Vector3::new(0.2, 0.0, -1.0), (-90.0, 90.0)),
            None
        );
        assert!(angles_for_axis(&k, &Vector3::new(0.2, 0.0, -1.0), (-180.0, 180.0)).is_some());
    }

    #[test]
    fn calibrated_skewed_axes_are_solved_too() {
        let k = TableKinematics::from_axes(
            [150.0, 150.0, 0.0],
            [0.01, -0.02, 1.0],
            [150.0, 150.0, 0.0],
            [1.0, 0.03, 0.005],
        );
        let d = Vector3::new(-0.7, 0.2, 0.3);
        let (a, b) = angles_for_axis(&k, &d, (-90.0, 90.0)).expect("reachable");
        assert!(axis_for_angles(&k, a, b).angle(&d.normalize()) < 1e-9);
    }
}
