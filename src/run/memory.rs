//! Gives the memory freed during a drive back to the kernel when the drive (or one of its video
//! files) ends.
//!
//! Two allocators hold what a run allocates: mimalloc holds dashflow's own (batches, Parquet
//! buffers; it is the binary's global allocator), and glibc's malloc holds GStreamer's and
//! libav's (decoded pictures, buffer structures). Both keep freed memory for reuse, and neither
//! gives all of it back while a run goes on: glibc gives every new GStreamer streaming thread (a
//! few per video file) an arena of its own, up to eight per core, and each arena keeps what its
//! threads freed; mimalloc purges freed pages only after a delay. Over a fleet the resident set
//! creeps up by the time it has touched every arena (on ten one-minute 720p drives decoded by two
//! workers, anonymous memory rose from about 120 MiB after the first drives to about 180 MiB).
//! Capping glibc at one arena and purging at once kept it flat, but cost about 10 % of the CPU
//! of a fleet run; releasing at boundaries costs a walk over the free lists per file.

// The only unsafe code of the crate: two calls into the allocators' C interfaces.
#![allow(unsafe_code)]

// Keeps mimalloc's static library linked into every binary of the crate, not only into the
// command line that makes it the global allocator, so that `mi_collect` below resolves.
use mimalloc as _;

unsafe extern "C" {
    /// mimalloc: collects the calling thread's heap and, when `force`, purges every arena's
    /// free pages at once instead of after its delay.
    fn mi_collect(force: bool);
}

use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// How often [`release_now_and_then`] releases: within one long file the arenas fill as its
/// chunks' pipelines come and go.
const PERIOD: Duration = Duration::from_secs(5);

/// Milliseconds from the first call to the last release.
static LAST_MS: AtomicU64 = AtomicU64::new(0);

fn now_ms() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_millis() as u64
}

/// Releases free memory if nobody did for 5 s: cheap to call from a loop (one atomic
/// load), and one thread of many does the release.
pub fn release_now_and_then() {
    let (now, last) = (now_ms(), LAST_MS.load(Ordering::Relaxed));
    if now.saturating_sub(last) >= PERIOD.as_millis() as u64
        && LAST_MS.compare_exchange(last, now, Ordering::Relaxed, Ordering::Relaxed).is_ok()
    {
        release();
    }
}

/// Returns freed memory of both allocators to the kernel. Cheap enough to call once per video
/// file: a walk over the free lists, a few milliseconds for a few hundred MiB of heap.
pub fn release_free_memory() {
    LAST_MS.store(now_ms(), Ordering::Relaxed);
    release();
}

fn release() {
    // SAFETY: neither call takes a pointer or touches a live allocation: both only walk the
    // allocators' own free lists, under the allocators' own locks, and may be called from any
    // thread at any time.
    unsafe {
        mi_collect(true);
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        libc::malloc_trim(0);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn releasing_free_memory_keeps_live_memory_intact() {
        let live: Vec<Vec<u8>> = (0..64u8).map(|i| vec![i; 1 << 16]).collect();
        drop((0..64).map(|_| vec![7u8; 1 << 20]).collect::<Vec<_>>());
        super::release_free_memory();
        super::release_now_and_then();
        for (i, v) in live.iter().enumerate() {
            assert!(v.iter().all(|&b| b == i as u8));
        }
    }
}
