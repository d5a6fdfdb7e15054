//! The threads a [`super::VecEnv`] steps its copies on, and the hand-off between them at every vector step.
//!
//! Each vector step, the calling thread and the workers take the next copy not yet stepped until none is
//! left (a copy's cost varies with its state: a fallen humanoid has more contacts), and the caller steps
//! copies too instead of sleeping until the workers are done. Between two vector steps (the policy acting
//! on the calling thread) a worker polls for the next one for a while before it sleeps: a thread put to sleep
//! is woken by the kernel 80-360 us later on this project's 2-vCPU VM, as long as a whole vector step of
//! HalfCheetah and a tenth of Humanoid's (BENCHMARKS.md, "The vector env's hand-off"). A worker that has
//! waited longer than that (PPO's update, an evaluation) sleeps, so it costs no CPU while nothing steps, and
//! so does a caller waiting longer for the workers' last copies (a socket env's slow client).

use anyhow::{anyhow, Result};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::*};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a worker spins on the next vector step before yielding the core in between polls.
const SPIN: Duration = Duration::from_micros(50);
/// How long a worker polls for the next vector step before it sleeps until woken.
const POLL_BEFORE_SLEEP: Duration = Duration::from_millis(1);
/// How long the caller polls for the workers' last copies before it sleeps until woken: longer than any
/// MuJoCo or Atari copy's step even on a contended host (sleeping at 1 ms made `ppo`'s Humanoid collection
/// 1.0-2.3x slower in three contended rounds), far shorter than a socket client that keeps the step waiting.
const CALLER_POLL_BEFORE_SLEEP: Duration = Duration::from_millis(20);

/// Something stepped by one thread at a time: an env copy with its action already in place.
pub trait Steppable: Send + 'static {
    fn step(&mut self) -> Result<()>;
}

/// The copies and what the threads share about the vector step in progress.
struct Shared<C> {
    copies: Vec<Mutex<C>>,
    /// The vector step's number (upper 32 bits) and the next copy to take (lower 32 bits), in one word so
    /// that a thread still in the previous step can never take a copy of the next one.
    ticket: AtomicU64,
    /// Copies of the current vector step not yet stepped to the end.
    unstepped: AtomicUsize,
    failures: Mutex<Vec<anyhow::Error>>,
    /// Workers asleep on `wake` (the caller only takes the lock to wake them when there are any).
    sleepers: AtomicUsize,
    sleep: Mutex<()>,
    wake: Condvar,
    /// The caller, asleep on `finished` until the last copy is stepped (a socket client can take seconds).
    caller_asleep: AtomicBool,
    finished: Condvar,
    stop: AtomicBool,
}

/// The copies of a vector env and the worker threads (if any) that step them beside the caller.
pub struct Workers<C: Steppable> {
    shared: Arc<Shared<C>>,
    generation: u32,
    handles: Vec<JoinHandle<()>>,
}

impl<C: Steppable> Workers<C> {
    /// The copies, stepped by the calling thread and `threads - 1` workers (named `env-worker-i`).
    pub fn new(copies: Vec<C>, threads: usize) -> Result<Workers<C>> {
        let shared = Arc::new(Shared {
            copies: copies.into_iter().map(Mutex::new).collect(),
            ticket: AtomicU64::new(0),
            unstepped: AtomicUsize::new(0),
            failures: Mutex::new(Vec::new()),
            sleepers: AtomicUsize::new(0),
            sleep: Mutex::new(()),
            wake: Condvar::new(),
            caller_asleep: AtomicBool::new(false),
            finished: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let mut workers = Workers { shared, generation: 0, handles: Vec::new() };
        for i in 0..threads.saturating_sub(1) {
            let shared = workers.shared.clone();
            let handle = std::thread::Builder::new()
                .name(format!("env-worker-{i}"))
                .spawn(move || shared.work())
                .map_err(|error| anyhow!("starting env worker thread {i}: {error}"))?;
            workers.handles.push(handle);
        }
        Ok(workers)
    }

    pub fn len(&self) -> usize {
        self.shared.copies.len()
    }

    /// Copy `i`, for setting its action before a step or reading its outcome after one.
    pub fn copy(&self, i: usize) -> std::sync::MutexGuard<'_, C> {
        self.shared.copies[i].lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Steps every copy once, on this thread and the workers; the first failure, if any copy failed.
    pub fn step_all(&mut self) -> Result<()> {
        let shared = &*self.shared;
        self.generation = self.generation.wrapping_add(1);
        shared.unstepped.store(shared.copies.len(), SeqCst);
        shared.ticket.store(u64::from(self.generation) << 32, SeqCst);
        if shared.sleepers.load(SeqCst) > 0 {
            let _sleeping = shared.sleep.lock().unwrap_or_else(PoisonError::into_inner);
            shared.wake.notify_all();
        }
        shared.step_copies(self.generation);
        // The workers' last copies: most often a few microseconds to one copy's step, polled for; a copy
        // that takes longer (a socket env's client) is waited for asleep, so the core is left to others.
        let started = Instant::now();
        while shared.unstepped.load(Acquire) > 0 {
            if started.elapsed() < CALLER_POLL_BEFORE_SLEEP {
                pause(started);
                continue;
            }
            let mut sleeping = shared.sleep.lock().unwrap_or_else(PoisonError::into_inner);
            shared.caller_asleep.store(true, SeqCst);
            // Checked again under the lock: the worker that steps the last copy wakes the caller under it.
            while shared.unstepped.load(SeqCst) > 0 {
                sleeping = shared.finished.wait(sleeping).unwrap_or_else(PoisonError::into_inner);
            }
            shared.caller_asleep.store(false, SeqCst);
        }
        let mut failures = shared.failures.lock().unwrap_or_else(PoisonError::into_inner);
        let first_failure = failures.drain(..).next();
        first_failure.map_or(Ok(()), Err)
    }
}

impl<C: Steppable> Drop for Workers<C> {
    fn drop(&mut self) {
        self.shared.stop.store(true, SeqCst);
        {
            let _sleeping = self.shared.sleep.lock().unwrap_or_else(PoisonError::into_inner);
            self.shared.wake.notify_all();
        }
        for handle in self.handles.drain(..) {
            let _ = handle.join();
        }
    }
}

impl<C: Steppable> Shared<C> {
    /// Takes and steps copies of vector step `generation` until none is left to take.
    fn step_copies(&self, generation: u32) {
        loop {
            let ticket = self.ticket.load(Acquire);
            let next = (ticket & u64::from(u32::MAX)) as usize;
            if (ticket >> 32) as u32 != generation || next >= self.copies.len() {
                return;
            }
            if self.ticket.compare_exchange_weak(ticket, ticket + 1, AcqRel, Relaxed).is_err() {
                continue;
            }
            let stepped = {
                let mut copy = self.copies[next].lock().unwrap_or_else(PoisonError::into_inner);
                // A panicking env must not leave the caller waiting for a copy that never finishes.
                catch_unwind(AssertUnwindSafe(|| copy.step())).unwrap_or_else(|panic| {
                    let message = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_default();
                    Err(anyhow!("the env panicked: {message}"))
                })
            };
            if let Err(error) = stepped {
                let error = error.context(format!("stepping env copy {next}"));
                self.failures.lock().unwrap_or_else(PoisonError::into_inner).push(error);
            }
            if self.unstepped.fetch_sub(1, SeqCst) == 1 && self.caller_asleep.load(SeqCst) {
                let _sleeping = self.sleep.lock().unwrap_or_else(PoisonError::into_inner);
                self.finished.notify_all();
            }
        }
    }

    /// A worker's life: wait for a vector step, step copies of it, repeat until the env is dropped.
    fn work(&self) {
        let mut seen = 0;
        loop {
            let started = Instant::now();
            let generation = loop {
                if self.stop.load(Acquire) {
                    return;
                }
                let generation = (self.ticket.load(Acquire) >> 32) as u32;
                if generation != seen {
                    break generation;
                }
                if started.elapsed() < POLL_BEFORE_SLEEP {
                    pause(started);
                    continue;
                }
                let mut sleeping = self.sleep.lock().unwrap_or_else(PoisonError::into_inner);
                self.sleepers.fetch_add(1, SeqCst);
                // Checked again under the lock: the caller wakes sleepers under it after a new step.
                while (self.ticket.load(SeqCst) >> 32) as u32 == seen && !self.stop.load(SeqCst) {
                    sleeping = self.wake.wait(sleeping).unwrap_or_else(PoisonError::into_inner);
                }
                self.sleepers.fetch_sub(1, SeqCst);
            };
            seen = generation;
            self.step_copies(generation);
        }
    }
}

/// One poll's pause: a spin hint at first, then the core yielded to any other runnable thread (the policy's
/// own threads while it acts).
fn pause(started: Instant) {
    if started.elapsed() < SPIN {
        std::hint::spin_loop();
    } else {
        std::thread::yield_now();
    }
}
