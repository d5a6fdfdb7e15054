//! The first layer of an Atari torso, 32 filters over the env's channels-first frames, as AVX-512 kernels
//! that read each patch straight from the frames instead of copying it into a patch matrix first.
//!
//! Through im2col and gemm this layer ran at half of gemm's peak rate, the other two at 65-90% of it
//! (BENCHMARKS.md, "Atari PPO training speed", run 13): its patch rows are 32 copies of 8 values per
//! output position, and 32 filters fill only half of the 64 rows of gemm's widest kernel tile. Here the
//! forward pass keeps the 32 filter sums of a few output positions of one output row in registers (two
//! 16-lane vectors each) while it walks the patch: per weight row (one input pixel of the patch, its 32
//! filters) it broadcasts each position's pixel and multiply-adds. A position's pixels are `stride`
//! values to the right of the previous position's, so they are read in place. The weight gradient
//! swaps the roles: a kernel row's `kernel` pixels times 32 filters stay in registers while it walks the
//! output positions, multiplying each position's pixels with its 32 output gradients.
//!
//! Only x86-64 CPUs with AVX-512 run these ([`applies`]); the others use the im2col path, which gives the
//! same results to rounding.

use super::{ConvShape, ImageLayout};
use std::arch::x86_64::{
    __m512, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_max_ps, _mm512_set1_ps, _mm512_setzero_ps,
    _mm512_storeu_ps,
};

/// The filter count these kernels are written for: two 16-lane vectors.
pub(super) const FILTERS: usize = 32;
const LANES: usize = 16;
/// Output positions per forward tile: 2 x 10 sums, 2 weight vectors and a broadcast pixel fit in the 32
/// vector registers.
const POSITIONS: usize = 10;
/// Pixels of a kernel row per weight-gradient tile: 2 x 8 sums, as many as the first layer's 8x8 kernel
/// has per row.
const ROW_PIXELS: usize = 8;

/// Whether this layer runs on these kernels: 32 filters over channels-first images, on a CPU with AVX-512.
pub(super) fn applies(shape: &ConvShape, input_layout: ImageLayout) -> bool {
    shape.filters == FILTERS
        && input_layout == ImageLayout::ChannelsFirst
        && std::arch::is_x86_feature_detected!("avx512f")
}

/// Where each kernel row (channel c, row ky) of a patch starts, relative to the patch's top-left pixel.
fn kernel_rows(shape: &ConvShape) -> Vec<usize> {
    let ConvShape { channels, height, width, kernel, .. } = *shape;
    (0..channels).flat_map(|c| (0..kernel).map(move |ky| (c * height + ky) * width)).collect()
}

/// `relu(conv(x) + b)` of whole images (channels-first, one after another) into their channels-last
/// output rows `out`. `weights` is the (patch x 32) matrix, rows in (channel, ky, kx) order, with the
/// input's scale already multiplied in.
pub(super) fn forward(
    shape: &ConvShape,
    images: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let image_count = images.len() / shape.input_len();
    assert!(
        applies(shape, ImageLayout::ChannelsFirst)
            && images.len() == image_count * shape.input_len()
            && out.len() == image_count * shape.output_len()
            && weights.len() == shape.patch_len() * FILTERS
            && bias.len() == FILTERS,
        "frames::forward: operands do not fit {shape:?}"
    );
    // SAFETY: AVX-512F is present (`applies`), and the sizes checked above keep every read inside its
    // image and every write inside `out` (see `forward_tile`).
    unsafe { forward_avx512(shape, images, weights, bias, out) }
}

#[target_feature(enable = "avx512f")]
unsafe fn forward_avx512(
    shape: &ConvShape,
    images: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let ConvShape { width, kernel, stride, .. } = *shape;
    let (out_h, out_w) = shape.output_size().unwrap_or((0, 0));
    let rows = kernel_rows(shape);
    let bias =
        unsafe { [_mm512_loadu_ps(bias.as_ptr()), _mm512_loadu_ps(bias.as_ptr().add(LANES))] };
    let tile = Tile { rows: &rows, kernel, stride, weights: weights.as_ptr(), bias };
    for (image, image_out) in
        images.chunks_exact(shape.input_len()).zip(out.chunks_exact_mut(shape.output_len()))
    {
        for oy in 0..out_h {
            let mut ox = 0;
            while ox < out_w {
                let positions = (out_w - ox).min(POSITIONS);
                // SAFETY: the tile's positions are within this output row, so its patches are within the
                // image and its outputs within this image's output rows.
                unsafe {
                    let x = image.as_ptr().add(oy * stride * width + ox * stride);
                    let y = image_out.as_mut_ptr().add((oy * out_w + ox) * FILTERS);
                    match positions {
                        10 => tile.forward::<10>(x, y),
                        9 => tile.forward::<9>(x, y),
                        8 => tile.forward::<8>(x, y),
                        7 => tile.forward::<7>(x, y),
                        6 => tile.forward::<6>(x, y),
                        5 => tile.forward::<5>(x, y),
                        4 => tile.forward::<4>(x, y),
                        3 => tile.forward::<3>(x, y),
                        2 => tile.forward::<2>(x, y),
                        _ => tile.forward::<1>(x, y),
                    }
                }
                ox += positions;
            }
        }
    }
}

/// What every forward tile shares: the patch's kernel rows, the weights and the bias.
struct Tile<'a> {
    rows: &'a [usize],
    kernel: usize,
    stride: usize,
    weights: *const f32,
    bias: [__m512; 2],
}

impl Tile<'_> {
    /// `N` neighbouring positions of one output row: `x` is the first one's top-left pixel, `y` its 32
    /// outputs, the others' follow.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn forward<const N: usize>(&self, x: *const f32, y: *mut f32) {
        let mut sums = [self.bias; N];
        let mut weights = self.weights;
        for &row in self.rows {
            let x = unsafe { x.add(row) };
            for kx in 0..self.kernel {
                // SAFETY (all reads here): weight row (row, kx) of the patch x 32 matrix, and pixel kx of
                // this kernel row in each of the N patches.
                let (w0, w1) =
                    unsafe { (_mm512_loadu_ps(weights), _mm512_loadu_ps(weights.add(LANES))) };
                weights = unsafe { weights.add(FILTERS) };
                for (i, sum) in sums.iter_mut().enumerate() {
                    let pixel = _mm512_set1_ps(unsafe { *x.add(i * self.stride + kx) });
                    sum[0] = _mm512_fmadd_ps(pixel, w0, sum[0]);
                    sum[1] = _mm512_fmadd_ps(pixel, w1, sum[1]);
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (i, sum) in sums.iter().enumerate() {
            // SAFETY: position i's 32 outputs.
            unsafe {
                _mm512_storeu_ps(y.add(i * FILTERS), _mm512_max_ps(sum[0], zero));
                _mm512_storeu_ps(y.add(i * FILTERS + LANES), _mm512_max_ps(sum[1], zero));
            }
        }
    }
}

/// Adds the weight gradient of whole images, unscaled and transposed (patch x 32, rows in (channel, ky,
/// kx) order), to `dw_t`: each weight's pixel times the ReLU-masked output gradients `dz` (channels-last,
/// positions x 32 per image), summed over the positions.
pub(super) fn weight_gradient(shape: &ConvShape, images: &[f32], dz: &[f32], dw_t: &mut [f32]) {
    let image_count = images.len() / shape.input_len();
    assert!(
        applies(shape, ImageLayout::ChannelsFirst)
            && images.len() == image_count * shape.input_len()
            && dz.len() == image_count * shape.output_len()
            && dw_t.len() == shape.patch_len() * FILTERS,
        "frames::weight_gradient: operands do not fit {shape:?}"
    );
    // SAFETY: AVX-512F is present, and the sizes checked above keep every access in bounds (see
    // `weight_gradient_tile`).
    unsafe { weight_gradient_avx512(shape, images, dz, dw_t) }
}

#[target_feature(enable = "avx512f")]
unsafe fn weight_gradient_avx512(shape: &ConvShape, images: &[f32], dz: &[f32], dw_t: &mut [f32]) {
    let kernel = shape.kernel;
    let rows = kernel_rows(shape);
    for (image, image_dz) in
        images.chunks_exact(shape.input_len()).zip(dz.chunks_exact(shape.output_len()))
    {
        for (r, &row) in rows.iter().enumerate() {
            let mut kx = 0;
            while kx < kernel {
                let pixels = (kernel - kx).min(ROW_PIXELS);
                // SAFETY: pixels kx.. of kernel row `row` of every patch lie in the image; the tile's
                // weight rows (r, kx..) in dw_t.
                unsafe {
                    let x = image.as_ptr().add(row + kx);
                    let dw = dw_t.as_mut_ptr().add((r * kernel + kx) * FILTERS);
                    let dz = image_dz.as_ptr();
                    match pixels {
                        8 => weight_gradient_tile::<8>(shape, x, dz, dw),
                        7 => weight_gradient_tile::<7>(shape, x, dz, dw),
                        6 => weight_gradient_tile::<6>(shape, x, dz, dw),
                        5 => weight_gradient_tile::<5>(shape, x, dz, dw),
                        4 => weight_gradient_tile::<4>(shape, x, dz, dw),
                        3 => weight_gradient_tile::<3>(shape, x, dz, dw),
                        2 => weight_gradient_tile::<2>(shape, x, dz, dw),
                        _ => weight_gradient_tile::<1>(shape, x, dz, dw),
                    }
                }
                kx += pixels;
            }
        }
    }
}

/// `N` neighbouring pixels of one kernel row: `x` is the first one in the top-left patch, `dz` the
/// image's output gradients, `dw` the first of the N weight rows.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn weight_gradient_tile<const N: usize>(
    shape: &ConvShape,
    x: *const f32,
    dz: *const f32,
    dw: *mut f32,
) {
    let (out_h, out_w) = shape.output_size().unwrap_or((0, 0));
    let (stride, width) = (shape.stride, shape.width);
    // SAFETY (all accesses here): the N weight rows at dw, each position's pixels and 32 gradients.
    let mut sums = [[_mm512_setzero_ps(); 2]; N];
    for (t, sum) in sums.iter_mut().enumerate() {
        unsafe {
            *sum = [
                _mm512_loadu_ps(dw.add(t * FILTERS)),
                _mm512_loadu_ps(dw.add(t * FILTERS + LANES)),
            ];
        }
    }
    let mut dz = dz;
    for oy in 0..out_h {
        let mut x = unsafe { x.add(oy * stride * width) };
        for _ in 0..out_w {
            let (g0, g1) = unsafe { (_mm512_loadu_ps(dz), _mm512_loadu_ps(dz.add(LANES))) };
            for (t, sum) in sums.iter_mut().enumerate() {
                let pixel = _mm512_set1_ps(unsafe { *x.add(t) });
                sum[0] = _mm512_fmadd_ps(pixel, g0, sum[0]);
                sum[1] = _mm512_fmadd_ps(pixel, g1, sum[1]);
            }
            unsafe {
                dz = dz.add(FILTERS);
                x = x.add(stride);
            }
        }
    }
    for (t, sum) in sums.iter().enumerate() {
        unsafe {
            _mm512_storeu_ps(dw.add(t * FILTERS), sum[0]);
            _mm512_storeu_ps(dw.add(t * FILTERS + LANES), sum[1]);
        }
    }
}
