//! The neural-network pieces every algorithm crate builds on, each written once (feature `nn`, on by
//! default): candle custom ops with hand-written backward passes, the layers and networks made of them,
//! Adam, Polyak averaging and the initialisers.
//!
//! Why custom ops at all: candle's autograd computes gradients nobody asked for (the input gradient of a
//! first layer), zero-fills and adds every accumulated gradient, and reduces biases slowly; the scalar
//! `tanhf`/`expf` of its unary ops do not vectorise. Each op here computes only the gradients some tensor
//! tracks, in one pass over memory where it can, and is checked against candle's own ops in its tests.
//!
//! - [`linear`]: `y = x W + b` ([`FusedLinear`]), the [`Linear`] layer and the [`Mlp`].
//! - [`ensemble`]: a whole critic ensemble as one op ([`EnsembleMlp`]), one layer of it ([`EnsembleLinear`]).
//! - [`activations`]: tanh, exp and ELU with vectorised approximations; LayerNorm + tanh; dropout + LayerNorm.
//! - [`batch_renorm`]: Batch Renormalization, CrossQ's normalisation layer (running statistics included).
//! - [`conv`]: a convolution + bias + ReLU as one op (AVX-512 kernels, or im2col and gemm), channels-last
//!   activations; [`conv::ConvStack`], a torso's convolutions as one op over a few images at a time.
//! - [`cnn`]: the Nature-DQN convolutional torso for Atari frames, made of those convolutions.
//! - [`columns`]: the observation values a network takes (asymmetric actor-critics).
//! - [`optimizer`]: [`Adam`] (optionally behind global-norm clipping), [`polyak_update`], [`copy_vars`].
//! - [`init`]: PyTorch's default uniform init, orthogonal matrices, variance scaling.
//! - [`policies`]: the two policy families the algorithms share: SAC's tanh-squashed Gaussian with its
//!   learned temperature, and the on-policy Gaussian/categorical policy with its value critic.

pub mod activations;
pub mod batch_renorm;
pub mod cnn;
pub mod columns;
pub mod conv;
pub mod ensemble;
pub mod init;
pub mod linear;
pub mod optimizer;
pub mod policies;

pub use activations::{DropoutLayerNorm, Elu, Exp, LayerNormTanh, Tanh};
pub use batch_renorm::BatchRenorm;
pub use cnn::{NatureCnn, Torso};
pub use columns::InputColumns;
pub use ensemble::{Ensemble, EnsembleLinear, EnsembleMlp};
pub use linear::{Activation, FusedLinear, Linear, Mlp};
pub use optimizer::{copy_vars, duplicate_vars, polyak_update, Adam};
pub use policies::{
    sac_metrics, squashed_gaussian_sample, ActingSample, ActorCritic, CriticSteps, Evaluation,
    OnPolicyActions, PolicyHead, SquashedGaussianPolicy, SquashedSample, StochasticPolicy,
    TargetEntropy, Temperature, TemperatureStep, ValueCritic,
};

use candle_core::{CpuStorage, Device, Layout, Storage, Tensor};
use gemm::Parallelism;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::OnceLock;

/// log(2 pi) / 2, the constant of every Gaussian log-density.
pub const HALF_LOG_TWO_PI: f64 = 0.918_938_533_204_672_7;

/// Layers at least this wide split their work over two threads (critic ensembles, SAC's two critics) when
/// the update has two (see [`splits_members`]). Measured: 64-unit critics gain from it once the second
/// thread is a pool's rather than a new one per op (BENCHMARKS.md).
pub const PARALLEL_MIN_UNITS: usize = 64;

/// Whether an ensemble of `hidden`-unit members computes its halves on two threads: wide enough, and the
/// update has at least two threads (`--threads 1` keeps it on one core).
pub fn splits_members(hidden: usize) -> bool {
    hidden >= PARALLEL_MIN_UNITS && MATMUL_THREADS.load(Ordering::Relaxed) >= 2
}

/// Matmuls of at least this many multiply-adds split over the matmul threads (see [`set_matmul_threads`]):
/// a layer of 256 units on a batch of 256 (16.8M) does, one of 64 (1M) does not.
pub const SPLIT_MIN_MACS: usize = 1 << 23;

/// The threads that wide matmuls split over; 1 keeps every matmul on its caller's thread.
static MATMUL_THREADS: AtomicUsize = AtomicUsize::new(1);
/// Their pool, made on the first split matmul (rayon's global pool is sized for candle's own ops).
static MATMUL_POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();

thread_local! {
    /// Set on both threads of a two-way split of an update's own (critic halves, ensemble members): they
    /// already keep two cores busy, so their matmuls stay on the thread that calls them.
    static IN_TWO_WAY_SPLIT: Cell<bool> = const { Cell::new(false) };
}

/// How many threads the wide matmuls of an update split over (the algorithms' `--threads`). Call it before
/// the first update: the pool keeps the size it was made with.
pub fn set_matmul_threads(threads: usize) {
    MATMUL_THREADS.store(threads.max(1), Ordering::Relaxed);
}

/// Runs `here` on this thread and `there` on a second one and returns both results. Matmuls inside either
/// are not split further (the two threads already use two cores), and neither are nested two-way splits
/// (an ensemble op inside one half of a SAC update): those run one half after the other on their thread,
/// as the second thread is busy with the other half. The second thread is a pool's, started once:
/// spawning one per call cost more than half the work of a 64-unit layer.
pub fn on_two_threads<A: Send, B: Send>(
    here: impl FnOnce() -> A + Send,
    there: impl FnOnce() -> B + Send,
) -> (A, B) {
    if IN_TWO_WAY_SPLIT.with(Cell::get) {
        return (here(), there());
    }
    static SECOND_THREAD: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    let pool = SECOND_THREAD
        .get_or_init(|| rayon::ThreadPoolBuilder::new().num_threads(1).build().ok())
        .as_ref();
    match pool {
        Some(pool) => {
            let (sender, receiver) = std::sync::mpsc::sync_channel(1);
            let results = pool.in_place_scope(|scope| {
                scope.spawn(move |_| {
                    let _ = sender.send(in_two_way_split(there));
                });
                let mine = in_two_way_split(here);
                let theirs = wait_briefly_then_block(&receiver)
                    .expect("the second thread of a two-way split panicked");
                (mine, theirs)
            });
            keep_warm(pool);
            results
        }
        None => std::thread::scope(|scope| {
            let there = scope.spawn(|| in_two_way_split(there));
            let mine = in_two_way_split(here);
            (mine, there.join().expect("the second thread of a two-way split panicked"))
        }),
    }
}

/// How long a thread of a two-way split spins, on the other half's result or on the next split, before it
/// polls with the core yielded in between (an env worker may want it).
const SPLIT_SPIN: std::time::Duration = std::time::Duration::from_micros(50);
/// How long it polls before it sleeps until woken. A sleeping thread is woken tens to hundreds of
/// microseconds late on this VM: the second thread of a CNN acting pass started 53-363 us late on average
/// when rayon's pool let it sleep between passes, a tenth of a 2.5 ms pass (BENCHMARKS.md, "Atari PPO
/// training speed", runs 15-16). Polling costs no core that anything else wants: it yields after the spin.
const SPLIT_POLL_BEFORE_SLEEP: std::time::Duration = std::time::Duration::from_millis(1);

/// The value on `receiver`: spun on, then polled with the core yielded, then blocked on. The other half of
/// a split most often ends within microseconds of this one, and a thread put to sleep is woken by the
/// kernel tens of microseconds later or more on this VM: polling made SAC's update 1.3x faster at 64 units
/// and 1.07x at 256 (BENCHMARKS.md, "Two-way splits without sleeping").
fn wait_briefly_then_block<T>(
    receiver: &std::sync::mpsc::Receiver<T>,
) -> Result<T, std::sync::mpsc::RecvError> {
    use std::sync::mpsc::{RecvError, TryRecvError};
    let started = std::time::Instant::now();
    loop {
        for _ in 0..64 {
            match receiver.try_recv() {
                Ok(value) => return Ok(value),
                Err(TryRecvError::Disconnected) => return Err(RecvError),
                Err(TryRecvError::Empty) => std::hint::spin_loop(),
            }
        }
        let waited = started.elapsed();
        if waited > SPLIT_POLL_BEFORE_SLEEP {
            return receiver.recv();
        }
        if waited > SPLIT_SPIN {
            std::thread::yield_now();
        }
    }
}

/// Whether the second thread is in [`keep_warm`]'s job.
static KEEPING_WARM: AtomicBool = AtomicBool::new(false);

/// Keeps the second thread of the two-way splits looking for the next split for
/// [`SPLIT_POLL_BEFORE_SLEEP`] after each one, rather than in rayon's idle loop, which puts it to sleep
/// after a few tens of microseconds. One such job at a time: the next split runs inside it (rayon's
/// `yield_now` executes pending jobs), and it ends once no split has come for that long.
fn keep_warm(pool: &'static rayon::ThreadPool) {
    if KEEPING_WARM.swap(true, Ordering::AcqRel) {
        return;
    }
    pool.spawn(|| {
        let mut idle_since = std::time::Instant::now();
        loop {
            match rayon::yield_now() {
                Some(rayon::Yield::Executed) => idle_since = std::time::Instant::now(),
                _ => {
                    let idle = idle_since.elapsed();
                    if idle > SPLIT_POLL_BEFORE_SLEEP {
                        break;
                    }
                    match idle > SPLIT_SPIN {
                        true => std::thread::yield_now(),
                        false => std::hint::spin_loop(),
                    }
                }
            }
        }
        KEEPING_WARM.store(false, Ordering::Release);
    });
}

/// Runs `first` and `second`, side by side on two threads when the update has two ([`set_matmul_threads`])
/// and is not already inside a split, else one after the other on this thread. For two independent halves
/// of an update (a policy's step and a critic's): each then runs on one core, with no synchronisation inside
/// it, and the values do not depend on the thread count.
pub fn side_by_side<A: Send, B: Send>(
    first: impl FnOnce() -> A + Send,
    second: impl FnOnce() -> B + Send,
) -> (A, B) {
    match update_has_two_threads() {
        true => on_two_threads(first, second),
        false => (first(), second()),
    }
}

/// Runs `f` with this thread marked as one of a two-way split.
fn in_two_way_split<R>(f: impl FnOnce() -> R) -> R {
    let before = IN_TWO_WAY_SPLIT.with(|flag| flag.replace(true));
    let result = f();
    IN_TWO_WAY_SPLIT.with(|flag| flag.set(before));
    result
}

/// The pool a matmul of `macs` multiply-adds on this thread splits over, if it does.
fn matmul_pool(macs: usize) -> Option<&'static rayon::ThreadPool> {
    let threads = MATMUL_THREADS.load(Ordering::Relaxed);
    if threads < 2 || macs < SPLIT_MIN_MACS || IN_TWO_WAY_SPLIT.with(Cell::get) {
        return None;
    }
    MATMUL_POOL
        .get_or_init(|| rayon::ThreadPoolBuilder::new().num_threads(threads).build().ok())
        .as_ref()
}

/// An (rows, cols) f32 tensor of a flat row-major slice (one row per observation, action, ...).
pub fn batch(values: &[f32], cols: usize) -> candle_core::Result<Tensor> {
    Tensor::from_slice(values, (values.len() / cols.max(1), cols), &Device::Cpu)
}

/// A (rows, cols) u8 tensor of image frames' pixels, one frame stack per row: what the Nature CNN reads
/// fastest (a quarter of the bytes of `f32` values; [`cnn::NatureCnn::features`]).
pub fn pixel_batch(pixels: &[u8], cols: usize) -> candle_core::Result<Tensor> {
    Tensor::from_slice(pixels, (pixels.len() / cols.max(1), cols), &Device::Cpu)
}

/// A (rows, cols) tensor of standard normal noise, drawn from the run's seeded generator (candle's own
/// CPU generator cannot be seeded).
pub fn standard_normal(
    rows: usize,
    cols: usize,
    rng: &mut ChaCha8Rng,
) -> candle_core::Result<Tensor> {
    let values: Vec<f32> = (0..rows * cols).map(|_| rng.sample(StandardNormal)).collect();
    Tensor::from_vec(values, (rows, cols), &Device::Cpu)
}

/// The contiguous f32 values of a custom op's operand, or an error naming the op.
pub(crate) fn f32_slice<'a>(
    op: &str,
    storage: &'a CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&data[start..end]),
        _ => candle_core::bail!("{op}: needs contiguous f32 tensors"),
    }
}

/// The mutable contiguous f32 values of an in-place op's target.
pub(crate) fn f32_slice_mut<'a>(
    op: &str,
    storage: &'a mut CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'a mut [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&mut data[start..end]),
        _ => candle_core::bail!("{op}: needs contiguous f32 tensors"),
    }
}

/// Runs `f` on a tensor's contiguous f32 values, borrowed in place (copied only if not contiguous).
pub(crate) fn with_f32<R>(
    op: &str,
    tensor: &Tensor,
    f: impl FnOnce(&[f32]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let tensor = tensor.contiguous()?;
    let (storage, layout) = tensor.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(f32_slice(op, cpu, layout)?),
        _ => candle_core::bail!("{op} runs on the CPU only"),
    }
}

/// `dst (m x n) = [dst +] lhs (m x k) * rhs (k x n)`, each operand given by its row and column strides, so
/// a transpose is a swap of strides rather than a copy. Wide ones split over the matmul threads.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    shape: (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    lhs_strides: (isize, isize),
    rhs: &[f32],
    rhs_strides: (isize, isize),
) {
    let pool = matmul_pool(shape.0 * shape.1 * shape.2);
    matmul_on(pool, shape, dst, accumulate, 1.0, (lhs, lhs_strides), (rhs, rhs_strides))
}

/// [`matmul`] of `scale * lhs * rhs`, always on the caller's thread (the convolutions split their images
/// over the threads themselves: gemm's own split of their tall, narrow shapes measured slower than one core).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_scaled(
    shape: (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    scale: f32,
    lhs: &[f32],
    lhs_strides: (isize, isize),
    rhs: &[f32],
    rhs_strides: (isize, isize),
) {
    matmul_on(None, shape, dst, accumulate, scale, (lhs, lhs_strides), (rhs, rhs_strides))
}

/// `values` (rows x columns, row-major) transposed into `out` (columns x rows), in 8 x 8 tiles: a tile's
/// 8 rows are read and its 8 columns written as whole 32-byte pieces (with AVX, as 8 vectors shuffled in
/// registers), where a plain double loop writes each value to another cache line. On the CNN's shapes
/// (the hidden layer's 256 x 3136; 256 images of 49 x 64): 0.5-2.1 ms a plain loop, 0.2-0.3 ms with AVX.
pub(crate) fn transpose_into(values: &[f32], shape: (usize, usize), out: &mut [f32]) {
    transpose_in_tiles(values, shape, out, true);
}

/// [`transpose_into`], its tiles shuffled with AVX when `allow_avx` and the CPU has it (the tests run
/// both ways).
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
fn transpose_in_tiles(
    values: &[f32],
    (rows, columns): (usize, usize),
    out: &mut [f32],
    allow_avx: bool,
) {
    #[cfg(target_arch = "x86_64")]
    let with_avx = allow_avx && std::arch::is_x86_feature_detected!("avx");
    const TILE: usize = 8;
    assert!(values.len() == rows * columns && out.len() == rows * columns);
    let (tiled_rows, tiled_columns) = (rows / TILE * TILE, columns / TILE * TILE);
    for r0 in (0..tiled_rows).step_by(TILE) {
        for c0 in (0..tiled_columns).step_by(TILE) {
            #[cfg(target_arch = "x86_64")]
            if with_avx {
                // SAFETY: the CPU has AVX; the tile's rows and columns lie inside the slices (the assert
                // above and the tiled bounds).
                unsafe {
                    transpose_tile_avx(
                        values,
                        columns,
                        r0 * columns + c0,
                        out,
                        rows,
                        c0 * rows + r0,
                    )
                };
                continue;
            }
            let mut tile = [[0.0f32; TILE]; TILE];
            for (i, row) in tile.iter_mut().enumerate() {
                row.copy_from_slice(&values[(r0 + i) * columns + c0..][..TILE]);
            }
            for j in 0..TILE {
                let column = &mut out[(c0 + j) * rows + r0..][..TILE];
                for (i, value) in column.iter_mut().enumerate() {
                    *value = tile[i][j];
                }
            }
        }
    }
    // The ragged edges: the last columns of the tiled rows, then the last rows whole.
    for r in 0..rows {
        let first_column = if r < tiled_rows { tiled_columns } else { 0 };
        for c in first_column..columns {
            out[c * rows + r] = values[r * columns + c];
        }
    }
}

/// One 8 x 8 tile of [`transpose_into`]: the 8 rows from `values[from + i * columns..]`, their columns to
/// `out[to + j * rows..]`. Three rounds of shuffles: pairs of rows interleaved, then pairs of pairs, then
/// the 128-bit halves exchanged.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn transpose_tile_avx(
    values: &[f32],
    columns: usize,
    from: usize,
    out: &mut [f32],
    rows: usize,
    to: usize,
) {
    use std::arch::x86_64::*;
    assert!(from + 7 * columns + 8 <= values.len() && to + 7 * rows + 8 <= out.len());
    let (src, dst) = (values.as_ptr().add(from), out.as_mut_ptr().add(to));
    let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(src.add(i * columns)));
    // a0 b0 a1 b1 | a4 b4 a5 b5 and a2 b2 a3 b3 | a6 b6 a7 b7, for the row pairs (0,1) (2,3) (4,5) (6,7)
    let low: [__m256; 4] = std::array::from_fn(|p| _mm256_unpacklo_ps(r[2 * p], r[2 * p + 1]));
    let high: [__m256; 4] = std::array::from_fn(|p| _mm256_unpackhi_ps(r[2 * p], r[2 * p + 1]));
    // Columns 0, 1, 2, 3 (| 4, 5, 6, 7) of rows 0-3 and of rows 4-7.
    let quads = [
        _mm256_shuffle_ps::<0x44>(low[0], low[1]),
        _mm256_shuffle_ps::<0xEE>(low[0], low[1]),
        _mm256_shuffle_ps::<0x44>(high[0], high[1]),
        _mm256_shuffle_ps::<0xEE>(high[0], high[1]),
        _mm256_shuffle_ps::<0x44>(low[2], low[3]),
        _mm256_shuffle_ps::<0xEE>(low[2], low[3]),
        _mm256_shuffle_ps::<0x44>(high[2], high[3]),
        _mm256_shuffle_ps::<0xEE>(high[2], high[3]),
    ];
    for j in 0..4 {
        _mm256_storeu_ps(dst.add(j * rows), _mm256_permute2f128_ps::<0x20>(quads[j], quads[j + 4]));
        _mm256_storeu_ps(
            dst.add((j + 4) * rows),
            _mm256_permute2f128_ps::<0x31>(quads[j], quads[j + 4]),
        );
    }
}

/// Whether an op's own two-way split (its halves on two threads) runs on two threads: the update has two
/// and is not already inside a split.
pub(crate) fn update_has_two_threads() -> bool {
    MATMUL_THREADS.load(Ordering::Relaxed) >= 2 && !IN_TWO_WAY_SPLIT.with(Cell::get)
}

/// [`matmul`] on `pool`'s threads, or on the caller's with `None`.
fn matmul_on(
    pool: Option<&rayon::ThreadPool>,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    scale: f32,
    (lhs, (lhs_rs, lhs_cs)): (&[f32], (isize, isize)),
    (rhs, (rhs_rs, rhs_cs)): (&[f32], (isize, isize)),
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= m * n);
    if k > 0 {
        assert!(lhs.len() as isize > (m as isize - 1) * lhs_rs + (k as isize - 1) * lhs_cs);
        assert!(rhs.len() as isize > (k as isize - 1) * rhs_rs + (n as isize - 1) * rhs_cs);
    }
    let mut run = |parallelism| {
        // SAFETY: the asserts above keep every index the strides describe inside the slices.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                dst.as_mut_ptr(),
                1,
                n as isize,
                accumulate,
                lhs.as_ptr(),
                lhs_cs,
                lhs_rs,
                rhs.as_ptr(),
                rhs_cs,
                rhs_rs,
                1.0,
                scale,
                false,
                false,
                false,
                parallelism,
            );
        }
    };
    // gemm splits the output into blocks, each summed over k as on one thread: the values do not depend
    // on the split.
    match pool {
        Some(pool) => pool.install(|| run(Parallelism::Rayon(pool.current_num_threads()))),
        None => run(Parallelism::None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A matmul split over two threads gives the same bits as on one, for SAC's and PPO's wide shapes and
    /// a transposed operand (the backward pass's x^T dy): `--threads` never changes a run's values.
    #[test]
    fn a_split_matmul_gives_the_same_bits() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for (m, n, k) in [(256, 256, 393), (393, 256, 256), (1536, 64, 376)] {
            let lhs = testing::values(m * k, 0.013);
            let rhs: Vec<f32> = testing::values(k * n, 0.007).iter().map(|v| v.sin()).collect();
            let (mut one, mut two) = (vec![0.5f32; m * n], vec![0.5f32; m * n]);
            // lhs read as its transpose (k x m stored), rhs row-major; accumulating into dst.
            let operands = |dst: &mut [f32], pool| {
                matmul_on(
                    pool,
                    (m, n, k),
                    dst,
                    true,
                    1.0,
                    (&lhs, (1, m as isize)),
                    (&rhs, (n as isize, 1)),
                )
            };
            operands(&mut one, None);
            operands(&mut two, Some(&pool));
            assert!(one.iter().zip(&two).all(|(a, b)| a.to_bits() == b.to_bits()), "{m}x{n}x{k}");
            assert!(one.iter().any(|v| (v - 0.5).abs() > 1e-3), "the product is not trivial");
        }
    }

    /// Every value lands at its transposed place, ragged edges included, with the tiles shuffled in AVX
    /// registers (where the CPU has it) and one value at a time.
    #[test]
    fn transpose_into_moves_every_value() {
        let shapes = [(16, 8), (3, 5), (17, 29), (256, 49), (8, 1)];
        for (with_avx, (rows, columns)) in
            [true, false].into_iter().flat_map(|w| shapes.map(|s| (w, s)))
        {
            let values: Vec<f32> = (0..rows * columns).map(|i| i as f32).collect();
            let mut out = vec![-1.0; rows * columns];
            transpose_in_tiles(&values, (rows, columns), &mut out, with_avx);
            for r in 0..rows {
                for c in 0..columns {
                    assert_eq!(
                        out[c * rows + r],
                        values[r * columns + c],
                        "{rows}x{columns} at {r},{c}"
                    );
                }
            }
        }
    }
}

/// Test helpers shared by the ops' checks against candle's own ops.
#[cfg(test)]
pub(crate) mod testing {
    use candle_core::Tensor;

    /// Deterministic values in [-8, 8] * scale, varied enough to catch index mistakes.
    pub fn values(n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|i| ((i * 37 % 17) as f32 - 8.0) * scale).collect()
    }

    /// Same shape and every element within `tolerance`.
    pub fn close(a: &Tensor, b: &Tensor, tolerance: f32) -> bool {
        let (a, b) = (
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| (x - y).abs() < tolerance)
    }
}
