//! `envs::memory::keep_freed_memory` with mimalloc as the global allocator, as in the algorithm binaries:
//! memory an update frees is still mapped when the next update reuses it. Its own test binary (one test), so
//! nothing else allocates or sets the option meanwhile.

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

/// The page faults of touching 64 MB that was allocated, touched and freed 500 ms before, with small
/// allocations in between (mimalloc returns memory to the OS lazily, while it allocates), as an update's
/// activations are between two updates.
fn faults_of_reused_memory() -> i64 {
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
    let before = minor_faults();
    let second = vec![2.0f32; VALUES];
    std::hint::black_box(&second);
    let faults = minor_faults() - before;
    drop(second);
    faults
}

#[test]
fn freed_memory_is_kept_for_the_next_update() {
    // 4 KiB pages, so that a page fault counts 4 KiB (with transparent huge pages, 2 MiB).
    // SAFETY: prctl with PR_SET_THP_DISABLE only sets a flag of this process.
    assert_eq!(unsafe { libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0) }, 0);
    // mimalloc's default returns freed memory to the OS after 10 ms (100 ms for its arenas): touching it
    // again faults it back in, 16k pages. It does so lazily, so not in every round.
    let by_default: i64 = (0..4).map(|_| faults_of_reused_memory()).sum();
    assert!(
        by_default > 10_000,
        "the default allocator kept the memory ({by_default} faults): this test shows nothing"
    );
    envs::memory::keep_freed_memory();
    // Purges the default had already scheduled still happen (two rounds here).
    faults_of_reused_memory();
    faults_of_reused_memory();
    let kept: i64 = (0..4).map(|_| faults_of_reused_memory()).sum();
    assert!(kept < 1000, "{kept} page faults reusing freed memory (by default {by_default})");
}
