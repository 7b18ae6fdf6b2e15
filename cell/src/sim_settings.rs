//! `[sim]` in config.toml: the simulated world behind `kind = "sim"`
//! devices, and the faults it can be given (thesis §5.2, §3.2.2).

use mend_geometry::synth::DamageKind;
use serde::{Deserialize, Serialize};

/// `[sim]`: the simulated world behind `kind = "sim"` devices.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSettings {
    /// Damage the simulator gives a loaded part: cavity, abrasion,
    /// attrition or fracture, at the top of the part.
    pub damage: String,
    /// Its size (cavity radius, …), mm.
    pub damage_size_mm: f64,
    /// Fault: where the tool really cuts relative to where the scanner
    /// thinks it does (thesis §5.2), mm in F0. Default [0, 0, 0].
    pub tool_offset_mm: [f64; 3],
    /// Fault: actual / commanded travel per axis (a wrong steps-per-mm),
    /// about the table centre. Default [1, 1, 1].
    pub axis_scale: [f64; 3],
    /// Fault: the table's real yaw (A) axis leans this many degrees about
    /// the pitch axis away from the calibrated one (thesis §3.2.2: the
    /// yaw axis is measured, not assumed vertical), so views taken at
    /// different yaws no longer merge onto one another. Default 0.
    pub yaw_axis_tilt_deg: f64,
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            damage: "cavity".into(),
            damage_size_mm: 4.0,
            tool_offset_mm: [0.0; 3],
            axis_scale: [1.0; 3],
            yaw_axis_tilt_deg: 0.0,
        }
    }
}

impl SimSettings {
    pub fn damage_kind(&self) -> Result<DamageKind, String> {
        match self.damage.as_str() {
            "cavity" => Ok(DamageKind::Cavity),
            "abrasion" => Ok(DamageKind::Abrasion),
            "attrition" => Ok(DamageKind::Attrition),
            "fracture" => Ok(DamageKind::Fracture),
            other => Err(format!(
                "sim.damage = {other:?}; use cavity, abrasion, attrition or fracture"
            )),
        }
    }

    pub fn check(&self) -> Result<(), String> {
        self.damage_kind()?;
        if !(self.damage_size_mm > 0.0 && self.damage_size_mm <= 50.0) {
            return Err(format!(
                "sim.damage_size_mm = {} must be within 0..50 mm",
                self.damage_size_mm
            ));
        }
        if self
            .axis_scale
            .iter()
            .any(|s| !(s.is_finite() && (0.9..=1.1).contains(s)))
        {
            return Err("sim.axis_scale entries must be within 0.9..1.1".into());
        }
        if self
            .tool_offset_mm
            .iter()
            .any(|v| !(v.is_finite() && v.abs() <= 10.0))
        {
            return Err("sim.tool_offset_mm entries must be within -10..10 mm".into());
        }
        if !(self.yaw_axis_tilt_deg.is_finite() && self.yaw_axis_tilt_deg.abs() <= 5.0) {
            return Err("sim.yaw_axis_tilt_deg must be within -5..5 degrees".into());
        }
        Ok(())
    }

    /// The table the simulator really has: `calibrated` with the yaw axis
    /// leaning by `yaw_axis_tilt_deg` about the pitch axis.
    pub fn real_table(
        &self,
        calibrated: &mend_geometry::kinematics::TableKinematics,
    ) -> mend_geometry::kinematics::TableKinematics {
        let lean = nalgebra::Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(calibrated.pitch_axis_direction),
            self.yaw_axis_tilt_deg.to_radians(),
        );
        mend_geometry::kinematics::TableKinematics {
            yaw_axis_direction: lean * calibrated.yaw_axis_direction,
            ..*calibrated
        }
    }
}
