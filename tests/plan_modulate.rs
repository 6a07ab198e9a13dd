//! Trajectory modulation against an independent implementation of the paper's equations, written in
//! another form (speed factors over v_avg, trapezoid sums from prefix sums, binary-search
//! interpolation), plus properties of the noisy mode.

use echovla::plan::modulate::modulate;
use echovla::plan::Emotion;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The paper's procedure, re-derived: S_i = Δt·(Σ_{k≤i} v_k − (v_0 + v_i)/2) for uniform Δt, divided
/// by S_{N−1}; positions found by binary search on the cumulative length.
fn reference(points: &[[f64; 2]], duration: f64, emotion: Emotion) -> Vec<[f64; 2]> {
    let n = points.len();
    let mut length = vec![0.0; n];
    for i in 1..n {
        let d = ((points[i][0] - points[i - 1][0]).powi(2)
            + (points[i][1] - points[i - 1][1]).powi(2))
        .sqrt();
        length[i] = length[i - 1] + d;
    }
    let total = length[n - 1];
    if total == 0.0 {
        return points.to_vec();
    }
    let v_avg = total / duration;
    let dt = duration / (n - 1) as f64;
    let factor = |i: usize| -> f64 {
        let t = i as f64 * dt;
        match emotion {
            Emotion::Urgent => (1.6 - 1.6 * (-2.0 * t).exp()).clamp(0.8, 1.5),
            Emotion::Hesitant => {
                let near_mid = (i as i64 - (n / 2) as i64).abs() <= 1;
                let f = 1.2 - 1.2 * (-t).exp();
                (if near_mid { 0.6 * f } else { f }).clamp(0.1, 1.5)
            }
            Emotion::Normal => 1.0,
        }
    };
    let v: Vec<f64> = (0..n).map(|i| v_avg * factor(i)).collect();
    let mut prefix = vec![0.0; n];
    let mut acc = 0.0;
    for i in 0..n {
        acc += v[i];
        prefix[i] = acc;
    }
    let s: Vec<f64> = (0..n)
        .map(|i| dt * (prefix[i] - 0.5 * (v[0] + v[i])))
        .collect();
    let s_end = s[n - 1];
    s.iter()
        .map(|&si| {
            let target = (si / s_end * total).clamp(0.0, total);
            // Last index whose L_j ≤ target; a run of equal L_j picks its end, skipping empty segments.
            let j = length.partition_point(|&l| l <= target) - 1;
            if j >= n - 1 {
                return points[n - 1];
            }
            let u = (target - length[j]) / (length[j + 1] - length[j]);
            [
                points[j][0] * (1.0 - u) + points[j + 1][0] * u,
                points[j][1] * (1.0 - u) + points[j + 1][1] * u,
            ]
        })
        .collect()
}

fn random_trajectory(rng: &mut StdRng) -> (Vec<[f64; 2]>, f64) {
    let n = rng.random_range(2..14);
    let mut p = [0.0f64, 0.0f64];
    let mut heading: f64 = rng.random_range(-0.5..0.5);
    let mut points = vec![p];
    for _ in 1..n {
        if rng.random_bool(0.1) {
            points.push(p); // a repeated point
            continue;
        }
        heading += rng.random_range(-0.6..0.6);
        let step = rng.random_range(0.0..5.0);
        p = [p[0] + step * heading.cos(), p[1] + step * heading.sin()];
        points.push(p);
    }
    (points, rng.random_range(0.5..8.0))
}

fn distance_to_polyline(q: [f64; 2], points: &[[f64; 2]]) -> f64 {
    points
        .windows(2)
        .map(|w| {
            let (a, b) = (w[0], w[1]);
            let ab = [b[0] - a[0], b[1] - a[1]];
            let len2 = ab[0] * ab[0] + ab[1] * ab[1];
            let u = if len2 == 0.0 {
                0.0
            } else {
                (((q[0] - a[0]) * ab[0] + (q[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
            };
            ((q[0] - a[0] - u * ab[0]).powi(2) + (q[1] - a[1] - u * ab[1]).powi(2)).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn noise_free_matches_the_independent_implementation() {
    let mut rng = StdRng::seed_from_u64(7);
    let mut worst = 0.0f64;
    for case in 0..1000 {
        let (points, duration) = random_trajectory(&mut rng);
        for emotion in [Emotion::Urgent, Emotion::Hesitant] {
            let ours = modulate(&points, duration, emotion, None).expect("valid trajectory");
            let theirs = reference(&points, duration, emotion);
            for (a, b) in ours.points.iter().zip(&theirs) {
                let err = (a[0] - b[0]).abs().max((a[1] - b[1]).abs());
                worst = worst.max(err);
                assert!(err < 1e-9, "case {case} {emotion}: {a:?} vs {b:?}");
            }
        }
    }
    eprintln!("largest difference: {worst:e}");
}

#[test]
fn noisy_properties() {
    let mut traj_rng = StdRng::seed_from_u64(11);
    for case in 0..1000u64 {
        let (points, duration) = random_trajectory(&mut traj_rng);
        for emotion in [Emotion::Urgent, Emotion::Hesitant] {
            let mut noise = StdRng::seed_from_u64(case);
            let m =
                modulate(&points, duration, emotion, Some(&mut noise)).expect("valid trajectory");
            assert_eq!(m.points.len(), points.len());
            assert_eq!(m.points[0], points[0], "case {case}: start moved");
            assert_eq!(m.points.last(), points.last(), "case {case}: end moved");
            for q in &m.points {
                assert!(q[0].is_finite() && q[1].is_finite());
                assert!(
                    distance_to_polyline(*q, &points) < 1e-9,
                    "case {case}: {q:?} is off the path"
                );
            }
            assert!(m.distances.windows(2).all(|w| w[0] <= w[1]), "case {case}");
            let total = *m.distances.last().expect("non-empty");
            let v_avg = total / duration;
            let (lo, hi) = if emotion == Emotion::Urgent {
                (0.8, 1.5)
            } else {
                (0.1, 1.5)
            };
            if total > 0.0 {
                for v in &m.speeds {
                    assert!(*v >= lo * v_avg - 1e-12 && *v <= hi * v_avg + 1e-12);
                }
            }
        }
    }
}

#[test]
fn seeded_noise_is_reproducible_and_changes_the_result() {
    let points: Vec<[f64; 2]> = (0..7)
        .map(|i| [i as f64 * 2.0, 0.1 * (i * i) as f64])
        .collect();
    let run = |seed: u64| {
        let mut rng = StdRng::seed_from_u64(seed);
        modulate(&points, 3.0, Emotion::Hesitant, Some(&mut rng))
            .expect("valid trajectory")
            .points
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
    let clean = modulate(&points, 3.0, Emotion::Hesitant, None).expect("valid trajectory");
    assert_ne!(run(3), clean.points);
}

#[test]
fn hesitant_lags_urgent() {
    let points: Vec<[f64; 2]> = (0..7).map(|i| [i as f64 * 2.0, 0.0]).collect();
    let urgent = modulate(&points, 3.0, Emotion::Urgent, None).expect("valid");
    let hesitant = modulate(&points, 3.0, Emotion::Hesitant, None).expect("valid");
    for i in 1..6 {
        assert!(hesitant.points[i][0] < urgent.points[i][0], "waypoint {i}");
    }
    let normal = modulate(&points, 3.0, Emotion::Normal, None).expect("valid");
    assert_eq!(normal.points, points);
}
