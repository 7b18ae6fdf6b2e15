//! The OpenAPI 3 document, generated from the handlers' annotations.

use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::{
    admin, auth, calibration, display, events, fleet, jobs, metrics, mtconnect, report, web,
    webhooks,
};

#[derive(OpenApi)]
#[openapi(
    info(title = "mendcell", description = "One hybrid repair cell: jobs, artifacts, live events."),
    paths(
        super::healthz,
        super::openapi_json,
        auth::login,
        auth::logout,
        jobs::create_job,
        jobs::job_parameters,
        jobs::list_jobs,
        jobs::get_job,
        jobs::job_action,
        jobs::download_artifact,
        jobs::cell_status,
        jobs::estop,
        jobs::cell_reset,
        calibration::get_calibration,
        calibration::post_calibration,
        events::events,
        admin::list_tokens,
        admin::create_token,
        admin::delete_token,
        admin::list_users,
        admin::create_user,
        admin::delete_user,
        admin::set_password,
        admin::get_config,
        admin::check_config,
        report::job_report,
        webhooks::create_webhook,
        webhooks::list_webhooks,
        webhooks::delete_webhook,
        webhooks::list_deliveries,
        fleet::fleet_jobs,
        metrics::metrics,
        mtconnect::root,
        mtconnect::probe,
        mtconnect::current,
        mtconnect::sample,
        mtconnect::assets,
        mtconnect::device_probe,
        mtconnect::device_current,
        mtconnect::device_sample,
        web::index,
        web::asset,
        display::display_artifact,
    ),
    components(schemas(crate::events::CellEvent, crate::auth::Role)),
    modifiers(&Security, &UploadEncoding, &CommonResponses),
    security(("bearer" = []), ("session" = []))
)]
struct ApiDoc;

struct Security;

impl Modify for Security {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
        components.add_security_scheme(
            "session",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::new(auth::SESSION_COOKIE))),
        );
    }
}

/// The `nominal` part of `POST /api/v1/jobs` is an STL file: documented
/// with the media types clients send it as (`model/stl`, RFC-registered,
/// or the generic `application/octet-stream`), both accepted.
struct UploadEncoding;

impl Modify for UploadEncoding {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let Some(item) = openapi.paths.paths.get_mut("/api/v1/jobs") else {
            return;
        };
        let Some(body) = item.post.as_mut().and_then(|op| op.request_body.as_mut()) else {
            return;
        };
        if let Some(content) = body.content.get_mut("multipart/form-data") {
            content.encoding.insert(
                "nominal".to_owned(),
                utoipa::openapi::encoding::EncodingBuilder::new()
                    .content_type(Some("model/stl, application/octet-stream"))
                    .build(),
            );
        }
    }
}

/// Answers any route can give besides its own, documented on every
/// operation that can give them: 401/403 where a caller is checked (403 also
/// for a session cookie from another origin), 413/422 where a body or query
/// is read, 500 anywhere (its body carries a request id, never internals).
struct CommonResponses;

impl Modify for CommonResponses {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::path::{Operation, ParameterIn};
        use utoipa::openapi::{RefOr, ResponseBuilder};
        let error = || {
            utoipa::openapi::ContentBuilder::new()
                .schema(Some(utoipa::openapi::Ref::from_schema_name("ErrorBody")))
                .build()
        };
        let add = |op: &mut Operation, code: &str, description: &str| {
            op.responses
                .responses
                .entry(code.to_owned())
                .or_insert_with(|| {
                    RefOr::T(
                        ResponseBuilder::new()
                            .description(description)
                            .content("application/json", error())
                            .build(),
                    )
                });
        };
        for (path, item) in openapi.paths.paths.iter_mut() {
            let mtconnect = path.starts_with("/mtconnect");
            for op in [
                &mut item.get,
                &mut item.post,
                &mut item.put,
                &mut item.delete,
            ] {
                let Some(op) = op.as_mut() else { continue };
                // `security(())` marks the public routes: an empty requirement.
                let public = op.security.as_ref().is_some_and(|s| {
                    s.len() == 1
                        && serde_json::to_value(&s[0]).is_ok_and(|v| v == serde_json::json!({}))
                });
                if !public {
                    add(op, "401", "no or an unknown token or session");
                    add(op, "403", "the caller's role is too low, or a session cookie came from another origin");
                }
                let reads_query = op
                    .parameters
                    .as_ref()
                    .is_some_and(|ps| ps.iter().any(|p| p.parameter_in == ParameterIn::Query));
                if op.request_body.is_some() {
                    add(op, "413", "the body is larger than server.max_upload_mb");
                    add(
                        op,
                        "422",
                        "the body is malformed or a value is out of range",
                    );
                } else if reads_query {
                    add(op, "422", "a query parameter is malformed or out of range");
                }
                if mtconnect {
                    // MTConnect Part 1 §8: INVALID_REQUEST / OUT_OF_RANGE
                    // as an MTConnectError document (XML or JSON).
                    op.responses
                        .responses
                        .entry("400".to_owned())
                        .or_insert_with(|| {
                            RefOr::T(
                                ResponseBuilder::new()
                                    .description("an MTConnectError document: INVALID_REQUEST or OUT_OF_RANGE")
                                    .build(),
                            )
                        });
                }
                add(
                    op,
                    "500",
                    "the daemon failed; the message carries a request id for its log",
                );
            }
        }
    }
}

/// The document served at `/api/v1/openapi.json`.
pub fn document() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}
