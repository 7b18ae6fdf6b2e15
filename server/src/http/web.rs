//! The dashboard: the static files of `web/`, embedded in the
//! binary at compile time by `server/build.rs`, served without
//! authentication (they hold no data; every API call they make is
//! authenticated). `/` is the page, `/assets/<path>` everything it loads.
//!
//! Caching: every answer carries an ETag (a hash of the content computed at
//! build time) and `Cache-Control: no-cache`, so a browser revalidates and
//! gets `304 Not Modified` while the binary is unchanged, and never runs a
//! stale dashboard against a newer daemon after an upgrade.

use axum::extract::Path;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use super::ApiError;

/// One embedded file.
#[derive(Debug)]
pub struct WebFile {
    /// Relative to `web/`, `/`-separated.
    pub path: &'static str,
    pub bytes: &'static [u8],
    /// Quoted, ready for the `ETag` header.
    pub etag: &'static str,
}

/// Every file under `web/` at build time, sorted by path.
pub static FILES: &[WebFile] = include!(concat!(env!("OUT_DIR"), "/web_files.rs"));

/// The embedded file at `path` (relative to `web/`), if any.
pub fn file(path: &str) -> Option<&'static WebFile> {
    FILES
        .binary_search_by(|f| f.path.cmp(path))
        .ok()
        .map(|i| &FILES[i])
}

/// The content type a dashboard file is served with. Browsers refuse ES
/// modules served as anything but a JavaScript MIME type (HTML spec,
/// "fetch a single module script"), hence `text/javascript` for `.js`/`.mjs`.
pub fn content_type(path: &str) -> &'static str {
    let ext = path
        .rsplit_once('.')
        .map(|(_, e)| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "html" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" | "map" => "application/json",
        "svg" => "image/svg+xml",
        "png" => "image/png",
        "ico" => "image/x-icon",
        "woff2" => "font/woff2",
        "txt" | "md" => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

fn serve(f: &'static WebFile, headers: &HeaderMap) -> Response {
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|tag| tag.trim() == f.etag));
    let common = [
        (header::ETAG, HeaderValue::from_static(f.etag)),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
    ];
    if fresh {
        return (StatusCode::NOT_MODIFIED, common).into_response();
    }
    (
        common,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(content_type(f.path)),
        )],
        f.bytes,
    )
        .into_response()
}

/// The dashboard page.
#[utoipa::path(get, path = "/", tag = "dashboard",
    security(()),
    responses((status = 200, description = "the dashboard (HTML)", content_type = "text/html"),
        (status = 304, description = "unchanged since the ETag in If-None-Match")))]
pub async fn index(headers: HeaderMap) -> Result<Response, ApiError> {
    file("index.html")
        .map(|f| serve(f, &headers))
        .ok_or_else(|| {
            ApiError::not_found(
                "this build has no dashboard (web/index.html was missing when it was compiled)",
            )
        })
}

/// A file the dashboard loads (scripts, styles, three.js).
#[utoipa::path(get, path = "/assets/{*path}", tag = "dashboard",
    security(()),
    params(("path" = String, Path, description = "file under web/, e.g. `app.js`")),
    responses((status = 200, description = "the file, with its content type"),
        (status = 304, description = "unchanged since the ETag in If-None-Match"),
        (status = 404, body = super::ErrorBody)))]
pub async fn asset(Path(path): Path<String>, headers: HeaderMap) -> Result<Response, ApiError> {
    // Only names in the embedded table are served: there is no file system
    // behind this, so `..` cannot reach anything.
    file(&path)
        .map(|f| serve(f, &headers))
        .ok_or_else(|| ApiError::not_found(format!("the dashboard has no file `{path}`")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_and_three_js_are_embedded_with_module_types() {
        let index = file("index.html").expect("web/index.html is embedded");
        assert_eq!(content_type(index.path), "text/html; charset=utf-8");
        let three = file("vendor/three/three.module.js").expect("three.js is vendored");
        assert_eq!(content_type(three.path), "text/javascript; charset=utf-8");
        assert!(three.bytes.len() > 100_000);
        assert!(file("vendor/three/LICENSE").is_some(), "MIT licence kept");
        assert!(file("../Cargo.toml").is_none());
        assert!(
            FILES.windows(2).all(|w| w[0].path < w[1].path),
            "sorted for binary search"
        );
    }

    #[test]
    fn etags_differ_by_content_and_revalidation_answers_304() {
        let a = file("index.html").unwrap();
        let b = file("vendor/three/three.module.js").unwrap();
        assert_ne!(a.etag, b.etag);
        let mut headers = HeaderMap::new();
        assert_eq!(serve(a, &headers).status(), StatusCode::OK);
        headers.insert(header::IF_NONE_MATCH, HeaderValue::from_static(a.etag));
        assert_eq!(serve(a, &headers).status(), StatusCode::NOT_MODIFIED);
        assert_eq!(serve(b, &headers).status(), StatusCode::OK);
    }
}
