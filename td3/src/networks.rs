//! TD3's networks: a deterministic policy mu(s) = tanh(MLP(s)) and two Q critics on concat(s, a), each an MLP
//! of two ReLU hidden layers with PyTorch's default init, drawn from the seeded generator. Each network is
//! one op ([`envs::nn::Ensemble`]): one forward and one hand-written backward for all of its layers, the
//! two critics together.

use anyhow::Result;
use candle_core::{Tensor, Var, D};
use envs::nn::{batch, Ensemble, InputColumns, Tanh};
use rand_chacha::ChaCha8Rng;

/// The deterministic policy: actions in [-1, 1], the tanh of the last layer.
pub struct Policy {
    pub net: Ensemble,
    /// The observation values the policy takes (all by default).
    pub input: InputColumns,
}

impl Policy {
    /// `input` selects `obs_dim` values of each observation.
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        action_dim: usize,
        hidden: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Policy> {
        let sizes = [obs_dim, hidden, hidden, action_dim];
        Ok(Policy { net: Ensemble::pytorch_default(1, &sizes, rng)?, input })
    }

    /// mu(s), (batch, action_dim), in the graph.
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        let pre_tanh = self.net.forward(&self.input.select(obs)?)?.squeeze(0)?;
        Ok(pre_tanh.apply_op1(Tanh)?)
    }

    /// mu(s) for each row of the flat `observations` (`obs_dim` values each).
    pub fn actions(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<f32>> {
        Ok(self.forward(&batch(observations, obs_dim)?)?.flatten_all()?.to_vec1()?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.net.vars()
    }

    /// A copy whose weights are separate variables (the target policy).
    pub fn duplicate(&self) -> Result<Policy> {
        Ok(Policy { net: self.net.duplicate()?, input: self.input.clone() })
    }
}

/// Q_1(s, a) and Q_2(s, a), computed together.
pub struct Critics {
    pub pair: Ensemble,
    pub input: InputColumns,
}

impl Critics {
    /// `input` selects `obs_dim` values of each observation. Critic 1 is initialised before critic 2.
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

    /// min(Q_1, Q_2), (batch,): the clipped double-Q estimate of the target and of the policy loss.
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
