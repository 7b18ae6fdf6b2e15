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
    modifiers(&Security),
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

/// The document served at `/api/v1/openapi.json`.
pub fn document() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}
