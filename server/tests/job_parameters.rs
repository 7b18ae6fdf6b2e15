//! A job's parameters over HTTP: the daemon lists them with their units,
//! ranges and config.toml values, and refuses a job whose parameters are
//! out of range (naming the parameter and its range) without storing
//! anything of it. That the executor plans with them is tested in
//! executor.rs (a job's layer height reaches its deposit program).

mod common;

use common::{spawn_app, TETRA_STL};
use serde_json::Value;

/// Every file under the artifact store (the upload's temporary files included).
fn stored_files(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    fn walk(p: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        let Ok(entries) = std::fs::read_dir(p) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            if path.is_dir() {
                walk(&path, out);
            } else {
                out.push(path);
            }
        }
    }
    let mut out = Vec::new();
    walk(&dir.join("artifacts"), &mut out);
    out
}

#[tokio::test]
async fn the_daemon_lists_the_job_parameters_with_units_ranges_and_config_values() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let (status, list) = app.get("/api/v1/job-parameters", &app.viewer).await;
    assert_eq!(status, 200, "{list}");
    let list = list.as_array().unwrap();
    let find = |key: &str| -> &Value {
        list.iter()
            .find(|p| p["key"] == key)
            .unwrap_or_else(|| panic!("no {key} in {list:?}"))
    };
    let defaults = mendcell::Settings::default();
    let layer = find("layer_height_mm");
    assert_eq!(layer["unit"], "mm");
    assert_eq!(
        layer["default"].as_f64(),
        Some(defaults.toolpath.deposit.layer_height_mm)
    );
    assert!(layer["min"].as_f64().unwrap() < layer["max"].as_f64().unwrap());
    assert_eq!(find("clearance_angle_deg")["unit"], "deg");
    for key in [
        "tool_diameter_mm",
        "bead_width_mm",
        "stepover_mm",
        "margin_mm",
    ] {
        let p = find(key);
        let (min, max, default) = (
            p["min"].as_f64().unwrap(),
            p["max"].as_f64().unwrap(),
            p["default"].as_f64().unwrap(),
        );
        assert!(
            (min..=max).contains(&default),
            "{key}: the config value lies in the range: {p}"
        );
    }
    let (status, _) = app.get("/api/v1/job-parameters", "mc_no-token").await;
    assert_eq!(status, 401);
    app.stop().await;
}

#[tokio::test]
async fn a_job_with_bad_parameters_is_refused_naming_the_parameter_and_nothing_is_stored() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let stl = || TETRA_STL.as_bytes().to_vec();
    for (parameters, key, range) in [
        (
            r#"{"layer_height_mm": 50}"#,
            "layer_height_mm",
            "0.1 mm to 5 mm",
        ),
        (
            r#"{"bead_width_mm": 0}"#,
            "bead_width_mm",
            "0.5 mm to 20 mm",
        ),
        (
            r#"{"clearance_angle_deg": 75}"#,
            "clearance_angle_deg",
            "0° to 60°",
        ),
        (
            r#"{"tool_diameter_mm": "4"}"#,
            "tool_diameter_mm",
            "must be a number",
        ),
        // 2 mm is more than 0.4 × the default 4 mm mill.
        (r#"{"stepover_mm": 2}"#, "stepover_mm", "0.2 mm to 1.6 mm"),
        (
            r#"{"layer_hieght_mm": 0.5}"#,
            "layer_hieght_mm",
            "layer_height_mm",
        ),
    ] {
        let (status, body) = app.upload(&app.operator, stl(), parameters).await;
        assert_eq!(status, 422, "{parameters}: {body}");
        assert_eq!(body["error"]["code"], "invalid_input", "{body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(
            message.contains(key) && message.contains(range),
            "{parameters}: the message names {key} and {range}: {message}"
        );
    }
    let (status, jobs) = app.get("/api/v1/jobs", &app.viewer).await;
    assert_eq!(status, 200);
    assert_eq!(jobs, Value::Array(vec![]), "no job was made");
    assert_eq!(
        stored_files(dir.path()),
        Vec::<std::path::PathBuf>::new(),
        "no nominal was stored"
    );

    // In range, the same parameters make a job that keeps them.
    let (status, body) = app
        .upload(
            &app.operator,
            stl(),
            r#"{"layer_height_mm": 0.5, "stepover_mm": 2, "tool_diameter_mm": 6}"#,
        )
        .await;
    assert_eq!(status, 201, "{body}");
    assert_eq!(body["job"]["parameters"]["layer_height_mm"], 0.5);
    assert_eq!(body["job"]["parameters"]["tool_diameter_mm"], 6);
    app.stop().await;
}
