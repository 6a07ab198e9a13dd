use std::f64::consts::FRAC_PI_2;

use super::*;

const DT: f64 = 0.5;

fn ego(speed_mps: f64, acceleration_mps2: f64, yaw_rate_rps: f64) -> EgoState {
    EgoState {
        speed_mps,
        acceleration_mps2,
        yaw_rate_rps,
        past_trajectory: None,
        navigation: None,
    }
}

/// Six waypoints 0.5 s apart from a position function of time.
fn sampled(f: impl Fn(f64) -> (f64, f64)) -> Vec<Waypoint> {
    (1..=6)
        .map(|k| {
            let t = k as f64 * DT;
            let (x, y) = f(t);
            Waypoint { t, x, y }
        })
        .collect()
}

/// Waypoints from each segment's speed and heading.
fn from_segments(speeds: &[f64], headings: &[f64]) -> Vec<Waypoint> {
    let (mut x, mut y) = (0.0, 0.0);
    speeds
        .iter()
        .zip(headings)
        .enumerate()
        .map(|(i, (&s, &h))| {
            x += s * DT * h.cos();
            y += s * DT * h.sin();
            Waypoint {
                t: (i + 1) as f64 * DT,
                x,
                y,
            }
        })
        .collect()
}

fn checked(w: &[Waypoint], e: Option<&EgoState>) -> PlanChecks {
    check(w, e, &KinematicLimits::default()).expect("checkable")
}

#[test]
fn smooth_trajectories_pass() {
    let cases: Vec<(&str, Vec<Waypoint>, Option<EgoState>)> = vec![
        (
            "cruise",
            sampled(|t| (10.0 * t, 0.0)),
            Some(ego(10.0, 0.0, 0.0)),
        ),
        (
            "gentle acceleration",
            sampled(|t| (10.0 * t + 0.5 * t * t, 0.0)),
            Some(ego(10.0, 1.0, 0.0)),
        ),
        (
            "braking at 2 m/s²",
            sampled(|t| (10.0 * t - t * t, 0.0)),
            Some(ego(10.0, -2.0, 0.0)),
        ),
        (
            // R = 50 m at 10 m/s: 2 m/s² lateral, 0.2 rad/s.
            "left curve",
            sampled(|t| (50.0 * (0.2 * t).sin(), 50.0 * (1.0 - (0.2 * t).cos()))),
            Some(ego(10.0, 0.0, 0.2)),
        ),
        (
            // From rest, acceleration rising at 0.5 m/s³ (1.5 m/s² after 3 s).
            "pulling away",
            sampled(|t| (t * t * t / 12.0, 0.0)),
            None,
        ),
        ("standing still", sampled(|_| (0.0, 0.0)), None),
    ];
    for (name, waypoints, e) in cases {
        let checks = checked(&waypoints, e.as_ref());
        assert!(checks.feasible, "{name}: {}", checks.summary());
        assert!(checks.violations.is_empty());
        let expected = if e.is_some() {
            InitialState::Ego
        } else {
            InitialState::Rest
        };
        assert_eq!(checks.initial_state, expected, "{name}");
    }
}

#[test]
fn too_fast_is_flagged_as_speed_only() {
    let w = sampled(|t| (40.0 * t, 0.0));
    let checks = checked(&w, Some(&ego(40.0, 0.0, 0.0)));
    assert!(!checks.feasible);
    assert_eq!(checks.kinds(), [ViolationKind::Speed]);
    assert_eq!(checks.violations.len(), 6);
    let v = &checks.violations[0];
    assert_eq!((v.step, v.unit.as_str()), (1, "m/s"));
    assert!((v.value - 40.0).abs() < 1e-9 && v.limit == 36.1, "{v:?}");
}

#[test]
fn a_one_g_stop_is_flagged_as_deceleration() {
    const G: f64 = 9.81;
    let stop_t = 10.0 / G;
    let w = sampled(|t| {
        let t = t.min(stop_t);
        (10.0 * t - 0.5 * G * t * t, 0.0)
    });
    let checks = checked(&w, Some(&ego(10.0, 0.0, 0.0)));
    assert!(!checks.feasible);
    let decel: Vec<&Violation> = checks
        .violations
        .iter()
        .filter(|v| v.kind == ViolationKind::LongitudinalAcceleration)
        .collect();
    assert!(!decel.is_empty(), "{}", checks.summary());
    let worst = decel.iter().map(|v| v.value).fold(f64::INFINITY, f64::min);
    assert!((worst + G).abs() < 0.5, "worst deceleration {worst}");
    assert!(decel.iter().all(|v| v.limit == -4.05 && v.value < -4.05));
    assert!(checks.kinds().contains(&ViolationKind::LongitudinalJerk));
}

#[test]
fn a_jerk_spike_is_flagged_as_jerk_only() {
    // −2 m/s² for 1.25 s, then +2 m/s²: both within the acceleration limits, a jerk of 8 m/s³.
    let speeds = [9.5, 8.5, 7.5, 8.5, 9.5, 10.5];
    let w = from_segments(&speeds, &[0.0; 6]);
    let checks = checked(&w, Some(&ego(10.0, -2.0, 0.0)));
    assert_eq!(checks.kinds(), [ViolationKind::LongitudinalJerk]);
    assert_eq!(checks.violations.len(), 1);
    let v = &checks.violations[0];
    assert_eq!(v.step, 4);
    assert!((v.value - 8.0).abs() < 1e-9 && v.limit == 4.13, "{v:?}");
    assert!((v.t - 1.25).abs() < 1e-9);
}

#[test]
fn a_ninety_degree_turn_in_one_step_is_flagged() {
    let headings = [0.0, 0.0, 0.0, FRAC_PI_2, FRAC_PI_2, FRAC_PI_2];
    let w = from_segments(&[10.0; 6], &headings);
    let checks = checked(&w, Some(&ego(10.0, 0.0, 0.0)));
    let turn: Vec<&Violation> = checks
        .violations
        .iter()
        .filter(|v| v.kind == ViolationKind::HeadingChange)
        .collect();
    assert_eq!(turn.len(), 1, "{}", checks.summary());
    assert_eq!(turn[0].step, 4);
    assert!((turn[0].value - FRAC_PI_2).abs() < 1e-9);
    assert!((turn[0].limit - 0.95 * DT).abs() < 1e-12);
    assert_eq!(
        checks.kinds(),
        [
            ViolationKind::LateralAcceleration,
            ViolationKind::Curvature,
            ViolationKind::HeadingChange
        ]
    );
}

#[test]
fn the_issues_example_ten_m_s_and_33_m_sideways_in_half_a_second() {
    let mut w = sampled(|t| (10.0 * t, 0.0));
    w[0].y = 33.0;
    let checks = checked(&w, Some(&ego(10.0, 0.0, 0.0)));
    assert!(!checks.feasible);
    let kinds = checks.kinds();
    for kind in [ViolationKind::Speed, ViolationKind::HeadingChange] {
        assert!(
            kinds.contains(&kind),
            "{kind:?} missing: {}",
            checks.summary()
        );
    }
}

#[test]
fn without_ego_the_check_starts_from_rest() {
    // Cruising at 10 m/s is fine for a moving car, a launch of 40 m/s² for a standing one.
    let w = sampled(|t| (10.0 * t, 0.0));
    assert!(checked(&w, Some(&ego(10.0, 0.0, 0.0))).feasible);
    let from_rest = checked(&w, None);
    assert_eq!(from_rest.initial_state, InitialState::Rest);
    let first = &from_rest.violations[0];
    assert_eq!(first.kind, ViolationKind::LongitudinalAcceleration);
    assert!((first.value - 40.0).abs() < 1e-9, "{first:?}");
}

#[test]
fn limits_are_configurable() {
    let w = sampled(|t| (40.0 * t, 0.0));
    let lenient = KinematicLimits {
        max_speed_mps: 45.0,
        ..KinematicLimits::default()
    };
    assert!(
        check(&w, Some(&ego(40.0, 0.0, 0.0)), &lenient)
            .expect("checkable")
            .feasible
    );
    let broken = KinematicLimits {
        max_jerk_mps3: 0.0,
        ..KinematicLimits::default()
    };
    assert!(matches!(
        check(&w, None, &broken),
        Err(KinematicsError::Limit {
            name: "max_jerk_mps3",
            ..
        })
    ));
}

#[test]
fn unusable_waypoints_are_errors_not_verdicts() {
    let mut w = sampled(|t| (10.0 * t, 0.0));
    w[2].x = f64::NAN;
    assert!(matches!(
        check(&w, None, &KinematicLimits::default()),
        Err(KinematicsError::Waypoint { step: 3, .. })
    ));
    let mut w = sampled(|t| (10.0 * t, 0.0));
    w[3].t = w[2].t;
    assert!(matches!(
        check(&w, None, &KinematicLimits::default()),
        Err(KinematicsError::Waypoint { step: 4, .. })
    ));
}

#[test]
fn clamping_makes_each_kind_of_infeasible_plan_feasible() {
    let limits = KinematicLimits::default();
    let turn = from_segments(
        &[10.0; 6],
        &[0.0, 0.0, 0.0, FRAC_PI_2, FRAC_PI_2, FRAC_PI_2],
    );
    let spike = from_segments(&[9.5, 8.5, 7.5, 8.5, 9.5, 10.5], &[0.0; 6]);
    let stop = sampled(|t| {
        let t = t.min(10.0 / 9.81);
        (10.0 * t - 0.5 * 9.81 * t * t, 0.0)
    });
    let cases = [
        (
            "too fast",
            sampled(|t| (40.0 * t, 0.0)),
            ego(30.0, 0.0, 0.0),
        ),
        ("1 g stop", stop, ego(10.0, 0.0, 0.0)),
        ("jerk spike", spike, ego(10.0, -2.0, 0.0)),
        ("90° turn", turn, ego(10.0, 0.0, 0.0)),
    ];
    for (name, w, e) in cases {
        assert!(!check(&w, Some(&e), &limits).expect("checkable").feasible);
        let clamped = clamp(&w, Some(&e), &limits).expect("clampable");
        assert!(
            clamped.checks.feasible,
            "{name}: {}",
            clamped.checks.summary()
        );
        assert_eq!(clamped.waypoints.len(), w.len());
        for (c, m) in clamped.waypoints.iter().zip(&w) {
            assert_eq!(c.t, m.t);
        }
    }
    // A feasible trajectory comes back as it was.
    let smooth = sampled(|t| (10.0 * t + 0.5 * t * t, 0.0));
    let e = ego(10.0, 1.0, 0.0);
    let clamped = clamp(&smooth, Some(&e), &limits).expect("clampable");
    for (c, m) in clamped.waypoints.iter().zip(&smooth) {
        assert!((c.x - m.x).abs() < 1e-9 && (c.y - m.y).abs() < 1e-9);
    }
}

#[test]
fn apply_follows_the_policy_and_never_touches_the_models_waypoints() {
    let turn = from_segments(
        &[10.0; 6],
        &[0.0, 0.0, 0.0, FRAC_PI_2, FRAC_PI_2, FRAC_PI_2],
    );
    let e = ego(10.0, 0.0, 0.0);
    let plan = Plan {
        waypoints: Some(turn.clone()),
        ..Plan::default()
    };
    let config = |on_infeasible| PlanCheckConfig {
        limits: KinematicLimits::default(),
        on_infeasible,
    };

    let mut passed = plan.clone();
    apply(&mut passed, Some(&e), &config(InfeasiblePolicy::Pass)).expect("pass");
    assert_eq!(passed.checks.as_ref().map(|c| c.feasible), Some(false));
    assert!(passed.clamped.is_none());
    assert_eq!(passed.waypoints.as_deref(), Some(&turn[..]));

    let mut clamped = plan.clone();
    apply(&mut clamped, Some(&e), &config(InfeasiblePolicy::Clamp)).expect("clamp");
    assert_eq!(clamped.waypoints.as_deref(), Some(&turn[..]));
    let beside = clamped.clamped.as_ref().expect("a clamped trajectory");
    assert!(beside.checks.feasible);
    assert_ne!(beside.waypoints, turn);

    let mut rejected = plan.clone();
    let e =
        apply(&mut rejected, Some(&e), &config(InfeasiblePolicy::Reject)).expect_err("rejected");
    let message = e.to_string();
    assert!(
        message.contains("heading_change 1.57 rad > 0.47 at waypoint 4"),
        "{message}"
    );

    // No waypoints (a parse error): nothing to check.
    let mut empty = Plan::default();
    apply(&mut empty, None, &config(InfeasiblePolicy::Reject)).expect("nothing to reject");
    assert!(empty.checks.is_none());
}

#[test]
fn policies_parse() {
    assert_eq!("clamp".parse(), Ok(InfeasiblePolicy::Clamp));
    assert_eq!("Reject".parse(), Ok(InfeasiblePolicy::Reject));
    assert!("drop".parse::<InfeasiblePolicy>().is_err());
}
