//! Errors on the shop LAN: no internals in 5xx answers (a request id
//! instead), 422 for every input limit, nominals that are no closed solid
//! refused at upload with nothing stored, a reused Idempotency-Key leaving
//! no blob behind, and `config/check` refusing a bind that is no address.

use std::path::Path;

use crate::common::{spawn_app, TETRA_STL};
use mendcell::artifacts::sha256_hex;
use serde_json::Value;

/// Every blob under the data directory's artifact store.
fn blobs(data: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let root = data.join("artifacts");
    for dir in std::fs::read_dir(&root).unwrap().flatten() {
        let name = dir.file_name().to_string_lossy().into_owned();
        if name == "tmp" || !dir.path().is_dir() {
            continue;
        }
        for f in std::fs::read_dir(dir.path()).unwrap().flatten() {
            out.push(format!("{name}{}", f.file_name().to_string_lossy()));
        }
    }
    out.sort();
    out
}

#[tokio::test]
async fn a_server_error_answers_a_request_id_and_no_internals() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let id = app.create_job().await;
    let (_, job) = app.get(&format!("/api/v1/jobs/{id}"), &app.viewer).await;
    let artifact = &job["artifacts"][0];
    let sha = artifact["sha256"].as_str().unwrap();
    std::fs::remove_file(dir.path().join("artifacts").join(&sha[..2]).join(&sha[2..])).unwrap();
    let r = app
        .client
        .get(app.url(&format!(
            "/api/v1/jobs/{id}/artifacts/{}",
            artifact["id"].as_i64().unwrap()
        )))
        .bearer_auth(&app.viewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 500);
    let body: Value = r.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap();
    let data_dir = dir.path().to_string_lossy();
    assert!(!message.contains(data_dir.as_ref()), "{message}");
    assert!(!message.contains(sha), "{message}");
    assert!(!message.contains("No such file"), "{message}");
    assert!(message.contains("request id "), "{message}");
    assert_eq!(body["error"]["code"], "internal");
    app.stop().await;
}

#[tokio::test]
async fn nominals_that_are_no_closed_solid_are_refused_and_nothing_is_stored() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let open_triangle = "solid x\nfacet normal 0 0 1\n outer loop\n  vertex 0 0 0\n  vertex 1 0 0\n  vertex 0 1 0\n endloop\nendfacet\nendsolid x\n";
    // The tetrahedron without its last face: a shell with a hole.
    let open_shell = TETRA_STL.rsplit_once("facet normal").unwrap().0.to_owned() + "endsolid t\n";
    let mut binary_empty = vec![0u8; 84];
    binary_empty[..5].copy_from_slice(b"empty");
    for (what, stl) in [
        ("no triangles", b"solid x\nendsolid x\n".to_vec()),
        ("one open triangle", open_triangle.as_bytes().to_vec()),
        ("an open shell", open_shell.into_bytes()),
        ("binary, 0 triangles", binary_empty),
    ] {
        let (status, body) = app.upload(&app.operator, stl, "{}").await;
        assert_eq!(status, 422, "{what}: {body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(
            message.contains("not a closed") || message.contains("not valid"),
            "{what}: {message}"
        );
    }
    let (_, jobs) = app.get("/api/v1/jobs", &app.viewer).await;
    assert_eq!(jobs, Value::Array(vec![]), "no job was stored");
    assert!(
        blobs(dir.path()).is_empty(),
        "no blob: {:?}",
        blobs(dir.path())
    );
    // A closed solid still goes through.
    app.create_job().await;
    assert_eq!(blobs(dir.path()).len(), 1);
    app.stop().await;
}

#[tokio::test]
async fn a_reused_idempotency_key_with_another_stl_leaves_no_blob() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let post = |stl: String| {
        let form = reqwest::multipart::Form::new()
            .part(
                "nominal",
                reqwest::multipart::Part::bytes(stl.into_bytes()).file_name("part.stl"),
            )
            .text("parameters", "{}");
        app.client
            .post(app.url("/api/v1/jobs"))
            .bearer_auth(&app.operator)
            .header("idempotency-key", "0f6d3a52-reuse")
            .multipart(form)
            .send()
    };
    let first = post(TETRA_STL.to_owned()).await.unwrap();
    assert_eq!(first.status(), 201);
    let bigger = TETRA_STL.replace("vertex 1 0 0", "vertex 2 0 0");
    let second = post(bigger.clone()).await.unwrap();
    assert_eq!(second.status(), 422);
    let sha = sha256_hex(bigger.as_bytes());
    let blobs = blobs(dir.path());
    assert_eq!(
        blobs,
        vec![sha256_hex(TETRA_STL.as_bytes())],
        "only the first STL"
    );
    assert!(!blobs.contains(&sha));
    // The same request again is the same job, as before.
    let again = post(TETRA_STL.to_owned()).await.unwrap();
    assert_eq!(again.status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn config_check_refuses_a_bind_that_is_no_address() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app(dir.path()).await;
    let check = |toml: &'static str| {
        app.client
            .post(app.url("/api/v1/admin/config/check"))
            .bearer_auth(&app.admin)
            .body(toml)
            .send()
    };
    let r = check("[server]\nbind = \"not-an-address\"\n")
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let body: Value = r.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("server.bind"),
        "{body}"
    );
    let r = check("[server]\nbind = \"0.0.0.0:8080\"\n").await.unwrap();
    assert_eq!(r.status(), 200);
    let r = check("[http]\nmax_topics_per_socket = 0\n").await.unwrap();
    assert_eq!(r.status(), 422);
    app.stop().await;
}
