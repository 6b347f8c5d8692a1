//! The map page at `/` and `/ui/...`: one page whose every asset is in the binary (Leaflet vendored from
//! npm under `ui/vendor/`, with its licence served at `/ui/licenses.txt`), and the headers every response
//! carries: `nosniff` and a Content-Security-Policy of the server's own origin only.

use axum::extract::{Path as UrlPath, Request};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::sync::LazyLock;

/// The policy every response carries: scripts, styles, images and requests from this server only.
pub const CONTENT_SECURITY_POLICY: &str =
    "default-src 'self'; base-uri 'self'; form-action 'self'; frame-ancestors 'self'; object-src 'none'";

/// How long a browser keeps an asset: versioned vendor files for a year, the page's own files until it
/// revalidates them by ETag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Caching {
    Immutable,
    Revalidate,
}

struct Asset {
    path: &'static str,
    bytes: &'static [u8],
    /// The bytes gzipped ahead (`gzip -9n`), for browsers that accept gzip.
    gzip: Option<&'static [u8]>,
    content_type: &'static str,
    caching: Caching,
}

const LICENSES: &str = concat!(
    "The map page of hevpr serve uses Leaflet 1.9.4 (https://leafletjs.com), from the npm package leaflet@1.9.4,\n",
    "vendored unchanged; its licence follows.\n\n",
    include_str!("ui/vendor/leaflet-1.9.4/LICENSE"),
);

macro_rules! asset {
    ($path:literal, $file:literal, $type:literal, $caching:expr) => {
        Asset {
            path: $path,
            bytes: include_bytes!($file),
            gzip: None,
            content_type: $type,
            caching: $caching,
        }
    };
    ($path:literal, $file:literal, gzip $gz:literal, $type:literal, $caching:expr) => {
        Asset {
            path: $path,
            bytes: include_bytes!($file),
            gzip: Some(include_bytes!($gz)),
            content_type: $type,
            caching: $caching,
        }
    };
}

static ASSETS: &[Asset] = &[
    asset!(
        "index.html",
        "ui/index.html",
        "text/html; charset=utf-8",
        Caching::Revalidate
    ),
    asset!(
        "app.js",
        "ui/app.js",
        "text/javascript; charset=utf-8",
        Caching::Revalidate
    ),
    asset!("app.css", "ui/app.css", "text/css; charset=utf-8", Caching::Revalidate),
    asset!("favicon.svg", "ui/favicon.svg", "image/svg+xml", Caching::Revalidate),
    Asset {
        path: "licenses.txt",
        bytes: LICENSES.as_bytes(),
        gzip: None,
        content_type: "text/plain; charset=utf-8",
        caching: Caching::Revalidate,
    },
    asset!(
        "vendor/leaflet-1.9.4/leaflet.js",
        "ui/vendor/leaflet-1.9.4/leaflet.js",
        gzip "ui/vendor/leaflet-1.9.4/leaflet.js.gz",
        "text/javascript; charset=utf-8",
        Caching::Immutable
    ),
    asset!(
        "vendor/leaflet-1.9.4/leaflet.css",
        "ui/vendor/leaflet-1.9.4/leaflet.css",
        gzip "ui/vendor/leaflet-1.9.4/leaflet.css.gz",
        "text/css; charset=utf-8",
        Caching::Immutable
    ),
    asset!(
        "vendor/leaflet-1.9.4/images/layers.png",
        "ui/vendor/leaflet-1.9.4/images/layers.png",
        "image/png",
        Caching::Immutable
    ),
    asset!(
        "vendor/leaflet-1.9.4/images/layers-2x.png",
        "ui/vendor/leaflet-1.9.4/images/layers-2x.png",
        "image/png",
        Caching::Immutable
    ),
    asset!(
        "vendor/leaflet-1.9.4/images/marker-icon.png",
        "ui/vendor/leaflet-1.9.4/images/marker-icon.png",
        "image/png",
        Caching::Immutable
    ),
    asset!(
        "vendor/leaflet-1.9.4/images/marker-icon-2x.png",
        "ui/vendor/leaflet-1.9.4/images/marker-icon-2x.png",
        "image/png",
        Caching::Immutable
    ),
    asset!(
        "vendor/leaflet-1.9.4/images/marker-shadow.png",
        "ui/vendor/leaflet-1.9.4/images/marker-shadow.png",
        "image/png",
        Caching::Immutable
    ),
];

/// Each asset's ETag: the first 16 hex digits of its sha256, quoted.
static ETAGS: LazyLock<Vec<String>> = LazyLock::new(|| {
    ASSETS
        .iter()
        .map(|a| format!("\"{}\"", &crate::checksum::sha256_hex(a.bytes)[..16]))
        .collect()
});

/// Whether the request's `If-None-Match` names `etag` (or `*`).
pub fn etag_matches(headers: &HeaderMap, etag: &str) -> bool {
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|t| t.trim().trim_start_matches("W/"))
        .any(|t| t == etag || t == "*")
}

fn serve(path: &str, headers: &HeaderMap) -> Response {
    let Some(i) = ASSETS.iter().position(|a| a.path == path) else {
        return (
            StatusCode::NOT_FOUND,
            [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
            format!("/ui/{path}: no such file\n"),
        )
            .into_response();
    };
    let asset = &ASSETS[i];
    let gzip = asset.gzip.filter(|_| accepts_gzip(headers));
    // Each encoding has its own tag, as a cache keeps each apart.
    let etag = match gzip {
        Some(_) => format!("{}-gz\"", ETAGS[i].trim_end_matches('"')),
        None => ETAGS[i].clone(),
    };
    let cache_control = match asset.caching {
        Caching::Immutable => "public, max-age=31536000, immutable",
        Caching::Revalidate => "no-cache",
    };
    let mut h = HeaderMap::new();
    h.insert(
        header::ETAG,
        HeaderValue::from_str(&etag).expect("hex digits and quotes"),
    );
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache_control));
    if asset.gzip.is_some() {
        h.insert(header::VARY, HeaderValue::from_static("accept-encoding"));
    }
    if etag_matches(headers, &etag) {
        return (StatusCode::NOT_MODIFIED, h).into_response();
    }
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(asset.content_type));
    if gzip.is_some() {
        h.insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
    }
    (h, gzip.unwrap_or(asset.bytes)).into_response()
}

/// Whether the request's `Accept-Encoding` takes gzip (and does not refuse it with `q=0`).
fn accepts_gzip(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT_ENCODING)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|c| {
            let mut parts = c.split(';').map(str::trim);
            let coding = parts.next().unwrap_or("");
            let refused = parts.any(|p| p.replace(' ', "") == "q=0" || p.replace(' ', "") == "q=0.0");
            (coding == "gzip" || coding == "*") && !refused
        })
}

pub async fn page(headers: HeaderMap) -> Response {
    serve("index.html", &headers)
}

pub async fn favicon(headers: HeaderMap) -> Response {
    serve("favicon.svg", &headers)
}

pub async fn file(UrlPath(path): UrlPath<String>, headers: HeaderMap) -> Response {
    serve(&path, &headers)
}

/// Adds `nosniff` and the content security policy to every response.
pub async fn security_headers(req: Request, next: Next) -> Response {
    let mut res = next.run(req).await;
    let h = res.headers_mut();
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    const LEAFLET_DIR: &str = "vendor/leaflet-1.9.4";

    /// The vendored files are the npm package's: each one's sha256 as VENDOR.json records it.
    #[test]
    fn vendored_files_match_their_recorded_checksums() {
        let vendor: serde_json::Value =
            serde_json::from_str(include_str!("ui/vendor/leaflet-1.9.4/VENDOR.json")).unwrap();
        let sums = vendor["sha256"].as_object().unwrap();
        let mut checked = 0;
        for a in ASSETS.iter().filter(|a| a.path.starts_with(LEAFLET_DIR)) {
            let name = &a.path[LEAFLET_DIR.len() + 1..];
            let want = sums[name]
                .as_str()
                .unwrap_or_else(|| panic!("{name} not in VENDOR.json"));
            assert_eq!(crate::checksum::sha256_hex(a.bytes), want, "{name}");
            checked += 1;
        }
        assert_eq!(checked + 1, sums.len(), "every vendored file but LICENSE is served");
        assert!(LICENSES.contains("Volodymyr Agafonkin"));
    }

    #[test]
    fn gzip_is_taken_unless_refused() {
        let with = |v: &'static str| {
            let mut h = HeaderMap::new();
            h.insert(header::ACCEPT_ENCODING, HeaderValue::from_static(v));
            accepts_gzip(&h)
        };
        assert!(with("gzip, deflate, br") && with("br;q=1.0, gzip;q=0.5") && with("*"));
        assert!(!with("br") && !with("gzip;q=0") && !accepts_gzip(&HeaderMap::new()));
    }

    #[test]
    fn if_none_match_takes_lists_and_weak_tags() {
        let mut h = HeaderMap::new();
        h.insert(header::IF_NONE_MATCH, HeaderValue::from_static("\"a\", W/\"b\""));
        assert!(etag_matches(&h, "\"b\"") && etag_matches(&h, "\"a\"") && !etag_matches(&h, "\"c\""));
    }
}
