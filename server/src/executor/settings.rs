//! `[job]` in config.toml: how the daemon runs a repair job on the cell.

use serde::{Deserialize, Serialize};

/// `[job]`: how the daemon runs a repair job on the cell.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct JobSettings {
    /// Table angles (a yaw, b pitch; degrees) of the views every scan takes.
    pub scan_views_deg: Vec<[f64; 2]>,
    /// Re-scan after milling vs the prepared part: largest allowed p95 of
    /// |deviation| (mm). The thesis measured 0.2–0.3 mm on its cell.
    pub machined_p95_tolerance_mm: f64,
    /// Re-scan after deposition vs the nominal: largest allowed p95 (mm).
    pub printed_p95_tolerance_mm: f64,
    /// A re-scan out of tolerance fails the step (true) or is only reported.
    pub fail_out_of_tolerance: bool,
}

impl Default for JobSettings {
    fn default() -> Self {
        JobSettings {
            scan_views_deg: (0..6).map(|i| [60.0 * i as f64, -20.0]).collect(),
            machined_p95_tolerance_mm: 0.3,
            printed_p95_tolerance_mm: 0.5,
            fail_out_of_tolerance: true,
        }
    }
}

impl JobSettings {
    pub fn validate(&self) -> Result<(), String> {
        if self.scan_views_deg.is_empty() {
            return Err("job.scan_views_deg is empty; list at least one [a, b] view".into());
        }
        for [a, b] in &self.scan_views_deg {
            if !a.is_finite() || !b.is_finite() || b.abs() > 90.0 {
                return Err(format!(
                    "job.scan_views_deg has view [{a}, {b}]; pitch b must be within -90..90 degrees"
                ));
            }
        }
        for (key, v) in [
            ("machined_p95_tolerance_mm", self.machined_p95_tolerance_mm),
            ("printed_p95_tolerance_mm", self.printed_p95_tolerance_mm),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!(
                    "job.{key} must be a positive number of mm, not {v}"
                ));
            }
        }
        Ok(())
    }
}
