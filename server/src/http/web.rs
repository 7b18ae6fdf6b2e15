//! The dashboard: the static files of `web/`, embedded in the
//! binary at compile time by `server/build.rs`, served without
//! authentication (they hold no data; every API call they make is
//! authenticated). `/` is the page, `/assets/<path>` everything it loads.
//!
//! Caching: every answer carries an ETag (a hash of the content computed at
//! build time) and `Cache-Control: no-cache`, so a browser revalidates and
//! gets `304 Not Modified` while the binary is unchanged, and never runs a
//! stale dashboard against a newer daemon after an upgrade.
//!
//! Every answer also carries `Content-Security-Policy` (scripts, styles,
//! connections only from the daemon itself; the page's one inline script,
//! the import map, allowed by its hash; no framing), `X-Frame-Options:
//! DENY` and `X-Content-Type-Options: nosniff`: a page of another site can
//! neither frame the dashboard (clickjacking the e-stop or approve buttons)
//! nor run script in it.

use std::sync::OnceLock;

use axum::extract::Path;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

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

/// The `sha256-…` CSP source of each inline `<script>` of index.html
/// (CSP Level 3 §2.3.1 hash-source: base64 of the SHA-256 of the text).
fn inline_script_hashes() -> Vec<String> {
    let Some(index) = file("index.html") else {
        return Vec::new();
    };
    let text = String::from_utf8_lossy(index.bytes);
    let mut hashes = Vec::new();
    let mut rest = text.as_ref();
    while let Some(start) = rest.find("<script") {
        rest = &rest[start..];
        let Some(open_end) = rest.find('>') else {
            break;
        };
        let open = &rest[..open_end];
        let body_start = open_end + 1;
        let Some(close) = rest[body_start..].find("</script>") else {
            break;
        };
        if !open.contains("src=") {
            let digest = Sha256::digest(&rest.as_bytes()[body_start..body_start + close]);
            hashes.push(format!("'sha256-{}'", base64(&digest)));
        }
        rest = &rest[body_start + close..];
    }
    hashes
}

/// Standard base64 with padding (RFC 4648 §4).
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(char::from(ALPHABET[((n >> (18 - 6 * i)) & 63) as usize]));
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// The dashboard's Content-Security-Policy.
pub fn content_security_policy() -> &'static str {
    static CSP: OnceLock<String> = OnceLock::new();
    CSP.get_or_init(|| {
        format!(
            "default-src 'self'; script-src 'self' {}; style-src 'self' 'unsafe-inline'; \
             img-src 'self' data: blob:; connect-src 'self'; worker-src 'self' blob:; \
             object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'",
            inline_script_hashes().join(" ")
        )
    })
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
        (header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")),
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(content_security_policy()),
        ),
        (
            header::REFERRER_POLICY,
            HeaderValue::from_static("same-origin"),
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
#[utoipa::path(get, path = "/assets/{path}", tag = "dashboard",
    security(()),
    params(("path" = String, Path, description = "file under web/, e.g. `app.js` (may contain `/`)")),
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
    fn base64_matches_rfc_4648_vectors() {
        for (input, want) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(input.as_bytes()), want);
        }
    }

    #[test]
    fn the_policy_allows_the_import_map_by_hash_and_forbids_framing() {
        let csp = content_security_policy();
        assert!(csp.contains("frame-ancestors 'none'"), "{csp}");
        assert_eq!(
            inline_script_hashes().len(),
            1,
            "index.html has one inline script"
        );
        assert!(csp.contains("'sha256-"), "{csp}");
        assert!(!csp.contains("unsafe-inline'; img") || csp.contains("script-src 'self' 'sha256-"));
        let response = serve(file("index.html").unwrap(), &HeaderMap::new());
        assert_eq!(response.headers()[header::X_FRAME_OPTIONS], "DENY");
        assert_eq!(response.headers()[header::CONTENT_SECURITY_POLICY], csp);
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
