//! The occupancy-grid collision protocol of UniAD / ST-P3 / VAD (`PlanningMetric.evaluate_coll`),
//! as EVAL.md describes it: the ground-truth boxes at each waypoint time are rasterised onto a
//! 200 × 200 bird's-eye grid of 0.5 m cells centred on the ego vehicle; the ego footprint — the
//! 1.85 × 4.084 m box shifted 0.5 m forward and *not* rotated — is rasterised once at the origin and
//! moved by whole cells to each waypoint; a waypoint collides when any footprint cell is occupied.
//! Waypoints where the ground-truth trajectory itself collides are not counted as collisions of the
//! prediction (the reference's `m2` mask), but stay in the denominator, as there.
//!
//! The frame is ours (x forward, y left); the reference's axis swaps and flips only map its lidar
//! frame onto image rows and columns. Cells belong to a polygon when their centre lies inside it or
//! on its border (the reference rounds box corners to whole cells before `cv2.fillPoly`, so a few
//! border cells can differ from it). Every object counts; the reference keeps only vehicle classes,
//! which EVAL.md's ground truth does not carry (filter the objects beforehand to reproduce that).

use super::geometry::{OrientedBox, EGO_LENGTH_M, EGO_WIDTH_M};

/// Cells per side of the grid ([-50 m, 50 m) on both axes).
pub const GRID_CELLS: usize = 200;
/// Side of one cell, in metres.
pub const CELL_M: f64 = 0.5;
/// How far forward of the waypoint the footprint's centre sits (the reference's `+ 0.5`).
pub const FOOTPRINT_SHIFT_M: f64 = 0.5;
const HALF_EXTENT_M: f64 = 0.5 * GRID_CELLS as f64 * CELL_M;

/// Cell (row along x, column along y) of the grid.
type Cell = (usize, usize);

/// Centre of cell index `i` along either axis, in metres.
fn cell_centre(i: usize) -> f64 {
    -HALF_EXTENT_M + (i as f64 + 0.5) * CELL_M
}

/// Occupied cells at one waypoint time.
pub struct OccupancyGrid {
    cells: Vec<bool>,
}

impl OccupancyGrid {
    /// The cells covered by any of `boxes`.
    pub fn from_boxes(boxes: &[OrientedBox]) -> Self {
        let mut cells = vec![false; GRID_CELLS * GRID_CELLS];
        for b in boxes {
            for (i, j) in polygon_cells(&b.corners()) {
                cells[i * GRID_CELLS + j] = true;
            }
        }
        Self { cells }
    }

    pub fn is_occupied(&self, (i, j): Cell) -> bool {
        self.cells[i * GRID_CELLS + j]
    }
}

/// The ego footprint at the origin, as cell indices (32 cells: 8 along x, 4 along y).
pub fn ego_footprint() -> Vec<Cell> {
    let (hl, hw) = (0.5 * EGO_LENGTH_M, 0.5 * EGO_WIDTH_M);
    let s = FOOTPRINT_SHIFT_M;
    polygon_cells(&[[s + hl, hw], [s - hl, hw], [s - hl, -hw], [s + hl, -hw]])
}

/// Whether the footprint moved to waypoint `p` touches an occupied cell. As in the reference, the
/// footprint moves by `floor(p / cell)` whole cells and its cells are clamped to the grid's edge.
pub fn footprint_collides(footprint: &[Cell], p: [f64; 2], grid: &OccupancyGrid) -> bool {
    let (di, dj) = ((p[0] / CELL_M).floor(), (p[1] / CELL_M).floor());
    let last = (GRID_CELLS - 1) as f64;
    footprint.iter().any(|&(i, j)| {
        let at = |base: usize, d: f64| (base as f64 + d).clamp(0.0, last) as usize;
        grid.is_occupied((at(i, di), at(j, dj)))
    })
}

/// Per waypoint of one sample: `Some(true)` where the prediction collides, `Some(false)` where it
/// does not or where the ground truth collides itself (excluded), `None` where `mask` is false.
/// Also returns how many waypoints were excluded.
pub fn sample_collisions(
    predicted: &[[f64; 2]],
    truth: &[[f64; 2]],
    objects: &[Vec<OrientedBox>],
    mask: &[bool],
) -> (Vec<Option<bool>>, usize) {
    let footprint = ego_footprint();
    let mut excluded = 0;
    let hits = (0..predicted.len())
        .map(|k| {
            if !mask[k] {
                return None;
            }
            let grid = OccupancyGrid::from_boxes(&objects[k]);
            if footprint_collides(&footprint, truth[k], &grid) {
                excluded += 1;
                return Some(false);
            }
            Some(footprint_collides(&footprint, predicted[k], &grid))
        })
        .collect();
    (hits, excluded)
}

/// Cells whose centre lies inside the convex polygon `corners` (in order, either orientation) or on
/// its border, clipped to the grid.
fn polygon_cells(corners: &[[f64; 2]]) -> Vec<Cell> {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for c in corners {
        for a in 0..2 {
            lo[a] = lo[a].min(c[a]);
            hi[a] = hi[a].max(c[a]);
        }
    }
    let range = |a: usize| {
        let first = ((lo[a] + HALF_EXTENT_M) / CELL_M - 0.5).ceil().max(0.0);
        let last = ((hi[a] + HALF_EXTENT_M) / CELL_M - 0.5)
            .floor()
            .min((GRID_CELLS - 1) as f64);
        if !(first.is_finite() && last.is_finite()) || first > last {
            return 0..0;
        }
        first as usize..last as usize + 1
    };
    let mut cells = Vec::new();
    for i in range(0) {
        for j in range(1) {
            if inside_convex(corners, [cell_centre(i), cell_centre(j)]) {
                cells.push((i, j));
            }
        }
    }
    cells
}

/// Point-in-convex-polygon, border included (with a tolerance for the float corners).
fn inside_convex(corners: &[[f64; 2]], p: [f64; 2]) -> bool {
    const EPS: f64 = 1e-9;
    let n = corners.len();
    let (mut pos, mut neg) = (false, false);
    for k in 0..n {
        let (a, b) = (corners[k], corners[(k + 1) % n]);
        let cross = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        pos |= cross > EPS;
        neg |= cross < -EPS;
    }
    !(pos && neg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxed(x: f64, y: f64, length: f64, width: f64, yaw: f64) -> OrientedBox {
        OrientedBox {
            x,
            y,
            length,
            width,
            yaw,
        }
    }

    #[test]
    fn the_footprint_is_the_references_32_cells() {
        let f = ego_footprint();
        assert_eq!(f.len(), 32);
        let rows: Vec<usize> = f.iter().map(|c| c.0).collect();
        let cols: Vec<usize> = f.iter().map(|c| c.1).collect();
        // x centres -1.25 … 2.25 m (shifted forward), y centres -0.75 … 0.75 m.
        assert_eq!(
            (rows.iter().min(), rows.iter().max()),
            (Some(&97), Some(&104))
        );
        assert_eq!(
            (cols.iter().min(), cols.iter().max()),
            (Some(&98), Some(&101))
        );
    }

    #[test]
    fn boxes_cover_the_cells_of_their_centres() {
        // A 1 × 1 m square on cell corners covers exactly 2 × 2 cells.
        let g = OccupancyGrid::from_boxes(&[boxed(10.0, 5.0, 1.0, 1.0, 0.0)]);
        let n = g.cells.iter().filter(|&&c| c).count();
        assert_eq!(n, 4);
        assert!(g.is_occupied((119, 109)) && g.is_occupied((120, 110)));
        // Rotated by 45°, a 2 × 2 m square is a diamond: 1 + 3 + 5 + … cells, none at its corners'
        // bounding-box corners.
        let d =
            OccupancyGrid::from_boxes(&[boxed(10.25, 5.25, 2.0, 2.0, std::f64::consts::FRAC_PI_4)]);
        assert!(d.is_occupied((120, 110)));
        assert!(!d.is_occupied((118, 108)));
        // Off the grid: nothing, no panic.
        let off = OccupancyGrid::from_boxes(&[boxed(80.0, 0.0, 4.0, 2.0, 0.3)]);
        assert!(off.cells.iter().all(|&c| !c));
    }

    #[test]
    fn an_object_just_ahead_of_the_box_hits_only_the_shifted_footprint() {
        // The ego box centred on the waypoint ends 2.042 m ahead; the shifted footprint reaches
        // cell centres up to 2.25 m. An object from 2.1 to 3.1 m ahead lies in between.
        let objects = vec![boxed(2.6, 0.0, 1.0, 1.0, 0.0)];
        let grid = OccupancyGrid::from_boxes(&objects);
        let f = ego_footprint();
        assert!(footprint_collides(&f, [0.0, 0.0], &grid));
        assert!(!OrientedBox::ego([0.0, 0.0], 0.0).intersects(&objects[0]));
        // Behind the ego: the footprint's rear is 0.5 m shorter than the box's.
        let behind = vec![boxed(-2.6, 0.0, 1.0, 1.0, 0.0)];
        let grid = OccupancyGrid::from_boxes(&behind);
        assert!(!footprint_collides(&f, [0.0, 0.0], &grid));
    }

    #[test]
    fn the_footprint_moves_in_whole_cells_and_is_clamped_to_the_grid() {
        let grid = OccupancyGrid::from_boxes(&[boxed(20.5, 0.0, 1.0, 1.0, 0.0)]);
        let f = ego_footprint();
        // floor(17.9 / 0.5) = 35 cells forward: the front row's centre at 19.75 m misses the object
        // (20 … 21 m); at 18.0 m (36 cells) it reaches 20.25 m.
        assert!(!footprint_collides(&f, [17.9, 0.0], &grid));
        assert!(footprint_collides(&f, [18.0, 0.0], &grid));
        // Far outside: clamped to the edge cells, which are free.
        assert!(!footprint_collides(&f, [500.0, -500.0], &grid));
        let edge = OccupancyGrid::from_boxes(&[boxed(49.9, -49.9, 0.4, 0.4, 0.0)]);
        assert!(footprint_collides(&f, [500.0, -500.0], &edge));
    }

    #[test]
    fn a_colliding_ground_truth_excludes_its_waypoint() {
        let gt = [[5.0, 0.0], [10.0, 0.0]];
        let pred = [[5.0, 0.0], [10.0, 0.0]];
        // At t0 an object on the ground truth's (and the prediction's) path; at t1 nothing.
        let objects = vec![vec![boxed(5.0, 0.0, 4.0, 2.0, 0.0)], vec![]];
        let (hits, excluded) = sample_collisions(&pred, &gt, &objects, &[true, true]);
        assert_eq!(hits, vec![Some(false), Some(false)]);
        assert_eq!(excluded, 1);
        // The same object against a prediction that swerves into it while the truth does not.
        let objects = vec![vec![], vec![boxed(10.0, 4.0, 4.0, 2.0, 0.0)]];
        let pred = [[5.0, 0.0], [10.0, 4.0]];
        let (hits, excluded) = sample_collisions(&pred, &gt, &objects, &[true, true]);
        assert_eq!(hits, vec![Some(false), Some(true)]);
        assert_eq!(excluded, 0);
        let (hits, _) = sample_collisions(&pred, &gt, &objects, &[true, false]);
        assert_eq!(hits[1], None);
    }
}
