//! Speaking rate by counting syllable nuclei, after de Jong & Wempe (2009), "Praat script to detect
//! syllable nuclei and measure speech rate automatically":
//!
//! 1. an intensity contour: dB of the Hann-weighted mean square, `window_s` frames every `hop_s`;
//! 2. a silence threshold `silence_db` below the contour's 99th percentile, so that a louder or
//!    quieter recording finds the same nuclei; the *speaking span* runs from the first to the last
//!    frame above it;
//! 3. candidate nuclei: intensity peaks kept apart by dips of at least `min_dip_db` on both sides (of
//!    two peaks without such a dip, the louder stays) and louder than the median frame of the
//!    speaking span, which leaves out the weaker peaks of consonants and releases;
//! 4. only candidates with a voiced frame within `voicing_tolerance_s` count: a vowel is voiced, a
//!    loud /s/ or a click is not.
//!
//! The rate is nuclei per second of speaking span, so leading and trailing silence do not count but
//! pauses inside the command do (a command with hesitant pauses is slower). A time stretch by r
//! divides the span by r and keeps the nuclei, so the rate follows r as long as the count holds.
//! docs/arousal.md has the measurement behind the settings: on twelve espeak-ng commands the count
//! equals the number of syllables of the text, and stretching by 0.7–1.4 scales the rate by r
//! within −11 % … +17 %.
//!
//! [`SpeechRate::tempo_bpm`] expresses the rate as beats per minute with one beat per
//! `syllables_per_beat` nuclei (default 2: English alternates stressed and unstressed syllables, so
//! a stress beat falls on about every second syllable). That puts espeak-ng's 120–210 words per
//! minute at 94–194 BPM, inside the arousal's 60–200 BPM normalisation range rather than beyond it.

use super::pitch::{yin_track, YinConfig};
use super::stft::hann;

/// Syllable-nucleus detector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeechRateConfig {
    /// Intensity analysis window: long enough to smooth over pitch periods, short enough to keep
    /// the dips between syllables of fast speech.
    pub window_s: f64,
    pub hop_s: f64,
    /// Frames more than this below the 99th-percentile intensity are silence (de Jong & Wempe's
    /// −25 dB).
    pub silence_db: f64,
    /// The least dip, in dB, that separates two nuclei (de Jong & Wempe's 2 dB).
    pub min_dip_db: f64,
    /// How far (in seconds) from a peak a voiced pitch frame may be for the peak to count.
    pub voicing_tolerance_s: f64,
    /// The pitch tracker that decides voicing. Its threshold (0.45) is looser than the F0 feature's
    /// (0.15): a vowel next to a consonant, or one that WSOLA has stretched, is often less periodic
    /// than YIN's default asks (at 0.3, WSOLA splices left whole vowels unvoiced at some stretches),
    /// and the median-loudness rule already keeps noise peaks out.
    pub voicing: YinConfig,
    /// Nuclei per beat of the reported tempo.
    pub syllables_per_beat: f64,
}

impl Default for SpeechRateConfig {
    fn default() -> Self {
        Self {
            window_s: 0.04,
            hop_s: 0.01,
            silence_db: 25.0,
            min_dip_db: 2.0,
            voicing_tolerance_s: 0.02,
            voicing: YinConfig {
                threshold: 0.45,
                ..YinConfig::default()
            },
            syllables_per_beat: 2.0,
        }
    }
}

/// The nuclei found and the rate they give.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeechRate {
    /// Centre time of each syllable nucleus, in seconds.
    pub nuclei_s: Vec<f64>,
    /// First to last frame above the silence threshold, in seconds (0 for silence).
    pub speaking_s: f64,
    pub syllables_per_beat: f64,
}

impl SpeechRate {
    /// Nuclei per second of speaking span; `None` without nuclei.
    pub fn syllables_per_s(&self) -> Option<f64> {
        (!self.nuclei_s.is_empty() && self.speaking_s > 0.0)
            .then(|| self.nuclei_s.len() as f64 / self.speaking_s)
    }

    /// The rate as beats per minute (`syllables_per_beat` nuclei a beat); `None` without nuclei.
    pub fn tempo_bpm(&self) -> Option<f64> {
        self.syllables_per_s()
            .map(|rate| 60.0 * rate / self.syllables_per_beat)
    }
}

/// Finds the syllable nuclei of a mono clip.
pub fn speech_rate(samples: &[f32], sample_rate_hz: u32, cfg: &SpeechRateConfig) -> SpeechRate {
    let sr = sample_rate_hz as f64;
    let window = ((cfg.window_s * sr).round() as usize).max(2);
    let hop = ((cfg.hop_s * sr).round() as usize).max(1);
    let db = intensity_db(samples, window, hop);
    let mut rate = SpeechRate {
        nuclei_s: Vec::new(),
        speaking_s: 0.0,
        syllables_per_beat: cfg.syllables_per_beat,
    };
    let Some(threshold) = silence_threshold(&db, cfg.silence_db) else {
        return rate;
    };
    let (Some(first), Some(last)) = (
        db.iter().position(|&v| v > threshold),
        db.iter().rposition(|&v| v > threshold),
    ) else {
        return rate;
    };
    // Frames are a hop apart: a span of one frame still lasts one hop.
    rate.speaking_s = (last + 1 - first) as f64 * hop as f64 / sr;
    let floor = median(&db[first..=last]).max(threshold);
    let f0 = yin_track(samples, sample_rate_hz, &cfg.voicing);
    let (first_centre_s, f0_hop_s) = cfg.voicing.frame_times(sample_rate_hz);
    let voicing = Voicing {
        f0_hz: &f0,
        first_centre_s,
        hop_s: f0_hop_s,
    };
    let centre_s = |k: usize| (k * hop) as f64 / sr + window as f64 / 2.0 / sr;
    rate.nuclei_s = separated_peaks(&db, floor, cfg.min_dip_db)
        .into_iter()
        .map(centre_s)
        .filter(|&t| voicing.voiced_near(t, cfg.voicing_tolerance_s))
        .collect();
    rate
}

/// Which frames of a pitch track are voiced, and where those frames lie in time.
struct Voicing<'a> {
    f0_hz: &'a [Option<f64>],
    first_centre_s: f64,
    hop_s: f64,
}

impl Voicing<'_> {
    /// Whether any frame centred within `tolerance_s` of `t_s` is voiced.
    fn voiced_near(&self, t_s: f64, tolerance_s: f64) -> bool {
        if self.f0_hz.is_empty() {
            return false;
        }
        let index = |t: f64| ((t - self.first_centre_s) / self.hop_s).max(0.0);
        let lo = index(t_s - tolerance_s).ceil() as usize;
        let hi = (index(t_s + tolerance_s).floor() as usize).min(self.f0_hz.len() - 1);
        (lo..=hi).any(|k| self.f0_hz[k].is_some())
    }
}

/// 10·log10 of the Hann-weighted mean square of each frame (frame `k` starts at `k·hop`; a clip
/// shorter than one window is one zero-padded frame). Digital silence sits at −200 dB.
fn intensity_db(samples: &[f32], window: usize, hop: usize) -> Vec<f64> {
    let w = hann(window);
    let w_sum: f64 = w.iter().map(|&v| v as f64).sum();
    let n_frames = if samples.len() <= window {
        1
    } else {
        1 + (samples.len() - window) / hop
    };
    (0..n_frames)
        .map(|k| {
            let start = (k * hop).min(samples.len());
            let end = (start + window).min(samples.len());
            let energy: f64 = samples[start..end]
                .iter()
                .zip(&w)
                .map(|(&x, &wi)| wi as f64 * (x as f64) * (x as f64))
                .sum();
            10.0 * (energy / w_sum).max(1e-20).log10()
        })
        .collect()
}

/// The 99th-percentile intensity less `silence_db`, raised to the quietest frame when that is
/// louder; `None` for digital silence.
fn silence_threshold(db: &[f64], silence_db: f64) -> Option<f64> {
    let mut sorted = db.to_vec();
    sorted.sort_by(f64::total_cmp);
    let top = *sorted.get((0.99 * (sorted.len().checked_sub(1)?) as f64).round() as usize)?;
    let quietest = *sorted.first()?;
    // −150 dB: below any recording's noise floor, above the −200 dB of digital zeros.
    (top > -150.0).then(|| (top - silence_db).max(quietest))
}

fn median(v: &[f64]) -> f64 {
    let mut sorted = v.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted
        .get(sorted.len() / 2)
        .copied()
        .unwrap_or(f64::NEG_INFINITY)
}

/// Local maxima above `floor` such that between any two kept peaks the contour dips at least
/// `min_dip_db` below both; of two peaks without such a dip, the louder stays.
fn separated_peaks(db: &[f64], floor: f64, min_dip_db: f64) -> Vec<usize> {
    let maxima = (1..db.len().saturating_sub(1))
        .filter(|&k| db[k] > floor && db[k] > db[k - 1] && db[k] >= db[k + 1]);
    let mut kept = Vec::new();
    let mut current: Option<usize> = None;
    for next in maxima {
        let Some(cur) = current else {
            current = Some(next);
            continue;
        };
        let dip = db[cur..=next].iter().copied().fold(f64::INFINITY, f64::min);
        if db[cur] - dip >= min_dip_db && db[next] - dip >= min_dip_db {
            kept.push(cur);
            current = Some(next);
        } else if db[next] > db[cur] {
            // The louder peak replaces the candidate; its dip to the last kept peak is still deep
            // enough, since the stretch between them only got longer and the peak higher.
            current = Some(next);
        }
    }
    kept.extend(current);
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    const SR: u32 = 16_000;

    /// `bursts` of a 150 Hz harmonic tone (`voiced`) or of white noise, 120 ms long, 300 ms apart.
    fn bursts(n: usize, voiced: bool) -> Vec<f32> {
        let mut x = vec![0.0f32; (SR as f64 * (0.2 + 0.3 * n as f64)) as usize];
        let mut state = 7u32;
        for b in 0..n {
            let s = (SR as f64 * (0.1 + 0.3 * b as f64)) as usize;
            for (j, v) in x[s..s + 1920].iter_mut().enumerate() {
                let t = j as f64 / SR as f64;
                let envelope = (std::f64::consts::PI * j as f64 / 1920.0).sin();
                *v = if voiced {
                    let tone: f64 = (1..=4)
                        .map(|h| {
                            (2.0 * std::f64::consts::PI * 150.0 * h as f64 * t).sin() / h as f64
                        })
                        .sum();
                    (0.2 * envelope * tone) as f32
                } else {
                    state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (0.4 * envelope * ((state >> 8) as f64 / (1u32 << 24) as f64 - 0.5)) as f32
                };
            }
        }
        x
    }

    #[test]
    fn peaks_need_a_dip_between_them() {
        // Two peaks with a 1 dB dip merge into the louder; a 5 dB dip keeps both.
        let shallow = [0.0, 10.0, 9.0, 11.0, 0.0];
        assert_eq!(separated_peaks(&shallow, -1.0, 2.0), vec![3]);
        let deep = [0.0, 10.0, 5.0, 11.0, 0.0];
        assert_eq!(separated_peaks(&deep, -1.0, 2.0), vec![1, 3]);
        // Below the floor a maximum is not a nucleus.
        assert_eq!(separated_peaks(&deep, 10.5, 2.0), vec![3]);
    }

    #[test]
    fn voiced_bursts_are_nuclei_and_noise_is_not() {
        let cfg = SpeechRateConfig::default();
        let rate = speech_rate(&bursts(5, true), SR, &cfg);
        assert_eq!(rate.nuclei_s.len(), 5, "{:?}", rate.nuclei_s);
        // Bursts from 0.1 s to 1.42 s: 5 nuclei in ≈ 1.3 s of speaking span.
        assert!((rate.speaking_s - 1.32).abs() < 0.08, "{}", rate.speaking_s);
        let bpm = rate.tempo_bpm().expect("five nuclei");
        assert!((bpm - 60.0 * 5.0 / rate.speaking_s / 2.0).abs() < 1e-9);
        let noise = speech_rate(&bursts(5, false), SR, &cfg);
        assert!(noise.nuclei_s.is_empty(), "{:?}", noise.nuclei_s);
        assert_eq!(noise.tempo_bpm(), None);
    }

    #[test]
    fn the_level_does_not_matter() {
        let cfg = SpeechRateConfig::default();
        let x = bursts(4, true);
        let quiet: Vec<f32> = x.iter().map(|v| v * 0.01).collect();
        assert_eq!(speech_rate(&x, SR, &cfg), speech_rate(&quiet, SR, &cfg));
    }

    #[test]
    fn silence_has_no_rate() {
        let cfg = SpeechRateConfig::default();
        assert_eq!(speech_rate(&[0.0; 16_000], SR, &cfg).tempo_bpm(), None);
        assert_eq!(speech_rate(&[], SR, &cfg).tempo_bpm(), None);
    }
}
