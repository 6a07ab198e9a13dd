//! When a plan's inputs were captured. A plan is made from one camera frame and one spoken command;
//! its waypoints' `t` are seconds after that frame (the ego frame the waypoints are in is the car's
//! pose at that frame). Timestamps are the client's clock, echoed so that a car can place the plan
//! on its own timeline: waypoint `k` is due at `frame_timestamp_s + t_k`.

use serde::{Deserialize, Serialize};

/// What a client says about its inputs (`/v1/plan`'s `timing`; on the WebSocket the `frame` and
/// `command_end` messages' own `timestamp`s).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputTimes {
    /// Capture time of the camera frame (of the last one, for a frame sequence), seconds.
    #[serde(default)]
    pub frame_timestamp_s: Option<f64>,
    /// When the user stopped speaking, seconds.
    #[serde(default)]
    pub speech_end_timestamp_s: Option<f64>,
}

impl InputTimes {
    /// Both timestamps, when given, are finite.
    pub fn validate(self) -> Result<Self, String> {
        for (name, value) in [
            ("frame_timestamp_s", self.frame_timestamp_s),
            ("speech_end_timestamp_s", self.speech_end_timestamp_s),
        ] {
            if value.is_some_and(|v| !v.is_finite()) {
                return Err(format!("timing.{name} must be a finite number of seconds"));
            }
        }
        Ok(self)
    }
}

/// `plan.timing`: the inputs' timestamps (null where the client gave none) and the length of the
/// command's audio.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PlanTiming {
    pub frame_timestamp_s: Option<f64>,
    pub speech_end_timestamp_s: Option<f64>,
    /// Duration of the spoken command the plan was made from; null without audio.
    pub speech_duration_s: Option<f64>,
}

impl PlanTiming {
    pub fn new(inputs: InputTimes, speech_duration_s: Option<f64>) -> Self {
        Self {
            frame_timestamp_s: inputs.frame_timestamp_s,
            speech_end_timestamp_s: inputs.speech_end_timestamp_s,
            speech_duration_s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_must_be_finite() {
        let ok = InputTimes {
            frame_timestamp_s: Some(12.4),
            speech_end_timestamp_s: None,
        };
        assert_eq!(ok.validate(), Ok(ok));
        let bad = InputTimes {
            speech_end_timestamp_s: Some(f64::INFINITY),
            ..ok
        };
        assert!(bad
            .validate()
            .is_err_and(|e| e.contains("speech_end_timestamp_s")));
    }
}
