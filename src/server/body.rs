//! Reading request bodies: the media type of the Content-Type header, and the whole body under the
//! configured limit with a JSON error instead of axum's plain-text rejection.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, HeaderMap, StatusCode};

use super::error::ApiError;
use super::AppState;

/// The `type/subtype` of the Content-Type header, lower-cased, parameters dropped.
pub fn media_type(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(
        value
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase(),
    )
}

/// Reads the whole body under the body limit.
pub async fn read_body(request: Request, app: &AppState) -> Result<Bytes, ApiError> {
    Bytes::from_request(request, app).await.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::too_large(format!(
                "the request body exceeds the limit of {} bytes",
                app.limits.max_body_bytes
            ))
        } else {
            ApiError::invalid(format!("cannot read the request body: {}", e.body_text()))
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn content_types_are_normalised() {
        let mut h = HeaderMap::new();
        assert_eq!(media_type(&h), None);
        h.insert(
            header::CONTENT_TYPE,
            "Multipart/Form-Data; boundary=x"
                .parse()
                .expect("valid header"),
        );
        assert_eq!(media_type(&h).as_deref(), Some("multipart/form-data"));
    }
}
