//! What a run gives each stage instance about where it runs: the worker ([`WorkerCtx`]), the
//! process's cores shared by everything that runs threads of its own ([`CoreBudget`]), and the
//! run's request to stop ([`StopFlag`]). The stage traits (`crate::stage`) take them; the engine
//! makes them.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The cores of one process, shared by everything that runs threads of its own (workers,
/// video decoders and their parallel chunks, later inference), so they do not oversubscribe.
///
/// A busy worker's share counts the idle workers that are about to get a drive too: while the
/// dispatcher still holds drives, a worker that is between two drives (or has not got its
/// first yet) is as good as busy. Otherwise the first drive of a run, and every file opened
/// while another worker changes drives, would be decoded in parallel chunks on cores that the
/// next moment's drives need (extra pipelines and queued chunks, for no gain in throughput).
#[derive(Debug)]
pub struct CoreBudget {
    cores: usize,
    busy: AtomicUsize,
    /// Worker threads of this process.
    workers: usize,
    /// Drives the dispatcher had not handed out at its last answer to this process.
    left: AtomicUsize,
}

impl CoreBudget {
    /// A budget of `cores` for one worker.
    pub fn new(cores: usize) -> Self {
        Self::for_workers(cores, 1)
    }

    /// A budget of `cores` shared by `workers` worker threads.
    pub fn for_workers(cores: usize, workers: usize) -> Self {
        Self { cores: cores.max(1), busy: AtomicUsize::new(0), workers: workers.max(1), left: AtomicUsize::new(0) }
    }

    /// The process's cores.
    pub fn cores(&self) -> usize {
        self.cores
    }

    /// A worker started (`true`) or stopped (`false`) having drives in flight.
    pub fn set_busy(&self, busy: bool) {
        if busy {
            self.busy.fetch_add(1, Ordering::Relaxed);
        } else {
            self.busy.fetch_sub(1, Ordering::Relaxed);
        }
    }

    /// Workers with drives in flight.
    pub fn busy(&self) -> usize {
        self.busy.load(Ordering::Relaxed)
    }

    /// The dispatcher's last answer: `left` drives are still to be handed out.
    pub fn set_left(&self, left: usize) {
        self.left.store(left, Ordering::Relaxed);
    }

    /// The cores one busy worker may use now: all of them divided among the busy workers and
    /// the idle ones that drives still to be handed out will keep busy.
    pub fn share(&self) -> usize {
        let busy = self.busy();
        let soon = busy + self.left.load(Ordering::Relaxed).min(self.workers.saturating_sub(busy));
        (self.cores / soon.max(1)).max(1)
    }
}

impl Default for CoreBudget {
    fn default() -> Self {
        Self::new(std::thread::available_parallelism().map_or(1, |n| n.get()))
    }
}

/// What a stage instance may know about the worker it runs on.
#[derive(Debug, Clone)]
pub struct WorkerCtx {
    /// Worker index over all processes.
    pub index: usize,
    /// Workers over all processes.
    pub peers: usize,
    /// Worker threads in this process.
    pub local: usize,
    /// This process's cores.
    pub cores: Arc<CoreBudget>,
    /// Set when the run is asked to stop (SIGINT / SIGTERM): sources end their drive early
    /// and sinks abandon a drive instead of committing it.
    pub stop: StopFlag,
}

/// A run's request to stop, shared by the engine and every stage instance: once set, drives in
/// flight are abandoned (their temporary files removed), nothing more is committed.
#[derive(Debug, Clone, Default)]
pub struct StopFlag(Arc<std::sync::atomic::AtomicBool>);

impl StopFlag {
    /// A flag that a signal handler sets (`signal_hook::flag::register`).
    pub fn from_atomic(flag: Arc<std::sync::atomic::AtomicBool>) -> Self {
        Self(flag)
    }

    /// Asks the run to stop.
    pub fn set(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether the run was asked to stop.
    pub fn is_set(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

impl WorkerCtx {
    /// The cores one worker of this process may keep busy for the whole run (a thread pool
    /// sized once, like an inference session's): the process's cores divided among its workers.
    pub fn core_share(&self) -> usize {
        (self.cores.cores() / self.local.max(1)).max(1)
    }
}

impl Default for WorkerCtx {
    fn default() -> Self {
        Self { index: 0, peers: 1, local: 1, cores: Arc::new(CoreBudget::default()), stop: StopFlag::default() }
    }
}
