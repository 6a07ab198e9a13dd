//! A `/v1/plan` JSON body through the server's own parsing and validation (base64 and `data:` URLs,
//! options, limits, the command/camera rule, image headers, WAV decoding). Any input must end in a
//! checked request or an `ApiError` with a 4xx status: a 5xx here would be a server fault.
#![no_main]

use echovla::server::validation::check_plan;
use echovla::server::{parse_plan_json, Limits};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut limits = Limits::default();
    // Small media so that one input stays fast; the checks are the same code.
    limits.max_image_pixels = 512 * 512;
    limits.max_audio_s = 5.0;
    let outcome = parse_plan_json(data).and_then(|raw| check_plan(raw, &limits));
    if let Err(e) = outcome {
        assert!(e.status().is_client_error(), "{e}");
    }
});
