//! A `/v1/stream` client text message through the protocol parser. Any input must end in a
//! message or a `WsError`; the error must serialize as the protocol's `error` event.
#![no_main]

use echovla::server::ws::protocol::parse;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Err(e) = parse(text) {
        assert!(!e.code.as_str().is_empty());
    }
});
