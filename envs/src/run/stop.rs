//! Stopping a run on a signal, so it can be resumed: SIGINT (Ctrl-C), SIGTERM (`kill`, a Slurm time limit
//! or preemption, `scontrol requeue`) and SIGUSR1 (what `sbatch --signal=USR1@<seconds>` sends ahead of the
//! time limit) ask the training loop to end after the step it is in. The loop then saves `models/latest`,
//! writes a last log row and the process exits with [`STOPPED_EXIT_STATUS`]; `--resume RUN_DIR` continues
//! from there. A second signal exits at once with [`INTERRUPTED_EXIT_STATUS`] (the `models/latest` of the
//! last periodic save stays whole: checkpoints are swapped in atomically).

use anyhow::{Context, Result};
use signal_hook::consts::{SIGINT, SIGTERM, SIGUSR1};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

/// The exit status of a run a signal stopped after saving: sysexits' `EX_TEMPFAIL` ("try again later"),
/// which a batch script can test for to requeue itself.
pub const STOPPED_EXIT_STATUS: i32 = 75;

/// The exit status when a second signal comes before the first one's stop is done (128 + SIGINT, the
/// shells' convention for an interrupted program).
pub const INTERRUPTED_EXIT_STATUS: i32 = 130;

const SIGNALS: [i32; 3] = [SIGINT, SIGTERM, SIGUSR1];

/// Set by the first signal; the number of the last one received.
struct StopRequest {
    requested: Arc<AtomicBool>,
    signal: Arc<AtomicUsize>,
}

static STOP: OnceLock<StopRequest> = OnceLock::new();

/// Installs the handlers (once per process; later calls do nothing). Before this, a signal ends the
/// process the default way, which is right while nothing has been trained yet.
pub fn watch_signals() -> Result<()> {
    if STOP.get().is_some() {
        return Ok(());
    }
    let stop = StopRequest { requested: Arc::new(AtomicBool::new(false)), signal: Arc::default() };
    for signal in SIGNALS {
        // Handlers run in the order they were registered: the first checks for an earlier signal and
        // exits at once if there was one; the others record this one.
        let requested = Arc::clone(&stop.requested);
        signal_hook::flag::register_conditional_shutdown(
            signal,
            INTERRUPTED_EXIT_STATUS,
            requested,
        )
        .context("installing the signal handlers")?;
        signal_hook::flag::register_usize(signal, Arc::clone(&stop.signal), signal as usize)?;
        signal_hook::flag::register(signal, Arc::clone(&stop.requested))?;
    }
    let _ = STOP.set(stop);
    Ok(())
}

/// The signal that asked the run to stop, if one did.
pub fn stop_requested() -> Option<&'static str> {
    let stop = STOP.get()?;
    if !stop.requested.load(Ordering::SeqCst) {
        return None;
    }
    Some(match stop.signal.load(Ordering::SeqCst) as i32 {
        SIGINT => "SIGINT",
        SIGTERM => "SIGTERM",
        SIGUSR1 => "SIGUSR1",
        _ => "a signal",
    })
}

/// The end of a run a signal stopped after saving: what [`super::exit_on_error`] turns into
/// [`STOPPED_EXIT_STATUS`].
#[derive(Debug)]
pub struct Stopped {
    pub signal: &'static str,
    pub global_step: u64,
    pub run_dir: PathBuf,
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} at step {}: models/latest holds the run; `--resume {}` continues it",
            self.signal,
            self.global_step,
            self.run_dir.display()
        )
    }
}

impl std::error::Error for Stopped {}
