//! Window and mel filter bank of the Whisper front end, as transformers builds them.

/// One triangular filter: its non-zero weights from FFT bin `start` on.
#[derive(Clone)]
pub(super) struct MelFilter {
    pub start: usize,
    pub weights: Vec<f64>,
}

/// torch's periodic `hann_window` in f32: `0.5 − 0.5·cos(n · f32(2π/N))` (ATen `hamming_window`).
pub(super) fn hann_window(n: usize) -> Vec<f64> {
    let step = (2.0 * std::f64::consts::PI / n as f64) as f32;
    (0..n)
        .map(|i| {
            let arg = i as f32 * step;
            (0.5f32 - 0.5f32 * (arg as f64).cos() as f32) as f64
        })
        .collect()
}

/// `audio_utils.mel_filter_bank(num_frequency_bins, num_mel_filters, 0, 8000, sampling_rate,
/// norm="slaney", mel_scale="slaney")` in f64, rounded to f32 as the torch path uses it.
pub(super) fn slaney_mel_filters(
    n_bins: usize,
    n_mels: usize,
    sampling_rate: u32,
) -> Vec<MelFilter> {
    let mel_max = hertz_to_mel(8000.0);
    // np.linspace: start + i·step, the last point set to the stop value.
    let step = mel_max / (n_mels + 1) as f64;
    let filter_freqs: Vec<f64> = (0..n_mels + 2)
        .map(|i| {
            if i == n_mels + 1 {
                mel_max
            } else {
                i as f64 * step
            }
        })
        .map(mel_to_hertz)
        .collect();
    let nyquist = (sampling_rate / 2) as f64;
    let bin_step = nyquist / (n_bins - 1) as f64;
    let fft_freqs: Vec<f64> = (0..n_bins)
        .map(|i| {
            if i == n_bins - 1 {
                nyquist
            } else {
                i as f64 * bin_step
            }
        })
        .collect();
    (0..n_mels)
        .map(|m| {
            let (lo, centre, hi) = (filter_freqs[m], filter_freqs[m + 1], filter_freqs[m + 2]);
            let enorm = 2.0 / (hi - lo);
            let dense: Vec<f64> = fft_freqs
                .iter()
                .map(|f| {
                    let down = -(lo - f) / (centre - lo);
                    let up = (hi - f) / (hi - centre);
                    (down.min(up).max(0.0) * enorm) as f32 as f64
                })
                .collect();
            // An empty filter (more mel bins than the FFT resolves) keeps no weights.
            let start = dense.iter().position(|w| *w != 0.0).unwrap_or(0);
            let end = dense.iter().rposition(|w| *w != 0.0).map_or(0, |e| e + 1);
            MelFilter {
                start,
                weights: dense[start..end.max(start)].to_vec(),
            }
        })
        .collect()
}

const MIN_LOG_HERTZ: f64 = 1000.0;
const MIN_LOG_MEL: f64 = 15.0;

pub(super) fn hertz_to_mel(freq: f64) -> f64 {
    if freq >= MIN_LOG_HERTZ {
        MIN_LOG_MEL + (freq / MIN_LOG_HERTZ).ln() * (27.0 / 6.4f64.ln())
    } else {
        3.0 * freq / 200.0
    }
}

pub(super) fn mel_to_hertz(mel: f64) -> f64 {
    if mel >= MIN_LOG_MEL {
        MIN_LOG_HERTZ * ((6.4f64.ln() / 27.0) * (mel - MIN_LOG_MEL)).exp()
    } else {
        200.0 * mel / 3.0
    }
}
