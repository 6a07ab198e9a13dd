//! What the CPU kernels (`gemm`, `q8`, `q4k`) share: a tile of up to 8 input rows, each row count
//! compiled as its own kernel (const generic `R`, so the accumulators stay in registers).

#![cfg_attr(
    not(target_arch = "x86_64"),
    allow(dead_code, unused_macros, unused_imports)
)]

/// Runs `$body` with `$r` a `const usize` equal to `$rows` (1 ..= 8; more take 8).
macro_rules! for_row_count {
    ($rows:expr, $r:ident => $body:expr) => {
        match $rows {
            1 => {
                const $r: usize = 1;
                $body
            }
            2 => {
                const $r: usize = 2;
                $body
            }
            3 => {
                const $r: usize = 3;
                $body
            }
            4 => {
                const $r: usize = 4;
                $body
            }
            5 => {
                const $r: usize = 5;
                $body
            }
            6 => {
                const $r: usize = 6;
                $body
            }
            7 => {
                const $r: usize = 7;
                $body
            }
            _ => {
                const $r: usize = 8;
                $body
            }
        }
    };
}
pub(crate) use for_row_count;

/// The outputs a quantized kernel call fills (`out[o·stride + r]` for `rows` input rows against
/// the weight rows `first..first + outputs` of `weight_rows`), checking that every slot and row it
/// touches exists — the kernels' unsafe loads rely on it.
pub(crate) fn task_outputs(
    rows: usize,
    max_rows: usize,
    first: usize,
    weight_rows: usize,
    out_len: usize,
    stride: usize,
) -> usize {
    let outputs = out_len.div_ceil(stride.max(1));
    assert!(rows <= max_rows && rows <= stride && first + outputs <= weight_rows);
    assert!(outputs == 0 || (outputs - 1) * stride + rows <= out_len);
    outputs
}
