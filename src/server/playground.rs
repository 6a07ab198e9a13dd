//! The playground: a web page at `/` that drives a session over `/v1/stream` (camera image,
//! microphone or WAV, the streamed chain of thought, the plan drawn on the road). Its files are
//! compiled into the binary, so it works offline and shows the version it was built with.
//!
//! Every answer carries a strict Content-Security-Policy: scripts, styles and connections only
//! from this server (`connect-src 'self'` covers the same-origin WebSocket), images and audio
//! also from `blob:` (the user's own files, shown locally), nothing framed, no forms posted.

use axum::extract::Path;
use axum::http::{header, HeaderName, HeaderValue};
use axum::response::{IntoResponse, Response};

use super::error::{ApiError, ErrorKind};

/// One file of the page.
struct Asset {
    name: &'static str,
    content_type: &'static str,
    body: &'static [u8],
}

/// An [`Asset`] named `name`, read at build time from `path` (relative to this file).
macro_rules! asset {
    ($name:literal, $content_type:expr, $path:literal) => {
        Asset {
            name: $name,
            content_type: $content_type,
            body: include_bytes!($path),
        }
    };
}

const JS: &str = "text/javascript; charset=utf-8";

/// The files under `/playground/`; `index.html` is also `/`.
const ASSETS: &[Asset] = &[
    asset!(
        "index.html",
        "text/html; charset=utf-8",
        "playground/index.html"
    ),
    asset!(
        "style.css",
        "text/css; charset=utf-8",
        "playground/style.css"
    ),
    asset!("app.js", JS, "playground/app.js"),
    asset!("session.js", JS, "playground/session.js"),
    asset!("draw.js", JS, "playground/draw.js"),
    asset!("capture-worklet.js", JS, "playground/capture-worklet.js"),
    asset!("icon.svg", "image/svg+xml", "playground/icon.svg"),
    // The bundled model's example (a synthetic-world frame and an urgent "Turn left at the
    // intersection."), so that the page plans something before the user brings anything.
    asset!(
        "example.jpg",
        "image/jpeg",
        "../../models/echovla-mini/examples/front_camera.jpg"
    ),
    asset!(
        "example.wav",
        "audio/wav",
        "../../models/echovla-mini/examples/turn_left_urgent.wav"
    ),
];

/// The page's Content-Security-Policy.
pub const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
    img-src 'self' blob:; media-src 'self' blob:; connect-src 'self'; \
    base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// URL paths the page is served under (open without an API key: the page holds no secret, and
/// asks for the key to call the API).
pub fn is_page_path(path: &str) -> bool {
    path == "/" || path.starts_with("/playground/")
}

/// `GET /`.
pub async fn index() -> Response {
    serve(&ASSETS[0])
}

/// `GET /playground/{name}`.
pub async fn asset(Path(name): Path<String>) -> Response {
    match ASSETS.iter().find(|a| a.name == name) {
        Some(asset) => serve(asset),
        None => ApiError::new(
            ErrorKind::NotFound,
            format!("the playground has no file {name:?}"),
        )
        .into_response(),
    }
}

fn serve(asset: &Asset) -> Response {
    let headers = [
        (
            header::CONTENT_TYPE,
            HeaderValue::from_static(asset.content_type),
        ),
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        ),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        (
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        ),
        (header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")),
        // The microphone for this origin only; no camera, no location.
        (
            HeaderName::from_static("permissions-policy"),
            HeaderValue::from_static("microphone=(self), camera=(), geolocation=()"),
        ),
        // The files change with the binary: revalidate rather than serve a stale page.
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ];
    (headers, asset.body).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_asset_has_a_unique_name_and_content() {
        for (i, a) in ASSETS.iter().enumerate() {
            assert!(!a.body.is_empty(), "{} is empty", a.name);
            assert!(
                ASSETS[i + 1..].iter().all(|b| b.name != a.name),
                "{} twice",
                a.name
            );
        }
        assert_eq!(ASSETS[0].name, "index.html");
    }

    #[test]
    fn page_paths() {
        assert!(is_page_path("/"));
        assert!(is_page_path("/playground/app.js"));
        assert!(!is_page_path("/v1/plan"));
        assert!(!is_page_path("/playgroundx"));
    }
}
