//! A torso's convolutions as one op, run a few images at a time through all of its layers, so that what one
//! layer hands the next (its output forward, its input gradient backward) is still in the core's cache when
//! the next one reads it.
//!
//! As separate ops each layer wrote its whole batch's output before the next layer read it back, and on the
//! way back each input gradient went through memory three more times: zero-filled, accumulated by the
//! kernels, and added onto zeros by candle's backward pass, then masked by the ReLU into a fourth buffer.
//! A minibatch step moved ~0.9 GB that way on two cores that share one memory system (BENCHMARKS.md,
//! "Atari PPO training speed", runs 15-16). Here the outputs of every layer but the last are still written
//! once, as the backward pass needs them, but the input gradients live only in per-chunk buffers of a few
//! hundred kilobytes. The same kernels as [`ConvRelu`]'s over the same images: the same values as the
//! separate ops to rounding (the in-place input gradient groups output positions by chunk, which orders a
//! few sums differently), and the same bits on one thread as on two.

use super::{
    as_floats, both, halves, pixel_group, relu_gradient, transposed, with_images, ConvRelu,
    ImageLayout, Images,
};
use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use std::sync::Mutex;

/// Values (inputs and outputs of the layers) a chunk's images keep in the cache at once: 512 KB, half of a
/// core's L2 here.
const CHUNK_VALUES: usize = 1 << 17;

/// The layers `relu(conv(...))`, first to last, as one op on (images, params): `params` holds every
/// layer's weights (PyTorch's layout) and bias, one after another.
pub struct ConvStack {
    pub layers: Vec<ConvRelu>,
    /// Keep the layers' outputs for a backward pass (not for acting, which has none).
    keep: bool,
    /// The outputs of every layer but the last (channels-last), from the forward pass.
    kept: Mutex<Vec<Vec<f32>>>,
}

impl ConvStack {
    /// `layers` chained: each reads what the one before hands on (channels-last), the last hands on its
    /// output in its own `output_layout`.
    pub fn new(layers: Vec<ConvRelu>, keep: bool) -> ConvStack {
        ConvStack { layers, keep, kept: Mutex::new(Vec::new()) }
    }

    /// Where each layer's weights and bias start in `params`, and the length of `params`.
    fn offsets(&self) -> (Vec<(usize, usize)>, usize) {
        let mut offset = 0;
        let offsets = self
            .layers
            .iter()
            .map(|layer| {
                let weights = offset;
                offset += layer.shape.patch_len() * layer.shape.filters;
                let bias = offset;
                offset += layer.shape.filters;
                (weights, bias)
            })
            .collect();
        (offsets, offset)
    }

    /// Images per chunk: as many as keep a chunk's outputs and input gradients within [`CHUNK_VALUES`].
    fn chunk_images(&self) -> usize {
        let per_image: usize = self.layers.iter().map(|l| l.shape.output_len()).sum::<usize>()
            + self.layers[1..].iter().map(|l| l.shape.input_len()).sum::<usize>();
        (CHUNK_VALUES / per_image.max(1)).max(1)
    }

    /// Every layer's output for `x`, the last one's channels-last.
    fn forward(&self, x: Images<'_>, params: &[f32], parallel: bool) -> Vec<Vec<f32>> {
        let first = &self.layers[0];
        let images = x.len() / first.shape.input_len();
        let (offsets, _) = self.offsets();
        let weights: Vec<(Vec<f32>, &[f32])> = self
            .layers
            .iter()
            .zip(&offsets)
            .map(|(layer, &(w, b))| {
                (layer.forward_weights(&params[w..b]), &params[b..b + layer.shape.filters])
            })
            .collect();
        let mut outputs: Vec<Vec<f32>> =
            self.layers.iter().map(|l| vec![0.0; images * l.shape.output_len()]).collect();
        let split = halves(images);
        let (x_first, x_second) = x.split_at(split * first.shape.input_len());
        let (mut outs_first, mut outs_second) = (Vec::new(), Vec::new());
        for (layer, output) in self.layers.iter().zip(&mut outputs) {
            let (a, b) = output.split_at_mut(split * layer.shape.output_len());
            outs_first.push(a);
            outs_second.push(b);
        }
        let weights = &weights;
        let half = |x: Images<'_>, mut outs: Vec<&mut [f32]>| {
            let chunk = self.chunk_images();
            let images = x.len() / first.shape.input_len();
            for start in (0..images).step_by(chunk) {
                let count = chunk.min(images - start);
                for (index, layer) in self.layers.iter().enumerate() {
                    let (w, b) = (&weights[index].0, weights[index].1);
                    let (before, after) = outs.split_at_mut(index);
                    let output_len = layer.shape.output_len();
                    let out = &mut after[0][start * output_len..][..count * output_len];
                    match before.last() {
                        None => {
                            let input_len = layer.shape.input_len();
                            let x = x.split_at(start * input_len).1.split_at(count * input_len).0;
                            as_floats(x, input_len, pixel_group(layer), |group, x| {
                                let out = &mut out[group * output_len..]
                                    [..x.len() / input_len * output_len];
                                layer.forward_images(x, w, b, out)
                            })
                        }
                        Some(previous) => {
                            let input_len = layer.shape.input_len();
                            let x = &previous[start * input_len..][..count * input_len];
                            layer.forward_images(x, w, b, out)
                        }
                    }
                }
            }
        };
        both(parallel && images > 1, || half(x_first, outs_first), || half(x_second, outs_second));
        outputs
    }

    /// The gradient of `params` for the output gradient `dy` of the last layer, whose output was `y`.
    fn backward(
        &self,
        (x, params, y, dy): (Images<'_>, &[f32], &[f32], &[f32]),
        kept: &[Vec<f32>],
        parallel: bool,
    ) -> Vec<f32> {
        let (first, last) = (&self.layers[0], &self.layers[self.layers.len() - 1]);
        let images = x.len() / first.shape.input_len();
        let (offsets, params_len) = self.offsets();
        // Per layer: the transposed weight matrix, and the weight rows its in-place input gradient reads.
        let weights: Vec<(Vec<f32>, Option<Vec<f32>>)> = self
            .layers
            .iter()
            .zip(&offsets)
            .enumerate()
            .map(|(index, (layer, &(w, b)))| {
                let rows = layer.input_gradient_rows(&params[w..b], index > 0);
                (layer.weight_matrix(&params[w..b]), rows)
            })
            .collect();
        let dz_last = last.masked_output_gradient(y, dy);
        let split = halves(images);
        let (x_first, x_second) = x.split_at(split * first.shape.input_len());
        let (dz_first, dz_second) = dz_last.split_at(split * last.shape.output_len());
        let weights = &weights;
        let half = |x: Images<'_>, dz_last: &[f32], offset: usize| {
            let mut sums: Vec<(Vec<f32>, Vec<f32>)> = weights
                .iter()
                .zip(&self.layers)
                .map(|((w, _), l)| (vec![0.0; w.len()], vec![0.0; l.shape.filters]))
                .collect();
            let chunk = self.chunk_images();
            // A chunk's ReLU-masked output gradient of the layer being run, and its input gradient.
            let most = self.layers.iter().map(|l| l.shape.output_len()).max().unwrap_or(0);
            let (mut dz, mut dx) = (vec![0.0; chunk * most], vec![0.0; chunk * most]);
            let images = x.len() / first.shape.input_len();
            for start in (0..images).step_by(chunk) {
                let count = chunk.min(images - start);
                let last_len = last.shape.output_len();
                dz[..count * last_len]
                    .copy_from_slice(&dz_last[start * last_len..][..count * last_len]);
                for (index, layer) in self.layers.iter().enumerate().rev() {
                    let (w, rows) = (weights[index].0.as_slice(), weights[index].1.as_deref());
                    let (dw, db) = &mut sums[index];
                    let (input_len, output_len) =
                        (layer.shape.input_len(), layer.shape.output_len());
                    if index == 0 {
                        let dz = &dz[..count * output_len];
                        let x = x.split_at(start * input_len).1.split_at(count * input_len).0;
                        as_floats(x, input_len, pixel_group(layer), |group, x| {
                            let dz = &dz[group * output_len..][..x.len() / input_len * output_len];
                            layer.backward_images(x, (w, rows), dz, (dw, db), None);
                        });
                        continue;
                    }
                    // This layer's input, the layer before's output, for these images.
                    let input =
                        &kept[index - 1][(offset + start) * input_len..][..count * input_len];
                    let dx = &mut dx[..count * input_len];
                    dx.fill(0.0);
                    layer.backward_images(
                        input,
                        (w, rows),
                        &dz[..count * output_len],
                        (dw, db),
                        Some(dx),
                    );
                    // The layer before's output gradient, through its ReLU.
                    for (g, (&y, &d)) in
                        dz[..count * input_len].iter_mut().zip(input.iter().zip(dx.iter()))
                    {
                        *g = relu_gradient(y, d);
                    }
                }
            }
            sums
        };
        let (mut sums, sums_second) = both(
            parallel && images > 1,
            || half(x_first, dz_first, 0),
            || half(x_second, dz_second, split),
        );
        // Halves summed, the input scale (left out of the sums) applied once, PyTorch's layout.
        let mut gradient = vec![0.0; params_len];
        for (((layer, &(w, b)), (dw, db)), (dw_second, db_second)) in
            self.layers.iter().zip(&offsets).zip(&mut sums).zip(&sums_second)
        {
            let scale = layer.input_scale;
            dw.iter_mut().zip(dw_second).for_each(|(a, b)| *a = scale * (*a + b));
            db.iter_mut().zip(db_second).for_each(|(a, b)| *a += b);
            gradient[w..b].copy_from_slice(&layer.weight_gradient(dw));
            gradient[b..b + layer.shape.filters].copy_from_slice(db);
        }
        gradient
    }
}

impl CustomOp2 for ConvStack {
    fn name(&self) -> &'static str {
        "conv-stack"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        params: &CpuStorage,
        pl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (first, last) = match (self.layers.first(), self.layers.last()) {
            (Some(first), Some(last)) => (first, last),
            _ => candle_core::bail!("{op}: no layers"),
        };
        for (index, layer) in self.layers.iter().enumerate() {
            let (height, width) = layer.shape.output_size()?;
            let Some(next) = self.layers.get(index + 1) else { break };
            let s = next.shape;
            if (s.channels, s.height, s.width) != (layer.shape.filters, height, width)
                || next.input_layout != ImageLayout::ChannelsLast
                || layer.output_layout != ImageLayout::ChannelsLast
            {
                candle_core::bail!(
                    "{op}: layer {} ({:?}, {:?} out) does not hand layer {} ({:?}, {:?} in) its channels-last output",
                    index,
                    layer.shape,
                    layer.output_layout,
                    index + 1,
                    s,
                    next.input_layout
                );
            }
        }
        let (images, values) = xl.shape().dims2()?;
        let (_, params_len) = self.offsets();
        if values != first.shape.input_len() || pl.shape().elem_count() != params_len {
            candle_core::bail!(
                "{op}: x {:?} and {} parameters do not fit {:?}",
                xl.dims(),
                pl.shape().elem_count(),
                self.layers.iter().map(|l| l.shape).collect::<Vec<_>>()
            );
        }
        let params = super::f32_slice(op, params, pl)?;
        let mut outputs =
            self.forward(super::images_of(op, x, xl)?, params, super::update_has_two_threads());
        let y = outputs.pop().unwrap_or_default();
        let y = match last.output_layout {
            ImageLayout::ChannelsLast => y,
            ImageLayout::ChannelsFirst => {
                transposed(&y, last.shape.positions(), last.shape.filters)
            }
        };
        if self.keep {
            *self.kept.lock().unwrap_or_else(|poisoned| poisoned.into_inner()) = outputs;
        }
        Ok((CpuStorage::F32(y), Shape::from((images, last.shape.output_len()))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let op = self.name();
        if x.track_op() {
            candle_core::bail!("{op}: computes no gradient for its input (a torso's frames)");
        }
        if !params.track_op() {
            return Ok((None, None));
        }
        let kept = std::mem::take(&mut *self.kept.lock().unwrap_or_else(|p| p.into_inner()));
        if kept.len() + 1 != self.layers.len() {
            candle_core::bail!(
                "{op}: a backward pass without its forward pass's outputs (built frozen?)"
            );
        }
        let gradient = with_images(op, x, |x_data| {
            super::with_f32(op, params, |params_data| {
                super::with_f32(op, y, |y_data| {
                    super::with_f32(op, dy, |dy_data| {
                        Ok(self.backward(
                            (x_data, params_data, y_data, dy_data),
                            &kept,
                            super::update_has_two_threads(),
                        ))
                    })
                })
            })
        })?;
        // The frames get no gradient: the first layer's input is the env's observations.
        Ok((None, Some(Tensor::from_vec(gradient, params.shape(), params.device())?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::conv::ConvShape;
    use crate::nn::testing::close;
    use candle_core::{Device, Var};

    /// Layers chained as a torso chains them: the first over channels-first frames (scaled by 1/255), the
    /// last handing on channels-first output.
    fn chain(frames: [usize; 3], convs: &[(usize, usize, usize)]) -> Vec<ConvRelu> {
        let [mut channels, mut height, mut width] = frames;
        let mut layers = Vec::new();
        for (index, &(filters, kernel, stride)) in convs.iter().enumerate() {
            let shape = ConvShape { channels, height, width, filters, kernel, stride };
            (height, width) = shape.output_size().unwrap();
            channels = filters;
            layers.push(ConvRelu {
                shape,
                input_layout: match index {
                    0 => ImageLayout::ChannelsFirst,
                    _ => ImageLayout::ChannelsLast,
                },
                input_scale: if index == 0 { 1.0 / 255.0 } else { 1.0 },
                output_layout: match index + 1 == convs.len() {
                    true => ImageLayout::ChannelsFirst,
                    false => ImageLayout::ChannelsLast,
                },
            });
        }
        layers
    }

    /// The stack against its layers as separate ops: outputs and every weight and bias gradient, from `f32`
    /// frames and from bytes, on one thread and two: on the in-place kernels (the Nature CNN at 84x84, 7
    /// frames: chunks of 3 and a short one in both halves) and through im2col.
    #[test]
    fn a_conv_stack_matches_its_layers_as_separate_ops() {
        // (frames, layers' (filters, kernel, stride), images)
        let cases = [
            ([4, 84, 84], crate::nn::cnn::NATURE_CNN_CONVS.to_vec(), 7),
            ([3, 17, 15], vec![(5, 4, 2), (6, 3, 1), (4, 2, 1)], 5),
        ];
        let device = &Device::Cpu;
        for (frames, convs, images) in cases {
            let layers = chain(frames, &convs);
            let input_len = frames.iter().product::<usize>();
            let pixels: Vec<u8> = (0..images * input_len).map(|i| (i * 97 % 251) as u8).collect();
            let vars: Vec<(Var, Var)> = layers
                .iter()
                .enumerate()
                .map(|(index, l)| {
                    let s = l.shape;
                    let n = s.filters * s.patch_len();
                    let w: Vec<f32> =
                        (0..n).map(|i| 0.05 * ((i * 7 + index) as f32 * 0.37).sin()).collect();
                    let b: Vec<f32> = (0..s.filters).map(|i| 0.01 * (i as f32).cos()).collect();
                    let w =
                        Tensor::from_vec(w, (s.filters, s.channels, s.kernel, s.kernel), device);
                    let b = Tensor::from_vec(b, (1, s.filters, 1, 1), device);
                    (Var::from_tensor(&w.unwrap()).unwrap(), Var::from_tensor(&b.unwrap()).unwrap())
                })
                .collect();
            let probe_len = layers.last().unwrap().shape.output_len();
            let probe: Vec<f32> =
                (0..images * probe_len).map(|i| ((i as f32) * 0.61).sin()).collect();
            let probe = Tensor::from_vec(probe, (images, probe_len), device).unwrap();
            let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let gradients = |out: &Tensor| {
                let grads = (out * &probe).unwrap().sum_all().unwrap().backward().unwrap();
                let mut all = vec![bits(out)];
                for (w, b) in &vars {
                    all.push(bits(grads.get(w).unwrap()));
                    all.push(bits(grads.get(b).unwrap()));
                }
                all
            };
            let x = Tensor::from_vec(pixels.clone(), (images, input_len), device).unwrap();
            let x_floats = x.to_dtype(candle_core::DType::F32).unwrap();
            let mut separate = x_floats.clone();
            for (layer, (w, b)) in layers.iter().zip(&vars) {
                separate = separate.apply_op3(w.as_tensor(), b.as_tensor(), *layer).unwrap();
            }
            let expected = gradients(&separate);
            assert!(expected[1].iter().any(|&g| g != 0.0), "the gradient reaches the first layer");
            let params: Vec<Tensor> = vars
                .iter()
                .flat_map(|(w, b)| [w.flatten_all().unwrap(), b.flatten_all().unwrap()])
                .collect();
            let params = Tensor::cat(&params, 0).unwrap();
            // Every way of running the stack gives the same bits; against the separate ops, whose
            // in-place input gradient groups positions across the whole half rather than a chunk's
            // images, the same values to rounding.
            let mut runs = Vec::new();
            for threads in [1, 2] {
                crate::nn::set_matmul_threads(threads);
                for input in [&x, &x_floats] {
                    let stack = ConvStack::new(layers.clone(), true);
                    runs.push(gradients(&input.apply_op2(&params, stack).unwrap()));
                }
            }
            for run in &runs[1..] {
                assert!(
                    run == &runs[0],
                    "{frames:?}: the stack's bits depend on its threads or input type"
                );
            }
            for (index, (got, expected)) in runs[0].iter().zip(&expected).enumerate() {
                let (got, expected) = (
                    Tensor::new(got.as_slice(), device).unwrap(),
                    Tensor::new(expected.as_slice(), device).unwrap(),
                );
                assert!(close(&got, &expected, 1e-5), "{frames:?}: value set {index}");
            }
            crate::nn::set_matmul_threads(1);
        }
    }

    /// Layers that do not chain (a layer's output is not the next one's input) are refused by name.
    #[test]
    fn layers_that_do_not_chain_are_refused() {
        let mut layers = chain([2, 12, 12], &[(3, 4, 2), (2, 3, 1)]);
        layers[1].shape.channels = 4;
        let (_, len) = ConvStack::new(layers.clone(), false).offsets();
        let params = Tensor::full(0.1f32, len, &Device::Cpu).unwrap();
        let x = Tensor::full(3.0f32, (2, 2 * 12 * 12), &Device::Cpu).unwrap();
        let error = x.apply_op2(&params, ConvStack::new(layers, false)).unwrap_err().to_string();
        assert!(error.contains("does not hand layer 1"), "{error}");
    }

    /// Built for acting (nothing kept), the stack refuses a backward pass rather than computing one from
    /// nothing.
    #[test]
    fn a_stack_built_for_acting_refuses_a_backward_pass() {
        let layers = chain([2, 12, 12], &[(3, 4, 2), (2, 3, 1)]);
        let (offsets, len) = ConvStack::new(layers.clone(), false).offsets();
        assert_eq!(offsets.len(), 2);
        let params = Var::from_tensor(&Tensor::full(0.1f32, len, &Device::Cpu).unwrap()).unwrap();
        let x = Tensor::full(3.0f32, (2, 2 * 12 * 12), &Device::Cpu).unwrap();
        let y = x.apply_op2(params.as_tensor(), ConvStack::new(layers, false)).unwrap();
        let error = y.sum_all().unwrap().backward().unwrap_err().to_string();
        assert!(error.contains("without its forward pass's outputs"), "{error}");
    }
}
