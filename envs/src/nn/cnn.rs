//! The Nature-DQN convolutional torso for stacked Atari frames (Mnih et al. 2015), with orthogonal init as
//! CleanRL's and SB3's Atari PPO use, and [`Torso`]: an MLP for vector observations or this CNN for images.

use super::conv::{ConvRelu, ConvShape, ConvStack, ImageLayout};
use super::{init, Activation, Linear, Mlp};
use candle_core::{Device, Tensor, Var};
use rand_chacha::ChaCha8Rng;

/// A convolution with a bias and a ReLU, `stride` in both directions and no padding ([`ConvRelu`], or a
/// layer of a [`ConvStack`]).
pub struct Conv {
    /// PyTorch's layout: (filters, channels, kernel, kernel).
    pub weight: Var,
    /// (1, filters, 1, 1), as candle's and PyTorch's broadcast bias.
    pub bias: Var,
    shape: ConvShape,
}

impl Conv {
    /// Orthogonal kernels (the (out, in x k x k) matrix) times `gain`, zero biases.
    fn orthogonal(shape: ConvShape, gain: f64, rng: &mut ChaCha8Rng) -> candle_core::Result<Conv> {
        let device = Device::Cpu;
        let ConvShape { channels, filters, kernel, .. } = shape;
        crate::nn::linear::check_layer_fits(channels * kernel * kernel, filters)?;
        let weight = init::orthogonal_matrix(filters, channels * kernel * kernel, gain, rng);
        Ok(Conv {
            weight: Var::from_tensor(&Tensor::from_vec(
                weight,
                (filters, channels, kernel, kernel),
                &device,
            )?)?,
            bias: Var::from_tensor(&Tensor::zeros(
                (1, filters, 1, 1),
                candle_core::DType::F32,
                &device,
            )?)?,
            shape,
        })
    }
}

/// The Nature CNN's convolutions, first to last: (filters, kernel, stride).
pub const NATURE_CNN_CONVS: [(usize, usize, usize); 3] = [(32, 8, 4), (64, 4, 2), (64, 3, 1)];

/// pixels / 255 -> 32 8x8 filters stride 4 -> 64 4x4 stride 2 -> 64 3x3 stride 1 -> 512 units, ReLU after
/// each, then a linear output layer.
pub struct NatureCnn {
    pub convs: Vec<Conv>,
    pub hidden: Linear,
    pub output: Linear,
}

impl NatureCnn {
    /// The torso for frames of (channels, height, width); an error when they are smaller than its 36x36
    /// minimum.
    pub fn new(
        [channels, height, width]: [usize; 3],
        outputs: usize,
        output_gain: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<NatureCnn> {
        let sqrt2 = std::f64::consts::SQRT_2;
        let mut shapes = Vec::new();
        let (mut channels, mut height, mut width) = (channels, height, width);
        for (filters, kernel, stride) in NATURE_CNN_CONVS {
            let shape = ConvShape { channels, height, width, filters, kernel, stride };
            (height, width) = shape.output_size().map_err(|e| {
                candle_core::Error::Msg(format!(
                    "the Nature CNN needs frames of at least 36x36: {e}"
                ))
            })?;
            channels = filters;
            shapes.push(shape);
        }
        let mut convs = Vec::new();
        for shape in shapes {
            convs.push(Conv::orthogonal(shape, sqrt2, rng)?);
        }
        Ok(NatureCnn {
            convs,
            hidden: Linear::orthogonal(channels * height * width, 512, sqrt2, rng)?,
            output: Linear::orthogonal(512, outputs, output_gain, rng)?,
        })
    }

    /// Rows of flat (channels x height x width) frames, `f32` values or `u8` pixels, to outputs.
    pub fn apply(&self, x: &Tensor, frozen: bool) -> candle_core::Result<Tensor> {
        self.output.apply(&self.features(x, frozen)?, frozen)
    }

    /// Rows of flat frames to the hidden layer's 512 ReLU features, the input of the output layer (and of
    /// any other head on the same torso). In the graph, the convolutions are one op ([`ConvStack`]: a few
    /// images at a time through all three, so the gradients between them stay in the cache; BENCHMARKS.md,
    /// "Atari PPO training speed", runs 20-23); frozen (acting, evaluation) they are one op each, which
    /// computes the same outputs without concatenating the weights first.
    pub fn features(&self, x: &Tensor, frozen: bool) -> candle_core::Result<Tensor> {
        let mut layers = Vec::new();
        let mut input = (ImageLayout::ChannelsFirst, 1.0 / 255.0);
        for (index, conv) in self.convs.iter().enumerate() {
            // Channels-last between the convolutions; the hidden layer's weights are in PyTorch's flatten
            // order, so the last convolution hands it channels-first images.
            let output_layout = match index + 1 == self.convs.len() {
                true => ImageLayout::ChannelsFirst,
                false => ImageLayout::ChannelsLast,
            };
            let (input_layout, input_scale) = input;
            layers.push(ConvRelu { shape: conv.shape, input_layout, input_scale, output_layout });
            input = (ImageLayout::ChannelsLast, 1.0);
        }
        let x = x.contiguous()?;
        let y = match frozen {
            true => {
                let mut y = x;
                for (conv, layer) in self.convs.iter().zip(layers) {
                    let (weight, bias) = (conv.weight.as_tensor(), conv.bias.as_tensor());
                    y = y.apply_op3(&weight.detach(), &bias.detach(), layer)?;
                }
                y
            }
            false => {
                let mut params = Vec::new();
                for conv in &self.convs {
                    params.push(conv.weight.as_tensor().flatten_all()?);
                    params.push(conv.bias.as_tensor().flatten_all()?);
                }
                x.apply_op2(&Tensor::cat(&params, 0)?, ConvStack::new(layers, true))?
            }
        };
        self.hidden.apply(&y, frozen)?.relu()
    }

    /// A copy whose weights are separate variables (a target network).
    pub fn duplicate(&self) -> candle_core::Result<NatureCnn> {
        let copy = |var: &Var| Var::from_tensor(&var.as_tensor().copy()?);
        let mut convs = Vec::new();
        for conv in &self.convs {
            convs.push(Conv {
                weight: copy(&conv.weight)?,
                bias: copy(&conv.bias)?,
                shape: conv.shape,
            });
        }
        let linear = |layer: &Linear| -> candle_core::Result<Linear> {
            Ok(Linear::from_vars(&[copy(&layer.weight)?, copy(&layer.bias)?]))
        };
        Ok(NatureCnn { convs, hidden: linear(&self.hidden)?, output: linear(&self.output)? })
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars: Vec<Var> =
            self.convs.iter().flat_map(|c| [c.weight.clone(), c.bias.clone()]).collect();
        vars.extend(self.hidden.vars());
        vars.extend(self.output.vars());
        vars
    }
}

/// What maps observations to a network's outputs: an MLP for vectors, the Nature CNN for images.
pub enum Torso {
    Mlp(Mlp),
    Cnn(NatureCnn),
}

impl Torso {
    /// For vectors, RL-X's PPO network: two tanh hidden layers of `hidden` units with orthogonal weights
    /// (gain sqrt 2) and a linear output layer with gain `output_gain`. For `image` observations of that
    /// (channels, height, width), the Nature CNN.
    pub fn orthogonal(
        obs_dim: usize,
        image: Option<[usize; 3]>,
        hidden: usize,
        outputs: usize,
        output_gain: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Torso> {
        let sqrt2 = std::f64::consts::SQRT_2;
        Ok(match image {
            Some(shape) => Torso::Cnn(NatureCnn::new(shape, outputs, output_gain, rng)?),
            None => Torso::Mlp(Mlp {
                layers: vec![
                    Linear::orthogonal(obs_dim, hidden, sqrt2, rng)?,
                    Linear::orthogonal(hidden, hidden, sqrt2, rng)?,
                    Linear::orthogonal(hidden, outputs, output_gain, rng)?,
                ],
                activation: Activation::Tanh,
            }),
        })
    }

    /// Outputs in the graph, or with the weights frozen (acting and evaluation build no graph).
    pub fn apply(&self, x: &Tensor, frozen: bool) -> candle_core::Result<Tensor> {
        match self {
            Torso::Mlp(mlp) => mlp.apply(x, frozen),
            Torso::Cnn(cnn) => cnn.apply(x, frozen),
        }
    }

    pub fn vars(&self) -> Vec<Var> {
        match self {
            Torso::Mlp(mlp) => mlp.vars(),
            Torso::Cnn(cnn) => cnn.vars(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testing::close;
    use rand::{Rng, SeedableRng};

    /// The whole torso against candle's own conv2d, bias, ReLU and PyTorch's channels-first flatten, on
    /// two raw frames: outputs and the gradients of the first conv's and the hidden layer's weights.
    #[test]
    fn nature_cnn_matches_candle_ops() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let shape = [4, 44, 52];
        let cnn = NatureCnn::new(shape, 3, 1.0, &mut rng).unwrap();
        // Non-zero biases, so their broadcast is checked too.
        for conv in &cnn.convs {
            let filters = conv.bias.dim(1).unwrap();
            let bias: Vec<f32> = (0..filters).map(|i| 0.05 * (i as f32).sin()).collect();
            conv.bias
                .set(&Tensor::from_vec(bias, (1, filters, 1, 1), &Device::Cpu).unwrap())
                .unwrap();
        }
        let pixels: Vec<f32> =
            (0..2 * 4 * 44 * 52).map(|_| rng.random_range(0..256) as f32).collect();
        let bytes: Vec<u8> = pixels.iter().map(|&p| p as u8).collect();
        let frames = Tensor::from_vec(pixels, (2, 4 * 44 * 52), &Device::Cpu).unwrap();
        let out = cnn.apply(&frames, false).unwrap();
        // The same frames as bytes (how the rollout buffer hands them on) give the same outputs.
        let from_bytes = cnn.apply(&crate::nn::pixel_batch(&bytes, 4 * 44 * 52).unwrap(), true);
        assert_eq!(from_bytes.unwrap().to_vec2::<f32>().unwrap(), out.to_vec2::<f32>().unwrap());

        let mut y = (frames.reshape((2, 4, 44, 52)).unwrap() / 255.0).unwrap();
        for conv in &cnn.convs {
            let z = y.conv2d(conv.weight.as_tensor(), 0, conv.shape.stride, 1, 1).unwrap();
            y = z.broadcast_add(conv.bias.as_tensor()).unwrap().relu().unwrap();
        }
        let y = y.flatten_from(1).unwrap();
        let hidden = y.matmul(cnn.hidden.weight.as_tensor()).unwrap();
        let hidden = hidden.broadcast_add(cnn.hidden.bias.as_tensor()).unwrap().relu().unwrap();
        let expected = hidden
            .matmul(cnn.output.weight.as_tensor())
            .unwrap()
            .broadcast_add(cnn.output.bias.as_tensor())
            .unwrap();
        assert!(close(&out, &expected, 1e-4), "{out} vs {expected}");

        let probe = Tensor::new(&[[1.0f32, -2.0, 0.5], [0.3, 0.7, -1.1]], &Device::Cpu).unwrap();
        let grads = (&out * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        let expected_grads = (&expected * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        for var in [&cnn.convs[0].weight, &cnn.convs[2].bias, &cnn.hidden.weight] {
            let (ours, theirs) = (grads.get(var).unwrap(), expected_grads.get(var).unwrap());
            assert!(close(ours, theirs, 1e-4), "{var:?}");
        }
    }

    #[test]
    fn frames_smaller_than_36_pixels_are_refused() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let error = NatureCnn::new([4, 35, 84], 3, 1.0, &mut rng).err().unwrap().to_string();
        assert!(error.contains("at least 36x36"), "{error}");
    }
}
