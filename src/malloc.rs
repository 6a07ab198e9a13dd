//! glibc malloc settings for the model's transient buffers.
//!
//! Every layer of a prompt allocates and frees buffers of a few MB (projections, scores, MLP
//! activations). glibc serves those from `mmap` at first and, once freed, returns the top of a
//! heap to the kernel (trim threshold 128 KB, raised only as far as its dynamic rule goes, and the
//! per-thread arenas that rayon's workers use shrink too). The next layer then faults the same
//! pages in again and the kernel zeroes each one: in the mid vision encoder over 1920 patches, 2.7 M
//! page faults per run and ~11 % of the samples in the kernel's fault path (benches/RESULTS.md).
//! [`init`] keeps buffers up to 32 MB (glibc's limit for this setting) on the heaps and returns
//! freed memory to the kernel only past 512 MB at a heap's top. Peak memory is unchanged (the same
//! buffers, reused); the resident size after a long prompt stays nearer its peak.

/// Largest allocation served from a heap rather than its own mapping (glibc's maximum on 64-bit).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at a heap's top kept before it is returned to the kernel.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: i32 = 512 << 20;

/// Applies the settings (see the module docs) unless the user set glibc's own variables for them.
/// Once, at start-up; elsewhere than glibc, nothing.
pub fn init() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let user_set = [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "GLIBC_TUNABLES",
        ]
        .iter()
        .any(|name| std::env::var_os(name).is_some());
        if user_set {
            return;
        }
        // SAFETY: mallopt only changes the allocator's parameters, under its own lock.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        }
    }
}
