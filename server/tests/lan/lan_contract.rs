//! The OpenAPI document's shape, checked here so a regression shows in
//! `cargo test` before the validators of scripts/contract run
//! (openapi-spec-validator and Schemathesis, in scripts/test).

use serde_json::Value;

fn document() -> Value {
    serde_json::to_value(mendcell::http::openapi::document()).unwrap()
}

#[test]
fn query_structs_are_query_parameters_and_paths_use_openapi_syntax() {
    let doc = document();
    assert!(
        doc["openapi"].as_str().unwrap().starts_with("3.1"),
        "OpenAPI 3.1"
    );
    for (path, item) in doc["paths"].as_object().unwrap() {
        assert!(!path.contains("{*"), "axum wildcard syntax in {path}");
        for (method, op) in item.as_object().unwrap() {
            let templated: Vec<&str> = path
                .split('/')
                .filter_map(|s| s.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
                .collect();
            for p in op["parameters"].as_array().into_iter().flatten() {
                let name = p["name"].as_str().unwrap();
                if p["in"] == "path" {
                    assert!(
                        templated.contains(&name),
                        "{method} {path}: `{name}` is `in: path` but not in the path"
                    );
                }
            }
            for name in &templated {
                assert!(
                    op["parameters"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .any(|p| p["in"] == "path" && p["name"] == *name),
                    "{method} {path}: path parameter `{name}` undocumented"
                );
            }
        }
    }
    let list = &doc["paths"]["/api/v1/jobs"]["get"]["parameters"];
    for p in list.as_array().unwrap() {
        assert_eq!(p["in"], "query", "{p}");
    }
}

#[test]
fn the_stl_upload_is_documented_as_sent() {
    let doc = document();
    let content =
        &doc["paths"]["/api/v1/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"];
    let encoding = content["encoding"]["nominal"]["contentType"]
        .as_str()
        .unwrap();
    assert!(encoding.contains("model/stl"), "{encoding}");
}

#[test]
fn the_new_limits_and_routes_are_documented() {
    let doc = document();
    let paths = &doc["paths"];
    assert!(paths["/api/v1/login"]["post"]["responses"]["429"].is_object());
    assert!(paths["/api/v1/logout"]["post"]["responses"]["204"].is_object());
    assert!(paths["/api/v1/admin/users/{name}"]["delete"].is_object());
    assert!(paths["/api/v1/admin/users/{name}/password"]["put"]["responses"]["422"].is_object());
    assert!(paths["/api/v1/jobs/{id}/{action}"]["post"]["responses"]["409"].is_object());
    let schemas = &doc["components"]["schemas"];
    assert_eq!(
        schemas["NewUser"]["properties"]["password"]["maxLength"],
        1024
    );
    assert_eq!(
        schemas["NewWebhook"]["properties"]["url"]["maxLength"],
        2048
    );
}
