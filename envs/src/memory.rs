//! Memory checked before it is used: a replay buffer or network that cannot fit in this machine's memory is
//! refused in the first second with a message that says what to lower, not found out hours later by the
//! out-of-memory killer (a replay buffer's pages are only touched as it fills).
//!
//! Available memory is Linux's `MemAvailable`, or less where a cgroup (a container, a Slurm job) caps the
//! process. Buffers filled over time are [`reserve`]d, so a later check does not count their memory as
//! free; memory that is used at once (network weights) is [`check`]ed against what is available now.

use anyhow::{bail, Result};
use std::sync::atomic::{AtomicU64, Ordering};

/// Bytes promised to buffers that fill over time and are not yet touched.
static RESERVED: AtomicU64 = AtomicU64::new(0);

/// Bytes this process may still allocate: `MemAvailable`, capped by the cgroup's limit less its usage;
/// `None` where neither can be read (not Linux).
pub fn available_bytes() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let available_kib: u64 = meminfo
        .lines()
        .find_map(|line| line.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    let mut available = available_kib * 1024;
    let read = |path: &str| std::fs::read_to_string(path).ok()?.trim().parse::<u64>().ok();
    if let (Some(limit), Some(usage)) =
        (read("/sys/fs/cgroup/memory.max"), read("/sys/fs/cgroup/memory.current"))
    {
        available = available.min(limit.saturating_sub(usage));
    }
    Some(available)
}

/// `bytes` in GB, for messages.
pub fn gigabytes(bytes: u64) -> String {
    format!("{:.2} GB", bytes as f64 / 1e9)
}

/// Refuses `bytes` for `what` unless they fit in what is available less what is already reserved; `fix`
/// says which flag lowers it.
pub fn check(what: &str, bytes: u64, fix: &str) -> Result<()> {
    let Some(available) = available_bytes() else { return Ok(()) };
    let free = available.saturating_sub(RESERVED.load(Ordering::Relaxed));
    if bytes > free {
        let reserved = RESERVED.load(Ordering::Relaxed);
        let held = match reserved {
            0 => String::new(),
            _ => format!(", {} of it already promised to buffers", gigabytes(reserved)),
        };
        bail!(
            "{what} needs about {}, but this machine has {} available{held}: {fix}",
            gigabytes(bytes),
            gigabytes(available)
        );
    }
    Ok(())
}

/// [`check`]s a buffer that fills over time, then counts it as taken for later checks.
pub fn reserve(what: &str, bytes: u64, fix: &str) -> Result<()> {
    check(what, bytes, fix)?;
    RESERVED.fetch_add(bytes, Ordering::Relaxed);
    Ok(())
}

/// mimalloc's `mi_option_purge_delay` and `mi_option_purge_decommits` (their positions in `mi_option_t`,
/// mimalloc.h v3, which libmimalloc-sys's bindings do not name): how long freed memory is kept before it is
/// purged, and whether a purge decommits it (`MADV_DONTNEED`: the next touch faults in a zeroed page) or
/// resets it (`MADV_FREE`: the kernel takes the pages back only when it needs memory, and until then touching
/// them again costs nothing).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
const MI_OPTION_PURGE_DECOMMITS: libmimalloc_sys::mi_option_t = 5;

/// How long the algorithm binaries' allocator (mimalloc) keeps freed memory before purging it: longer than
/// an update's alloc-and-free cycle (an Atari PPO iteration's rollout and update take seconds).
const KEEP_FREED_MILLISECONDS: std::ffi::c_long = 10_000;

/// Keeps freed memory for the next update: purged after [`KEEP_FREED_MILLISECONDS`] instead of mimalloc's
/// 1 s, and then reset rather than decommitted. Every update frees and reallocates the same tens of
/// megabytes of activations and gradients; decommitted between updates, each reuse faulted them back in,
/// zeroed, which made an Atari PPO minibatch step markedly slower (BENCHMARKS.md, "Atari PPO training
/// speed"). The delay alone was not enough in a long run: mimalloc does not hand a freed block back to the
/// next allocation of its size but other free memory of its arena, so blocks still reach their purge while
/// the process keeps allocating as many; decommitted, those faulted back in at some hundred pages a second
/// (5% of a profile in `clear_page`). Reset, they stay mapped until the kernel is short of memory, which
/// also takes back a one-off spike (a checkpoint's replay buffer being restored). A no-op for a binary
/// whose global allocator is not mimalloc.
pub fn keep_freed_memory() {
    keep_freed_memory_for(KEEP_FREED_MILLISECONDS);
}

/// [`keep_freed_memory`] with another delay (its test uses a short one).
pub fn keep_freed_memory_for(milliseconds: std::ffi::c_long) {
    // SAFETY: mi_option_set only writes an option's value; any value is valid for these two options.
    unsafe {
        libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, milliseconds);
        libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DECOMMITS, 0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_terabyte_is_refused_and_a_kilobyte_fits() {
        assert!(available_bytes().is_some_and(|b| b > 1 << 20), "{:?}", available_bytes());
        let error = check("the replay buffer", 1 << 40, "lower --buffer-size").unwrap_err();
        let text = format!("{error}");
        assert!(
            text.contains("the replay buffer needs about 1099.51 GB")
                && text.contains("lower --buffer-size"),
            "{text}"
        );
        check("a layer", 1024, "").unwrap();
    }
}
