//! The process's CPU thread count, fixed once at start-up.

/// Fixes the thread count for the whole process; call it first in `main`,
/// before any thread exists.
///
/// Why: candle 0.11.1 asks `utils::get_num_threads()` on every CPU matmul,
/// and without `RAYON_NUM_THREADS` that reads `/proc/cpuinfo` each time
/// (`num_cpus::get_physical`): 228k file opens, a third of the wall time of
/// one fusion-train run. The count candle would pick is resolved once and
/// exported, which rayon's global pool (the project's kernels) reads too.
pub fn pin_thread_count() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = candle_core::utils::get_num_threads();
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
}
