//! The scan plan: which raw views were taken at which table angles, and the
//! calibration that merges them (`machine_from_scanner`, the table axes).
//! Written by `mendcell synth` and the scan step, read by `mendcell merge`.
//!
//! ```json
//! {"machine_from_scanner": [[r00,r01,r02,tx],[…],[…],[0,0,0,1]],
//!  "t_alpha": [x,y,z], "t_beta": [x,y,z],
//!  "yaw_axis": [0,0,1], "pitch_axis": [1,0,0],
//!  "views": [{"file": "views/view_00.ply", "alpha_deg": 0.0, "beta_deg": 30.0}]}
//! ```
//! View files are relative to the plan's directory; `yaw_axis` and
//! `pitch_axis` are optional with those defaults. Millimetres and degrees.

use std::path::{Path, PathBuf};

use mend_geometry::kinematics::TableKinematics;
use mend_geometry::math::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

/// One raw view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanView {
    /// PLY in the scanner frame, relative to the plan's directory.
    pub file: String,
    pub alpha_deg: f64,
    pub beta_deg: f64,
}

fn default_yaw_axis() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

fn default_pitch_axis() -> [f64; 3] {
    [1.0, 0.0, 0.0]
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanPlan {
    /// Rigid 4×4, row-major, mm.
    pub machine_from_scanner: [[f64; 4]; 4],
    /// A point on the yaw axis, F0 at home (mm).
    pub t_alpha: [f64; 3],
    /// A point on the pitch axis, F0 at home (mm).
    pub t_beta: [f64; 3],
    #[serde(default = "default_yaw_axis")]
    pub yaw_axis: [f64; 3],
    #[serde(default = "default_pitch_axis")]
    pub pitch_axis: [f64; 3],
    pub views: Vec<PlanView>,
}

#[derive(Debug, thiserror::Error)]
pub enum ScanPlanError {
    #[error("cannot read scan plan {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot write scan plan {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error(
        "scan plan {path} is not valid JSON for a plan (line {line}, column {column}): {message}"
    )]
    Parse {
        path: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("scan plan {path}: {reason}")]
    Invalid { path: String, reason: String },
}

// The row-major 4×4 form of a rigid transform is shared with the stored
// calibrations, which the cell crate reads.
pub use mend_cell::calibration::{isometry_from_rows, rows_from_isometry};

impl ScanPlan {
    pub fn new(
        machine_from_scanner: &Isometry3,
        table: &TableKinematics,
        views: Vec<PlanView>,
    ) -> ScanPlan {
        let a = |v: &Vector3| [v.x, v.y, v.z];
        ScanPlan {
            machine_from_scanner: rows_from_isometry(machine_from_scanner),
            t_alpha: a(&table.yaw_axis_point.coords),
            t_beta: a(&table.pitch_axis_point.coords),
            yaw_axis: a(&table.yaw_axis_direction),
            pitch_axis: a(&table.pitch_axis_direction),
            views,
        }
    }

    /// Reads and checks a plan.
    pub fn load(path: &Path) -> Result<ScanPlan, ScanPlanError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ScanPlanError::Read {
            path: name.clone(),
            source,
        })?;
        let plan: ScanPlan = serde_json::from_str(&text).map_err(|e| ScanPlanError::Parse {
            path: name.clone(),
            line: e.line(),
            column: e.column(),
            message: e.to_string(),
        })?;
        plan.validate()
            .map_err(|reason| ScanPlanError::Invalid { path: name, reason })?;
        Ok(plan)
    }

    /// Writes the plan as pretty JSON.
    pub fn save(&self, path: &Path) -> Result<(), ScanPlanError> {
        let name = path.display().to_string();
        self.validate().map_err(|reason| ScanPlanError::Invalid {
            path: name.clone(),
            reason,
        })?;
        let mut text = serde_json::to_string_pretty(self).map_err(|e| ScanPlanError::Invalid {
            path: name.clone(),
            reason: e.to_string(),
        })?;
        text.push('\n');
        std::fs::write(path, text).map_err(|source| ScanPlanError::Write { path: name, source })
    }

    /// Checks the calibration and the views; says what is wrong.
    pub fn validate(&self) -> Result<(), String> {
        isometry_from_rows(&self.machine_from_scanner)
            .map_err(|e| format!("machine_from_scanner: {e}"))?;
        for (name, v) in [("t_alpha", self.t_alpha), ("t_beta", self.t_beta)] {
            if v.iter().any(|c| !c.is_finite()) {
                return Err(format!("{name} {v:?} has a non-finite coordinate"));
            }
        }
        for (name, v) in [("yaw_axis", self.yaw_axis), ("pitch_axis", self.pitch_axis)] {
            let n = Vector3::from(v).norm();
            if !(n.is_finite() && n > 1e-9) {
                return Err(format!(
                    "{name} {v:?} is not a direction; give a non-zero vector"
                ));
            }
        }
        if self.views.is_empty() {
            return Err("the plan lists no views; add at least one".into());
        }
        for (i, v) in self.views.iter().enumerate() {
            if v.file.trim().is_empty() {
                return Err(format!("view {i} has an empty file name"));
            }
            if Path::new(&v.file).is_absolute() {
                return Err(format!(
                    "view {i} file {} is absolute; give it relative to the plan's directory",
                    v.file
                ));
            }
            if !(v.alpha_deg.is_finite() && v.beta_deg.is_finite()) {
                return Err(format!("view {i} has a non-finite table angle"));
            }
        }
        Ok(())
    }

    /// `machine_from_scanner` as a transform (the plan must have been checked).
    pub fn machine_from_scanner(&self) -> Result<Isometry3, String> {
        isometry_from_rows(&self.machine_from_scanner)
    }

    pub fn table(&self) -> TableKinematics {
        TableKinematics::from_axes(self.t_alpha, self.yaw_axis, self.t_beta, self.pitch_axis)
    }

    /// Where view `view`'s file is, for a plan read from `plan_path`.
    pub fn view_path(&self, plan_path: &Path, view: &PlanView) -> PathBuf {
        plan_path
            .parent()
            .unwrap_or_else(|| Path::new("."))
            .join(&view.file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> ScanPlan {
        let m = Isometry3::new(
            Vector3::new(150.0, -260.0, 430.0),
            Vector3::new(2.5, 0.1, 0.0),
        );
        ScanPlan::new(
            &m,
            &TableKinematics::default(),
            vec![PlanView {
                file: "views/view_00.ply".into(),
                alpha_deg: 0.0,
                beta_deg: 30.0,
            }],
        )
    }

    #[test]
    fn scan_plan_round_trips_and_axes_default() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("plan.json");
        let p = plan();
        p.save(&path).expect("save");
        let back = ScanPlan::load(&path).expect("load");
        assert_eq!(back, p);
        let m = back.machine_from_scanner().expect("rigid");
        let orig = Isometry3::new(
            Vector3::new(150.0, -260.0, 430.0),
            Vector3::new(2.5, 0.1, 0.0),
        );
        assert!((m.to_homogeneous() - orig.to_homogeneous()).amax() < 1e-12);
        let text = r#"{"machine_from_scanner": [[1,0,0,0],[0,1,0,0],[0,0,1,500],[0,0,0,1]],
            "t_alpha": [150,150,0], "t_beta": [150,150,0],
            "views": [{"file": "a.ply", "alpha_deg": 10, "beta_deg": 0}]}"#;
        std::fs::write(&path, text).expect("write");
        let p = ScanPlan::load(&path).expect("load");
        assert_eq!(p.yaw_axis, [0.0, 0.0, 1.0]);
        assert_eq!(p.pitch_axis, [1.0, 0.0, 0.0]);
        assert_eq!(p.view_path(&path, &p.views[0]), dir.path().join("a.ply"));
    }

    #[test]
    fn scan_plan_errors_say_what_is_wrong() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("plan.json");
        assert!(matches!(
            ScanPlan::load(&path),
            Err(ScanPlanError::Read { .. })
        ));
        std::fs::write(&path, "{\"views\": [").expect("write");
        assert!(matches!(
            ScanPlan::load(&path),
            Err(ScanPlanError::Parse { .. })
        ));
        let mut p = plan();
        p.machine_from_scanner[0][0] = 2.0;
        let e = p.save(&path).expect_err("not rigid");
        assert!(e.to_string().contains("orthonormal"), "{e}");
        let mut p = plan();
        p.views.clear();
        assert!(p
            .save(&path)
            .expect_err("no views")
            .to_string()
            .contains("no views"));
        let mut p = plan();
        p.views[0].file = "/abs/view.ply".into();
        assert!(p.validate().is_err());
    }
}
