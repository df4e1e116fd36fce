//! Process-wide settings every compute binary makes first in `main`, before
//! any thread exists (a fixed thread count, glibc allocator thresholds), and
//! the thread pool its work then runs on ([`run_on_pool`]).

/// Applies [`pin_thread_count`] and [`keep_freed_memory`].
pub fn configure() {
    pin_thread_count();
    keep_freed_memory();
}

/// Fixes the thread count for the whole process.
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

/// Heap blocks freed below this size stay in the process (glibc's default
/// returns anything above 128 KiB to the OS at once).
pub const TRIM_THRESHOLD_BYTES: i32 = 1 << 30;

/// Keeps freed activation buffers inside the process, unless the user set
/// `GLIBC_TUNABLES` (which then wins): the heap is trimmed only above
/// [`TRIM_THRESHOLD_BYTES`], and no allocation gets a mapping of its own
/// (`M_MMAP_MAX = 0`; a thread arena still maps what its 64 MiB heaps
/// cannot hold).
///
/// Why: a training step frees and re-allocates the same multi-MiB tensors;
/// with glibc's defaults each step returns them to the OS and page-faults
/// them back, and with two threads every such fault also flushes the other
/// core's TLB. Measured: a quick seg-train epoch 124-129 -> 170-171
/// samples/s (2 threads, peak RSS 172 -> 177 MB); the bench's seg and depth
/// steps at batch 32, 2 threads, 145-153 -> 173-213 and 2,664-2,853 ->
/// 3,969-4,074 samples/s. A raised mmap threshold alone stops at glibc's
/// 32 MiB ceiling, and the seg decoder's batch-64 logits (`[64, 8, 128,
/// 128]` f32) are exactly 32 MiB, so every bank batch mapped and faulted
/// them afresh: with no mappings, evaluate's ClearNoon bank on the paper
/// profile (21,000 seg passes, 2 threads) went from 54.0 to 45.8 s wall,
/// system time 13.6 -> 1.0 s, peak RSS 762 -> 733 MB (docs/performance.md,
/// "Allocator: no fresh mappings").
#[allow(unsafe_code)] // glibc's mallopt has no safe wrapper
pub fn keep_freed_memory() {
    if std::env::var_os("GLIBC_TUNABLES").is_some() {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets glibc's allocator parameters; called first
    // in `main`, before any other thread can be allocating.
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES);
        libc::mallopt(libc::M_MMAP_MAX, 0);
    }
}

/// Stack of the pool's threads: the main thread's usual 8 MiB (rayon's
/// default is 2 MiB), as [`run_on_pool`] runs whole stages on one of them.
const POOL_STACK_BYTES: usize = 8 << 20;

/// Runs `f` on a thread of a new rayon pool of the process's thread count
/// (candle's, as pinned by [`pin_thread_count`]) and returns its result.
///
/// Why: called from `main`, every parallel kernel hands its work to the pool
/// and puts `main` to sleep until a worker wakes it, so with 2 threads three
/// threads take turns on 2 cores and each op pays a hand-off. Run on a pool
/// thread, the caller does its own share of each split (work stealing) and
/// the serial candle ops between kernels run without a hand-off. Measured on
/// the bench, 2 threads, median step: seg batch 32 143.7 -> 120.9 ms, depth
/// batch 128 27.7 -> 20.1 ms. If the pool cannot be built (no threads to
/// spawn), `f` runs on the calling thread.
pub fn run_on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(candle_core::utils::get_num_threads())
        .stack_size(POOL_STACK_BYTES)
        .thread_name(|i| format!("fusion-{i}"))
        .build();
    match pool {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

/// CPU seconds (user + system) this process has used so far, all threads
/// together; `None` where the platform gives no such count here.
#[allow(unsafe_code)] // getrusage has no safe wrapper in std
pub fn cpu_seconds() -> Option<f64> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let mut usage = std::mem::MaybeUninit::<libc::rusage>::uninit();
        // SAFETY: getrusage writes one `rusage` into the pointer it is given,
        // which points at storage of that type; it is read only on success.
        let usage = unsafe {
            if libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr()) != 0 {
                return None;
            }
            usage.assume_init()
        };
        let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        Some(s(usage.ru_utime) + s(usage.ru_stime))
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    None
}

/// Wall and CPU seconds of one named phase of a stage.
#[derive(Debug, Clone, PartialEq)]
pub struct Phase {
    pub name: String,
    pub wall_s: f64,
    /// `None` where [`cpu_seconds`] is not available.
    pub cpu_s: Option<f64>,
}

impl Phase {
    /// `name: wall 12.3 s, cpu 23.4 s (1.90 cores)`.
    pub fn describe(&self) -> String {
        match self.cpu_s {
            Some(c) => format!(
                "{}: wall {:.1} s, cpu {:.1} s ({:.2} cores)",
                self.name,
                self.wall_s,
                c,
                c / self.wall_s.max(1e-9)
            ),
            None => format!("{}: wall {:.1} s", self.name, self.wall_s),
        }
    }
}

/// Where a phase began ([`Phases::mark`]).
#[derive(Debug, Clone, Copy)]
pub struct Mark {
    wall: std::time::Instant,
    cpu_s: Option<f64>,
}

/// The phases of a stage, timed one after another (not part of any
/// deterministic output: they go to stdout).
#[derive(Debug, Clone, Default)]
pub struct Phases {
    pub phases: Vec<Phase>,
}

impl Phases {
    /// Runs `f` and records its wall and CPU time as phase `name`.
    pub fn time<R>(&mut self, name: &str, f: impl FnOnce() -> R) -> R {
        let mark = Phases::mark();
        let r = f();
        self.record(name, mark);
        r
    }

    /// The clocks now, for [`Phases::record`].
    pub fn mark() -> Mark {
        Mark {
            wall: std::time::Instant::now(),
            cpu_s: cpu_seconds(),
        }
    }

    /// Records phase `name` as the time from `mark` to now.
    pub fn record(&mut self, name: &str, mark: Mark) {
        self.phases.push(Phase {
            name: name.to_string(),
            wall_s: mark.wall.elapsed().as_secs_f64(),
            cpu_s: mark.cpu_s.zip(cpu_seconds()).map(|(a, b)| b - a),
        });
    }

    /// Wall seconds of the phases named `name`, summed.
    pub fn wall_s(&self, name: &str) -> f64 {
        self.phases
            .iter()
            .filter(|p| p.name == name)
            .map(|p| p.wall_s)
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_phase_records_its_wall_and_cpu_time() {
        let mut phases = Phases::default();
        let sum = phases.time("spin", || {
            let t = std::time::Instant::now();
            let mut x = 0u64;
            while t.elapsed().as_millis() < 30 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
            x
        });
        std::hint::black_box(sum);
        let p = &phases.phases[0];
        assert_eq!(p.name, "spin");
        assert!(p.wall_s >= 0.03, "{p:?}");
        if let Some(cpu) = p.cpu_s {
            assert!(cpu > 0.0, "{p:?}");
        }
        assert_eq!(phases.wall_s("spin"), p.wall_s);
        assert_eq!(phases.wall_s("other"), 0.0);
        assert!(p.describe().starts_with("spin: wall "));
    }
}
