//! How well a model heard the command, beyond where it drove: meta-action and emotion accuracy
//! against the dataset's labels, L2 / collision / accuracies per commanded emotion, and the
//! correlation between the model's arousal and the acoustic arousal of the input speech — the
//! paper's user-awareness figures. Samples without labels are simply not counted here.

use serde::{Deserialize, Serialize};

use super::eval::{evaluate, CollisionProtocol, Convention, GroundTruth, Horizons, Prediction};
use super::types::Emotion;

/// What a dataset sample says the model should have understood (all optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct IntentLabels {
    /// The delivery the command was rendered with (normal / urgent / hesitant).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub emotion: Option<Emotion>,
    /// The meta action the command asks for, e.g. "turn left, accelerate".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meta_action: Option<String>,
    /// The acoustic arousal of the command's audio, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arousal: Option<f64>,
}

/// What the model said about the command (from its plan).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ModelIntent {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meta_action: Option<String>,
    /// The model's own arousal estimate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arousal: Option<f64>,
    /// The acoustic arousal the server measured on the input audio (preferred over the label's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acoustic_arousal: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Accuracy {
    pub correct: usize,
    pub total: usize,
    /// `correct / total` in %.
    pub percent: f64,
}

impl Accuracy {
    fn of(outcomes: impl Iterator<Item = bool>) -> Option<Accuracy> {
        let (correct, total) = outcomes.fold((0, 0), |(c, t), ok| (c + usize::from(ok), t + 1));
        (total > 0).then(|| Accuracy {
            correct,
            total,
            percent: 100.0 * correct as f64 / total as f64,
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Correlation {
    /// Pearson's r; `None` when either side is constant.
    pub pearson: Option<f64>,
    pub samples: usize,
}

/// The figures of the samples commanded with one emotion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmotionFigures {
    pub emotion: Emotion,
    pub samples: usize,
    pub l2: Horizons,
    pub collision: Horizons,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meta_action: Option<Accuracy>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub emotion_accuracy: Option<Accuracy>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntentReport {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meta_action: Option<Accuracy>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub emotion: Option<Accuracy>,
    /// The model's arousal against the acoustic arousal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arousal: Option<Correlation>,
    /// One entry per emotion that labels at least one sample, in the order normal, urgent, hesitant.
    pub by_emotion: Vec<EmotionFigures>,
}

/// Whether two meta actions name the same manoeuvres: case, spacing, a final full stop and the order
/// of comma-separated parts do not matter ("Turn left, accelerate." = "accelerate, turn left").
pub fn same_meta_action(a: &str, b: &str) -> bool {
    fn parts(s: &str) -> Vec<String> {
        let mut parts: Vec<String> = s
            .trim()
            .trim_end_matches('.')
            .split(',')
            .map(|p| {
                p.split_whitespace()
                    .collect::<Vec<_>>()
                    .join(" ")
                    .to_lowercase()
            })
            .filter(|p| !p.is_empty())
            .collect();
        parts.sort();
        parts
    }
    parts(a) == parts(b)
}

/// The intent figures of scored predictions against labelled ground truth; `None` when no ground
/// truth carries a label. Predictions and truths are matched by token (the first of duplicates,
/// which [`evaluate`] reports).
pub fn intent_report(
    predictions: &[(usize, Prediction)],
    truths: &[(usize, GroundTruth)],
    convention: Convention,
    protocol: CollisionProtocol,
) -> Option<IntentReport> {
    let labelled = |g: &GroundTruth| {
        g.labels.emotion.is_some() || g.labels.meta_action.is_some() || g.labels.arousal.is_some()
    };
    if !truths.iter().any(|(_, g)| labelled(g)) {
        return None;
    }
    let mut by_token = std::collections::HashMap::new();
    for (_, g) in truths {
        by_token.entry(g.token.as_str()).or_insert(g);
    }
    let pairs: Vec<(&Prediction, &GroundTruth)> = predictions
        .iter()
        .filter_map(|(_, p)| by_token.get(p.token.as_str()).map(|g| (p, *g)))
        .collect();
    let by_emotion = [Emotion::Normal, Emotion::Urgent, Emotion::Hesitant]
        .into_iter()
        .filter_map(|emotion| {
            let truths: Vec<(usize, GroundTruth)> = truths
                .iter()
                .filter(|(_, g)| g.labels.emotion == Some(emotion))
                .cloned()
                .collect();
            if truths.is_empty() {
                return None;
            }
            let subset: Vec<(&Prediction, &GroundTruth)> = pairs
                .iter()
                .filter(|(_, g)| g.labels.emotion == Some(emotion))
                .copied()
                .collect();
            let report = evaluate(
                predictions,
                &truths,
                convention,
                protocol,
                ("", ""),
                Vec::new(),
            );
            Some(EmotionFigures {
                emotion,
                samples: report.samples,
                l2: report.l2,
                collision: report.collision,
                meta_action: meta_action_accuracy(&subset),
                emotion_accuracy: emotion_accuracy(&subset),
            })
        })
        .collect();
    let arousal: Vec<(f64, f64)> = pairs
        .iter()
        .filter_map(|(p, g)| {
            let acoustic = p.intent.acoustic_arousal.or(g.labels.arousal)?;
            Some((p.intent.arousal?, acoustic))
        })
        .collect();
    Some(IntentReport {
        meta_action: meta_action_accuracy(&pairs),
        emotion: emotion_accuracy(&pairs),
        arousal: (!arousal.is_empty()).then(|| Correlation {
            pearson: pearson(&arousal),
            samples: arousal.len(),
        }),
        by_emotion,
    })
}

/// Over the samples whose ground truth names a meta action; a prediction without one is wrong.
fn meta_action_accuracy(pairs: &[(&Prediction, &GroundTruth)]) -> Option<Accuracy> {
    Accuracy::of(pairs.iter().filter_map(|(p, g)| {
        let want = g.labels.meta_action.as_deref()?;
        Some(
            p.intent
                .meta_action
                .as_deref()
                .is_some_and(|got| same_meta_action(got, want)),
        )
    }))
}

/// Over the samples whose ground truth names an emotion; a prediction without one is wrong.
fn emotion_accuracy(pairs: &[(&Prediction, &GroundTruth)]) -> Option<Accuracy> {
    Accuracy::of(pairs.iter().filter_map(|(p, g)| {
        let want = g.labels.emotion?;
        Some(p.emotion == Some(want))
    }))
}

fn pearson(xy: &[(f64, f64)]) -> Option<f64> {
    let n = xy.len() as f64;
    let (mx, my) = xy
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in xy {
        sxy += (x - mx) * (y - my);
        sxx += (x - mx) * (x - mx);
        syy += (y - my) * (y - my);
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

/// Accuracies and figures per emotion as markdown (under the paper's table).
pub fn markdown_table(report: &IntentReport) -> String {
    let acc = |a: &Option<Accuracy>| {
        a.map_or("–".to_string(), |a| {
            format!("{:.1} ({}/{})", a.percent, a.correct, a.total)
        })
    };
    let num = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.2}"));
    let mut out = String::from(
        "| Emotion | Samples | L2 1s (m) | L2 2s (m) | L2 3s (m) | L2 Avg. (m) | Col. Avg. (%) | Meta action (%) | Emotion (%) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for f in &report.by_emotion {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            f.emotion,
            f.samples,
            num(f.l2.s1),
            num(f.l2.s2),
            num(f.l2.s3),
            num(f.l2.avg),
            num(f.collision.avg),
            acc(&f.meta_action),
            acc(&f.emotion_accuracy),
        ));
    }
    out.push_str(&format!(
        "\nMeta-action accuracy: {}; emotion accuracy: {}; arousal (model vs acoustic): {}.\n",
        acc(&report.meta_action),
        acc(&report.emotion),
        report.arousal.map_or("–".to_string(), |c| format!(
            "Pearson r = {} over {} samples",
            num(c.pearson),
            c.samples
        )),
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt(token: &str, emotion: Emotion, meta: &str, arousal: f64) -> (usize, GroundTruth) {
        (
            1,
            GroundTruth {
                token: token.into(),
                trajectory: vec![[1.0, 0.0]; 6],
                mask: None,
                objects: None,
                ego: None,
                labels: IntentLabels {
                    emotion: Some(emotion),
                    meta_action: Some(meta.into()),
                    arousal: Some(arousal),
                },
            },
        )
    }

    fn pred(
        token: &str,
        emotion: Emotion,
        meta: &str,
        arousal: f64,
        dx: f64,
    ) -> (usize, Prediction) {
        (
            1,
            Prediction {
                token: token.into(),
                trajectory: vec![[1.0 + dx, 0.0]; 6],
                emotion: Some(emotion),
                intent: ModelIntent {
                    meta_action: Some(meta.into()),
                    arousal: Some(arousal),
                    acoustic_arousal: None,
                },
            },
        )
    }

    #[test]
    fn meta_actions_compare_by_their_parts() {
        assert!(same_meta_action(
            "Turn left, accelerate.",
            "accelerate,  turn left"
        ));
        assert!(!same_meta_action("turn left", "turn right"));
        assert!(!same_meta_action("turn left, accelerate", "turn left"));
    }

    #[test]
    fn accuracies_and_figures_per_emotion() {
        let truths = vec![
            gt("a", Emotion::Urgent, "turn left, accelerate", 0.9),
            gt("b", Emotion::Urgent, "stop", 0.8),
            gt("c", Emotion::Hesitant, "turn right", 0.2),
        ];
        let predictions = vec![
            pred("a", Emotion::Urgent, "accelerate, turn left", 0.85, 0.0),
            pred("b", Emotion::Normal, "stop", 0.7, 1.0),
            pred("c", Emotion::Hesitant, "turn left", 0.1, 0.5),
        ];
        let r = intent_report(
            &predictions,
            &truths,
            Convention::Uniad,
            CollisionProtocol::Box,
        )
        .expect("labelled");
        let meta = r.meta_action.expect("meta");
        assert_eq!((meta.correct, meta.total), (2, 3));
        let emotion = r.emotion.expect("emotion");
        assert_eq!((emotion.correct, emotion.total), (2, 3));
        assert_eq!(r.by_emotion.len(), 2);
        let urgent = &r.by_emotion[0];
        assert_eq!((urgent.emotion, urgent.samples), (Emotion::Urgent, 2));
        assert!((urgent.l2.avg.expect("l2") - 0.5).abs() < 1e-12);
        let hesitant = &r.by_emotion[1];
        assert_eq!(hesitant.meta_action.map(|a| a.correct), Some(0));
        let r = r.arousal.expect("arousal").pearson.expect("not constant");
        assert!(r > 0.9, "{r}");
    }

    #[test]
    fn no_labels_no_report() {
        let mut truths = vec![gt("a", Emotion::Urgent, "stop", 0.5)];
        truths[0].1.labels = IntentLabels::default();
        let predictions = vec![pred("a", Emotion::Urgent, "stop", 0.5, 0.0)];
        assert!(intent_report(
            &predictions,
            &truths,
            Convention::Uniad,
            CollisionProtocol::Box
        )
        .is_none());
    }
}
