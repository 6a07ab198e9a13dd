//! Emotion-conditioned trajectory modulation, step by step as the paper's "Multimodal CoT" section:
//!
//! 1. cumulative path length L (L_0 = 0, L_i = Σ_{k<i} ‖p_{k+1} − p_k‖), L_total = L_{N−1};
//! 2. v_avg = L_total / T;
//! 3. speed law at t_i = i·T/(N−1):
//!    - urgent:   v = 1.6·v_avg·(1 − e^(−2t)) + ε, ε ~ N(0, (0.03·v_avg)²), clipped to [0.8, 1.5]·v_avg;
//!    - hesitant: v = 1.2·v_avg·(1 − e^(−t)) + ε, ε ~ N(0, (0.05·v_avg)²), then ×0.6 where
//!      |i − ⌊N/2⌋| ≤ 1 (the midpoint hesitation), then clipped to [0.1, 1.5]·v_avg;
//! 4. re-parameterisation: v̄_i = (v_i + v_{i+1})/2, δs_i = v̄_i·Δt_i, S_0 = 0, S_{i+1} = S_i + δs_i;
//! 5. S̃ = L_total·S / max(S), Ŝ = min(max(S̃, 0), L_total);
//! 6. p̃(Ŝ_i) by linear interpolation on the segment [L_j, L_{j+1}) that holds Ŝ_i.
//!
//! What the equations leave open, and the choice made here:
//! - `normal` emotion: the paper defines no law; the input is returned unchanged.
//! - Fewer than two points: nothing moves; returned unchanged. No points, T ≤ 0 or non-finite input
//!   are errors.
//! - Stationary trajectory (L_total = 0): v_avg = 0 makes S ≡ 0 and S/max(S) = 0/0; the vehicle stays
//!   where it is, so the input is returned unchanged.
//! - Repeated points (d_j = 0): the segment [L_j, L_{j+1}) is empty, so the indicator never selects it
//!   and its 0/0 slope is never evaluated.
//! - The final point: Ŝ_{N−1} = L_total lies in no half-open interval, so the sum would give (0, 0);
//!   the last input point is used instead (the left limit, as `numpy.interp` does).
//! - The noise is drawn once per waypoint, in order i = 0..N−1, from the caller's RNG; without an RNG
//!   (noise-free mode) ε = 0. The clip keeps every speed ≥ 0.1·v_avg > 0, so S is strictly increasing
//!   and max(S) = S_{N−1}.

use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use super::types::Emotion;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ModulateError {
    #[error("the trajectory has no waypoints")]
    Empty,
    #[error("duration must be a positive number of seconds, got {0}")]
    Duration(f64),
    #[error("waypoint {index} is not finite: ({x}, {y})")]
    NotFinite { index: usize, x: f64, y: f64 },
}

/// Intermediate quantities of one modulation, for inspection and plots.
#[derive(Debug, Clone, PartialEq)]
pub struct Modulation {
    /// v_e(t_i), after hesitation and clipping (m/s).
    pub speeds: Vec<f64>,
    /// Ŝ_i: distance along the path of each output point (m).
    pub distances: Vec<f64>,
    pub points: Vec<[f64; 2]>,
}

/// Modulates `points` (sampled uniformly over [0, `duration_s`], first point at t = 0) to `emotion`'s
/// speed profile. `rng = None` is the noise-free mode.
pub fn modulate(
    points: &[[f64; 2]],
    duration_s: f64,
    emotion: Emotion,
    rng: Option<&mut StdRng>,
) -> Result<Modulation, ModulateError> {
    validate(points, duration_s)?;
    let n = points.len();
    let lengths = cumulative_length(points);
    let total = lengths[n - 1];
    let unchanged = || Modulation {
        speeds: vec![0.0; n],
        distances: lengths.clone(),
        points: points.to_vec(),
    };
    if n < 2 || total == 0.0 || emotion == Emotion::Normal {
        return Ok(unchanged());
    }
    let v_avg = total / duration_s;
    let times: Vec<f64> = (0..n)
        .map(|i| duration_s * i as f64 / (n - 1) as f64)
        .collect();
    let speeds = speed_profile(&times, v_avg, emotion, rng);
    let distances = reparameterise(&times, &speeds, total);
    let out = distances
        .iter()
        .map(|&s| point_at(points, &lengths, s))
        .collect();
    Ok(Modulation {
        speeds,
        distances,
        points: out,
    })
}

fn validate(points: &[[f64; 2]], duration_s: f64) -> Result<(), ModulateError> {
    if points.is_empty() {
        return Err(ModulateError::Empty);
    }
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err(ModulateError::Duration(duration_s));
    }
    match points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        Some(index) => Err(ModulateError::NotFinite {
            index,
            x: points[index][0],
            y: points[index][1],
        }),
        None => Ok(()),
    }
}

/// L_i: path length up to point i.
pub fn cumulative_length(points: &[[f64; 2]]) -> Vec<f64> {
    let mut lengths = Vec::with_capacity(points.len());
    let mut run = 0.0;
    lengths.push(0.0);
    for w in points.windows(2) {
        run += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        lengths.push(run);
    }
    lengths.truncate(points.len());
    lengths
}

/// v_e(t_i) with noise, hesitation and clipping (step 3).
fn speed_profile(
    times: &[f64],
    v_avg: f64,
    emotion: Emotion,
    rng: Option<&mut StdRng>,
) -> Vec<f64> {
    let (gain, rate, sigma, lo, hi) = match emotion {
        Emotion::Urgent => (1.6, 2.0, 0.03, 0.8, 1.5),
        Emotion::Hesitant => (1.2, 1.0, 0.05, 0.1, 1.5),
        Emotion::Normal => unreachable!("normal trajectories are returned before modulation"),
    };
    let normal = Normal::new(0.0, sigma * v_avg).expect("σ = c·v_avg is finite and positive");
    let mut rng = rng;
    let mid = times.len() / 2;
    times
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            let noise = rng.as_deref_mut().map_or(0.0, |r| normal.sample(r));
            let mut v = v_avg * gain * (1.0 - (-rate * t).exp()) + noise;
            if emotion == Emotion::Hesitant && i.abs_diff(mid) <= 1 {
                v *= 0.6;
            }
            v.clamp(lo * v_avg, hi * v_avg)
        })
        .collect()
}

/// Ŝ_i (steps 4 and 5).
fn reparameterise(times: &[f64], speeds: &[f64], total: f64) -> Vec<f64> {
    let mut s = Vec::with_capacity(times.len());
    s.push(0.0);
    for i in 0..times.len() - 1 {
        let v_bar = 0.5 * (speeds[i] + speeds[i + 1]);
        s.push(s[i] + v_bar * (times[i + 1] - times[i]));
    }
    let max = s.iter().cloned().fold(f64::MIN, f64::max);
    s.iter()
        .map(|&si| (total * (si / max)).clamp(0.0, total))
        .collect()
}

/// p̃(s) (step 6): the point at distance `s` along the polyline.
fn point_at(points: &[[f64; 2]], lengths: &[f64], s: f64) -> [f64; 2] {
    for j in 0..points.len() - 1 {
        let (a, b) = (lengths[j], lengths[j + 1]);
        if a <= s && s < b {
            let u = (s - a) / (b - a);
            let (p, q) = (points[j], points[j + 1]);
            return [p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])];
        }
    }
    points[points.len() - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_line_urgent_by_hand() {
        // 3 points on the x axis, 2 m apart, T = 2 s: v_avg = 2, t = 0, 1, 2.
        let p = [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]];
        let m = modulate(&p, 2.0, Emotion::Urgent, None).expect("valid input");
        let v1 = 2.0 * 1.6 * (1.0 - (-2.0f64).exp()); // 2.767, inside [1.6, 3.0]
        let v2 = (2.0 * 1.6 * (1.0 - (-4.0f64).exp())).min(3.0);
        let expected = [1.6, v1, v2];
        for (a, b) in m.speeds.iter().zip(expected) {
            assert!((a - b).abs() < 1e-12, "{a} {b}");
        }
        let s1 = 0.5 * (1.6 + v1);
        let s2 = s1 + 0.5 * (v1 + v2);
        assert!((m.distances[1] - 4.0 * s1 / s2).abs() < 1e-12);
        assert!((m.points[1][0] - 4.0 * s1 / s2).abs() < 1e-12);
        assert_eq!(m.points[2], [4.0, 0.0]);
    }

    #[test]
    fn undefined_cases() {
        let still = [[1.0, 2.0]; 4];
        let m = modulate(&still, 3.0, Emotion::Hesitant, None).expect("stationary is valid");
        assert_eq!(m.points, still.to_vec());
        let one = [[1.0, 2.0]];
        assert_eq!(
            modulate(&one, 3.0, Emotion::Urgent, None).map(|m| m.points),
            Ok(one.to_vec())
        );
        let repeated = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0]];
        let m = modulate(&repeated, 2.0, Emotion::Urgent, None).expect("repeated points are valid");
        assert!(m.points.iter().all(|p| p[0].is_finite() && p[1] == 0.0));
        assert_eq!(m.points[4], [2.0, 0.0]);
        assert_eq!(
            modulate(&[], 1.0, Emotion::Urgent, None),
            Err(ModulateError::Empty)
        );
        assert_eq!(
            modulate(&one, 0.0, Emotion::Urgent, None),
            Err(ModulateError::Duration(0.0))
        );
        assert!(matches!(
            modulate(&[[0.0, f64::NAN]], 1.0, Emotion::Urgent, None),
            Err(ModulateError::NotFinite { index: 0, .. })
        ));
    }
}
