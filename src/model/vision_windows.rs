//! The index bookkeeping of the vision encoder, computed on the host from `grid_thw`
//! (transformers' `vision_utils.py`): rotary coordinates of each patch, the window permutation and
//! the attention segments (per frame for full-attention blocks, per window for the others).

/// One contiguous run of rows that attend to each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    pub start: usize,
    pub len: usize,
}

/// `get_vision_position_ids`: (row, col) of every patch in merge-block order, repeated per temporal step.
pub fn rotary_positions(grid_thw: &[[usize; 3]], merge: usize) -> Vec<[u32; 2]> {
    let mut out = Vec::new();
    for &[t, h, w] in grid_thw {
        let mut frame = Vec::with_capacity(h * w);
        for bh in 0..h / merge {
            for bw in 0..w / merge {
                for mh in 0..merge {
                    for mw in 0..merge {
                        frame.push([(bh * merge + mh) as u32, (bw * merge + mw) as u32]);
                    }
                }
            }
        }
        for _ in 0..t {
            out.extend_from_slice(&frame);
        }
    }
    out
}

/// `get_vision_cu_seqlens` (merge_temporal = false): one segment of h·w rows per frame (temporal step).
pub fn frame_segments(grid_thw: &[[usize; 3]]) -> Vec<Segment> {
    let mut out = Vec::new();
    let mut start = 0;
    for &[t, h, w] in grid_thw {
        for _ in 0..t {
            out.push(Segment { start, len: h * w });
            start += h * w;
        }
    }
    out
}

/// The window order of the merged units and the window segments (in patch rows).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WindowLayout {
    /// `window_index`: for each position in window order, the merged unit (group of merge² patches)
    /// that goes there.
    pub window_index: Vec<usize>,
    /// Non-empty windows in window order, in patch rows.
    pub segments: Vec<Segment>,
}

impl WindowLayout {
    /// Patch-row permutation into window order: row r of the permuted sequence is `rows[r]`.
    pub fn row_permutation(&self, unit: usize) -> Vec<u32> {
        self.window_index
            .iter()
            .flat_map(|&u| (0..unit).map(move |i| (u * unit + i) as u32))
            .collect()
    }

    /// `argsort(window_index)`: the permutation that restores merge-block raster order.
    pub fn reverse_index(&self) -> Vec<u32> {
        let mut reverse = vec![0u32; self.window_index.len()];
        for (pos, &unit) in self.window_index.iter().enumerate() {
            reverse[unit] = pos as u32;
        }
        reverse
    }
}

/// `get_vision_window_index`: windows of `window_size / merge / patch` merged units a side, per
/// temporal step, enumerated row-major; the unit grid is padded by `side − n mod side` (a whole
/// empty window row/column when n is already a multiple), and empty windows vanish.
pub fn window_layout(
    grid_thw: &[[usize; 3]],
    merge: usize,
    window_size: usize,
    patch_size: usize,
) -> WindowLayout {
    let side = (window_size / merge / patch_size).max(1);
    let unit = merge * merge;
    let mut window_index = Vec::new();
    let mut segments = Vec::new();
    let (mut unit_offset, mut row_start) = (0, 0);
    for &[t, h, w] in grid_thw {
        let (gh, gw) = (h / merge, w / merge);
        let (pad_h, pad_w) = (side - gh % side, side - gw % side);
        let (nwh, nww) = ((gh + pad_h) / side, (gw + pad_w) / side);
        for step in 0..t {
            for wy in 0..nwh {
                for wx in 0..nww {
                    let before = window_index.len();
                    for y in wy * side..((wy + 1) * side).min(gh) {
                        for x in wx * side..((wx + 1) * side).min(gw) {
                            window_index.push(unit_offset + (step * gh + y) * gw + x);
                        }
                    }
                    let len = (window_index.len() - before) * unit;
                    if len > 0 {
                        segments.push(Segment {
                            start: row_start,
                            len,
                        });
                        row_start += len;
                    }
                }
            }
        }
        unit_offset += t * gh * gw;
    }
    WindowLayout {
        window_index,
        segments,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_follow_merge_blocks() {
        let pos = rotary_positions(&[[1, 2, 4]], 2);
        let expected = [
            [0, 0],
            [0, 1],
            [1, 0],
            [1, 1],
            [0, 2],
            [0, 3],
            [1, 2],
            [1, 3],
        ];
        assert_eq!(pos, expected);
        assert_eq!(rotary_positions(&[[2, 2, 2]], 2).len(), 8);
    }

    #[test]
    fn window_index_matches_transformers() {
        // transformers' get_vision_window_index for grid (1, 12, 10), merge 2, window 112, patch 14:
        // unit grid 6×5, side 4 → windows (0,0) 4×4, (0,1) 4×1, (1,0) 2×4, (1,1) 2×1.
        let layout = window_layout(&[[1, 12, 10]], 2, 112, 14);
        let expected: Vec<usize> = vec![
            0, 1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13, 15, 16, 17, 18, // window (0,0)
            4, 9, 14, 19, // (0,1)
            20, 21, 22, 23, 25, 26, 27, 28, // (1,0)
            24, 29, // (1,1)
        ];
        assert_eq!(layout.window_index, expected);
        let lens: Vec<usize> = layout.segments.iter().map(|s| s.len).collect();
        assert_eq!(lens, vec![64, 16, 32, 8]);
        let reverse = layout.reverse_index();
        for (unit, &pos) in reverse.iter().enumerate() {
            assert_eq!(layout.window_index[pos as usize], unit);
        }
    }

    #[test]
    fn divisible_grid_gets_an_empty_window_that_vanishes() {
        // Unit grid 4×4: padded to 8×8, three empty windows, one segment.
        let layout = window_layout(&[[1, 8, 8]], 2, 112, 14);
        assert_eq!(layout.segments, vec![Segment { start: 0, len: 64 }]);
        assert_eq!(layout.window_index, (0..16).collect::<Vec<_>>());
    }

    #[test]
    fn video_windows_stay_within_each_temporal_step() {
        let grids = [[1, 4, 6], [2, 2, 2]];
        let layout = window_layout(&grids, 2, 112, 14);
        // Image: 2×3 units in one window; video: one unit per step.
        assert_eq!(layout.window_index, vec![0, 1, 2, 3, 4, 5, 6, 7]);
        let lens: Vec<usize> = layout.segments.iter().map(|s| s.len).collect();
        assert_eq!(lens, vec![24, 4, 4]);
        let frames: Vec<usize> = frame_segments(&grids).iter().map(|s| s.len).collect();
        assert_eq!(frames, vec![24, 4, 4]);
        assert_eq!(layout.row_permutation(4)[..8], [0, 1, 2, 3, 4, 5, 6, 7]);
    }
}
