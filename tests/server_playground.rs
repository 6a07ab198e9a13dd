//! The playground page at `/`: every file it references is served with its content type and the
//! strict CSP, it holds nothing the CSP would block, it opens without an API key while the API
//! behind it does not, and a browser's WebSocket (which cannot set headers) can carry the key as a
//! subprotocol. The page driven in a real browser: scripts/browser-test.sh (docs/playground.md).

mod server_support;

use std::time::Duration;

use echovla::server::{ApiKey, ServerConfig};
use server_support::{scripted, TestServer};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

struct Fetched {
    status: u16,
    content_type: String,
    csp: String,
    body: String,
}

async fn fetch(server: &TestServer, path: &str) -> Fetched {
    let r = reqwest::get(server.url(path)).await.expect("GET");
    let header = |name: &str| {
        r.headers()
            .get(name)
            .and_then(|v| v.to_str().ok())
            .unwrap_or_default()
            .to_string()
    };
    let (content_type, csp) = (header("content-type"), header("content-security-policy"));
    let status = r.status().as_u16();
    let body = String::from_utf8_lossy(&r.bytes().await.expect("a body")).into_owned();
    Fetched {
        status,
        content_type,
        csp,
        body,
    }
}

/// Every `/playground/…` path named in `text` (attributes, imports, fetches).
fn referenced(text: &str) -> Vec<String> {
    let mut paths = Vec::new();
    for (at, _) in text.match_indices("/playground/") {
        let rest = &text[at..];
        let end = rest
            .find(|c: char| c == '"' || c == '\'' || c == '`' || c.is_whitespace())
            .unwrap_or(rest.len());
        paths.push(rest[..end].to_string());
    }
    // Relative module imports: `from "./draw.js"`.
    for (at, _) in text.match_indices("from \"./") {
        let rest = &text[at + 8..];
        if let Some(end) = rest.find('"') {
            paths.push(format!("/playground/{}", &rest[..end]));
        }
    }
    paths.sort();
    paths.dedup();
    paths
}

fn expected_type(path: &str) -> &'static str {
    match path.rsplit('.').next() {
        Some("html") => "text/html",
        Some("js") => "text/javascript",
        Some("css") => "text/css",
        Some("svg") => "image/svg+xml",
        Some("jpg") => "image/jpeg",
        Some("wav") => "audio/wav",
        _ => "?",
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_and_everything_it_references_are_served_under_a_strict_csp() {
    let server = TestServer::start(ServerConfig::default(), scripted(2, Duration::ZERO)).await;
    let page = fetch(&server, "/").await;
    assert_eq!(page.status, 200);
    assert_eq!(page.content_type, "text/html; charset=utf-8");
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "connect-src 'self'",
        "frame-ancestors 'none'",
    ] {
        assert!(page.csp.contains(directive), "CSP {:?}", page.csp);
    }
    assert!(!page.csp.contains("unsafe"), "CSP {:?}", page.csp);
    // What the CSP would block: inline scripts, inline styles, inline handlers, other origins.
    let html = &page.body;
    assert!(
        !html.contains("<script>") && !html.contains("<style"),
        "inline code"
    );
    assert!(
        !html.contains(" style=") && !html.contains(" onclick="),
        "inline attributes"
    );
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "no CDN"
    );

    let mut queue = referenced(html);
    let mut seen = Vec::new();
    while let Some(path) = queue.pop() {
        if seen.contains(&path) {
            continue;
        }
        let file = fetch(&server, &path).await;
        assert_eq!(file.status, 200, "{path}");
        assert!(
            file.content_type.starts_with(expected_type(&path)),
            "{path}: {}",
            file.content_type
        );
        assert_eq!(file.csp, page.csp, "{path}");
        if path.ends_with(".js") {
            assert!(!file.body.contains("eval("), "{path} uses eval");
            queue.extend(referenced(&file.body));
        }
        seen.push(path);
    }
    for needed in [
        "/playground/app.js",
        "/playground/session.js",
        "/playground/draw.js",
        "/playground/capture-worklet.js",
        "/playground/style.css",
        "/playground/example.jpg",
        "/playground/example.wav",
    ] {
        assert!(
            seen.iter().any(|p| p == needed),
            "{needed} not reached: {seen:?}"
        );
    }

    let missing = fetch(&server, "/playground/secrets.txt").await;
    assert_eq!(missing.status, 404);
    assert!(missing.body.contains("\"not_found\""), "{}", missing.body);
    let traversal = fetch(&server, "/playground/..%2fCargo.toml").await;
    assert_eq!(traversal.status, 404);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_playground_means_a_json_404_at_the_root() {
    let config = ServerConfig {
        playground: false,
        ..ServerConfig::default()
    };
    let server = TestServer::start(config, scripted(2, Duration::ZERO)).await;
    for path in ["/", "/playground/app.js"] {
        let r = fetch(&server, path).await;
        assert_eq!(r.status, 404, "{path}");
        assert!(r.content_type.starts_with("application/json"), "{path}");
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_an_api_key_the_page_opens_and_its_websocket_carries_the_key_as_a_subprotocol() {
    let config = ServerConfig {
        api_key: ApiKey::new(Some("s3cret")),
        ..ServerConfig::default()
    };
    let server = TestServer::start(config, scripted(2, Duration::ZERO)).await;
    assert_eq!(fetch(&server, "/").await.status, 200);
    assert_eq!(fetch(&server, "/playground/app.js").await.status, 200);
    assert_eq!(fetch(&server, "/v1/models").await.status, 401);

    let url = format!("{}/v1/stream", server.base.replacen("http://", "ws://", 1));
    let upgrade = |protocols: &str| {
        let mut request = url.as_str().into_client_request().expect("a ws request");
        request.headers_mut().insert(
            "sec-websocket-protocol",
            protocols.parse().expect("a header value"),
        );
        tokio_tungstenite::connect_async(request)
    };
    let (socket, response) = upgrade("echovla, bearer.s3cret")
        .await
        .expect("the upgrade with the key as a subprotocol");
    assert_eq!(response.status().as_u16(), 101);
    // The server names the protocol, not the key: a browser requires one of those it offered.
    assert_eq!(response.headers()["sec-websocket-protocol"], "echovla");
    drop(socket);
    for wrong in ["echovla, bearer.s3cre", "echovla", "bearer s3cret"] {
        match upgrade(wrong).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
                assert_eq!(response.status().as_u16(), 401, "{wrong}")
            }
            other => panic!("{wrong:?} must be refused: {:?}", other.map(|r| r.1)),
        }
    }
    // Only the WebSocket route takes the key that way.
    let r = reqwest::Client::new()
        .get(server.url("/v1/models"))
        .header("sec-websocket-protocol", "echovla, bearer.s3cret")
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status(), 401);
    server.stop().await;
}
