//! The request id: `x-request-id` from the client, or a UUID that tower-http's layer set; it names the
//! request in logs, in the response's `id` and in the `x-request-id` response header.

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use std::convert::Infallible;

/// The request's id, as text.
#[derive(Debug, Clone)]
pub struct RequestId(pub String);

impl<S: Send + Sync> FromRequestParts<S> for RequestId {
    type Rejection = Infallible;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        let id = parts
            .extensions
            .get::<tower_http::request_id::RequestId>()
            .and_then(|id| id.header_value().to_str().ok())
            .map(sanitise)
            .unwrap_or_else(|| uuid::Uuid::new_v4().to_string());
        Ok(RequestId(id))
    }
}

/// Keeps a client-chosen id to characters that are safe in JSON ids and log lines.
fn sanitise(id: &str) -> String {
    let clean: String = id
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        .take(128)
        .collect();
    if clean.is_empty() {
        uuid::Uuid::new_v4().to_string()
    } else {
        clean
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn client_ids_are_sanitised() {
        assert_eq!(super::sanitise("abc-1_2.3"), "abc-1_2.3");
        assert_eq!(super::sanitise("a b\"c"), "abc");
        assert_eq!(super::sanitise("\"\"").len(), 36);
    }
}
