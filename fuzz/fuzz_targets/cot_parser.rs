//! Model output through the CoT parser in both frames, and the canonical rendering of whatever it
//! parsed. The parser is documented as never panicking on any text.
#![no_main]

use echovla::plan::{render_canonical, Frame, PlanParser};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    for frame in [Frame::XForwardYLeft, Frame::XRightYForward] {
        let Ok(parser) = PlanParser::new(frame, 0.5) else {
            return;
        };
        let plan = parser.with_expected_waypoints(Some(6)).parse(&text);
        let _ = render_canonical(&plan);
    }
});
