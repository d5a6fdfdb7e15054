//! Does splitting one matmul over two threads pay at the sizes of an RL update? Times gemm on one thread
//! against the same gemm split over a two-thread rayon pool (gemm's own `Parallelism::Rayon`), for the
//! shapes of SAC's layers (batch 256, 64 and 256 units, Humanoid's 376 + 17 inputs) and PPO's first layer
//! (minibatch 1536). Interleaved rounds; prints one JSON line per shape and round.
//!
//! `cargo run --release -p envs --example gemm_split [ROUNDS]`

use gemm::Parallelism;
use std::time::Instant;

/// dst (m x n) = a (m x k) * b (k x n), all row-major.
fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    parallelism: Parallelism,
) {
    assert!(dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    // SAFETY: the assert keeps every row-major index inside its slice.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

fn main() {
    let rounds: usize = std::env::args().nth(1).and_then(|r| r.parse().ok()).unwrap_or(3);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("a rayon pool");
    let shapes = [(256, 64, 64), (256, 64, 393), (256, 256, 256), (256, 256, 393), (1536, 64, 376)];
    for round in 0..rounds {
        for &(m, n, k) in &shapes {
            let (a, b, mut dst) = (vec![0.5f32; m * k], vec![0.25f32; k * n], vec![0f32; m * n]);
            // About a second of work per measurement.
            let reps = (1_000_000_000 / (m * n * k)).max(20);
            let time = |dst: &mut [f32], split: bool| {
                let started = Instant::now();
                for _ in 0..reps {
                    match split {
                        true => pool.install(|| {
                            matmul((m, n, k), dst, &a, &b, Parallelism::Rayon(2));
                        }),
                        false => matmul((m, n, k), dst, &a, &b, Parallelism::None),
                    }
                }
                started.elapsed().as_secs_f64() / reps as f64
            };
            let (one, two) = (time(&mut dst, false), time(&mut dst, true));
            println!(
                "{{\"shape\": [{m}, {n}, {k}], \"round\": {round}, \"one_thread_us\": {:.1}, \"two_threads_us\": {:.1}, \"speedup\": {:.2}}}",
                one * 1e6,
                two * 1e6,
                one / two
            );
        }
    }
}
