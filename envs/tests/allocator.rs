//! `envs::memory::keep_freed_memory` with mimalloc as the global allocator, as in the algorithm binaries:
//! memory an update frees is still mapped when the next update reuses it, and memory purged after the delay
//! is reset (`MADV_FREE`), not decommitted. Its own test binary (one test), so nothing else allocates or sets
//! the options meanwhile.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// This process's minor page faults so far (each a page mapped in, zeroed, on first touch).
fn minor_faults() -> i64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes a whole rusage into the pointer it is given.
    let usage = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr());
        usage.assume_init()
    };
    usage.ru_minflt
}

/// Bytes of this process's memory that were reset with `MADV_FREE` and not yet taken back by the kernel.
fn lazily_freed_bytes() -> u64 {
    let rollup = std::fs::read_to_string("/proc/self/smaps_rollup").expect("reading smaps_rollup");
    let kib: u64 = rollup
        .lines()
        .find_map(|line| line.strip_prefix("LazyFree:"))
        .and_then(|value| value.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("smaps_rollup has LazyFree");
    kib * 1024
}

/// The page faults of touching 64 MB that was allocated, touched and freed 500 ms before, with small
/// allocations in between (mimalloc returns memory to the OS lazily, while it allocates), as an update's
/// activations are between two updates; and the bytes lazily freed (reset) just before the second touch.
fn faults_of_reused_memory() -> (i64, u64) {
    const VALUES: usize = 16 << 20;
    let first = vec![1.0f32; VALUES];
    std::hint::black_box(&first);
    drop(first);
    let started = std::time::Instant::now();
    while started.elapsed() < std::time::Duration::from_millis(500) {
        for len in 1..200 {
            std::hint::black_box(vec![0u8; len * 640]);
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    let lazily_freed = lazily_freed_bytes();
    let before = minor_faults();
    let second = vec![2.0f32; VALUES];
    std::hint::black_box(&second);
    let faults = minor_faults() - before;
    drop(second);
    (faults, lazily_freed)
}

#[test]
fn freed_memory_is_kept_for_the_next_update() {
    // 4 KiB pages, so that a page fault counts 4 KiB (with transparent huge pages, 2 MiB).
    // SAFETY: prctl with PR_SET_THP_DISABLE only sets a flag of this process.
    assert_eq!(unsafe { libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0) }, 0);
    // mimalloc's default decommits freed memory well within 500 ms: touching it again faults it back in,
    // 16k pages. It does so lazily, so not in every round.
    let by_default: i64 = (0..4).map(|_| faults_of_reused_memory().0).sum();
    assert!(
        by_default > 10_000,
        "the default allocator kept the memory ({by_default} faults): this test shows nothing"
    );
    // Purged past a short delay, the memory is reset rather than decommitted: the kernel's to take back,
    // and touched again before that, mapped as it was.
    envs::memory::keep_freed_memory_for(10);
    faults_of_reused_memory(); // purges the default had already scheduled
    let short: Vec<(i64, u64)> = (0..4).map(|_| faults_of_reused_memory()).collect();
    let reset_faults: i64 = short.iter().map(|round| round.0).sum();
    let reset_bytes = short.iter().map(|round| round.1).max().unwrap_or(0);
    assert!(
        reset_bytes >= 16 << 20,
        "{reset_bytes} bytes reset (MADV_FREE) before reuse: the 10 ms delay purged nothing, or decommitted"
    );
    assert!(
        reset_faults < 1000,
        "{reset_faults} page faults reusing reset memory (decommitted: {by_default})"
    );
    // With the binaries' delay the memory is not even purged between two updates.
    envs::memory::keep_freed_memory();
    faults_of_reused_memory();
    faults_of_reused_memory();
    let kept: Vec<(i64, u64)> = (0..4).map(|_| faults_of_reused_memory()).collect();
    let kept_faults: i64 = kept.iter().map(|round| round.0).sum();
    let kept_reset = kept.iter().map(|round| round.1).max().unwrap_or(0);
    assert!(
        kept_faults < 1000,
        "{kept_faults} page faults reusing freed memory (by default {by_default})"
    );
    assert!(kept_reset < 16 << 20, "{kept_reset} bytes purged within 500 ms of being freed");
}
