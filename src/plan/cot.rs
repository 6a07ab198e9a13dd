//! Chain-of-thought → [`Plan`] (shared/COT_FORMAT.md), and the canonical rendering of a plan.
//!
//! The parser is line based: a line whose start (after markdown bullets, numbering and bold markers)
//! names a known field followed by `:` is that field; every other line is free reasoning. A trajectory
//! field may carry its list on the following lines, which are then consumed until the brackets
//! balance. It never fails: what it cannot read becomes a warning, or the plan's `error` when no
//! trajectory can be read.

use super::types::{Emotion, Frame, Plan, Waypoint};
use super::waypoint_list::{brackets_balanced, parse_number, parse_points, starts_list, ListError};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanParserError {
    #[error("waypoint spacing must be a positive number of seconds, got {0}")]
    Spacing(f64),
}

/// Settings of the model whose output is parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanParser {
    /// Frame the model writes its trajectory in; plans are always returned in x-forward/y-left.
    frame: Frame,
    /// Seconds between waypoints; the first waypoint is at one spacing (nuScenes keyframes: 0.5 s).
    spacing_s: f64,
    /// How many waypoints a complete trajectory has; another count is a warning, not an error.
    expected_waypoints: Option<usize>,
}

impl Default for PlanParser {
    fn default() -> Self {
        Self {
            frame: Frame::XForwardYLeft,
            spacing_s: 0.5,
            expected_waypoints: Some(6),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Field {
    AudioAnalysis,
    Emotion,
    Arousal,
    MetaAction,
    Trajectory,
}

impl Field {
    fn from_name(name: &str) -> Option<Field> {
        Some(match name {
            "audio analysis" => Field::AudioAnalysis,
            "emotion" | "user emotion" | "emotion detection" => Field::Emotion,
            "arousal" => Field::Arousal,
            "meta action" | "meta actions" => Field::MetaAction,
            "trajectory" | "waypoints" | "planned trajectory" | "future trajectory"
            | "planned waypoints" => Field::Trajectory,
            _ => return None,
        })
    }

    fn label(self) -> &'static str {
        match self {
            Field::AudioAnalysis => "audio analysis",
            Field::Emotion => "emotion",
            Field::Arousal => "arousal",
            Field::MetaAction => "meta action",
            Field::Trajectory => "trajectory",
        }
    }
}

/// One trajectory field as found: its 1-based line and what its list read as.
struct Candidate {
    line: usize,
    points: Result<Vec<(f64, f64)>, ListError>,
}

impl PlanParser {
    pub fn new(frame: Frame, spacing_s: f64) -> Result<Self, PlanParserError> {
        if !(spacing_s.is_finite() && spacing_s > 0.0) {
            return Err(PlanParserError::Spacing(spacing_s));
        }
        Ok(Self {
            frame,
            spacing_s,
            ..Self::default()
        })
    }

    /// Sets the number of waypoints a complete trajectory has (`None`: any number).
    pub fn with_expected_waypoints(mut self, n: Option<usize>) -> Self {
        self.expected_waypoints = n;
        self
    }

    pub fn frame(&self) -> Frame {
        self.frame
    }

    pub fn spacing_s(&self) -> f64 {
        self.spacing_s
    }

    /// Parses a model's output. Never panics; see the module docs.
    pub fn parse(&self, text: &str) -> Plan {
        let mut plan = Plan {
            source_frame: self.frame,
            ..Plan::default()
        };
        let lines: Vec<&str> = text.lines().collect();
        let mut reasoning: Vec<&str> = Vec::new();
        let mut candidates = Vec::new();
        let mut seen: Vec<Field> = Vec::new();
        let mut i = 0;
        while i < lines.len() {
            let Some((field, value)) = split_field(lines[i]) else {
                reasoning.push(lines[i].trim_end());
                i += 1;
                continue;
            };
            if field != Field::Trajectory && seen.contains(&field) {
                plan.warnings.push(format!(
                    "the {} field appears more than once; line {} was used",
                    field.label(),
                    i + 1
                ));
            }
            seen.push(field);
            let line = i + 1;
            i += 1;
            match field {
                Field::AudioAnalysis => plan.audio_analysis = non_empty(value),
                Field::MetaAction => plan.meta_action = non_empty(value),
                Field::Emotion => plan.emotion = self.read_emotion(value, line, &mut plan.warnings),
                Field::Arousal => plan.arousal = read_arousal(value, line, &mut plan.warnings),
                Field::Trajectory => {
                    let (list, used) = gather_list(value, &lines[i..]);
                    i += used;
                    candidates.push(Candidate {
                        line,
                        points: parse_points(&list),
                    });
                }
            }
        }
        plan.reasoning = reasoning.join("\n").trim().to_string();
        self.choose_trajectory(candidates, &mut plan);
        plan
    }

    fn read_emotion(
        &self,
        value: &str,
        line: usize,
        warnings: &mut Vec<String>,
    ) -> Option<Emotion> {
        let found = value
            .split(|c: char| !c.is_ascii_alphabetic())
            .find_map(Emotion::from_word);
        if found.is_none() {
            warnings.push(format!("line {line}: unrecognised emotion {value:?}"));
        }
        found
    }

    /// The last complete trajectory wins (COT_FORMAT.md); others are mentioned in warnings.
    fn choose_trajectory(&self, candidates: Vec<Candidate>, plan: &mut Plan) {
        let total = candidates.len();
        let Some(pos) = candidates.iter().rposition(|c| c.points.is_ok()) else {
            plan.error = Some(match candidates.last() {
                None => "no trajectory field".to_string(),
                Some(c) => match &c.points {
                    Err(why) => format!("line {}: {why}", c.line),
                    Ok(_) => unreachable!("no candidate is complete"),
                },
            });
            return;
        };
        let chosen = &candidates[pos];
        if total > 1 {
            plan.warnings.push(format!(
                "{total} trajectories in the output; the one at line {} (the last complete one) was used",
                chosen.line
            ));
        }
        for c in &candidates[pos + 1..] {
            if let Err(why) = &c.points {
                plan.warnings
                    .push(format!("line {}: later trajectory ignored: {why}", c.line));
            }
        }
        let points = match &chosen.points {
            Ok(points) => points,
            Err(_) => unreachable!("rposition found a complete candidate"),
        };
        if let Some(n) = self.expected_waypoints {
            if points.len() != n {
                plan.warnings.push(format!(
                    "{} waypoints where {n} were expected",
                    points.len()
                ));
            }
        }
        plan.waypoints = Some(
            points
                .iter()
                .enumerate()
                .map(|(k, &(x, y))| {
                    let (x, y) = self.frame.to_forward_left(x, y);
                    Waypoint {
                        t: self.spacing_s * (k + 1) as f64,
                        x,
                        y,
                    }
                })
                .collect(),
        );
    }
}

/// Splits `Name: value` when `Name` is a known field, after stripping markdown decoration
/// (`- `, `* `, `1. `, `## `, `**Name:**`).
fn split_field(line: &str) -> Option<(Field, &str)> {
    let (name, value) = line.split_once(':')?;
    let name = name
        .trim()
        .trim_start_matches(['#', '>', '-', '*', '•', ' ', '\t'])
        .trim_start_matches(|c: char| c.is_ascii_digit())
        .trim_start_matches(['.', ')', ' '])
        .trim_matches(['*', '_', ' ']);
    if name.len() > 30 {
        return None;
    }
    let name = name
        .to_ascii_lowercase()
        .replace(['-', '_'], " ")
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ");
    let field = Field::from_name(&name)?;
    Some((field, value.trim().trim_matches(['*', '_']).trim()))
}

/// The list text for a trajectory field: the rest of its line, or the following line(s) when the line
/// holds no list, extended until the brackets balance. Returns the text and the lines consumed.
fn gather_list(value: &str, following: &[&str]) -> (String, usize) {
    let mut text = value.to_string();
    let mut used = 0;
    if !(value.contains('[') || starts_list(value)) {
        if let Some(k) = following.iter().position(|l| !l.trim().is_empty()) {
            if starts_list(following[k]) {
                text = following[k].trim().to_string();
                used = k + 1;
            }
        }
    }
    while !brackets_balanced(&text) && used < following.len() {
        if split_field(following[used]).is_some() {
            break;
        }
        text.push('\n');
        text.push_str(following[used]);
        used += 1;
    }
    (text, used)
}

fn non_empty(value: &str) -> Option<String> {
    (!value.is_empty()).then(|| value.to_string())
}

fn read_arousal(value: &str, line: usize, warnings: &mut Vec<String>) -> Option<f64> {
    let token = value
        .split(|c: char| c.is_whitespace() || c == ',' || c == ';' || c == '(')
        .find(|t| !t.is_empty())
        .unwrap_or("");
    let (token, scale) = match token.strip_suffix('%') {
        Some(t) => (t, 100.0),
        None => (token.trim_end_matches('.'), 1.0),
    };
    match parse_number(token) {
        Ok(v) => {
            let v = v / scale;
            if (0.0..=1.0).contains(&v) {
                Some(v)
            } else {
                warnings.push(format!("line {line}: arousal {v} outside [0, 1], clamped"));
                Some(v.clamp(0.0, 1.0))
            }
        }
        Err(_) => {
            warnings.push(format!("line {line}: unreadable arousal {value:?}"));
            None
        }
    }
}

/// Two decimals with an explicit sign; a value that rounds to zero is `+0.00`.
fn signed(v: f64) -> String {
    let s = format!("{v:+.2}");
    if s == "-0.00" {
        "+0.00".into()
    } else {
        s
    }
}

/// The canonical CoT text of a plan (COT_FORMAT.md): reasoning first, then one line per present field
/// in the canonical order; waypoints in x-forward/y-left with two decimals and explicit signs.
pub fn render_canonical(plan: &Plan) -> String {
    let mut out = String::new();
    if !plan.reasoning.is_empty() {
        out.push_str(&plan.reasoning);
        out.push('\n');
    }
    if let Some(a) = &plan.audio_analysis {
        out.push_str(&format!("Audio analysis: {a}\n"));
    }
    if let Some(e) = plan.emotion {
        out.push_str(&format!("Emotion: {e}\n"));
    }
    if let Some(a) = plan.arousal {
        out.push_str(&format!("Arousal: {a:.2}\n"));
    }
    if let Some(m) = &plan.meta_action {
        out.push_str(&format!("Meta action: {m}\n"));
    }
    if let Some(w) = &plan.waypoints {
        let points: Vec<String> = w
            .iter()
            .map(|p| format!("({}, {})", signed(p.x), signed(p.y)))
            .collect();
        out.push_str(&format!("Trajectory: [{}]\n", points.join(", ")));
    }
    out
}
