//! The dashboard's HTTP side (issue #8): the embedded static files and the
//! display-buffer endpoint, over real HTTP against the daemon on port 0.

mod common;

use common::spawn_app;

#[tokio::test]
async fn the_dashboard_is_served_without_login_with_module_types_and_etags() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let page = app.client.get(app.url("/")).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert_eq!(page.headers()["content-type"], "text/html; charset=utf-8");
    let etag = page.headers()["etag"].clone();
    let html = page.text().await.unwrap();
    assert!(html.contains("/assets/app.js") && html.contains("three.module.js"));
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "no CDN: every asset is local"
    );

    let again = app
        .client
        .get(app.url("/"))
        .header("if-none-match", etag)
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 304, "an unchanged page revalidates");

    for (path, ty) in [
        ("/assets/app.js", "text/javascript; charset=utf-8"),
        (
            "/assets/vendor/three/three.module.js",
            "text/javascript; charset=utf-8",
        ),
        ("/assets/style.css", "text/css; charset=utf-8"),
        ("/assets/favicon.svg", "image/svg+xml"),
    ] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        assert_eq!(r.headers()["content-type"], ty, "{path}");
        assert_eq!(r.headers()["cache-control"], "no-cache", "{path}");
    }
    for path in [
        "/assets/nope.js",
        "/assets/../Cargo.toml",
        "/assets/%2e%2e/Cargo.toml",
    ] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 404, "{path}");
    }
    app.stop().await;
}

#[tokio::test]
async fn display_sends_the_nominal_as_binary_buffers_and_refuses_what_it_cannot_show() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let id = app.create_job().await;
    let (_, detail) = app.get(&format!("/api/v1/jobs/{id}"), &app.viewer).await;
    let nominal = detail["artifacts"][0]["id"].as_i64().unwrap();
    let url = app.url(&format!(
        "/api/v1/jobs/{id}/artifacts/{nominal}/display?max_points=1000"
    ));

    let r = app
        .client
        .get(&url)
        .bearer_auth(&app.viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.headers()["content-type"],
        "application/vnd.mendcell.display"
    );
    let etag = r.headers()["etag"].clone();
    let body = r.bytes().await.unwrap();
    assert_eq!(&body[..4], b"MCD1");
    let len = u32::from_le_bytes(body[4..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&body[8..8 + len]).unwrap();
    assert_eq!(header["kind"], "mesh");
    assert_eq!(header["count"], 4, "the tetrahedron's welded vertices");
    assert_eq!(header["triangles"], 4);
    let index = header["buffers"]
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["name"] == "index")
        .unwrap();
    let end = 8 + len + index["offset"].as_u64().unwrap() as usize + 4 * 3 * 4;
    assert_eq!(body.len(), end, "the index buffer ends the body");

    let cached = app
        .client
        .get(&url)
        .bearer_auth(&app.viewer)
        .header("if-none-match", etag)
        .send()
        .await
        .unwrap();
    assert_eq!(
        cached.status(),
        304,
        "artifacts never change: revalidation is free"
    );

    // A step's JSON report has no 3D view.
    app.post(&format!("/api/v1/jobs/{id}/start"), &app.operator)
        .await;
    let mut report = None;
    for _ in 0..100 {
        let (_, d) = app.get(&format!("/api/v1/jobs/{id}"), &app.viewer).await;
        if let Some(a) = d["artifacts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["name"].as_str().unwrap().ends_with(".json"))
        {
            report = a["id"].as_i64();
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let report = report.expect("the scripted scan step wrote a JSON artifact");
    let (s, e) = app
        .get(
            &format!("/api/v1/jobs/{id}/artifacts/{report}/display"),
            &app.viewer,
        )
        .await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"]["message"]
        .as_str()
        .unwrap()
        .contains("download it instead"));

    for (path, status) in [
        (
            format!("/api/v1/jobs/{id}/artifacts/{nominal}/display?max_points=0"),
            422,
        ),
        (
            format!("/api/v1/jobs/{id}/artifacts/{nominal}/display?max_points=x"),
            422,
        ),
        (
            format!("/api/v1/jobs/{id}/artifacts/{nominal}/display?scalar=a%2Fb"),
            422,
        ),
        (format!("/api/v1/jobs/{id}/artifacts/999/display"), 404),
        (format!("/api/v1/jobs/999/artifacts/{nominal}/display"), 404),
        (format!("/api/v1/jobs/x/artifacts/{nominal}/display"), 404),
    ] {
        let (s, e) = app.get(&path, &app.viewer).await;
        assert_eq!(s, status, "{path}: {e}");
        assert!(e["error"]["message"].is_string(), "{path}: a JSON error");
    }
    let anonymous = app.client.get(&url).send().await.unwrap();
    assert_eq!(anonymous.status(), 401, "display data needs a login");
    app.stop().await;
}

#[tokio::test]
async fn cell_status_carries_the_device_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let (s, status) = app.get("/api/v1/cell/status", &app.viewer).await;
    assert_eq!(s, 200);
    let snap = &status["snapshot"];
    for key in ["motion", "torch", "scanner", "estop"] {
        assert!(!snap[key].is_null(), "snapshot.{key} is there: {snap}");
    }
    assert!(snap["motion"]["position"]["x"].is_number());
    assert_eq!(snap["torch"]["arc"], false);
    app.stop().await;
}
