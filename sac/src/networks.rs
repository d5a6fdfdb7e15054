//! SAC's networks: the tanh-squashed Gaussian policy (the SAC family's, [`envs::nn::SquashedGaussianPolicy`])
//! and two Q critics, each an MLP on concat(s, a) with PyTorch's default init, from the seeded generator.
//! Both critics are computed by one op ([`envs::nn::Ensemble`], the members of the SAC family's
//! ensembles): one forward and one hand-written backward for the pair, instead of a graph node per layer.

use anyhow::Result;
use candle_core::{Tensor, Var, D};
use envs::nn::{Ensemble, InputColumns};
use rand_chacha::ChaCha8Rng;

pub use envs::nn::SquashedGaussianPolicy as Policy;

/// Q_1(s, a) and Q_2(s, a): two critics of two ReLU hidden layers and one output, on the observation
/// values `input` selects.
pub struct Critics {
    pub pair: Ensemble,
    pub input: InputColumns,
}

impl Critics {
    /// `input` selects `obs_dim` values of each observation (all of them by default). Critic 1 is
    /// initialised before critic 2, each as its own PyTorch-default MLP.
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        action_dim: usize,
        hidden: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Critics> {
        let sizes = [obs_dim + action_dim, hidden, hidden, 1];
        Ok(Critics { pair: Ensemble::pytorch_default(2, &sizes, rng)?, input })
    }

    /// Both critics' Q values, (2, batch), in the graph (`frozen`: gradients reach the action, not the
    /// weights).
    pub fn q(&self, obs: &Tensor, action: &Tensor, frozen: bool) -> Result<Tensor> {
        let q = self.pair.forward_pair((&self.input.select(obs)?, action), frozen)?;
        Ok(q.squeeze(D::Minus1)?)
    }

    /// min(Q_1, Q_2), (batch,): the clipped double-Q estimate of the target and the policy loss.
    pub fn min_q(&self, obs: &Tensor, action: &Tensor, frozen: bool) -> Result<Tensor> {
        let q = self.q(obs, action, frozen)?;
        Ok(q.get(0)?.minimum(&q.get(1)?)?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.pair.vars()
    }

    /// A copy whose weights are separate variables (the target critics).
    pub fn duplicate(&self) -> Result<Critics> {
        Ok(Critics { pair: self.pair.duplicate()?, input: self.input.clone() })
    }
}
