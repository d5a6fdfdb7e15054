//! The Nature-DQN convolutional torso for stacked Atari frames (Mnih et al. 2015), with orthogonal init as
//! CleanRL's and SB3's Atari PPO use, and [`Torso`]: an MLP for vector observations or this CNN for images.

use super::{init, Activation, Linear, Mlp};
use candle_core::{Device, Tensor, Var};
use rand_chacha::ChaCha8Rng;

/// A convolution with a bias, `stride` in both directions and no padding.
pub struct Conv {
    pub weight: Var,
    pub bias: Var,
    stride: usize,
}

impl Conv {
    /// Orthogonal kernels (the (out, in x k x k) matrix) times `gain`, zero biases.
    fn orthogonal(
        inputs: usize,
        outputs: usize,
        (kernel, stride): (usize, usize),
        gain: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Conv> {
        let device = Device::Cpu;
        crate::nn::linear::check_layer_fits(inputs * kernel * kernel, outputs)?;
        let weight = init::orthogonal_matrix(outputs, inputs * kernel * kernel, gain, rng);
        Ok(Conv {
            weight: Var::from_tensor(&Tensor::from_vec(
                weight,
                (outputs, inputs, kernel, kernel),
                &device,
            )?)?,
            bias: Var::from_tensor(&Tensor::zeros(
                (1, outputs, 1, 1),
                candle_core::DType::F32,
                &device,
            )?)?,
            stride,
        })
    }

    fn apply(&self, x: &Tensor, frozen: bool) -> candle_core::Result<Tensor> {
        let (weight, bias) = (self.weight.as_tensor(), self.bias.as_tensor());
        let (weight, bias) = match frozen {
            true => (weight.detach(), bias.detach()),
            false => (weight.clone(), bias.clone()),
        };
        x.conv2d(&weight, 0, self.stride, 1, 1)?.broadcast_add(&bias)
    }
}

/// pixels / 255 -> 32 8x8 filters stride 4 -> 64 4x4 stride 2 -> 64 3x3 stride 1 -> 512 units, ReLU after
/// each, then a linear output layer.
pub struct NatureCnn {
    pub convs: Vec<Conv>,
    pub hidden: Linear,
    pub output: Linear,
    /// (channels, height, width) of an observation.
    shape: [usize; 3],
}

impl NatureCnn {
    pub fn new(
        [channels, height, width]: [usize; 3],
        outputs: usize,
        output_gain: f64,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<NatureCnn> {
        let sqrt2 = std::f64::consts::SQRT_2;
        let out_size = |size: usize| ((size - 8) / 4 + 1 - 4) / 2 + 1 - 2;
        let flat = 64 * out_size(height) * out_size(width);
        Ok(NatureCnn {
            convs: vec![
                Conv::orthogonal(channels, 32, (8, 4), sqrt2, rng)?,
                Conv::orthogonal(32, 64, (4, 2), sqrt2, rng)?,
                Conv::orthogonal(64, 64, (3, 1), sqrt2, rng)?,
            ],
            hidden: Linear::orthogonal(flat, 512, sqrt2, rng)?,
            output: Linear::orthogonal(512, outputs, output_gain, rng)?,
            shape: [channels, height, width],
        })
    }

    /// Rows of flat (channels x height x width) frames to outputs.
    pub fn apply(&self, x: &Tensor, frozen: bool) -> candle_core::Result<Tensor> {
        let rows = x.dim(0)?;
        let [c, h, w] = self.shape;
        let mut y = (x.reshape((rows, c, h, w))? / 255.0)?;
        for conv in &self.convs {
            y = conv.apply(&y, frozen)?.relu()?;
        }
        let y = y.flatten_from(1)?.contiguous()?;
        let y = self.hidden.apply(&y, frozen)?.relu()?;
        self.output.apply(&y, frozen)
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
