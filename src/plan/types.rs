//! The typed plan a chain-of-thought parses into (shared/COT_FORMAT.md, "What a parse returns").

use serde::{Deserialize, Serialize};

use super::ego::EgoState;
use super::kinematics::{ClampedPlan, PlanChecks};
use super::timing::PlanTiming;
use crate::audio::arousal::ArousalReport;

/// The user's emotional state: the paper's three classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Emotion {
    Normal,
    Urgent,
    Hesitant,
}

impl Emotion {
    /// The canonical word and the synonyms COT_FORMAT.md lists for each class.
    const WORDS: [(&'static str, Emotion); 11] = [
        ("normal", Emotion::Normal),
        ("calm", Emotion::Normal),
        ("neutral", Emotion::Normal),
        ("urgent", Emotion::Urgent),
        ("hurried", Emotion::Urgent),
        ("anxious", Emotion::Urgent),
        ("rushed", Emotion::Urgent),
        ("hesitant", Emotion::Hesitant),
        ("uncertain", Emotion::Hesitant),
        ("hesitating", Emotion::Hesitant),
        ("unsure", Emotion::Hesitant),
    ];

    /// Reads one word (case-insensitive): the class name or one of its synonyms.
    pub fn from_word(word: &str) -> Option<Emotion> {
        let word = word.to_ascii_lowercase();
        Self::WORDS
            .iter()
            .find(|(w, _)| *w == word)
            .map(|&(_, e)| e)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Emotion::Normal => "normal",
            Emotion::Urgent => "urgent",
            Emotion::Hesitant => "hesitant",
        }
    }
}

impl std::fmt::Display for Emotion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Emotion {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Emotion::from_word(s.trim()).ok_or_else(|| {
            format!("unknown emotion {s:?} (expected normal, urgent or hesitant, or a synonym)")
        })
    }
}

/// Coordinate frame of 2-D waypoints in the ego frame at the current keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Frame {
    /// x forward, y left (nuScenes ego frame, OmniDrive, this project's canonical format).
    #[default]
    XForwardYLeft,
    /// x right, y forward (GPT-Driver, Agent-Driver).
    XRightYForward,
}

impl Frame {
    /// Converts a point written in `self` into x-forward/y-left.
    pub fn to_forward_left(self, x: f64, y: f64) -> (f64, f64) {
        match self {
            Frame::XForwardYLeft => (x, y),
            Frame::XRightYForward => (y, -x),
        }
    }
}

impl std::str::FromStr for Frame {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().replace('-', "_").as_str() {
            "x_forward_y_left" | "forward_left" | "omnidrive" => Ok(Frame::XForwardYLeft),
            "x_right_y_forward" | "right_forward" | "gpt_driver" => Ok(Frame::XRightYForward),
            other => Err(format!(
                "unknown coordinate frame {other:?} (expected x_forward_y_left or x_right_y_forward)"
            )),
        }
    }
}

/// One planned position: `t` seconds after the current keyframe, metres in the plan's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Waypoint {
    pub t: f64,
    pub x: f64,
    pub y: f64,
}

/// What a chain-of-thought parses into. Either `waypoints` or `error` is set, never both; the raw text
/// travels next to the plan (the server's and CLI's `text` field), so nothing the model said is lost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Plan {
    /// Free text outside the recognised fields, in order, one line per line.
    pub reasoning: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub audio_analysis: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub emotion: Option<Emotion>,
    /// The model's own arousal estimate, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arousal: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meta_action: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waypoints: Option<Vec<Waypoint>>,
    /// The frame `waypoints` are given in (always x-forward/y-left after parsing).
    #[serde(default)]
    pub frame: Frame,
    /// The frame the model wrote its trajectory in, before conversion.
    #[serde(default)]
    pub source_frame: Frame,
    #[serde(default)]
    pub warnings: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The paper's acoustic arousal of the input audio, filled by whoever has the audio (plan CLI,
    /// server), so a client sees when it disagrees with the model's `emotion`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acoustic_arousal: Option<ArousalReport>,
    /// The ego state the plan was made from (as validated), so a client can log it with the plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ego: Option<EgoState>,
    /// When the frame and the command were captured; waypoint times count from the frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timing: Option<PlanTiming>,
    /// The kinematic check of `waypoints` (absent without waypoints).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checks: Option<PlanChecks>,
    /// A trajectory within the limits, beside the model's (`--on-infeasible clamp`, infeasible plans).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clamped: Option<ClampedPlan>,
}
