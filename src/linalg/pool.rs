//! A fixed set of threads for matrix work, so the process's address space stays bounded.
//!
//! # Why
//!
//! faer's dense kernels on x86-64 (its `private-gemm-x86` backend) keep a **per-thread** packing
//! buffer of twice the L3 size the kernel reports, allocated on a thread's first product and kept
//! until the thread ends. Virtual machines often report the host's whole L3: on the build machine
//! `/sys/devices/system/cpu/cpu0/cache/index3/size` is 491520K, so every thread that ever
//! multiplies a matrix reserves 960 MiB of address space (untouched, so RSS stays small). A server
//! that runs fits on an elastic blocking pool (up to hundreds of threads), plus faer's own rayon
//! workers, reaches tens of GB of VmPeak and aborts under `ulimit -v`. Measured with a probe that
//! runs a direct fit (3000 × 32 → 28, J = 18) and an exact GP (400 rows) on 8 threads: VmPeak
//! 10.5 GB (two 4800 MiB anonymous mappings, 960 MiB per thread, 10 threads with faer's rayon
//! workers). The buffer's size is not configurable, so the number of threads that do matrix work
//! is what must be bounded.
//!
//! # What
//!
//! [`ComputePool`] runs jobs on a fixed number of threads (the [`global`] pool: one per available
//! core). Callers that do core work on a thread pool of their own (an async runtime's blocking
//! pool) hand it to [`ComputePool::run`] (the calling thread waits and does no matrix work) or to
//! [`ComputePool::submit`] with a completion callback. Creating the global pool also sets faer's
//! global parallelism to sequential: the pool's threads already give one job per core, and
//! rayon's workers would each reserve the same buffer and oversubscribe the cores. Address space
//! is then bounded by `threads × 2 · L3` whatever the load.

use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::thread::JoinHandle;

type Job = Box<dyn FnOnce() + Send + 'static>;

/// A fixed number of threads taking jobs from one queue.
pub struct ComputePool {
    queue: Mutex<Option<Sender<Job>>>,
    threads: usize,
    handles: Mutex<Vec<JoinHandle<()>>>,
}

impl ComputePool {
    /// Starts `threads` (at least 1) worker threads named `mantra-compute-<i>`. If a thread
    /// cannot be started the pool keeps those that could; with none at all it runs every job on
    /// the submitting thread ([`ComputePool::threads`] is then 0), so it never fails.
    pub fn new(threads: usize) -> Self {
        let (tx, rx) = channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let mut handles = Vec::new();
        for i in 0..threads.max(1) {
            let rx = Arc::clone(&rx);
            let spawned = std::thread::Builder::new()
                .name(format!("mantra-compute-{i}"))
                .spawn(move || worker(&rx));
            match spawned {
                Ok(h) => handles.push(h),
                Err(_) => break,
            }
        }
        Self {
            threads: handles.len(),
            queue: Mutex::new((!handles.is_empty()).then_some(tx)),
            handles: Mutex::new(handles),
        }
    }

    /// Number of worker threads (0: jobs run on the submitting thread).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Queues `job`; `done` receives its result on the worker thread. A job that panics is
    /// contained: `done` gets `Err` with the panic message, the worker goes on.
    pub fn submit<R, F, D>(&self, job: F, done: D)
    where
        R: Send + 'static,
        F: FnOnce() -> R + Send + 'static,
        D: FnOnce(Result<R, String>) + Send + 'static,
    {
        let boxed: Job = Box::new(move || {
            let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(job)).map_err(|p| {
                p.downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| p.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "a compute job panicked".into())
            });
            done(out);
        });
        let queue = self.queue.lock().unwrap_or_else(|e| e.into_inner());
        match queue.as_ref() {
            Some(tx) => {
                if let Err(std::sync::mpsc::SendError(job)) = tx.send(boxed) {
                    // All workers are gone (cannot happen while the pool lives); run here.
                    job();
                }
            }
            None => boxed(),
        }
    }

    /// Runs `job` on the pool and waits for its result (`Err` with the message if it panicked).
    pub fn run<R, F>(&self, job: F) -> Result<R, String>
    where
        R: Send + 'static,
        F: FnOnce() -> R + Send + 'static,
    {
        let (tx, rx) = channel();
        self.submit(job, move |r| {
            let _ = tx.send(r);
        });
        rx.recv()
            .unwrap_or_else(|_| Err("the compute pool dropped the job".into()))
    }
}

impl Drop for ComputePool {
    /// Closes the queue, lets the workers finish what is queued, and joins them.
    fn drop(&mut self) {
        self.queue.lock().unwrap_or_else(|e| e.into_inner()).take();
        let handles = std::mem::take(&mut *self.handles.lock().unwrap_or_else(|e| e.into_inner()));
        for h in handles {
            let _ = h.join();
        }
    }
}

fn worker(rx: &Mutex<Receiver<Job>>) {
    loop {
        let job = {
            let guard = rx.lock().unwrap_or_else(|e| e.into_inner());
            guard.recv()
        };
        match job {
            Ok(job) => job(),
            Err(_) => return, // the pool was dropped
        }
    }
}

/// The process-wide pool: one thread per available core (1 if unknown). The first call also
/// sets faer's global parallelism to sequential (module docs).
pub fn global() -> &'static ComputePool {
    static POOL: OnceLock<ComputePool> = OnceLock::new();
    POOL.get_or_init(|| {
        faer::set_global_parallelism(faer::Par::Seq);
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        ComputePool::new(n)
    })
}

/// Runs `a` on the calling thread and `b` on the [`global`] pool at the same time, and returns
/// both results (a panic in either is resumed on the caller once both are finished).
///
/// If no pool thread has started `b` by the time `a` is done, the caller takes `b` back and
/// runs it itself. So a job that joins from inside the pool never waits on a queue that its
/// own thread should be serving (no deadlock however many jobs join at once), and on a busy
/// machine the pair degrades to running one after the other on the caller. Which thread runs
/// `b` never changes what it computes: callers split their work at fixed points.
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA,
    B: FnOnce() -> RB + Send,
    RB: Send,
{
    struct Task<B, R> {
        job: Option<B>,
        out: Option<std::thread::Result<R>>,
    }
    /// Runs the task behind `ptr` (a `*mut Task<B, R>`).
    unsafe fn run<B: FnOnce() -> R, R>(ptr: *mut ()) {
        // SAFETY: `ptr` points to the caller's `Task<B, R>`, which outlives the run (below).
        let task = unsafe { &mut *(ptr as *mut Task<B, R>) };
        if let Some(job) = task.job.take() {
            task.out = Some(std::panic::catch_unwind(std::panic::AssertUnwindSafe(job)));
        }
    }
    #[derive(PartialEq)]
    enum State {
        Queued,
        Running,
        Done,
        Taken,
    }
    struct Erased(*mut (), unsafe fn(*mut ()));
    // SAFETY: the pointee is only touched by the one thread that moved the state to `Running`
    // (or by the caller after `Taken`/`Done`), and `B` and `R` are `Send`.
    unsafe impl Send for Erased {}

    let pool = global();
    if pool.threads() < 2 {
        return (a(), b());
    }
    let mut task = Task {
        job: Some(b),
        out: None,
    };
    let shared = Arc::new((Mutex::new(State::Queued), Condvar::new()));
    let erased = Erased((&mut task as *mut Task<B, RB>).cast(), run::<B, RB>);
    let remote = Arc::clone(&shared);
    pool.submit(
        move || {
            let erased = erased;
            let (state, cv) = &*remote;
            {
                let mut s = state.lock().unwrap_or_else(|e| e.into_inner());
                if *s != State::Queued {
                    return;
                }
                *s = State::Running;
            }
            // SAFETY: the caller waits for `Done` before `task` goes out of scope.
            unsafe { (erased.1)(erased.0) };
            *state.lock().unwrap_or_else(|e| e.into_inner()) = State::Done;
            cv.notify_all();
        },
        |_| {},
    );
    let ra = std::panic::catch_unwind(std::panic::AssertUnwindSafe(a));
    let take_back = {
        let (state, cv) = &*shared;
        let mut s = state.lock().unwrap_or_else(|e| e.into_inner());
        if *s == State::Queued {
            *s = State::Taken;
            true
        } else {
            while *s != State::Done {
                s = cv.wait(s).unwrap_or_else(|e| e.into_inner());
            }
            false
        }
    };
    if take_back {
        // SAFETY: the state is `Taken`, so no pool thread will touch `task`.
        unsafe { run::<B, RB>((&mut task as *mut Task<B, RB>).cast()) };
    }
    let rb = task.out.take().expect("the joined job ran");
    match (ra, rb) {
        (Ok(ra), Ok(rb)) => (ra, rb),
        (Err(p), _) | (_, Err(p)) => std::panic::resume_unwind(p),
    }
}
