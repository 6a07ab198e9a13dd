//! The CPU threads the model computes on: rayon's global pool, which this project's kernels
//! (`model::linear`, `model::gemm`) and candle's CPU ops split their work over.
//!
//! Two costs of using that pool naively, both measured on the mid decoder (q4k, 2 cores, one
//! decode step; benches/RESULTS.md, "Decode on the compute pool, …"):
//! - a parallel loop started by a thread outside the pool hands its work to the pool and sleeps on
//!   a condition variable until it is done. A decode step runs about a hundred such loops (every
//!   product, every attention matmul), and on a small machine the wake-ups cost as much as the
//!   products. [`on_pool`] runs a whole step on a pool thread instead, so that each loop splits by
//!   work stealing.
//! - candle 0.11 asks `num_cpus` for the physical core count, which reads `/proc/cpuinfo`, on every
//!   CPU matmul unless `RAYON_NUM_THREADS` is set. [`init`] sets it once, at start-up.

/// Sets `RAYON_NUM_THREADS` to the CPUs this process may use when the user has not set it, so that
/// candle does not re-read `/proc/cpuinfo` on every matmul (see the module docs). Call it first
/// thing in `main`, before any thread starts: the environment is not safe to write while another
/// thread reads it.
pub fn init() {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return;
    }
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
}

/// Runs `f` on a thread of rayon's global pool (at once when already on one), so that the parallel
/// loops inside it split by work stealing rather than each waking the pool and sleeping until it is
/// done (see the module docs). Blocks the calling thread until `f` returns; a panic in `f` comes
/// back to the caller.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    // `rayon::scope` runs its closure on a pool thread (unlike `in_place_scope`).
    rayon::scope(|_| f())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn runs_on_a_pool_thread_and_returns_the_result() {
        assert!(rayon::current_thread_index().is_none());
        let (index, sum) = on_pool(|| {
            let sum: u64 = (0..1000u64).into_par_iter().sum();
            (rayon::current_thread_index(), sum)
        });
        assert!(index.is_some());
        assert_eq!(sum, 499_500);
        // Nested: already on the pool, it runs in place, on the same thread.
        let (outer, inner) = on_pool(|| {
            (
                rayon::current_thread_index(),
                on_pool(rayon::current_thread_index),
            )
        });
        assert_eq!(outer, inner);
    }
}
