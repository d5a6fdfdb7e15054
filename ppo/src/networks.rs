//! The policy and the critic: orthogonal initialisation (from a seeded generator) and forward passes.
//! Weights are candle `Var`s; a network is a list of them in a fixed order, which is also the order the
//! optimiser and the checkpoint use.

use crate::fused_linear::FusedLinear;
use crate::tanh::Tanh;
use anyhow::Result;
use candle_core::{Device, Tensor, Var, D};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A fully connected layer `y = x W + b`, W stored (in, out) so the forward needs no transpose.
pub struct Linear {
    pub weight: Var,
    pub bias: Var,
}

impl Linear {
    /// Orthogonal weights scaled by `gain` and zero biases, as RL-X (and SB3's PPO) initialise: this
    /// keeps activations from growing or shrinking through the layers at the start of training.
    pub fn orthogonal(
        inputs: usize,
        outputs: usize,
        gain: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Linear> {
        let weight = orthogonal_matrix(inputs, outputs, gain, rng);
        Ok(Linear {
            weight: Var::from_tensor(&Tensor::from_vec(weight, (inputs, outputs), device)?)?,
            bias: Var::from_tensor(&Tensor::zeros(outputs, candle_core::DType::F32, device)?)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.apply_op3(self.weight.as_tensor(), self.bias.as_tensor(), FusedLinear)?)
    }

    /// The same layer outside autograd (acting and evaluation build no graph).
    pub fn forward_detached(&self, x: &Tensor) -> Result<Tensor> {
        let (weight, bias) = (self.weight.as_tensor().detach(), self.bias.as_tensor().detach());
        Ok(x.apply_op3(&weight, &bias, FusedLinear)?)
    }

    /// `forward`, or `forward_detached` when `detached`.
    fn apply(&self, x: &Tensor, detached: bool) -> Result<Tensor> {
        if detached {
            self.forward_detached(x)
        } else {
            self.forward(x)
        }
    }

    fn vars(&self) -> [&Var; 2] {
        [&self.weight, &self.bias]
    }
}

/// A (rows x cols) row-major matrix with orthonormal columns (rows >= cols) or rows (rows < cols), times
/// `gain`: the Q of a QR decomposition of a standard normal matrix, with R's diagonal made positive (the
/// distribution `torch.nn.init.orthogonal_` and `jax.nn.initializers.orthogonal` draw from). Computed by
/// modified Gram-Schmidt in f64, which yields that positive-diagonal Q directly.
pub fn orthogonal_matrix(rows: usize, cols: usize, gain: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    // `columns[j]` is column j of a tall (tall x short) matrix.
    let mut columns: Vec<Vec<f64>> =
        (0..short).map(|_| (0..tall).map(|_| StandardNormal.sample(rng)).collect()).collect();
    for j in 0..short {
        for k in 0..j {
            let (done, rest) = columns.split_at_mut(j);
            let dot: f64 = done[k].iter().zip(&rest[0]).map(|(a, b)| a * b).sum();
            for (x, q) in rest[0].iter_mut().zip(&done[k]) {
                *x -= dot * q;
            }
        }
        let norm = columns[j].iter().map(|x| x * x).sum::<f64>().sqrt();
        columns[j].iter_mut().for_each(|x| *x /= norm);
    }
    let mut matrix = vec![0.0f32; rows * cols];
    for (j, column) in columns.iter().enumerate() {
        for (i, value) in column.iter().enumerate() {
            // rows >= cols: the tall matrix itself; otherwise its transpose.
            let (r, c) = if rows >= cols { (i, j) } else { (j, i) };
            matrix[r * cols + c] = (gain * value) as f32;
        }
    }
    matrix
}

/// Two tanh hidden layers and a linear output layer.
pub struct Mlp {
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// Hidden layers with gain sqrt(2), the output layer with `output_gain`.
    pub fn new(
        inputs: usize,
        hidden: usize,
        outputs: usize,
        output_gain: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Mlp> {
        let sqrt2 = std::f64::consts::SQRT_2;
        Ok(Mlp {
            layers: vec![
                Linear::orthogonal(inputs, hidden, sqrt2, rng, device)?,
                Linear::orthogonal(hidden, hidden, sqrt2, rng, device)?,
                Linear::orthogonal(hidden, outputs, output_gain, rng, device)?,
            ],
        })
    }

    fn run(&self, x: &Tensor, detached: bool) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.apply(&h, detached)?;
            if i + 1 < self.layers.len() {
                h = h.apply_op1(Tanh)?;
            }
        }
        Ok(h)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, false)
    }

    pub fn forward_detached(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, true)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.layers.iter().flat_map(|l| l.vars()).cloned().collect()
    }
}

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
        kernel: usize,
        stride: usize,
        gain: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Conv> {
        let weight = orthogonal_matrix(outputs, inputs * kernel * kernel, gain, rng);
        Ok(Conv {
            weight: Var::from_tensor(&Tensor::from_vec(
                weight,
                (outputs, inputs, kernel, kernel),
                device,
            )?)?,
            bias: Var::from_tensor(&Tensor::zeros(
                (1, outputs, 1, 1),
                candle_core::DType::F32,
                device,
            )?)?,
            stride,
        })
    }

    fn forward(&self, x: &Tensor, detached: bool) -> Result<Tensor> {
        let (weight, bias) = (self.weight.as_tensor(), self.bias.as_tensor());
        let (weight, bias) = if detached {
            (weight.detach(), bias.detach())
        } else {
            (weight.clone(), bias.clone())
        };
        Ok(x.conv2d(&weight, 0, self.stride, 1, 1)?.broadcast_add(&bias)?)
    }

    fn vars(&self) -> [&Var; 2] {
        [&self.weight, &self.bias]
    }
}

/// The Nature-DQN torso (Mnih et al. 2015) for stacked 84x84 frames, then a linear output layer:
/// pixels / 255 -> 32 8x8 filters stride 4 -> 64 4x4 stride 2 -> 64 3x3 stride 1 -> 512 units, ReLU after
/// each, as CleanRL's and SB3's Atari PPO use.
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
        device: &Device,
    ) -> Result<NatureCnn> {
        let sqrt2 = std::f64::consts::SQRT_2;
        let out_size = |size: usize| ((size - 8) / 4 + 1 - 4) / 2 + 1 - 2;
        let flat = 64 * out_size(height) * out_size(width);
        Ok(NatureCnn {
            convs: vec![
                Conv::orthogonal(channels, 32, 8, 4, sqrt2, rng, device)?,
                Conv::orthogonal(32, 64, 4, 2, sqrt2, rng, device)?,
                Conv::orthogonal(64, 64, 3, 1, sqrt2, rng, device)?,
            ],
            hidden: Linear::orthogonal(flat, 512, sqrt2, rng, device)?,
            output: Linear::orthogonal(512, outputs, output_gain, rng, device)?,
            shape: [channels, height, width],
        })
    }

    fn run(&self, x: &Tensor, detached: bool) -> Result<Tensor> {
        let rows = x.dim(0)?;
        let [c, h, w] = self.shape;
        let mut y = (x.reshape((rows, c, h, w))? / 255.0)?;
        for conv in &self.convs {
            y = conv.forward(&y, detached)?.relu()?;
        }
        let y = y.flatten_from(1)?.contiguous()?;
        let y = self.hidden.apply(&y, detached)?.relu()?;
        self.output.apply(&y, detached)
    }

    fn vars(&self) -> Vec<Var> {
        let mut vars: Vec<Var> = self.convs.iter().flat_map(|c| c.vars()).cloned().collect();
        vars.extend(self.hidden.vars().into_iter().cloned());
        vars.extend(self.output.vars().into_iter().cloned());
        vars
    }
}

/// What maps observations to a network's outputs: an MLP for vectors, the Nature CNN for images.
pub enum Network {
    Mlp(Mlp),
    Cnn(NatureCnn),
}

impl Network {
    /// An MLP with `hidden` units, or (for `image` observations of that (channels, height, width)) the CNN.
    pub fn new(
        obs_dim: usize,
        image: Option<[usize; 3]>,
        hidden: usize,
        outputs: usize,
        output_gain: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Network> {
        Ok(match image {
            Some(shape) => Network::Cnn(NatureCnn::new(shape, outputs, output_gain, rng, device)?),
            None => Network::Mlp(Mlp::new(obs_dim, hidden, outputs, output_gain, rng, device)?),
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Network::Mlp(mlp) => mlp.forward(x),
            Network::Cnn(cnn) => cnn.run(x, false),
        }
    }

    pub fn forward_detached(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Network::Mlp(mlp) => mlp.forward_detached(x),
            Network::Cnn(cnn) => cnn.run(x, true),
        }
    }

    pub fn vars(&self) -> Vec<Var> {
        match self {
            Network::Mlp(mlp) => mlp.vars(),
            Network::Cnn(cnn) => cnn.vars(),
        }
    }
}

/// The action distribution the policy network parameterises.
pub enum PolicyHead {
    /// Diagonal Gaussian with a state-independent, learned log standard deviation.
    Gaussian { log_std: Var },
    /// Categorical over the network's outputs (logits).
    Categorical,
}

/// pi(a | s): a network whose outputs are the Gaussian's mean or the categorical logits.
pub struct Policy {
    pub net: Network,
    pub head: PolicyHead,
    pub action_dim: usize,
}

/// Log-probabilities and entropies of a batch of actions under the current policy, in the graph.
pub struct Evaluation {
    /// (batch,)
    pub log_prob: Tensor,
    /// (batch,) for categorical policies, (1,) for Gaussian ones (the entropy does not depend on the state).
    pub entropy: Tensor,
}

const HALF_LOG_TWO_PI: f64 = 0.918_938_533_204_672_7;

impl Policy {
    /// A categorical policy over `action_dim` actions if `discrete`, else a Gaussian over `action_dim` dimensions.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        obs_dim: usize,
        image: Option<[usize; 3]>,
        action_dim: usize,
        discrete: bool,
        hidden: usize,
        std_dev: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Policy> {
        // Output gain 0.01: the first actions are near the mean (or uniform), whatever the observation.
        let net = Network::new(obs_dim, image, hidden, action_dim, 0.01, rng, device)?;
        let head = if discrete {
            PolicyHead::Categorical
        } else {
            let log_std = vec![std_dev.ln() as f32; action_dim];
            PolicyHead::Gaussian {
                log_std: Var::from_tensor(&Tensor::from_vec(log_std, action_dim, device)?)?,
            }
        };
        Ok(Policy { net, head, action_dim })
    }

    /// The network's outputs (means or logits) for acting, as a flat row-major vector.
    pub fn outputs(&self, obs: &Tensor) -> Result<Vec<f32>> {
        Ok(self.net.forward_detached(obs)?.flatten_all()?.to_vec1()?)
    }

    /// The current standard deviations (Gaussian), or an empty vector.
    pub fn std_devs(&self) -> Result<Vec<f32>> {
        match &self.head {
            PolicyHead::Gaussian { log_std } => Ok(log_std.as_tensor().exp()?.to_vec1()?),
            PolicyHead::Categorical => Ok(Vec::new()),
        }
    }

    /// log pi(a|s) and the entropy for stored `actions` (raw Gaussian samples, or one-hot rows of the
    /// chosen discrete actions).
    pub fn evaluate(&self, obs: &Tensor, actions: &Tensor) -> Result<Evaluation> {
        let outputs = self.net.forward(obs)?;
        match &self.head {
            PolicyHead::Gaussian { log_std } => {
                let log_std = log_std.as_tensor();
                let z = actions.sub(&outputs)?.broadcast_div(&log_std.exp()?)?;
                // log N(a; mean, std) = -z^2 / 2 - log std - log(2 pi) / 2, summed over dimensions.
                let log_prob = ((z.sqr()? * -0.5)?.broadcast_sub(log_std)? - HALF_LOG_TWO_PI)?
                    .sum(D::Minus1)?;
                let entropy = (log_std + (0.5 + HALF_LOG_TWO_PI))?.sum_keepdim(0)?;
                Ok(Evaluation { log_prob, entropy })
            }
            PolicyHead::Categorical => {
                // log-softmax with the maximum subtracted (outside the graph) for stability.
                let max = outputs.max_keepdim(D::Minus1)?.detach();
                let shifted = outputs.broadcast_sub(&max)?;
                let log_sum = shifted.exp()?.sum_keepdim(D::Minus1)?.log()?;
                let log_probs = shifted.broadcast_sub(&log_sum)?;
                let log_prob = (&log_probs * actions)?.sum(D::Minus1)?;
                let entropy = (log_probs.exp()? * &log_probs)?.sum(D::Minus1)?.neg()?;
                Ok(Evaluation { log_prob, entropy })
            }
        }
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.net.vars();
        if let PolicyHead::Gaussian { log_std } = &self.head {
            vars.push(log_std.clone());
        }
        vars
    }
}

/// V(s): a network with one output (with its own torso: RL-X's PPO shares nothing between the two).
pub struct Critic {
    pub net: Network,
}

impl Critic {
    pub fn new(
        obs_dim: usize,
        image: Option<[usize; 3]>,
        hidden: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Critic> {
        Ok(Critic { net: Network::new(obs_dim, image, hidden, 1, 1.0, rng, device)? })
    }

    /// Values in the graph, (batch,).
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.net.forward(obs)?.squeeze(D::Minus1)?)
    }

    /// Values outside the graph, one per row of `obs`.
    pub fn values(&self, obs: &Tensor) -> Result<Vec<f32>> {
        Ok(self.net.forward_detached(obs)?.flatten_all()?.to_vec1()?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.net.vars()
    }
}

/// Makes an (rows, cols) f32 tensor from a flat slice.
pub fn batch(values: &[f32], cols: usize, device: &Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(values, (values.len() / cols.max(1), cols), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// W^T W = gain^2 I for a tall matrix, W W^T = gain^2 I for a wide one.
    #[test]
    fn orthogonal_matrices_are_orthogonal() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for (rows, cols) in [(7, 3), (3, 7), (5, 5)] {
            let gain = 2.0;
            let w = orthogonal_matrix(rows, cols, gain, &mut rng);
            let small = rows.min(cols);
            for a in 0..small {
                for b in 0..small {
                    let dot: f64 = if rows >= cols {
                        (0..rows)
                            .map(|i| f64::from(w[i * cols + a]) * f64::from(w[i * cols + b]))
                            .sum()
                    } else {
                        (0..cols)
                            .map(|j| f64::from(w[a * cols + j]) * f64::from(w[b * cols + j]))
                            .sum()
                    };
                    let expected = if a == b { gain * gain } else { 0.0 };
                    assert!((dot - expected).abs() < 1e-5, "{rows}x{cols} [{a},{b}] = {dot}");
                }
            }
        }
    }

    /// The Gaussian log-probability and entropy match the closed forms at a hand-checked point.
    #[test]
    fn gaussian_log_prob_and_entropy() {
        let device = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let policy = Policy::new(2, None, 1, false, 4, 0.5, &mut rng, &device).unwrap();
        let obs = batch(&[0.3, -0.2], 2, &device).unwrap();
        let mean = policy.outputs(&obs).unwrap()[0] as f64;
        let action = mean + 0.5; // one standard deviation away
        let actions = batch(&[action as f32], 1, &device).unwrap();
        let eval = policy.evaluate(&obs, &actions).unwrap();
        let log_prob = eval.log_prob.to_vec1::<f32>().unwrap()[0] as f64;
        let expected = -0.5 - 0.5f64.ln() - HALF_LOG_TWO_PI;
        assert!((log_prob - expected).abs() < 1e-5, "{log_prob} vs {expected}");
        let entropy = eval.entropy.to_vec1::<f32>().unwrap()[0] as f64;
        assert!((entropy - (0.5 + HALF_LOG_TWO_PI + 0.5f64.ln())).abs() < 1e-5);
    }

    /// The categorical log-probabilities are normalised and the entropy of the near-uniform initial
    /// policy is close to log(n).
    #[test]
    fn categorical_log_probs_sum_to_one() {
        let device = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let policy = Policy::new(3, None, 4, true, 8, 1.0, &mut rng, &device).unwrap();
        let obs = batch(&[0.1, 0.2, -0.3], 3, &device).unwrap();
        let mut total = 0.0;
        for a in 0..4 {
            let mut one_hot = [0.0f32; 4];
            one_hot[a] = 1.0;
            let eval = policy.evaluate(&obs, &batch(&one_hot, 4, &device).unwrap()).unwrap();
            total += (eval.log_prob.to_vec1::<f32>().unwrap()[0] as f64).exp();
            let entropy = eval.entropy.to_vec1::<f32>().unwrap()[0] as f64;
            assert!((entropy - 4f64.ln()).abs() < 1e-3, "{entropy}");
        }
        assert!((total - 1.0).abs() < 1e-5, "{total}");
    }
}
