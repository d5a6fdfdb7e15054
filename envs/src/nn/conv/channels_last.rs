//! The layers after the first (64 filters over channels-last activations) as AVX-512 kernels that read
//! each patch in place, as [`super::frames`] does for the first layer: no patch matrix is written for the
//! forward pass or the weight gradient, and the input gradient is added straight onto the pixels instead
//! of going through a patch-gradient matrix and col2im.
//!
//! In a channels-last image a patch is `kernel` runs of `kernel x channels` adjacent values, one per
//! kernel row (a "span"); the patch rows here are in that order. The three kernels:
//! - forward: 6 output positions (anywhere, each with its own pointer) keep their 64 filter sums in
//!   4 x 6 registers while the kernel walks the patch, broadcasting each position's value against the
//!   weight row's 64 filters;
//! - weight gradient: 4 adjacent patch values of 64 filters (4 x 4 registers) summed over an image's
//!   positions, each position's 4 pixels times its 64 output gradients;
//! - input gradient: 6 positions x 64 adjacent values of a span (4 x 6 registers), summed over the 64
//!   filters (each position's output gradient broadcast against the filter's weights), then added onto
//!   those 64 pixels of each position's patch. Patches overlap when the stride is below the kernel; the
//!   adds go one position after another, so every overlap is summed.
//!
//! Only x86-64 CPUs with AVX-512 run these ([`applies`]); the others use the im2col path.

use super::{ConvShape, ImageLayout};
use std::arch::x86_64::{
    __m512, _mm512_add_ps, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_max_ps, _mm512_set1_ps,
    _mm512_setzero_ps, _mm512_storeu_ps,
};

/// The filter count these kernels are written for: four 16-lane vectors.
pub(super) const FILTERS: usize = 64;
const LANES: usize = 16;
/// Output positions per forward and input-gradient tile: 4 x 6 sums, 4 weight vectors and a broadcast
/// value fit in the 32 vector registers.
const POSITIONS: usize = 6;
/// Patch values per weight-gradient tile (4 x 4 sums).
const PATCH_VALUES: usize = 4;
/// Patch values per input-gradient tile: four vectors.
const SPAN_VALUES: usize = 4 * LANES;

/// Whether this layer runs on these kernels: 64 filters over channels-last images whose kernel rows are
/// whole multiples of 64 values, on a CPU with AVX-512.
pub(super) fn applies(shape: &ConvShape, input_layout: ImageLayout) -> bool {
    shape.filters == FILTERS
        && input_layout == ImageLayout::ChannelsLast
        && (shape.kernel * shape.channels).is_multiple_of(SPAN_VALUES)
        && std::arch::is_x86_feature_detected!("avx512f")
}

/// The geometry the kernels walk: where each kernel row of a patch starts relative to its top-left value,
/// and where each output position's patch starts in its image.
struct Walk {
    spans: Vec<usize>,
    span_len: usize,
    patches: Vec<usize>,
}

impl Walk {
    fn new(shape: &ConvShape) -> Walk {
        let ConvShape { channels, width, kernel, stride, .. } = *shape;
        let (out_h, out_w) = shape.output_size().unwrap_or((0, 0));
        Walk {
            spans: (0..kernel).map(|ky| ky * width * channels).collect(),
            span_len: kernel * channels,
            patches: (0..out_h * out_w)
                .map(|p| ((p / out_w * stride) * width + p % out_w * stride) * channels)
                .collect(),
        }
    }

    /// Where position `r`'s patch starts, positions counted over all images one after another.
    fn patch(&self, image_len: usize, r: usize) -> usize {
        let positions = self.patches.len();
        r / positions * image_len + self.patches[r % positions]
    }
}

fn check(shape: &ConvShape, what: &str, fits: bool) {
    assert!(
        applies(shape, ImageLayout::ChannelsLast) && fits,
        "channels_last::{what}: operands do not fit {shape:?}"
    );
}

/// `relu(conv(x) + b)` of whole channels-last images into their channels-last output rows. `weights` is
/// the (patch x 64) matrix in the patch rows' order, the input scale multiplied in.
pub(super) fn forward(
    shape: &ConvShape,
    images: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let count = images.len() / shape.input_len();
    check(
        shape,
        "forward",
        images.len() == count * shape.input_len()
            && out.len() == count * shape.output_len()
            && weights.len() == shape.patch_len() * FILTERS
            && bias.len() == FILTERS,
    );
    // SAFETY: AVX-512F is present, and the sizes checked above keep every patch inside its image and
    // every output row inside `out`.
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
    let walk = Walk::new(shape);
    let rows = out.len() / FILTERS;
    let bias: [__m512; 4] =
        std::array::from_fn(|v| unsafe { _mm512_loadu_ps(bias.as_ptr().add(v * LANES)) });
    let mut r = 0;
    while r < rows {
        let n = (rows - r).min(POSITIONS);
        // Positions past the last repeat it (unused), so every pointer is one into the images.
        let patch = |i: usize| unsafe {
            images.as_ptr().add(walk.patch(shape.input_len(), r + i.min(n - 1)))
        };
        let patches: [*const f32; POSITIONS] = std::array::from_fn(patch);
        // SAFETY: positions r..r + n exist; their patches lie in their images, their outputs in `out`.
        unsafe {
            let y = out.as_mut_ptr().add(r * FILTERS);
            match n {
                6 => forward_tile::<6>(&walk, &patches, weights.as_ptr(), bias, y),
                5 => forward_tile::<5>(&walk, &patches, weights.as_ptr(), bias, y),
                4 => forward_tile::<4>(&walk, &patches, weights.as_ptr(), bias, y),
                3 => forward_tile::<3>(&walk, &patches, weights.as_ptr(), bias, y),
                2 => forward_tile::<2>(&walk, &patches, weights.as_ptr(), bias, y),
                _ => forward_tile::<1>(&walk, &patches, weights.as_ptr(), bias, y),
            }
        }
        r += n;
    }
}

/// `N` output positions whose patches start at `patches`; their 64 outputs each go to `y` onwards.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn forward_tile<const N: usize>(
    walk: &Walk,
    patches: &[*const f32; POSITIONS],
    weights: *const f32,
    bias: [__m512; 4],
    y: *mut f32,
) {
    let mut sums = [bias; N];
    let mut w = weights;
    for &span in &walk.spans {
        for j in span..span + walk.span_len {
            // SAFETY (all accesses here): weight row (span, j), value j of each patch, the outputs.
            let weight: [__m512; 4] =
                std::array::from_fn(|v| unsafe { _mm512_loadu_ps(w.add(v * LANES)) });
            w = unsafe { w.add(FILTERS) };
            for (i, sum) in sums.iter_mut().enumerate() {
                let value = _mm512_set1_ps(unsafe { *patches[i].add(j) });
                for (s, &wv) in sum.iter_mut().zip(&weight) {
                    *s = _mm512_fmadd_ps(value, wv, *s);
                }
            }
        }
    }
    let zero = _mm512_setzero_ps();
    for (i, sum) in sums.iter().enumerate() {
        for (v, &s) in sum.iter().enumerate() {
            unsafe { _mm512_storeu_ps(y.add(i * FILTERS + v * LANES), _mm512_max_ps(s, zero)) };
        }
    }
}

/// Adds the unscaled, transposed weight gradient (patch x 64, the patch rows' order) of whole images
/// to `dw_t`: each patch value times the positions' ReLU-masked output gradients `dz`, summed.
pub(super) fn weight_gradient(shape: &ConvShape, images: &[f32], dz: &[f32], dw_t: &mut [f32]) {
    let count = images.len() / shape.input_len();
    check(
        shape,
        "weight_gradient",
        images.len() == count * shape.input_len()
            && dz.len() == count * shape.output_len()
            && dw_t.len() == shape.patch_len() * FILTERS,
    );
    // SAFETY: AVX-512F is present; the sizes checked above keep every access in bounds.
    unsafe { weight_gradient_avx512(shape, images, dz, dw_t) }
}

#[target_feature(enable = "avx512f")]
unsafe fn weight_gradient_avx512(shape: &ConvShape, images: &[f32], dz: &[f32], dw_t: &mut [f32]) {
    let walk = Walk::new(shape);
    // One image at a time, so that its output gradients stay in the L1 cache across the patch.
    for (image, image_dz) in
        images.chunks_exact(shape.input_len()).zip(dz.chunks_exact(shape.output_len()))
    {
        let mut p = 0;
        for &span in &walk.spans {
            for j in (span..span + walk.span_len).step_by(PATCH_VALUES) {
                // SAFETY: values j..j + 4 of every patch of this image, weight rows p..p + 4.
                unsafe {
                    weight_gradient_tile(
                        &walk,
                        image.as_ptr().add(j),
                        image_dz,
                        dw_t.as_mut_ptr().add(p * FILTERS),
                    );
                }
                p += PATCH_VALUES;
            }
        }
    }
}

/// Four adjacent patch values (`x`, the first in the top-left patch) of 64 filters, over one image.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn weight_gradient_tile(walk: &Walk, x: *const f32, dz: &[f32], dw: *mut f32) {
    // SAFETY (all accesses here): the 4 weight rows at dw, each position's 4 values and 64 gradients.
    let mut sums: [[__m512; 4]; PATCH_VALUES] = std::array::from_fn(|t| {
        std::array::from_fn(|v| unsafe { _mm512_loadu_ps(dw.add(t * FILTERS + v * LANES)) })
    });
    for (&patch, g) in walk.patches.iter().zip(dz.chunks_exact(FILTERS)) {
        let gradient: [__m512; 4] =
            std::array::from_fn(|v| unsafe { _mm512_loadu_ps(g.as_ptr().add(v * LANES)) });
        let x = unsafe { x.add(patch) };
        for (t, sum) in sums.iter_mut().enumerate() {
            let value = _mm512_set1_ps(unsafe { *x.add(t) });
            for (s, &gv) in sum.iter_mut().zip(&gradient) {
                *s = _mm512_fmadd_ps(value, gv, *s);
            }
        }
    }
    for (t, sum) in sums.iter().enumerate() {
        for (v, &s) in sum.iter().enumerate() {
            unsafe { _mm512_storeu_ps(dw.add(t * FILTERS + v * LANES), s) };
        }
    }
}

/// Adds the input gradient of whole images to `dimages`: each position's output gradient `dz` times the
/// (64 x patch) weight matrix `weights` (the patch rows' order, the input scale multiplied in), onto the
/// pixels of its patch.
pub(super) fn input_gradient(shape: &ConvShape, dz: &[f32], weights: &[f32], dimages: &mut [f32]) {
    let count = dimages.len() / shape.input_len();
    check(
        shape,
        "input_gradient",
        dimages.len() == count * shape.input_len()
            && dz.len() == count * shape.output_len()
            && weights.len() == shape.patch_len() * FILTERS,
    );
    // SAFETY: AVX-512F is present; the sizes checked above keep every access in bounds.
    unsafe { input_gradient_avx512(shape, dz, weights, dimages) }
}

#[target_feature(enable = "avx512f")]
unsafe fn input_gradient_avx512(
    shape: &ConvShape,
    dz: &[f32],
    weights: &[f32],
    dimages: &mut [f32],
) {
    let walk = Walk::new(shape);
    let (rows, patch_len) = (dz.len() / FILTERS, shape.patch_len());
    let mut r = 0;
    while r < rows {
        let n = (rows - r).min(POSITIONS);
        let base = dimages.as_mut_ptr();
        let patch = |i: usize| unsafe { base.add(walk.patch(shape.input_len(), r + i.min(n - 1))) };
        let patches: [*mut f32; POSITIONS] = std::array::from_fn(patch);
        let mut p = 0;
        for &span in &walk.spans {
            for j in (span..span + walk.span_len).step_by(SPAN_VALUES) {
                // SAFETY: positions r..r + n exist; values j..j + 64 of their patches lie in their
                // images; weight columns p..p + 64 in `weights`.
                unsafe {
                    let g = dz.as_ptr().add(r * FILTERS);
                    let w = weights.as_ptr().add(p);
                    match n {
                        6 => input_gradient_tile::<6>(g, w, patch_len, &patches, j),
                        5 => input_gradient_tile::<5>(g, w, patch_len, &patches, j),
                        4 => input_gradient_tile::<4>(g, w, patch_len, &patches, j),
                        3 => input_gradient_tile::<3>(g, w, patch_len, &patches, j),
                        2 => input_gradient_tile::<2>(g, w, patch_len, &patches, j),
                        _ => input_gradient_tile::<1>(g, w, patch_len, &patches, j),
                    }
                }
                p += SPAN_VALUES;
            }
        }
        r += n;
    }
}

/// `N` positions (output gradients from `dz`, 64 each) times 64 weight columns (from `w`, rows
/// `patch_len` apart), added onto values `j..j + 64` of each position's patch.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn input_gradient_tile<const N: usize>(
    dz: *const f32,
    w: *const f32,
    patch_len: usize,
    patches: &[*mut f32; POSITIONS],
    j: usize,
) {
    // SAFETY (all accesses here): the N positions' gradients, the 64 x 64 block of weights, the patches.
    let mut sums = [[_mm512_setzero_ps(); 4]; N];
    for f in 0..FILTERS {
        let weight: [__m512; 4] =
            std::array::from_fn(|v| unsafe { _mm512_loadu_ps(w.add(f * patch_len + v * LANES)) });
        for (i, sum) in sums.iter_mut().enumerate() {
            let g = _mm512_set1_ps(unsafe { *dz.add(i * FILTERS + f) });
            for (s, &wv) in sum.iter_mut().zip(&weight) {
                *s = _mm512_fmadd_ps(g, wv, *s);
            }
        }
    }
    for (i, sum) in sums.iter().enumerate() {
        for (v, &s) in sum.iter().enumerate() {
            unsafe {
                let to = patches[i].add(j + v * LANES);
                _mm512_storeu_ps(to, _mm512_add_ps(_mm512_loadu_ps(to), s));
            }
        }
    }
}
