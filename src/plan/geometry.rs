//! Bird's-eye-view geometry for the collision check: oriented rectangles, separating-axis
//! intersection, and headings along a path.

use serde::{Deserialize, Serialize};

/// The nuScenes ego vehicle (EVAL.md): 4.084 m long, 1.85 m wide.
pub const EGO_LENGTH_M: f64 = 4.084;
pub const EGO_WIDTH_M: f64 = 1.85;

/// A rectangle centred at (x, y), `length` along its heading `yaw` (radians, counter-clockwise from
/// x forward), `width` across it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub x: f64,
    pub y: f64,
    pub length: f64,
    pub width: f64,
    pub yaw: f64,
}

impl OrientedBox {
    /// The ego vehicle at `p` heading `yaw`.
    pub fn ego(p: [f64; 2], yaw: f64) -> Self {
        Self {
            x: p[0],
            y: p[1],
            length: EGO_LENGTH_M,
            width: EGO_WIDTH_M,
            yaw,
        }
    }

    /// Unit vectors along the length and the width.
    fn axes(&self) -> [[f64; 2]; 2] {
        let (s, c) = self.yaw.sin_cos();
        [[c, s], [-s, c]]
    }

    pub fn corners(&self) -> [[f64; 2]; 4] {
        let [u, v] = self.axes();
        let (hl, hw) = (0.5 * self.length, 0.5 * self.width);
        let at = |a: f64, b: f64| [self.x + a * u[0] + b * v[0], self.y + a * u[1] + b * v[1]];
        [at(hl, hw), at(-hl, hw), at(-hl, -hw), at(hl, -hw)]
    }

    /// Whether the interiors overlap (separating axis theorem over the four edge normals). Boxes that
    /// only touch along an edge or at a corner do not count: a collision needs overlapping area.
    pub fn intersects(&self, other: &OrientedBox) -> bool {
        let (a, b) = (self.corners(), other.corners());
        self.axes().into_iter().chain(other.axes()).all(|axis| {
            let (a_lo, a_hi) = project(&a, axis);
            let (b_lo, b_hi) = project(&b, axis);
            a_lo < b_hi && b_lo < a_hi
        })
    }
}

fn project(corners: &[[f64; 2]; 4], axis: [f64; 2]) -> (f64, f64) {
    corners
        .iter()
        .map(|p| p[0] * axis[0] + p[1] * axis[1])
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), d| {
            (lo.min(d), hi.max(d))
        })
}

/// Heading at each waypoint along the path from the previous one, the first from the origin (the
/// ego position now). A waypoint that does not move from its predecessor keeps the previous heading
/// (0, straight ahead, for the first).
pub fn path_headings(points: &[[f64; 2]]) -> Vec<f64> {
    let mut prev = [0.0, 0.0];
    let mut yaw = 0.0;
    points
        .iter()
        .map(|p| {
            let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
            if dx != 0.0 || dy != 0.0 {
                yaw = dy.atan2(dx);
            }
            prev = *p;
            yaw
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_4;

    fn square(x: f64, y: f64, side: f64, yaw: f64) -> OrientedBox {
        OrientedBox {
            x,
            y,
            length: side,
            width: side,
            yaw,
        }
    }

    #[test]
    fn axis_aligned_cases() {
        let a = square(0.0, 0.0, 2.0, 0.0);
        assert!(a.intersects(&square(1.5, 0.0, 2.0, 0.0)));
        assert!(!a.intersects(&square(2.0, 0.0, 2.0, 0.0)), "touching edges");
        assert!(!a.intersects(&square(2.01, 0.0, 2.0, 0.0)));
        assert!(a.intersects(&square(0.0, 0.0, 0.5, 0.3)), "contained");
    }

    #[test]
    fn rotation_matters() {
        // A 2 m square rotated 45° reaches √2 from its centre along x: centres 2.3 m apart overlap
        // when rotated (1 + √2 > 2.3) and not when aligned (1 + 1 < 2.3).
        let a = square(0.0, 0.0, 2.0, 0.0);
        assert!(a.intersects(&square(2.3, 0.0, 2.0, FRAC_PI_4)));
        assert!(!a.intersects(&square(2.3, 0.0, 2.0, 0.0)));
        // Diagonal gap: two rotated squares whose bounding boxes overlap but the squares do not.
        let b = square(0.0, 0.0, 2.0, FRAC_PI_4);
        assert!(!b.intersects(&square(1.5, 1.5, 2.0, FRAC_PI_4)));
    }

    #[test]
    fn headings() {
        let h = path_headings(&[[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0]]);
        let expected = [
            0.0,
            std::f64::consts::FRAC_PI_2,
            std::f64::consts::FRAC_PI_2,
            std::f64::consts::PI,
        ];
        for (a, b) in h.iter().zip(expected) {
            assert!((a - b).abs() < 1e-12);
        }
        assert_eq!(path_headings(&[[0.0, 0.0]]), vec![0.0]);
    }
}
