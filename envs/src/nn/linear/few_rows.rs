//! `y += x W` for a few rows (an acting pass: one observation per env) through a large layer (the Nature
//! CNN's 3136 x 512 hidden layer), as an AVX-512 kernel that reads each weight once.
//!
//! With a handful of rows each weight takes part in as few multiply-adds, so the layer's time is the time
//! to read its 6 MB of weights. gemm tiles 8 rows as 6 + 2 and so streamed the weights twice (the
//! layer took 38% of an acting pass, BENCHMARKS.md "Atari PPO training speed", run 13). Here all the rows
//! go together: for each block of 32 outputs, every row's 32 sums stay in registers while the kernel walks
//! the inputs, each weight row's 32 values multiplied by every row's input.

use std::arch::x86_64::{
    __m512, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_storeu_ps, _mm_prefetch,
    _MM_HINT_T1,
};

const LANES: usize = 16;
/// Outputs per block: two vectors.
const BLOCK: usize = 2 * LANES;
/// The most rows one pass takes: 2 x 8 sums.
pub(super) const MAX_ROWS: usize = 8;
/// Weight rows per run: 64 x 512 outputs is 128 KB.
const RUN: usize = 64;
/// Below this many weights a layer stays in the cache and gemm's own tiling costs nothing extra.
const MIN_WEIGHTS: usize = 1 << 20;

/// Whether `rows` rows through an (inputs x outputs) layer take this kernel.
pub(super) fn applies(rows: usize, inputs: usize, outputs: usize) -> bool {
    (1..=MAX_ROWS).contains(&rows)
        && outputs.is_multiple_of(BLOCK)
        && inputs * outputs >= MIN_WEIGHTS
        && std::arch::is_x86_feature_detected!("avx512f")
}

/// Adds `x W` to `y`: x (rows x inputs), W (inputs x outputs), y (rows x outputs), all row-major.
pub(super) fn add_product(
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    (rows, inputs, outputs): (usize, usize, usize),
) {
    assert!(
        applies(rows, inputs, outputs)
            && x.len() == rows * inputs
            && w.len() == inputs * outputs
            && y.len() == rows * outputs,
        "few_rows::add_product: operands do not fit {rows} x {inputs} x {outputs}"
    );
    // SAFETY: AVX-512F is present and the sizes are checked above.
    unsafe {
        match rows {
            8 => add_product_avx512::<8>(x, w, y, inputs, outputs),
            7 => add_product_avx512::<7>(x, w, y, inputs, outputs),
            6 => add_product_avx512::<6>(x, w, y, inputs, outputs),
            5 => add_product_avx512::<5>(x, w, y, inputs, outputs),
            4 => add_product_avx512::<4>(x, w, y, inputs, outputs),
            3 => add_product_avx512::<3>(x, w, y, inputs, outputs),
            2 => add_product_avx512::<2>(x, w, y, inputs, outputs),
            _ => add_product_avx512::<1>(x, w, y, inputs, outputs),
        }
    }
}

#[target_feature(enable = "avx512f")]
unsafe fn add_product_avx512<const N: usize>(
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
    inputs: usize,
    outputs: usize,
) {
    // The weights in runs of whole rows that fit the L2 cache, read from memory once, in order; each
    // run's blocks of 32 outputs then go from the cache.
    for first in (0..inputs).step_by(RUN) {
        let run = RUN.min(inputs - first);
        let rows: [*const f32; N] =
            std::array::from_fn(|r| unsafe { x.as_ptr().add(r * inputs + first) });
        for block in (0..outputs).step_by(BLOCK) {
            // SAFETY (all accesses here): outputs block..block + 32 of each row of y and of weight rows
            // first..first + run, inputs first..first + run of each row of x.
            let mut sums: [[__m512; 2]; N] = std::array::from_fn(|r| unsafe {
                let y = y.as_ptr().add(r * outputs + block);
                [_mm512_loadu_ps(y), _mm512_loadu_ps(y.add(LANES))]
            });
            let mut weights = unsafe { w.as_ptr().add(first * outputs + block) };
            // The same block of the next run's rows is fetched into the L2 cache meanwhile.
            let next = (first + RUN) * outputs + block;
            let ahead = (inputs.saturating_sub(first + RUN)).min(RUN);
            for i in 0..run {
                if i < ahead {
                    let line = w.as_ptr().wrapping_add(next + i * outputs).cast::<i8>();
                    _mm_prefetch::<_MM_HINT_T1>(line);
                    _mm_prefetch::<_MM_HINT_T1>(line.wrapping_add(64));
                }
                let (w0, w1) =
                    unsafe { (_mm512_loadu_ps(weights), _mm512_loadu_ps(weights.add(LANES))) };
                weights = unsafe { weights.add(outputs) };
                for (sum, row) in sums.iter_mut().zip(&rows) {
                    let input = _mm512_set1_ps(unsafe { *row.add(i) });
                    sum[0] = _mm512_fmadd_ps(input, w0, sum[0]);
                    sum[1] = _mm512_fmadd_ps(input, w1, sum[1]);
                }
            }
            for (r, sum) in sums.iter().enumerate() {
                unsafe {
                    let y = y.as_mut_ptr().add(r * outputs + block);
                    _mm512_storeu_ps(y, sum[0]);
                    _mm512_storeu_ps(y.add(LANES), sum[1]);
                }
            }
        }
    }
}
