//! A convolution layer (no padding, equal strides) with its bias and ReLU as one candle custom op, forward
//! and backward written against gemm: the Nature CNN's three layers, for ppo's and dqn's Atari torsos.
//!
//! candle's CPU conv2d, and its backward pass above all, made an Atari PPO update ~26x slower than
//! PyTorch's. Here each layer is im2col + one gemm per chunk of images: the patches under every output
//! position become the rows of a matrix (`cols`, one row per position, one column per weight of a filter),
//! and `y = relu(scale * cols W^T + b)`. The backward pass recomputes the patches rather than keeping a
//! ~100 MB matrix per layer alive between the passes: `dW = scale * dz^T cols` (computed as its transpose,
//! the orientation gemm runs fastest here), `db = column sums of dz`
//! and, only where the input tracks a gradient (not for the frames themselves), `dx = col2im(scale * dz W)`,
//! with `dz` the output gradient masked by the ReLU.
//!
//! On x86-64 CPUs with AVX-512 the Nature CNN's layers skip the patch matrix: [`frames`] (the first
//! layer: 32 filters over channels-first frames) and [`channels_last`] (64 filters over channels-last
//! activations) read each patch where it lies in the image, keeping a tile of sums in registers, and
//! add the input gradient straight onto the pixels. The same products, summed in another order: they
//! agree with the im2col path (which other shapes and CPUs take) to rounding.
//!
//! Activations are channels-last (each position's channels adjacent), so a patch row is `kernel` contiguous
//! copies of `kernel x channels` values; the first layer reads the env's channels-first frames (`f32`
//! values, or the rollout's `u8` pixels, widened a frame stack at a time), and `scale` folds the frames'
//! /255 into the gemm. Weights keep PyTorch's (filters, channels, kernel, kernel) layout
//! (checkpoints, orthogonal init); each call reorders them (tens of thousands of values) into the patch
//! rows' order, transposed. The last layer can hand its output on channels-first, the order in which the
//! linear layer after it expects PyTorch's flattened images. A batch's images split into two halves, each
//! on its own thread when the update has two; the split and the chunks do not depend on the thread count,
//! so one thread gives the same bits as two.
//!
//! [`ConvStack`] chains such layers into one op for training: a few images at a time through every layer,
//! so that what passes between the layers (outputs forward, input gradients backward) stays in the cache.

use super::{f32_slice, on_two_threads, update_has_two_threads, with_f32};
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Storage, Tensor};

#[cfg(target_arch = "x86_64")]
mod channels_last;
#[cfg(target_arch = "x86_64")]
mod frames;
mod stack;

pub use stack::ConvStack;

/// How an image's values are ordered: (channels, height, width), as envs give frames, or (height, width,
/// channels), as the layers here pass activations on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageLayout {
    ChannelsFirst,
    ChannelsLast,
}

/// The geometry of one convolution: its input image and its filters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub filters: usize,
    pub kernel: usize,
    pub stride: usize,
}

impl ConvShape {
    /// Output rows and columns, or an error when the image is smaller than the kernel.
    pub fn output_size(&self) -> candle_core::Result<(usize, usize)> {
        if self.height < self.kernel || self.width < self.kernel || self.stride == 0 {
            candle_core::bail!(
                "a {k}x{k} convolution with stride {s} does not fit an image of {h}x{w}",
                k = self.kernel,
                s = self.stride,
                h = self.height,
                w = self.width
            );
        }
        Ok((
            (self.height - self.kernel) / self.stride + 1,
            (self.width - self.kernel) / self.stride + 1,
        ))
    }

    /// Values of one input image.
    pub fn input_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Values of one output image (channels-last).
    pub fn output_len(&self) -> usize {
        let (rows, cols) = self.output_size().unwrap_or((0, 0));
        rows * cols * self.filters
    }

    /// Weights of one filter: the columns of a patch row.
    fn patch_len(&self) -> usize {
        self.channels * self.kernel * self.kernel
    }

    fn positions(&self) -> usize {
        let (rows, cols) = self.output_size().unwrap_or((0, 0));
        rows * cols
    }

    /// Images per gemm: as many as keep a chunk's patch matrix near 1 MB, the size of a core's L2 cache
    /// here, so im2col's writes are still cached when gemm reads them (BENCHMARKS.md, "Atari PPO training
    /// speed").
    fn chunk_images(&self) -> usize {
        const CHUNK_VALUES: usize = 1 << 18;
        (CHUNK_VALUES / (self.positions() * self.patch_len()).max(1)).max(1)
    }
}

/// `relu(scale * conv(x, W) + b)` for rows of flat images in `input_layout`, rows in `output_layout` out.
#[derive(Clone, Copy, Debug)]
pub struct ConvRelu {
    pub shape: ConvShape,
    pub input_layout: ImageLayout,
    /// Multiplies the input (1/255 for raw frames).
    pub input_scale: f32,
    /// Channels-last to feed another of these layers; channels-first for the last one, whose output a
    /// linear layer reads in PyTorch's flatten order (transposed here, in a plain loop over a few thousand
    /// values an image, where candle's strided copy took 3% of an acting pass).
    pub output_layout: ImageLayout,
}

/// A batch of flat input images: `f32` values, or raw frames of `u8` pixels (Atari's), which the first
/// layer reads at a quarter of the memory traffic and widens to `f32` a few images at a time, in a buffer
/// small enough to stay in the core's cache (BENCHMARKS.md, "Atari PPO training speed", run 17).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Images<'a> {
    Floats(&'a [f32]),
    Pixels(&'a [u8]),
}

impl<'a> Images<'a> {
    fn len(&self) -> usize {
        match self {
            Images::Floats(values) => values.len(),
            Images::Pixels(pixels) => pixels.len(),
        }
    }

    fn split_at(&self, at: usize) -> (Images<'a>, Images<'a>) {
        match *self {
            Images::Floats(values) => {
                let (first, second) = values.split_at(at);
                (Images::Floats(first), Images::Floats(second))
            }
            Images::Pixels(pixels) => {
                let (first, second) = pixels.split_at(at);
                (Images::Pixels(first), Images::Pixels(second))
            }
        }
    }
}

/// Images per widened group of pixels: one at a time where the patches are read in place (a 4x84x84
/// frame stack is 113 KB as `f32`), a gemm chunk's worth on the im2col path.
fn pixel_group(layer: &ConvRelu) -> usize {
    match layer.reads_patches_in_place() {
        true => 1,
        false => layer.shape.chunk_images(),
    }
}

/// `out = pixels as f32`. AVX-512 where the CPU has it: the compiler's baseline (SSE2) takes 4x as many
/// instructions for the widening.
fn widen(pixels: &[u8], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        #[target_feature(enable = "avx512f")]
        unsafe fn widen_avx512(pixels: &[u8], out: &mut [f32]) {
            out.iter_mut().zip(pixels).for_each(|(o, &p)| *o = f32::from(p));
        }
        // SAFETY: AVX-512F is present.
        return unsafe { widen_avx512(pixels, out) };
    }
    out.iter_mut().zip(pixels).for_each(|(o, &p)| *o = f32::from(p));
}

/// Runs `f` on `images` as `f32` values: floats as they are, in one call; pixels widened `group` images
/// at a time into this thread's scratch buffer, with the index of each group's first image.
fn as_floats(images: Images<'_>, image_len: usize, group: usize, mut f: impl FnMut(usize, &[f32])) {
    match images {
        Images::Floats(values) => f(0, values),
        Images::Pixels(pixels) => {
            let mut widened = scratch(2, group * image_len);
            for (index, group_pixels) in pixels.chunks(group * image_len).enumerate() {
                let widened = &mut widened[..group_pixels.len()];
                widen(group_pixels, widened);
                f(index * group, widened);
            }
            give_back(2, widened);
        }
    }
}

impl ConvRelu {
    /// Each filter's weights (a row of PyTorch's (filters, channels x kernel x kernel) matrix) in the patch
    /// rows' order: as they are for a channels-first input; for a channels-last one, whose patch rows run
    /// over (ky, kx, channel), each filter's (channels, kernel x kernel) block transposed.
    fn filters_in_patch_order(&self, w: &[f32]) -> Vec<f32> {
        let ConvShape { channels, kernel, .. } = self.shape;
        match self.input_layout {
            ImageLayout::ChannelsFirst => w.to_vec(),
            ImageLayout::ChannelsLast => {
                let patch = self.shape.patch_len();
                let mut rows = vec![0.0; w.len()];
                for (filter, row) in w.chunks_exact(patch).zip(rows.chunks_exact_mut(patch)) {
                    super::transpose_into(filter, (channels, kernel * kernel), row);
                }
                rows
            }
        }
    }

    /// The weights as a (patch, filters) matrix, its rows in the patch rows' order. Transposed, so that
    /// gemm (which computes the forward pass as `out^T = W cols^T`) and the in-place kernels find each
    /// patch value's filters adjacent, and gemm does not repack the weights per call (BENCHMARKS.md,
    /// "Atari PPO training speed", run 4). Made with tiled transposes: a scattered copy per weight was 4-5%
    /// of an acting pass.
    fn weight_matrix(&self, w: &[f32]) -> Vec<f32> {
        let rows = self.filters_in_patch_order(w);
        let mut matrix = vec![0.0; w.len()];
        super::transpose_into(&rows, (self.shape.filters, self.shape.patch_len()), &mut matrix);
        matrix
    }

    /// A transposed weight gradient (patch x filters, the patch rows' order) in PyTorch's layout: the
    /// steps of [`Self::weight_matrix`] undone.
    fn weight_gradient(&self, dw_t: &[f32]) -> Vec<f32> {
        let ConvShape { channels, kernel, filters, .. } = self.shape;
        let patch = self.shape.patch_len();
        let mut rows = vec![0.0; dw_t.len()];
        super::transpose_into(dw_t, (patch, filters), &mut rows);
        match self.input_layout {
            ImageLayout::ChannelsFirst => rows,
            ImageLayout::ChannelsLast => {
                let mut dw = vec![0.0; dw_t.len()];
                for (row, filter) in rows.chunks_exact(patch).zip(dw.chunks_exact_mut(patch)) {
                    super::transpose_into(row, (kernel * kernel, channels), filter);
                }
                dw
            }
        }
    }

    /// The patch rows of `images` (whole images, one after another) into `cols`.
    fn im2col(&self, images: &[f32], cols: &mut [f32]) {
        let ConvShape { channels, height, width, kernel, stride, .. } = self.shape;
        let (out_h, out_w) = self.shape.output_size().unwrap_or((0, 0));
        let patch = self.shape.patch_len();
        let per_image = out_h * out_w * patch;
        for (image, image_cols) in
            images.chunks_exact(self.shape.input_len()).zip(cols.chunks_exact_mut(per_image))
        {
            match self.input_layout {
                ImageLayout::ChannelsFirst => {
                    // Row by input row: one kernel-wide window of it per output column.
                    for oy in 0..out_h {
                        let out_row = &mut image_cols[oy * out_w * patch..][..out_w * patch];
                        for c in 0..channels {
                            for ky in 0..kernel {
                                let from = (c * height + oy * stride + ky) * width;
                                let input_row = &image[from..from + width];
                                let column = (c * kernel + ky) * kernel;
                                for (ox, row) in out_row.chunks_exact_mut(patch).enumerate() {
                                    copy_span(
                                        &mut row[column..column + kernel],
                                        &input_row[ox * stride..ox * stride + kernel],
                                    );
                                }
                            }
                        }
                    }
                }
                ImageLayout::ChannelsLast => {
                    let span = kernel * channels;
                    for (position, row) in image_cols.chunks_exact_mut(patch).enumerate() {
                        let (y, x) = (position / out_w * stride, position % out_w * stride);
                        for ky in 0..kernel {
                            let from = ((y + ky) * width + x) * channels;
                            row[ky * span..][..span].copy_from_slice(&image[from..from + span]);
                        }
                    }
                }
            }
        }
    }

    /// Adds the patch-row gradients `dcols` back onto the pixels they were read from (the transpose of
    /// [`Self::im2col`]).
    fn col2im(&self, dcols: &[f32], dimages: &mut [f32]) {
        let ConvShape { channels, height, width, kernel, stride, .. } = self.shape;
        let (out_h, out_w) = self.shape.output_size().unwrap_or((0, 0));
        let patch = self.shape.patch_len();
        let per_image = out_h * out_w * patch;
        for (dimage, image_dcols) in
            dimages.chunks_exact_mut(self.shape.input_len()).zip(dcols.chunks_exact(per_image))
        {
            for (position, row) in image_dcols.chunks_exact(patch).enumerate() {
                let (y, x) = (position / out_w * stride, position % out_w * stride);
                let add = |to: &mut [f32], from: &[f32]| {
                    to.iter_mut().zip(from).for_each(|(t, f)| *t += f)
                };
                match self.input_layout {
                    ImageLayout::ChannelsFirst => {
                        for c in 0..channels {
                            for ky in 0..kernel {
                                let to = (c * height + y + ky) * width + x;
                                add(
                                    &mut dimage[to..to + kernel],
                                    &row[(c * kernel + ky) * kernel..][..kernel],
                                );
                            }
                        }
                    }
                    ImageLayout::ChannelsLast => {
                        let span = kernel * channels;
                        for ky in 0..kernel {
                            let to = ((y + ky) * width + x) * channels;
                            add(&mut dimage[to..to + span], &row[ky * span..][..span]);
                        }
                    }
                }
            }
        }
    }

    /// Whether this layer reads its patches in place, with the kernels of [`frames`] (the first layer) or
    /// [`channels_last`] (the others), rather than through im2col and gemm.
    fn reads_patches_in_place(&self) -> bool {
        #[cfg(target_arch = "x86_64")]
        return frames::applies(&self.shape, self.input_layout)
            || channels_last::applies(&self.shape, self.input_layout);
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    /// The weights as a (filters x patch) matrix, its columns in the patch rows' order, times the input
    /// scale: what the in-place input gradient multiplies the output gradients by.
    fn weight_rows(&self, w: &[f32]) -> Vec<f32> {
        let mut rows = self.filters_in_patch_order(w);
        rows.iter_mut().for_each(|v| *v *= self.input_scale);
        rows
    }

    /// The weights the forward pass multiplies by: [`Self::weight_matrix`], times the input scale when the
    /// patches are read in place (gemm applies the scale itself).
    fn forward_weights(&self, w: &[f32]) -> Vec<f32> {
        let mut matrix = self.weight_matrix(w);
        if self.reads_patches_in_place() {
            matrix.iter_mut().for_each(|v| *v *= self.input_scale);
        }
        matrix
    }

    /// The weight rows the in-place input gradient reads (it reads the weights by rows, not transposed),
    /// where this layer computes its input gradient on those kernels.
    fn input_gradient_rows(&self, w: &[f32], input_gradient: bool) -> Option<Vec<f32>> {
        (input_gradient
            && self.reads_patches_in_place()
            && self.input_layout == ImageLayout::ChannelsLast)
            .then(|| self.weight_rows(w))
    }

    /// The output gradient `dy` through the ReLU (zero where the output `y` is), channels-last.
    fn masked_output_gradient(&self, y: &[f32], dy: &[f32]) -> Vec<f32> {
        let dz: Vec<f32> = y.iter().zip(dy).map(|(&y, &g)| relu_gradient(y, g)).collect();
        match self.output_layout {
            ImageLayout::ChannelsLast => dz,
            ImageLayout::ChannelsFirst => {
                transposed(&dz, self.shape.filters, self.shape.positions())
            }
        }
    }

    /// The forward pass of whole images into their output rows, chunk by chunk. `weights` is the
    /// transposed matrix of [`Self::weight_matrix`], times the input scale when the patches are read in
    /// place.
    fn forward_images(&self, images: &[f32], weights: &[f32], bias: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if self.reads_patches_in_place() {
            return match self.input_layout {
                ImageLayout::ChannelsFirst => {
                    frames::forward(&self.shape, images, weights, bias, out)
                }
                ImageLayout::ChannelsLast => {
                    channels_last::forward(&self.shape, images, weights, bias, out)
                }
            };
        }
        let filters = self.shape.filters;
        let patch = self.shape.patch_len();
        let chunk = self.shape.chunk_images();
        let positions = self.shape.positions();
        let mut cols = scratch(0, chunk * positions * patch);
        for (chunk_images, chunk_out) in images
            .chunks(chunk * self.shape.input_len())
            .zip(out.chunks_mut(chunk * self.shape.output_len()))
        {
            let rows = chunk_out.len() / filters;
            let cols = &mut cols[..rows * patch];
            self.im2col(chunk_images, cols);
            // out (rows x filters) = scale * cols (rows x patch) W^T (patch x filters)
            super::matmul_scaled(
                (rows, filters, patch),
                chunk_out,
                false,
                self.input_scale,
                cols,
                (patch as isize, 1),
                weights,
                (filters as isize, 1),
            );
            // The bias and the ReLU in one pass, while the chunk's outputs are still cached.
            for row in chunk_out.chunks_exact_mut(filters) {
                row.iter_mut().zip(bias).for_each(|(v, b)| *v = (*v + b).max(0.0));
            }
        }
        give_back(0, cols);
    }

    /// The backward pass over whole images: adds their transposed weight gradient (patch x filters),
    /// not yet multiplied by the input scale, to `dw_t` and their bias gradient to `db`, and writes their input gradients to `dimages` when it is
    /// given. `dz` is the ReLU-masked output gradient.
    fn backward_images(
        &self,
        images: &[f32],
        (weights, weight_rows): (&[f32], Option<&[f32]>),
        dz: &[f32],
        (dw_t, db): (&mut [f32], &mut [f32]),
        mut dimages: Option<&mut [f32]>,
    ) {
        let filters = self.shape.filters;
        let patch = self.shape.patch_len();
        // In place: the first layer has no input gradient kernel (its input is the frames).
        #[cfg(target_arch = "x86_64")]
        if self.reads_patches_in_place()
            && (dimages.is_none() || self.input_layout == ImageLayout::ChannelsLast)
        {
            for row in dz.chunks_exact(filters) {
                db.iter_mut().zip(row).for_each(|(sum, g)| *sum += g);
            }
            match self.input_layout {
                ImageLayout::ChannelsFirst => {
                    frames::weight_gradient(&self.shape, images, dz, dw_t)
                }
                ImageLayout::ChannelsLast => {
                    channels_last::weight_gradient(&self.shape, images, dz, dw_t)
                }
            }
            if let (Some(dimages), Some(rows)) = (dimages, weight_rows) {
                channels_last::input_gradient(&self.shape, dz, rows, dimages);
            }
            return;
        }
        let chunk = self.shape.chunk_images();
        let positions = self.shape.positions();
        let mut cols = scratch(0, chunk * positions * patch);
        let mut dcols = scratch(1, if dimages.is_some() { chunk * positions * patch } else { 0 });
        for (index, (chunk_images, chunk_dz)) in images
            .chunks(chunk * self.shape.input_len())
            .zip(dz.chunks(chunk * self.shape.output_len()))
            .enumerate()
        {
            let rows = chunk_dz.len() / filters;
            for row in chunk_dz.chunks_exact(filters) {
                db.iter_mut().zip(row).for_each(|(sum, g)| *sum += g);
            }
            let cols = &mut cols[..rows * patch];
            self.im2col(chunk_images, cols);
            // dW^T (patch x filters) += cols^T (patch x rows) dz (rows x filters): gemm runs this
            // orientation 1.3-2x faster than dW (filters x patch) itself (tall, narrow outputs suit it).
            super::matmul_scaled(
                (patch, filters, rows),
                dw_t,
                true,
                1.0,
                cols,
                (1, patch as isize),
                chunk_dz,
                (filters as isize, 1),
            );
            if let Some(dimages) = dimages.as_deref_mut() {
                let dcols = &mut dcols[..rows * patch];
                // dcols (rows x patch) = scale * dz (rows x filters) W (filters x patch)
                super::matmul_scaled(
                    (rows, patch, filters),
                    dcols,
                    false,
                    self.input_scale,
                    chunk_dz,
                    (filters as isize, 1),
                    weights,
                    (1, filters as isize),
                );
                let per_chunk = chunk * self.shape.input_len();
                let start = index * per_chunk;
                let dchunk = &mut dimages[start..start + chunk_images.len()];
                self.col2im(dcols, dchunk);
            }
        }
        give_back(0, cols);
        give_back(1, dcols);
    }
}

thread_local! {
    /// Each thread's patch matrices (index 0), their gradients (1) and widened pixels (2), kept between calls: allocating and
    /// freeing megabytes per layer cost page faults and, with two threads, a TLB shootdown per free.
    static SCRATCH: [std::cell::Cell<Vec<f32>>; 3] = const { [std::cell::Cell::new(Vec::new()), std::cell::Cell::new(Vec::new()), std::cell::Cell::new(Vec::new())] };
}

/// This thread's scratch buffer `which`, at least `len` values long (contents unspecified).
fn scratch(which: usize, len: usize) -> Vec<f32> {
    let mut buffer = SCRATCH.with(|s| s[which].take());
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    buffer
}

/// Returns a buffer from [`scratch`] for the next call.
fn give_back(which: usize, buffer: Vec<f32>) {
    SCRATCH.with(|s| s[which].set(buffer));
}

/// Copies `from` onto `to`. A channels-first patch row is many copies of one kernel row (8 values in the
/// first layer): at the Nature CNN's widths a fixed-size copy the compiler turns into one vector move,
/// rather than a `memcpy` call each (those were 15% of an update).
#[inline(always)]
fn copy_span(to: &mut [f32], from: &[f32]) {
    fn fixed<const N: usize>(to: &mut [f32], from: &[f32]) {
        if let (Ok(to), Ok(from)) = (<&mut [f32; N]>::try_from(to), <&[f32; N]>::try_from(from)) {
            *to = *from;
        }
    }
    match to.len() {
        8 => fixed::<8>(to, from),
        4 => fixed::<4>(to, from),
        3 => fixed::<3>(to, from),
        _ => to.copy_from_slice(from),
    }
}

/// Each image of `values` (rows x columns, row-major) as columns x rows: channels-last to channels-first
/// with (positions, filters), and back with (filters, positions).
fn transposed(values: &[f32], rows: usize, columns: usize) -> Vec<f32> {
    let mut out = vec![0.0; values.len()];
    for (image, out) in
        values.chunks_exact(rows * columns).zip(out.chunks_exact_mut(rows * columns))
    {
        super::transpose_into(image, (rows, columns), out);
    }
    out
}

/// The contiguous values of an op's input images: `f32` values, or `u8` pixels.
fn images_of<'a>(op: &str, x: &'a CpuStorage, layout: &Layout) -> candle_core::Result<Images<'a>> {
    match (x, layout.contiguous_offsets()) {
        (CpuStorage::F32(values), Some((start, end))) => Ok(Images::Floats(&values[start..end])),
        (CpuStorage::U8(pixels), Some((start, end))) => Ok(Images::Pixels(&pixels[start..end])),
        _ => candle_core::bail!("{op}: needs contiguous f32 images or u8 pixels"),
    }
}

/// Runs `f` on a tensor's contiguous images ([`images_of`]), borrowed in place (copied only if not
/// contiguous).
fn with_images<R>(
    op: &str,
    tensor: &Tensor,
    f: impl FnOnce(Images<'_>) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let tensor = tensor.contiguous()?;
    let (storage, layout) = tensor.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(images_of(op, cpu, layout)?),
        _ => candle_core::bail!("{op} runs on the CPU only"),
    }
}

/// The gradient of a ReLU's input: the output's gradient `g` where the output `y` is positive, else 0.
#[inline(always)]
fn relu_gradient(y: f32, g: f32) -> f32 {
    if y > 0.0 {
        g
    } else {
        0.0
    }
}

/// Where a batch of `images` images splits into the two halves that may run on two threads.
fn halves(images: usize) -> usize {
    images.div_ceil(2)
}

/// `first` and `second`, on two threads when `parallel`, else one after the other on this one.
fn both<A: Send, B: Send>(
    parallel: bool,
    first: impl FnOnce() -> A + Send,
    second: impl FnOnce() -> B + Send,
) -> (A, B) {
    match parallel {
        true => on_two_threads(first, second),
        false => (first(), second()),
    }
}

impl ConvRelu {
    /// The forward pass of `images` flat images, on two threads when `parallel`.
    pub(crate) fn forward(
        &self,
        x: Images<'_>,
        weight: &[f32],
        bias: &[f32],
        parallel: bool,
    ) -> Vec<f32> {
        let (input_len, output_len) = (self.shape.input_len(), self.shape.output_len());
        let images = x.len() / input_len;
        let weights = self.forward_weights(weight);
        let mut y = vec![0.0; images * self.shape.output_len()];
        let split = halves(images);
        let (x_first, x_second) = x.split_at(split * self.shape.input_len());
        let (y_first, y_second) = y.split_at_mut(split * self.shape.output_len());
        let weights = &weights;
        let half = |x: Images<'_>, y: &mut [f32]| {
            as_floats(x, input_len, pixel_group(self), |first, x| {
                let y = &mut y[first * output_len..][..x.len() / input_len * output_len];
                self.forward_images(x, weights, bias, y)
            })
        };
        both(parallel && images > 1, || half(x_first, y_first), || half(x_second, y_second));
        match self.output_layout {
            ImageLayout::ChannelsLast => y,
            ImageLayout::ChannelsFirst => {
                transposed(&y, self.shape.positions(), self.shape.filters)
            }
        }
    }

    /// Input, weight and bias gradients (the input's only when `input_gradient`, which pixels never
    /// have), on two threads when `parallel`. `y` is the forward pass's output, `dy` its gradient.
    pub(crate) fn backward(
        &self,
        (x, weight, y, dy): (Images<'_>, &[f32], &[f32], &[f32]),
        input_gradient: bool,
        parallel: bool,
    ) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
        let (input_len, output_len) = (self.shape.input_len(), self.shape.output_len());
        let images = x.len() / input_len;
        let input_gradient = input_gradient && matches!(x, Images::Floats(_));
        let filters = self.shape.filters;
        let weights = self.weight_matrix(weight);
        let dz = self.masked_output_gradient(y, dy);
        let mut dx = input_gradient.then(|| vec![0.0; x.len()]);
        let split = halves(images);
        let (x_first, x_second) = x.split_at(split * self.shape.input_len());
        let (dz_first, dz_second) = dz.split_at(split * self.shape.output_len());
        let (dx_first, dx_second) = match dx.as_deref_mut() {
            Some(dx) => {
                let (first, second) = dx.split_at_mut(split * self.shape.input_len());
                (Some(first), Some(second))
            }
            None => (None, None),
        };
        let weight_rows = self.input_gradient_rows(weight, input_gradient);
        let weights = (weights.as_slice(), weight_rows.as_deref());
        let half = |x: Images<'_>, dz: &[f32], mut dx: Option<&mut [f32]>| {
            let (mut dw, mut db) = (vec![0.0; weights.0.len()], vec![0.0; filters]);
            as_floats(x, input_len, pixel_group(self), |first, x| {
                let group = x.len() / input_len;
                let dz = &dz[first * output_len..][..group * output_len];
                let dx = dx.as_deref_mut().map(|dx| &mut dx[first * input_len..][..x.len()]);
                self.backward_images(x, weights, dz, (&mut dw, &mut db), dx);
            });
            (dw, db)
        };
        let ((mut dw, mut db), (dw_second, db_second)) = both(
            parallel && images > 1,
            || half(x_first, dz_first, dx_first),
            || half(x_second, dz_second, dx_second),
        );
        // The input scale, left out of the sums, multiplies them once here.
        let scale = self.input_scale;
        dw.iter_mut().zip(&dw_second).for_each(|(a, b)| *a = scale * (*a + b));
        db.iter_mut().zip(&db_second).for_each(|(a, b)| *a += b);
        (dx, self.weight_gradient(&dw), db)
    }
}

impl CustomOp3 for ConvRelu {
    fn name(&self) -> &'static str {
        "conv-relu"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        w: &CpuStorage,
        wl: &Layout,
        b: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let ConvShape { channels, filters, kernel, .. } = self.shape;
        self.shape.output_size()?;
        let (images, values) = xl.shape().dims2()?;
        if values != self.shape.input_len()
            || wl.dims() != [filters, channels, kernel, kernel]
            || bl.shape().elem_count() != filters
        {
            candle_core::bail!(
                "{op}: x {:?}, W {:?}, b {:?} do not fit {:?}",
                xl.dims(),
                wl.dims(),
                bl.dims(),
                self.shape
            );
        }
        let (w, b) = (f32_slice(op, w, wl)?, f32_slice(op, b, bl)?);
        let y = self.forward(images_of(op, x, xl)?, w, b, update_has_two_threads());
        Ok((CpuStorage::F32(y), Shape::from((images, self.shape.output_len()))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = self.name();
        let (x_track, w_track) = (x.track_op(), w.track_op() || b.track_op());
        if !x_track && !w_track {
            return Ok((None, None, None));
        }
        let (dx, dw, db) = with_images(op, x, |x_data| {
            with_f32(op, w, |w_data| {
                with_f32(op, y, |y_data| {
                    with_f32(op, dy, |dy_data| {
                        Ok(self.backward(
                            (x_data, w_data, y_data, dy_data),
                            x_track,
                            update_has_two_threads(),
                        ))
                    })
                })
            })
        })?;
        let dx = dx.map(|dx| Tensor::from_vec(dx, x.shape(), x.device())).transpose()?;
        let (dw, db) = match w_track {
            true => (
                Some(Tensor::from_vec(dw, w.shape(), w.device())?),
                Some(Tensor::from_vec(db, b.shape(), b.device())?),
            ),
            false => (None, None),
        };
        Ok((dx, dw, db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testing::{close, values};
    use candle_core::{Device, Var};

    fn tensor(n: usize, scale: f32, phase: f32, shape: &[usize]) -> Tensor {
        let v: Vec<f32> = values(n, scale)
            .iter()
            .enumerate()
            .map(|(i, v)| v + (i as f32 * phase).sin() * scale)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// A layer's weights as a variable, in PyTorch's (filters, channels, kernel, kernel) layout.
    fn filter_weights(s: &ConvShape) -> Var {
        let shape = [s.filters, s.channels, s.kernel, s.kernel];
        Var::from_tensor(&tensor(s.filters * s.patch_len(), 0.05, 1.3, &shape)).unwrap()
    }

    /// Shapes with odd sizes, a stride that skips pixels, more than one chunk and unequal halves.
    fn cases() -> Vec<(ConvShape, usize)> {
        vec![
            (ConvShape { channels: 3, height: 11, width: 13, filters: 5, kernel: 3, stride: 2 }, 5),
            (ConvShape { channels: 4, height: 36, width: 36, filters: 8, kernel: 8, stride: 4 }, 3),
            (ConvShape { channels: 2, height: 7, width: 6, filters: 3, kernel: 2, stride: 1 }, 1),
            (ConvShape { channels: 6, height: 9, width: 9, filters: 4, kernel: 4, stride: 2 }, 2),
            // The first layer's kernels (32 filters): a short last tile of positions, and kernel rows
            // longer than one weight-gradient tile.
            (
                ConvShape { channels: 4, height: 36, width: 40, filters: 32, kernel: 8, stride: 4 },
                3,
            ),
            (
                ConvShape {
                    channels: 2,
                    height: 49,
                    width: 82,
                    filters: 32,
                    kernel: 10,
                    stride: 3,
                },
                2,
            ),
            // The later layers' kernels (64 filters over channels-last images): the Nature CNN's last
            // layer, and overlapping patches with a short last tile of positions.
            (ConvShape { channels: 64, height: 9, width: 9, filters: 64, kernel: 3, stride: 1 }, 2),
            (
                ConvShape {
                    channels: 32,
                    height: 12,
                    width: 10,
                    filters: 64,
                    kernel: 4,
                    stride: 2,
                },
                3,
            ),
        ]
    }

    /// candle's own ops: relu(conv2d(scale * x, W) + b), channels-last rows out.
    fn reference(x_nchw: &Tensor, w: &Tensor, b: &Tensor, s: &ConvShape, scale: f64) -> Tensor {
        let y = (x_nchw * scale).unwrap().conv2d(w, 0, s.stride, 1, 1).unwrap();
        let y = y.broadcast_add(&b.reshape((1, s.filters, 1, 1)).unwrap()).unwrap().relu().unwrap();
        let images = y.dim(0).unwrap();
        y.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap().reshape((images, ())).unwrap()
    }

    /// The op's forward pass and its three gradients match candle's conv2d and autograd in both input
    /// layouts, on two threads and on one.
    #[test]
    fn conv_relu_matches_candle_forward_and_backward() {
        for (s, images) in cases() {
            let (c, h, w) = (s.channels, s.height, s.width);
            let x_nchw =
                Var::from_tensor(&tensor(images * c * h * w, 0.11, 0.7, &[images, c, h, w]))
                    .unwrap();
            let weight = filter_weights(&s);
            let bias =
                Var::from_tensor(&tensor(s.filters, 0.02, 0.9, &[1, s.filters, 1, 1])).unwrap();
            let expected = reference(&x_nchw, &weight, &bias, &s, 0.5);
            let probe = tensor(expected.elem_count(), 0.3, 2.1, expected.dims());
            let expected_grads =
                (&expected * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(
                expected.flatten_all().unwrap().to_vec1::<f32>().unwrap().contains(&0.0),
                "the ReLU clips some outputs"
            );
            // Every input layout, and channels-first output (the last layer's) with either.
            let layouts = [
                (ImageLayout::ChannelsFirst, ImageLayout::ChannelsLast),
                (ImageLayout::ChannelsLast, ImageLayout::ChannelsLast),
                (ImageLayout::ChannelsFirst, ImageLayout::ChannelsFirst),
                (ImageLayout::ChannelsLast, ImageLayout::ChannelsFirst),
            ];
            // Channels-last rows as channels-first ones.
            let channels_first = |t: &Tensor| {
                let t = t.reshape((images, (), s.filters)).unwrap().transpose(1, 2).unwrap();
                t.contiguous().unwrap().reshape((images, ())).unwrap()
            };
            let (expected_first, probe_first) = (channels_first(&expected), channels_first(&probe));
            for (layout, output_layout) in layouts {
                let op =
                    ConvRelu { shape: s, input_layout: layout, input_scale: 0.5, output_layout };
                let (expected, probe) = match output_layout {
                    ImageLayout::ChannelsLast => (&expected, &probe),
                    ImageLayout::ChannelsFirst => (&expected_first, &probe_first),
                };
                let x = match layout {
                    ImageLayout::ChannelsFirst => x_nchw.as_tensor().reshape((images, ())).unwrap(),
                    ImageLayout::ChannelsLast => x_nchw
                        .permute((0, 2, 3, 1))
                        .unwrap()
                        .contiguous()
                        .unwrap()
                        .reshape((images, ()))
                        .unwrap(),
                };
                let y = x.apply_op3(weight.as_tensor(), bias.as_tensor(), op).unwrap();
                assert!(close(&y, expected, 1e-4), "{s:?} {layout:?} forward");
                let grads = (&y * probe).unwrap().sum_all().unwrap().backward().unwrap();
                let dx = grads.get(&x_nchw).unwrap();
                assert!(
                    close(dx, expected_grads.get(&x_nchw).unwrap(), 1e-4),
                    "{s:?} {layout:?} dx"
                );
                assert!(
                    close(grads.get(&weight).unwrap(), expected_grads.get(&weight).unwrap(), 1e-4),
                    "{s:?} {layout:?} dW"
                );
                assert!(
                    close(grads.get(&bias).unwrap(), expected_grads.get(&bias).unwrap(), 1e-4),
                    "{s:?} {layout:?} db"
                );
            }
        }
    }

    /// Frozen weights (acting, or a detached copy) get no gradient, and the frames (not a Var) none
    /// either, while the weights' gradient is unchanged.
    #[test]
    fn conv_relu_computes_only_tracked_gradients() {
        let (s, images) = cases()[1];
        let x = tensor(images * s.input_len(), 3.0, 0.3, &[images, s.input_len()]).abs().unwrap();
        let weight = filter_weights(&s);
        let bias = Var::from_tensor(
            &Tensor::zeros((1, s.filters, 1, 1), candle_core::DType::F32, &Device::Cpu).unwrap(),
        )
        .unwrap();
        let op = ConvRelu {
            shape: s,
            input_layout: ImageLayout::ChannelsFirst,
            input_scale: 1.0 / 255.0,
            output_layout: ImageLayout::ChannelsLast,
        };
        let frozen =
            x.apply_op3(&weight.as_tensor().detach(), &bias.as_tensor().detach(), op).unwrap();
        assert!(frozen.sum_all().unwrap().backward().unwrap().get(&weight).is_none());
        let y = x.apply_op3(weight.as_tensor(), bias.as_tensor(), op).unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        let x_nchw = x.reshape((images, s.channels, s.height, s.width)).unwrap();
        let expected = reference(&x_nchw, &weight, &bias, &s, 1.0 / 255.0);
        let expected_grads = expected.sum_all().unwrap().backward().unwrap();
        assert!(close(&y, &expected, 1e-4));
        assert!(close(grads.get(&weight).unwrap(), expected_grads.get(&weight).unwrap(), 1e-3));
        assert!(grads.get(&x).is_none());
    }

    /// With frames that track no gradient (a torso's first layer, where 32 filters run on the kernels of
    /// [`frames`]), the weight and bias gradients still match candle's conv2d and autograd.
    #[test]
    fn conv_relu_matches_candle_gradients_for_untracked_frames() {
        for (s, images) in cases() {
            let (c, h, w) = (s.channels, s.height, s.width);
            let x =
                tensor(images * s.input_len(), 3.0, 0.3, &[images, s.input_len()]).abs().unwrap();
            let weight = filter_weights(&s);
            let bias =
                Var::from_tensor(&tensor(s.filters, 0.02, 0.9, &[1, s.filters, 1, 1])).unwrap();
            let x_nchw = x.reshape((images, c, h, w)).unwrap();
            let expected = reference(&x_nchw, &weight, &bias, &s, 1.0 / 255.0);
            let probe = tensor(expected.elem_count(), 0.01, 2.1, expected.dims());
            let expected_grads =
                (&expected * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let op = ConvRelu {
                shape: s,
                input_layout: ImageLayout::ChannelsFirst,
                input_scale: 1.0 / 255.0,
                output_layout: ImageLayout::ChannelsLast,
            };
            let y = x.apply_op3(weight.as_tensor(), bias.as_tensor(), op).unwrap();
            assert!(close(&y, &expected, 1e-4), "{s:?} forward");
            let grads = (&y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            for (var, name) in [(&weight, "dW"), (&bias, "db")] {
                let (got, expected) = (grads.get(var).unwrap(), expected_grads.get(var).unwrap());
                assert!(close(got, expected, 1e-4), "{s:?} {name}");
            }
        }
    }

    /// The halves on two threads give the same bits as on one: `--threads` never changes a run.
    #[test]
    fn conv_relu_gives_the_same_bits_on_one_and_two_threads() {
        let layouts = [ImageLayout::ChannelsLast, ImageLayout::ChannelsFirst];
        for ((s, images), input_layout) in cases().into_iter().flat_map(|c| layouts.map(|l| (c, l)))
        {
            let op = ConvRelu {
                shape: s,
                input_layout,
                input_scale: 1.0,
                output_layout: ImageLayout::ChannelsFirst,
            };
            let inputs = values(images * s.input_len(), 0.1);
            let x = Images::Floats(&inputs);
            let w: Vec<f32> =
                values(s.filters * s.patch_len(), 0.03).iter().map(|v| v.sin()).collect();
            let b = vec![0.01; s.filters];
            let (one, two) = (op.forward(x, &w, &b, false), op.forward(x, &w, &b, true));
            assert_eq!(one, two);
            let dy: Vec<f32> = (0..one.len()).map(|i| (i as f32 * 0.37).cos()).collect();
            // With and without the input's gradient (the first layer's weight gradient has its own path).
            for input_gradient in [true, false] {
                let one = op.backward((x, &w, &one, &dy), input_gradient, false);
                let two = op.backward((x, &w, &two, &dy), input_gradient, true);
                assert_eq!(one, two, "{s:?}");
                assert!(one.1.iter().any(|&g| g != 0.0));
            }
        }
    }

    /// Frames given as `u8` pixels give the same bits as the same frames given as `f32` values: outputs
    /// and weight and bias gradients, on the in-place kernels and through im2col, on one thread and two;
    /// pixels never get a gradient of their own.
    #[test]
    fn pixels_give_the_same_bits_as_their_float_values() {
        for (s, images) in cases() {
            let pixels: Vec<u8> =
                (0..images * s.input_len()).map(|i| (i * 37 % 256) as u8).collect();
            let floats: Vec<f32> = pixels.iter().map(|&p| f32::from(p)).collect();
            let device = &Device::Cpu;
            let weight = filter_weights(&s);
            let bias =
                Var::from_tensor(&tensor(s.filters, 0.02, 0.9, &[1, s.filters, 1, 1])).unwrap();
            let op = ConvRelu {
                shape: s,
                input_layout: ImageLayout::ChannelsFirst,
                input_scale: 1.0 / 255.0,
                output_layout: ImageLayout::ChannelsLast,
            };
            let x_pixels = Tensor::from_vec(pixels, (images, s.input_len()), device).unwrap();
            let x_floats = Tensor::from_vec(floats, (images, s.input_len()), device).unwrap();
            let probe = tensor(images * s.output_len(), 0.01, 2.1, &[images, s.output_len()]);
            let run = |x: &Tensor| {
                let y = x.apply_op3(weight.as_tensor(), bias.as_tensor(), op).unwrap();
                let grads = (&y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
                assert!(grads.get(x).is_none());
                let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                [bits(&y), bits(grads.get(&weight).unwrap()), bits(grads.get(&bias).unwrap())]
            };
            let from_floats = run(&x_floats);
            assert!(from_floats[0].iter().any(|&v| v > 0.0), "{s:?}: some outputs pass the ReLU");
            assert_eq!(run(&x_pixels), from_floats, "{s:?}");
            let one_thread = {
                let values = x_pixels.flatten_all().unwrap().to_vec1::<u8>().unwrap();
                let w = weight.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let b = bias.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let y = op.forward(Images::Pixels(&values), &w, &b, false);
                let dy = probe.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let (dx, dw, db) = op.backward((Images::Pixels(&values), &w, &y, &dy), true, false);
                assert!(dx.is_none());
                [y, dw, db]
            };
            assert_eq!(one_thread, from_floats, "{s:?} on one thread");
        }
    }

    #[test]
    fn an_image_smaller_than_the_kernel_is_refused() {
        let s = ConvShape { channels: 1, height: 5, width: 20, filters: 2, kernel: 8, stride: 4 };
        let error = s.output_size().unwrap_err().to_string();
        assert!(error.contains("8x8") && error.contains("5x20"), "{error}");
    }
}
