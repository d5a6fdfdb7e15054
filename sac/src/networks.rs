//! SAC's networks: the tanh-squashed Gaussian policy (the SAC family's, [`envs::nn::SquashedGaussianPolicy`])
//! and two Q critics, each an MLP on concat(s, a) with PyTorch's default init, from the seeded generator.

use anyhow::Result;
use candle_core::{Tensor, Var, D};
use envs::nn::{Activation, InputColumns, Mlp};
use rand_chacha::ChaCha8Rng;

pub use envs::nn::SquashedGaussianPolicy as Policy;

/// Q(s, a): two ReLU hidden layers and one output, on the observation values `input` selects.
pub struct Critic {
    pub net: Mlp,
    pub input: InputColumns,
}

impl Critic {
    /// `input` selects `obs_dim` values of each observation (all of them by default).
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        action_dim: usize,
        hidden: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Critic> {
        let sizes = [obs_dim + action_dim, hidden, hidden, 1];
        Ok(Critic { net: Mlp::pytorch_default(&sizes, Activation::Relu, rng)?, input })
    }

    /// Q values, (batch,), in the graph (`frozen`: gradients reach the action, not the weights).
    pub fn q(&self, obs: &Tensor, action: &Tensor, frozen: bool) -> Result<Tensor> {
        let input = Tensor::cat(&[&self.input.select(obs)?, action], D::Minus1)?;
        Ok(self.net.apply(&input, frozen)?.squeeze(D::Minus1)?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.net.vars()
    }

    /// A copy whose weights are separate variables (the target critic).
    pub fn duplicate(&self) -> Result<Critic> {
        Ok(Critic { net: self.net.duplicate()?, input: self.input.clone() })
    }
}
