//! Next-token choice: greedy or sampled, with transformers' processor order — repetition penalty, then
//! temperature, top-k, top-p — and a seeded RNG so a request is reproducible.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// The repetition penalties a request may ask for (1 = none): wide enough for any real use, and
/// within f32's normal range so that the penalty never rounds to 0 or overflows to infinity.
pub const REPETITION_PENALTY_MIN: f64 = 1e-6;
pub const REPETITION_PENALTY_MAX: f64 = 1e6;

/// Sampling settings of one request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplingParams {
    /// 0 means greedy.
    pub temperature: f64,
    pub top_k: Option<usize>,
    pub top_p: Option<f64>,
    /// 1.0 means none; > 1 discourages tokens already in the prompt or the output.
    pub repetition_penalty: f32,
    pub seed: u64,
}

impl Default for SamplingParams {
    fn default() -> Self {
        Self::greedy()
    }
}

impl SamplingParams {
    pub fn greedy() -> Self {
        Self {
            temperature: 0.0,
            top_k: None,
            top_p: None,
            repetition_penalty: 1.0,
            seed: 0,
        }
    }

    pub fn is_greedy(&self) -> bool {
        self.temperature <= 0.0
    }

    /// Greedy with nothing that needs the logits on the host (no repetition penalty): the choice
    /// is the argmax alone, which a GPU takes without copying the logits back.
    pub fn is_plain_greedy(&self) -> bool {
        self.is_greedy() && self.repetition_penalty == 1.0
    }

    /// Rejects settings that cannot be sampled from.
    pub fn validate(&self) -> Result<(), String> {
        if !self.temperature.is_finite() || self.temperature < 0.0 {
            return Err(format!("temperature must be ≥ 0, got {}", self.temperature));
        }
        if let Some(p) = self.top_p {
            if !(p > 0.0 && p <= 1.0) {
                return Err(format!("top_p must be in (0, 1], got {p}"));
            }
        }
        if self.top_k == Some(0) {
            return Err("top_k must be ≥ 1".into());
        }
        let p = self.repetition_penalty;
        // The bounds as f32: a value checked in f64 and then narrowed stays within them.
        if !(p >= REPETITION_PENALTY_MIN as f32 && p <= REPETITION_PENALTY_MAX as f32) {
            return Err(format!(
                "repetition_penalty must be in [{REPETITION_PENALTY_MIN:e}, {REPETITION_PENALTY_MAX:e}], got {p}"
            ));
        }
        Ok(())
    }
}

/// `repetition_penalty` within [`REPETITION_PENALTY_MIN`, `REPETITION_PENALTY_MAX`] (checked in f64,
/// before any narrowing to f32, so the message shows what the caller sent).
pub fn check_repetition_penalty(p: f64) -> Result<f32, String> {
    if (REPETITION_PENALTY_MIN..=REPETITION_PENALTY_MAX).contains(&p) {
        Ok(p as f32)
    } else {
        Err(format!(
            "repetition_penalty must be in [{REPETITION_PENALTY_MIN:e}, {REPETITION_PENALTY_MAX:e}], got {p}"
        ))
    }
}

pub struct Sampler {
    params: SamplingParams,
    rng: StdRng,
}

impl Sampler {
    pub fn new(params: SamplingParams) -> Self {
        let rng = StdRng::seed_from_u64(params.seed);
        Self { params, rng }
    }

    pub fn params(&self) -> &SamplingParams {
        &self.params
    }

    /// Picks the next token from `logits`; `context` holds the prompt and generated ids (for the
    /// repetition penalty). `allowed` restricts the choice (constrained decoding); `None` allows all.
    pub fn sample(&mut self, logits: &mut [f32], context: &[u32], allowed: Option<&[bool]>) -> u32 {
        apply_repetition_penalty(logits, context, self.params.repetition_penalty);
        if let Some(mask) = allowed {
            for (l, &ok) in logits.iter_mut().zip(mask) {
                if !ok {
                    *l = f32::NEG_INFINITY;
                }
            }
        }
        if self.params.is_greedy() {
            return argmax(logits);
        }
        let t = self.params.temperature as f32;
        let mut candidates: Vec<(u32, f32)> = logits
            .iter()
            .enumerate()
            .filter(|(_, l)| l.is_finite())
            .map(|(i, &l)| (i as u32, l / t))
            .collect();
        if candidates.is_empty() {
            return argmax(logits);
        }
        candidates.sort_unstable_by(|a, b| b.1.total_cmp(&a.1));
        if let Some(k) = self.params.top_k {
            candidates.truncate(k.max(1));
        }
        let max = candidates[0].1;
        let mut probs: Vec<f64> = candidates
            .iter()
            .map(|(_, l)| ((l - max) as f64).exp())
            .collect();
        let sum: f64 = probs.iter().sum();
        probs.iter_mut().for_each(|p| *p /= sum);
        if let Some(top_p) = self.params.top_p {
            // Keep the smallest prefix whose mass reaches top_p (at least one token), as HF's TopPLogitsWarper.
            let mut acc = 0.0;
            let mut keep = probs.len();
            for (i, p) in probs.iter().enumerate() {
                acc += p;
                if acc >= top_p {
                    keep = i + 1;
                    break;
                }
            }
            probs.truncate(keep);
            candidates.truncate(keep);
            let sum: f64 = probs.iter().sum();
            probs.iter_mut().for_each(|p| *p /= sum);
        }
        let mut r: f64 = self.rng.random::<f64>();
        for (i, p) in probs.iter().enumerate() {
            r -= p;
            if r <= 0.0 {
                return candidates[i].0;
            }
        }
        candidates[candidates.len() - 1].0
    }
}

/// HF's RepetitionPenaltyLogitsProcessor: each distinct token seen gets score/penalty if positive,
/// score·penalty if negative.
pub fn apply_repetition_penalty(logits: &mut [f32], context: &[u32], penalty: f32) {
    if penalty == 1.0 {
        return;
    }
    let mut seen = vec![false; logits.len()];
    for &id in context {
        let i = id as usize;
        if i < logits.len() && !seen[i] {
            seen[i] = true;
            let l = logits[i];
            logits[i] = if l < 0.0 { l * penalty } else { l / penalty };
        }
    }
}

/// First index of the maximum, as torch.argmax.
pub fn argmax(logits: &[f32]) -> u32 {
    let mut best = 0usize;
    for (i, &l) in logits.iter().enumerate() {
        if l > logits[best] {
            best = i;
        }
    }
    best as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn greedy_is_first_argmax() {
        let mut s = Sampler::new(SamplingParams::greedy());
        assert_eq!(s.sample(&mut [0.0, 2.0, 2.0, 1.0], &[], None), 1);
    }

    #[test]
    fn repetition_penalty_matches_hf() {
        let mut l = vec![2.0, -2.0, 1.0];
        apply_repetition_penalty(&mut l, &[0, 1, 1], 2.0);
        assert_eq!(l, vec![1.0, -4.0, 1.0]);
    }

    #[test]
    fn top_k_one_is_greedy_and_seed_reproducible() {
        let params = SamplingParams {
            temperature: 1.0,
            top_k: Some(1),
            ..SamplingParams::greedy()
        };
        let mut s = Sampler::new(params);
        assert_eq!(s.sample(&mut [0.0, 0.5, 3.0], &[], None), 2);
        let p = SamplingParams {
            temperature: 1.0,
            seed: 7,
            ..SamplingParams::greedy()
        };
        let draw = |p: &SamplingParams| {
            let mut s = Sampler::new(p.clone());
            (0..20)
                .map(|_| s.sample(&mut [0.1, 0.2, 0.3, 0.4], &[], None))
                .collect::<Vec<_>>()
        };
        assert_eq!(draw(&p), draw(&p));
        assert!(
            draw(&p).iter().any(|&t| t != 3),
            "sampling never left the argmax"
        );
    }

    #[test]
    fn top_p_keeps_smallest_prefix() {
        let params = SamplingParams {
            temperature: 1.0,
            top_p: Some(0.5),
            seed: 3,
            ..SamplingParams::greedy()
        };
        let mut s = Sampler::new(params);
        // p ≈ [0.84, 0.11, 0.04]: top_p 0.5 keeps only the first.
        for _ in 0..50 {
            assert_eq!(s.sample(&mut [4.0, 2.0, 1.0], &[], None), 0);
        }
    }

    #[test]
    fn allowed_mask_is_respected() {
        let mut s = Sampler::new(SamplingParams {
            temperature: 1.0,
            seed: 1,
            ..SamplingParams::greedy()
        });
        for _ in 0..50 {
            let t = s.sample(&mut [5.0, 1.0, 1.0], &[], Some(&[false, true, true]));
            assert!(t == 1 || t == 2);
        }
    }
}
