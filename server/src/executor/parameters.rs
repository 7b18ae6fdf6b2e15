//! The parameters an operator picks for one job (the dashboard's new-job
//! form; `parameters` of `POST /api/v1/jobs`). Each overrides one
//! config.toml value for that job only: the prepare step plans the cut and
//! both programs with them. They are checked when the job is created (so a
//! job that exists has parameters its steps accept) and again when the step
//! runs (a job stored by an older daemon may not).

use serde::Serialize;
use serde_json::Value;

use crate::config::Settings;

/// One parameter a job may carry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct JobParameter {
    /// The key in the job's `parameters` object (its unit is in the name).
    pub key: &'static str,
    /// What it is, for people.
    pub label: &'static str,
    /// `mm` or `deg`.
    pub unit: &'static str,
    /// Smallest and largest accepted value (in `unit`).
    pub min: f64,
    pub max: f64,
    /// The config.toml value it replaces for the job.
    pub overrides: &'static str,
}

/// Milling stepover as a share of the tool diameter: the range
/// `toolpath.mill.step_over_fraction` accepts (0.4 D keeps the raster's
/// cusps under the tool's corner; thesis §5.2).
const STEPOVER_FRACTION: (f64, f64) = (0.05, 0.4);
const TOOL_DIAMETER_MM: (f64, f64) = (1.0, 20.0);

/// Every parameter a job may carry. The ranges are what this cell can run
/// (a PTA bead of 0.5–20 mm, layers of 0.1–5 mm, end mills of 1–20 mm);
/// they lie inside the ranges the planners themselves accept.
pub static JOB_PARAMETERS: [JobParameter; 6] = [
    JobParameter {
        key: "tool_diameter_mm",
        label: "Milling tool diameter",
        unit: "mm",
        min: TOOL_DIAMETER_MM.0,
        max: TOOL_DIAMETER_MM.1,
        overrides: "strategy.mill_diameter_mm and the diameter_mm of [[toolpath.tools]] number toolpath.mill.tool",
    },
    JobParameter {
        key: "clearance_angle_deg",
        label: "Wall clearance angle from the tool axis",
        unit: "deg",
        min: 0.0,
        max: 60.0,
        overrides: "strategy.min_wall_deg",
    },
    JobParameter {
        key: "layer_height_mm",
        label: "Deposition layer height",
        unit: "mm",
        min: 0.1,
        max: 5.0,
        overrides: "toolpath.deposit.layer_height_mm",
    },
    JobParameter {
        key: "bead_width_mm",
        label: "Deposition bead width",
        unit: "mm",
        min: 0.5,
        max: 20.0,
        overrides: "toolpath.deposit.bead_width_mm",
    },
    JobParameter {
        key: "stepover_mm",
        label: "Milling stepover (0.05 to 0.4 × the tool diameter)",
        unit: "mm",
        min: STEPOVER_FRACTION.0 * TOOL_DIAMETER_MM.0,
        max: STEPOVER_FRACTION.1 * TOOL_DIAMETER_MM.1,
        overrides: "toolpath.mill.step_over_fraction (stepover / tool diameter)",
    },
    JobParameter {
        key: "margin_mm",
        label: "Cut margin beyond the damage",
        unit: "mm",
        min: 0.0,
        max: 10.0,
        overrides: "strategy.margin_mm",
    },
];

/// A parameter the job cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct ParameterError {
    /// The parameter at fault (empty when it is the object itself).
    pub key: String,
    pub message: String,
}

fn error(key: &str, message: String) -> ParameterError {
    ParameterError {
        key: key.to_owned(),
        message,
    }
}

fn unit_text(unit: &str) -> &str {
    if unit == "deg" {
        "°"
    } else {
        " mm"
    }
}

/// A parameter with its value for a job that does not set it (from the
/// daemon's config.toml), for the new-job form.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct JobParameterDefault {
    #[serde(flatten)]
    pub parameter: JobParameter,
    /// The value config.toml gives it.
    pub default: f64,
}

/// The mill the toolpath planner cuts with, or None when
/// `toolpath.mill.tool` names no tool (config validation refuses that).
fn mill_tool_diameter(settings: &Settings) -> Option<f64> {
    let t = &settings.toolpath;
    t.tools
        .iter()
        .find(|tool| tool.number == t.mill.tool)
        .map(|tool| tool.diameter_mm)
}

/// Every parameter with the value config.toml gives it.
pub fn defaults(settings: &Settings) -> Vec<JobParameterDefault> {
    let diameter = mill_tool_diameter(settings).unwrap_or(settings.strategy.mill_diameter_mm);
    JOB_PARAMETERS
        .iter()
        .map(|p| JobParameterDefault {
            parameter: *p,
            default: match p.key {
                "tool_diameter_mm" => diameter,
                "clearance_angle_deg" => settings.strategy.min_wall_deg,
                "layer_height_mm" => settings.toolpath.deposit.layer_height_mm,
                "bead_width_mm" => settings.toolpath.deposit.bead_width_mm,
                "stepover_mm" => settings.toolpath.mill.step_over_fraction * diameter,
                "margin_mm" => settings.strategy.margin_mm,
                other => unreachable!("JOB_PARAMETERS lists {other} without a default"),
            },
        })
        .collect()
}

/// Reads and range-checks the job's parameters: an object of known keys
/// with finite numbers in range.
fn values(parameters: &Value) -> Result<Vec<(&'static JobParameter, f64)>, ParameterError> {
    let Some(object) = parameters.as_object() else {
        return Err(error(
            "",
            "parameters must be a JSON object like {\"layer_height_mm\": 0.8}".into(),
        ));
    };
    let mut out = Vec::new();
    for (key, value) in object {
        let Some(p) = JOB_PARAMETERS.iter().find(|p| p.key == key) else {
            let known: Vec<&str> = JOB_PARAMETERS.iter().map(|p| p.key).collect();
            return Err(error(
                key,
                format!(
                    "parameters has an unknown key `{key}`; a job takes {}",
                    known.join(", ")
                ),
            ));
        };
        let u = unit_text(p.unit);
        let range = format!("{}{u} to {}{u}", p.min, p.max);
        let Some(v) = value.as_f64().filter(|v| v.is_finite()) else {
            return Err(error(
                key,
                format!("parameter {key} must be a number ({range}), not {value}"),
            ));
        };
        if !(p.min..=p.max).contains(&v) {
            return Err(error(
                key,
                format!(
                    "parameter {key} = {v}{u} is out of range: {} must be {range}",
                    p.label.to_lowercase()
                ),
            ));
        }
        out.push((p, v));
    }
    Ok(out)
}

/// The daemon's settings with the job's parameters in place, checked the
/// way config.toml is (the cut's tool shape and the toolpath planner's
/// ranges), so a job is refused at creation rather than failing in its
/// prepare step.
pub fn job_settings(settings: &Settings, parameters: &Value) -> Result<Settings, ParameterError> {
    let given = values(parameters)?;
    let mut s = settings.clone();
    for &(p, v) in &given {
        match p.key {
            "tool_diameter_mm" => {
                s.strategy.mill_diameter_mm = v;
                let number = s.toolpath.mill.tool;
                let tool = s.toolpath.tools.iter_mut().find(|t| t.number == number);
                let Some(tool) = tool else {
                    return Err(error(
                        p.key,
                        format!("toolpath.mill.tool = {number} names no [[toolpath.tools]] entry in config.toml; fix the configuration before setting tool_diameter_mm"),
                    ));
                };
                tool.diameter_mm = v;
            }
            "clearance_angle_deg" => s.strategy.min_wall_deg = v,
            "layer_height_mm" => s.toolpath.deposit.layer_height_mm = v,
            "bead_width_mm" => s.toolpath.deposit.bead_width_mm = v,
            "margin_mm" => s.strategy.margin_mm = v,
            // After the diameter: the fraction is of the job's tool.
            "stepover_mm" => {}
            other => unreachable!("JOB_PARAMETERS lists {other} without an override"),
        }
    }
    if let Some(&(p, stepover)) = given.iter().find(|(p, _)| p.key == "stepover_mm") {
        let diameter = mill_tool_diameter(&s).unwrap_or(s.strategy.mill_diameter_mm);
        let (lo, hi) = STEPOVER_FRACTION;
        // The form shows values to 6 digits: a config value read back may
        // sit a rounding error outside the range.
        let slack = 1e-6;
        let fraction = stepover / diameter;
        if !(lo * (1.0 - slack)..=hi * (1.0 + slack)).contains(&fraction) {
            return Err(error(
                p.key,
                format!(
                    "parameter stepover_mm = {stepover} mm is out of range: with a {diameter} mm tool the stepover must be {} mm to {} mm ({lo} to {hi} × the tool diameter)",
                    lo * diameter,
                    hi * diameter
                ),
            ));
        }
        s.toolpath.mill.step_over_fraction = fraction.clamp(lo, hi);
    }
    if !given.is_empty() {
        let keys: Vec<&str> = given.iter().map(|(p, _)| p.key).collect();
        let refused = |e: &dyn std::fmt::Display| {
            error(
                keys.first().copied().unwrap_or(""),
                format!(
                    "with the job's {} the configuration is refused: {e}",
                    keys.join(", ")
                ),
            )
        };
        s.strategy
            .config(&s.table)
            .cut_shape()
            .map_err(|e| refused(&e))?;
        s.toolpath_config("check")
            .validate()
            .map_err(|e| refused(&e))?;
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn each_parameter_replaces_its_config_value_for_the_job_only() {
        let settings = Settings::default();
        let s = job_settings(
            &settings,
            &json!({
                "tool_diameter_mm": 6, "clearance_angle_deg": 25.0, "layer_height_mm": 0.5,
                "bead_width_mm": 4.0, "stepover_mm": 1.8, "margin_mm": 1.5,
            }),
        )
        .unwrap();
        assert_eq!(s.strategy.mill_diameter_mm, 6.0);
        assert_eq!(mill_tool_diameter(&s), Some(6.0));
        assert_eq!(s.strategy.min_wall_deg, 25.0);
        assert_eq!(s.toolpath.deposit.layer_height_mm, 0.5);
        assert_eq!(s.toolpath.deposit.bead_width_mm, 4.0);
        assert!((s.toolpath.mill.step_over_fraction - 0.3).abs() < 1e-12);
        assert_eq!(s.strategy.margin_mm, 1.5);
        // The daemon's own settings are untouched.
        assert_eq!(settings, Settings::default());
        // No parameters: the configuration as it is.
        assert_eq!(job_settings(&settings, &json!({})).unwrap(), settings);
    }

    #[test]
    fn the_defaults_are_the_configuration_and_pass_their_own_check() {
        let settings = Settings::default();
        let d = defaults(&settings);
        assert_eq!(d.len(), JOB_PARAMETERS.len());
        let as_object: serde_json::Map<String, Value> = d
            .iter()
            .map(|p| (p.parameter.key.to_owned(), json!(p.default)))
            .collect();
        let s = job_settings(&settings, &Value::Object(as_object)).unwrap();
        assert_eq!(s.toolpath.deposit, settings.toolpath.deposit);
        assert!(
            (s.toolpath.mill.step_over_fraction - settings.toolpath.mill.step_over_fraction).abs()
                < 1e-12
        );
    }

    #[test]
    fn bad_parameters_are_refused_naming_the_key_and_its_range() {
        let settings = Settings::default();
        let refused = |v: Value| job_settings(&settings, &v).unwrap_err();
        let e = refused(json!({"layer_height_mm": 50}));
        assert_eq!(e.key, "layer_height_mm");
        assert!(e.message.contains("0.1 mm to 5 mm"), "{e}");
        let e = refused(json!({"clearance_angle_deg": -3}));
        assert!(e.message.contains("0° to 60°"), "{e}");
        let e = refused(json!({"bead_width_mm": "wide"}));
        assert!(e.message.contains("must be a number"), "{e}");
        let e = refused(json!({"layer_hieght_mm": 0.5}));
        assert_eq!(e.key, "layer_hieght_mm");
        assert!(
            e.message.contains("layer_height_mm"),
            "lists the known keys: {e}"
        );
        assert_eq!(refused(json!([0.5])).key, "");
        // The stepover's range follows the job's tool: 3 mm is fine for a
        // 10 mm mill and too much for the 4 mm default.
        let e = refused(json!({"stepover_mm": 3.0}));
        assert!(e.message.contains("0.2 mm to 1.6 mm"), "{e}");
        assert!(job_settings(
            &settings,
            &json!({"stepover_mm": 3.0, "tool_diameter_mm": 10})
        )
        .is_ok());
    }
}
