//! The admin configuration routes: the effective configuration (secrets
//! redacted) and the check of a candidate file. Admin only.

mod common;

use std::sync::Arc;

use common::{settings, spawn_app_with_executor};
use mendcell::runner::scripted::ScriptedExecutor;
use serde_json::Value;

async fn post_toml(app: &common::TestApp, token: &str, body: &str) -> (u16, Value) {
    let r = app
        .client
        .post(app.url("/api/v1/admin/config/check"))
        .bearer_auth(token)
        .header("content-type", "application/toml")
        .body(body.to_owned())
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

#[tokio::test]
async fn admins_read_the_effective_configuration_with_secrets_redacted() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = settings(dir.path());
    // A non-default value from "the file", and a password in a URL. The
    // daemon keeps SQLite (database.url stays for the view only).
    s.motion.rapid_mm_per_min = 4321.0;
    s.scanner.url = "http://shim:hunter2@10.0.0.7:8090".into();
    let expected_data_dir = dir.path().display().to_string();
    let app = spawn_app_with_executor(s, Arc::new(ScriptedExecutor::new())).await;

    for token in [&app.viewer, &app.operator] {
        let (status, body) = app.get("/api/v1/admin/config", token).await;
        assert_eq!(status, 403, "{body}");
        assert_eq!(body["error"]["code"], "forbidden", "{body}");
        let (status, _) = post_toml(&app, token, "").await;
        assert_eq!(status, 403);
    }
    let r = app
        .client
        .get(app.url("/api/v1/admin/config"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 401, "no token, no configuration");

    let (status, body) = app.get("/api/v1/admin/config", &app.admin).await;
    assert_eq!(status, 200, "{body}");
    let config = &body["config"];
    // Effective: the command-line-style overrides and the changed key.
    assert_eq!(config["server"]["bind"], "127.0.0.1:0");
    assert_eq!(config["server"]["data_dir"], expected_data_dir);
    assert_eq!(config["server"]["max_upload_mb"], 1);
    assert_eq!(config["motion"]["rapid_mm_per_min"], 4321.0);
    // Every section of config.toml is there, defaults included.
    for section in [
        "io",
        "server",
        "database",
        "table",
        "merge",
        "clean",
        "sampling",
        "align",
        "damage",
        "job",
        "torch",
        "scanner",
        "cell",
        "sim",
        "motion",
        "mtconnect",
        "webhooks",
        "metrics",
        "fleet",
        "strategy",
        "toolpath",
        "post",
    ] {
        assert!(
            config[section].is_object(),
            "section [{section}] missing: {body}"
        );
    }
    assert_eq!(
        config["scanner"]["url"],
        "http://shim:<redacted>@10.0.0.7:8090"
    );
    assert!(!body.to_string().contains("hunter2"), "{body}");
    assert_eq!(body["redacted"], serde_json::json!(["scanner.url"]));
    assert_eq!(body["restart_required_for_changes"], true);
    assert!(body["how_to_apply"].as_str().unwrap().contains("restart"));
    app.stop().await;
}

#[tokio::test]
async fn a_candidate_file_is_checked_and_its_changes_listed_without_applying_them() {
    let dir = tempfile::tempdir().unwrap();
    let app =
        spawn_app_with_executor(settings(dir.path()), Arc::new(ScriptedExecutor::new())).await;

    // The shipped config.toml against a test daemon: the test's overrides
    // show as changes (bind, data_dir, upload limit), nothing else.
    let shipped =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../config.toml")).unwrap();
    let (status, body) = post_toml(&app, &app.admin, &shipped).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["valid"], true);
    let keys: Vec<&str> = body["changed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["key"].as_str().unwrap())
        .collect();
    assert_eq!(
        keys,
        ["server.bind", "server.data_dir", "server.max_upload_mb"],
        "{body}"
    );
    assert_eq!(body["restart_required"], true);

    // A database password in the candidate never comes back.
    let candidate = "[server]\nbind = \"127.0.0.1:0\"\nmax_upload_mb = 1\ndata_dir = \"DIR\"\n\
        [database]\nurl = \"postgres://mendcell:s3cret@db:5432/mendcell\"\n\
        [motion]\nrapid_mm_per_min = 6000.0\n"
        .replace("DIR", &dir.path().display().to_string());
    let (status, body) = post_toml(&app, &app.admin, &candidate).await;
    assert_eq!(status, 200, "{body}");
    assert!(!body.to_string().contains("s3cret"), "{body}");
    let changed = body["changed"].as_array().unwrap();
    assert_eq!(changed.len(), 2, "{body}");
    assert_eq!(changed[0]["key"], "database.url");
    assert_eq!(changed[0]["running"], "");
    assert_eq!(
        changed[0]["candidate"],
        "postgres://mendcell:<redacted>@db:5432/mendcell"
    );
    assert_eq!(changed[1]["key"], "motion.rapid_mm_per_min");
    assert_eq!(changed[1]["candidate"], 6000.0);

    // The same as the running configuration: nothing to restart for.
    let same = "[server]\nbind = \"127.0.0.1:0\"\nmax_upload_mb = 1\ndata_dir = \"DIR\"\n"
        .replace("DIR", &dir.path().display().to_string());
    let (status, body) = post_toml(&app, &app.admin, &same).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["changed"], serde_json::json!([]));
    assert_eq!(body["restart_required"], false);

    // Bad candidates: a clear 422 naming the problem.
    for (text, says) in [
        ("[server\nbind = 1", "is not valid"),
        ("[motion]\nrapid = 1.0\n", "unknown field `rapid`"),
        (
            "[server]\nmax_upload_mb = 0\n",
            "server.max_upload_mb = 0 is out of range",
        ),
        ("[database]\nurl = \"mysql://x\"\n", "database.url"),
        ("[io]\nstl_weld_tolerance_mm = \"x\"\n", "is not valid"),
    ] {
        let (status, body) = post_toml(&app, &app.admin, text).await;
        assert_eq!(status, 422, "{text}: {body}");
        assert_eq!(body["error"]["code"], "invalid_input", "{body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.contains(says), "{text}: {message}");
    }
    let r = app
        .client
        .post(app.url("/api/v1/admin/config/check"))
        .bearer_auth(&app.admin)
        .header("content-type", "application/toml")
        .body(vec![0xff, 0xfe, b'[', b']'])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400, "not UTF-8");

    // Checking changed nothing.
    let (_, body) = app.get("/api/v1/admin/config", &app.admin).await;
    assert_eq!(body["config"]["database"]["url"], "");
    assert_eq!(
        body["config"]["motion"]["rapid_mm_per_min"],
        serde_json::json!(mendcell::Settings::default().motion.rapid_mm_per_min)
    );
    app.stop().await;
}
