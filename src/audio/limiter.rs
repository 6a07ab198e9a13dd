//! A look-ahead peak limiter: keeps every sample within `±ceiling` by turning the gain down only
//! around the peaks that need it, so a gain change keeps its effect on the loudness of the rest.
//!
//! The gain curve is built so that it can never let a peak through:
//! 1. each sample's required gain `min(1, ceiling / |x|)`;
//! 2. its minimum over `±lookahead` (the gain is down before the peak arrives and stays down after);
//! 3. an exponential release towards 1 (`release_s` time constant), never above step 2;
//! 4. a moving average over `lookahead` samples centred on each sample, which smooths the attack.
//!
//! At a peak p every sample of the averaging window lies within `lookahead` of p, so each value
//! averaged is at most p's required gain and so is their mean: the output stays within the ceiling
//! (up to f32 rounding, which the final clamp removes).

use std::collections::VecDeque;

/// Limiter settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LimiterConfig {
    /// The largest absolute sample value let through.
    pub ceiling: f32,
    /// How long before (and after) a peak the gain is already down: long enough that the attack is
    /// not a click, short enough that a syllable's loudness outside its peaks is kept.
    pub lookahead_s: f64,
    /// Time constant of the gain's recovery after a peak.
    pub release_s: f64,
}

impl Default for LimiterConfig {
    fn default() -> Self {
        Self {
            ceiling: 0.99,
            lookahead_s: 0.005,
            release_s: 0.05,
        }
    }
}

/// What the limiter did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LimiterReport {
    /// The deepest gain reduction, in dB (0 when nothing was limited).
    pub max_reduction_db: f64,
    /// Share of the samples whose gain was turned down by 0.1 dB or more (the release tail of a
    /// peak lasts long below that).
    pub limited_fraction: f64,
}

/// Limits `x` in place to `±cfg.ceiling`.
pub fn limit(x: &mut [f32], sample_rate_hz: u32, cfg: &LimiterConfig) -> LimiterReport {
    let ceiling = cfg.ceiling.abs() as f64;
    let required: Vec<f64> = x
        .iter()
        .map(|&v| {
            let a = (v as f64).abs();
            if a > ceiling {
                ceiling / a
            } else {
                1.0
            }
        })
        .collect();
    if required.iter().all(|&g| g >= 1.0) {
        return LimiterReport {
            max_reduction_db: 0.0,
            limited_fraction: 0.0,
        };
    }
    let sr = sample_rate_hz as f64;
    let half = ((cfg.lookahead_s * sr).round() as usize).max(1);
    let held = sliding_min(&required, half);
    let release = 1.0 - (-1.0 / (cfg.release_s * sr).max(1.0)).exp();
    // Worked as reductions 1 − g, so that a stretch without limiting sums to exactly 0 (and its
    // samples stay bit for bit) however much limiting came before.
    let mut reduction = Vec::with_capacity(held.len());
    let mut r = 0.0f64;
    for &h in &held {
        r = (1.0 - h).max(r * (1.0 - release));
        // Below f64 resolution the decay would never reach 0.
        if r < 1e-12 {
            r = 0.0;
        }
        reduction.push(r);
    }
    let smoothed = centred_mean(&reduction, half / 2);
    let noticeable = 1.0 - 10f64.powf(-0.1 / 20.0);
    let mut limited = 0usize;
    let mut deepest = 1.0f64;
    for (v, &r) in x.iter_mut().zip(&smoothed) {
        if r > 0.0 {
            limited += usize::from(r >= noticeable);
            deepest = deepest.min(1.0 - r);
            *v = ((*v as f64) * (1.0 - r)).clamp(-ceiling, ceiling) as f32;
        }
    }
    LimiterReport {
        max_reduction_db: -20.0 * deepest.log10(),
        limited_fraction: limited as f64 / x.len() as f64,
    }
}

/// `out[n] = min(v[n − half ..= n + half])` (clipped to the ends), in O(len) with a monotonic deque.
fn sliding_min(v: &[f64], half: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut window: VecDeque<usize> = VecDeque::new();
    let mut next = 0;
    for n in 0..v.len() {
        while next < v.len() && next <= n + half {
            while window.back().is_some_and(|&b| v[b] >= v[next]) {
                window.pop_back();
            }
            window.push_back(next);
            next += 1;
        }
        while window.front().is_some_and(|&f| f + half < n) {
            window.pop_front();
        }
        out.push(window.front().map_or(1.0, |&f| v[f]));
    }
    out
}

/// `out[n] = mean(v[n − half ..= n + half])`, the window clipped to the ends; exactly 0 where the
/// window holds only zeros.
fn centred_mean(v: &[f64], half: usize) -> Vec<f64> {
    let mut prefix = Vec::with_capacity(v.len() + 1);
    prefix.push(0.0);
    for &x in v {
        prefix.push(prefix[prefix.len() - 1] + x);
    }
    (0..v.len())
        .map(|n| {
            let lo = n.saturating_sub(half);
            let hi = (n + half + 1).min(v.len());
            // Equal prefix sums subtract to exactly 0; a tiny negative from rounding is 0 too.
            ((prefix[hi] - prefix[lo]) / (hi - lo) as f64).max(0.0)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sliding_min_and_mean() {
        let v = [5.0, 3.0, 4.0, 1.0, 6.0, 7.0, 8.0];
        assert_eq!(sliding_min(&v, 1), vec![3.0, 3.0, 1.0, 1.0, 1.0, 6.0, 7.0]);
        assert_eq!(
            centred_mean(&[1.0, 2.0, 3.0, 6.0], 1),
            vec![1.5, 2.0, 11.0 / 3.0, 4.5]
        );
    }

    #[test]
    fn peaks_stay_under_the_ceiling_and_the_rest_keeps_its_level() {
        let sr = 16_000;
        // A 200 Hz tone at 0.5 with a 10 ms burst at 1.6 in the middle.
        let mut x: Vec<f32> = (0..sr as usize)
            .map(|i| 0.5 * (2.0 * std::f32::consts::PI * 200.0 * i as f32 / sr as f32).sin())
            .collect();
        for v in &mut x[8000..8160] {
            *v *= 3.2;
        }
        let original = x.clone();
        let report = limit(&mut x, sr, &LimiterConfig::default());
        assert!(x.iter().all(|v| v.abs() <= 0.99), "a peak got through");
        assert!(
            (report.max_reduction_db - 20.0 * (1.6f64 / 0.99).log10()).abs() < 0.1,
            "{report:?}"
        );
        // Only around the burst (lookahead, and 3.7 release time constants to fall below 0.1 dB)
        // is the gain turned down.
        assert!(report.limited_fraction < 0.25, "{report:?}");
        assert_eq!(&x[..7000], &original[..7000]);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        /// Any signal at any gain: nothing over the ceiling, and samples far from every peak
        /// unchanged.
        #[test]
        fn nothing_gets_through(
            seed in 0u64..u64::MAX,
            gain in 0.5f32..8.0,
            peaks in 1usize..6,
        ) {
            let sr = 16_000;
            let mut state = seed | 1;
            let mut next = || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f32 / (1u64 << 53) as f32
            };
            let mut x: Vec<f32> = (0..8000).map(|_| gain * 0.3 * (2.0 * next() - 1.0)).collect();
            let mut loud = Vec::new();
            for _ in 0..peaks {
                let at = (next() * 7900.0) as usize;
                loud.push(at);
                x[at..at + 100].iter_mut().for_each(|v| *v *= 3.0);
            }
            let original = x.clone();
            let cfg = LimiterConfig::default();
            limit(&mut x, sr, &cfg);
            proptest::prop_assert!(x.iter().all(|v| v.abs() <= cfg.ceiling));
            // Before the first sample over the ceiling (less look-ahead and smoothing), untouched.
            if let Some(first) = original.iter().position(|v| v.abs() > cfg.ceiling) {
                let clear = first.saturating_sub(80 + 40 + 1);
                proptest::prop_assert_eq!(&x[..clear], &original[..clear]);
            } else {
                proptest::prop_assert_eq!(&x, &original);
            }
        }
    }

    #[test]
    fn quiet_audio_is_untouched() {
        let mut x = vec![0.5f32, -0.9, 0.2];
        let report = limit(&mut x, 16_000, &LimiterConfig::default());
        assert_eq!(x, vec![0.5, -0.9, 0.2]);
        assert_eq!(report.max_reduction_db, 0.0);
    }
}
