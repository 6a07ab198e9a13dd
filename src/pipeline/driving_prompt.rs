//! The user text of driving requests: `models/prompts/driving_user.jinja` rendered with the
//! request's instruction and ego state. The template's variables are documented in its header and
//! declared here; the template is compiled once and refused if it names anything else.

use std::sync::LazyLock;

use serde::Serialize;

use super::plan::DRIVING_USER_PROMPT;
use crate::plan::ego::EgoState;
use crate::prompt::text_template::{TextTemplate, TextTemplateError};

/// The template's source, part of the binary like the other driving prompts.
pub const DRIVING_USER_TEMPLATE: &str = include_str!("../../models/prompts/driving_user.jinja");

/// Everything the template may use (see its header).
pub const DRIVING_USER_VARIABLES: &[&str] = &[
    "instruction",
    "ego",
    "ego.speed_mps",
    "ego.acceleration_mps2",
    "ego.yaw_rate_rps",
    "ego.past_trajectory",
    "ego.navigation",
];

static TEMPLATE: LazyLock<Result<TextTemplate, TextTemplateError>> = LazyLock::new(|| {
    TextTemplate::new(
        "models/prompts/driving_user.jinja",
        DRIVING_USER_TEMPLATE,
        DRIVING_USER_VARIABLES,
    )
});

/// The template's variables. `ego` serialises every field (absent ones as `none`), so the template
/// can test them under strict undefined handling.
#[derive(Debug, Serialize)]
pub struct DrivingPromptContext<'a> {
    pub instruction: &'a str,
    pub ego: Option<&'a EgoState>,
}

/// The user text: `prompt` (or the default instruction) with the ego state, if any, before it.
pub fn driving_user_text(
    prompt: Option<&str>,
    ego: Option<&EgoState>,
) -> Result<String, TextTemplateError> {
    let instruction = prompt.unwrap_or_else(|| DRIVING_USER_PROMPT.trim_end());
    let template = TEMPLATE.as_ref().map_err(Clone::clone)?;
    template.render(&DrivingPromptContext { instruction, ego })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::ego::PastPoint;

    fn ego() -> EgoState {
        EgoState {
            speed_mps: 8.304,
            acceleration_mps2: -0.4,
            yaw_rate_rps: 0.0,
            past_trajectory: Some(vec![
                PastPoint {
                    t: -1.0,
                    x: -8.5,
                    y: 0.25,
                },
                PastPoint {
                    t: -0.5,
                    x: -4.2,
                    y: 0.06,
                },
            ]),
            navigation: Some("turn left in 80 m".into()),
        }
    }

    #[test]
    fn without_ego_the_text_is_todays_driving_prompt_byte_for_byte() {
        assert_eq!(
            driving_user_text(None, None).expect("renders"),
            DRIVING_USER_PROMPT.trim_end()
        );
        assert_eq!(
            driving_user_text(Some("Go left."), None).expect("renders"),
            "Go left."
        );
    }

    #[test]
    fn every_variable_is_rendered() {
        let text = driving_user_text(Some("Plan."), Some(&ego())).expect("renders");
        assert_eq!(
            text,
            "Ego state: speed 8.30 m/s, acceleration -0.40 m/s², yaw rate +0.000 rad/s.\n\
             Past trajectory (t s, x m, y m): [(-1.00, -8.50, +0.25), (-0.50, -4.20, +0.06)]\n\
             Navigation: turn left in 80 m\n\
             Plan."
        );
    }

    #[test]
    fn optional_parts_are_left_out_when_absent() {
        let bare = EgoState {
            past_trajectory: None,
            navigation: None,
            ..ego()
        };
        let text = driving_user_text(None, Some(&bare)).expect("renders");
        assert_eq!(
            text,
            format!(
                "Ego state: speed 8.30 m/s, acceleration -0.40 m/s², yaw rate +0.000 rad/s.\n{}",
                DRIVING_USER_PROMPT.trim_end()
            )
        );
        let empty_past = EgoState {
            past_trajectory: Some(vec![]),
            ..bare
        };
        assert!(!driving_user_text(None, Some(&empty_past))
            .expect("renders")
            .contains("Past trajectory"));
    }

    #[test]
    fn the_shipped_template_declares_exactly_what_it_uses() {
        // Every declared variable is used: dropping any one of them makes the template unloadable.
        for skip in DRIVING_USER_VARIABLES {
            let fewer: Vec<&str> = DRIVING_USER_VARIABLES
                .iter()
                .copied()
                .filter(|v| v != skip)
                .collect();
            let e = TextTemplate::new("driving_user.jinja", DRIVING_USER_TEMPLATE, &fewer)
                .expect_err("a used variable was not declared");
            assert!(e.to_string().contains(skip), "{skip}: {e}");
        }
    }
}
