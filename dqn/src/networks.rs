//! DQN's network: Q(s, .) for every discrete action at once, an MLP of two ReLU hidden layers on vector
//! observations with PyTorch's default init, drawn from the seeded generator, computed as one op
//! ([`envs::nn::Ensemble`] of one member: one forward and one hand-written backward for all layers).

use anyhow::Result;
use candle_core::{Tensor, Var};
use envs::nn::{batch, Ensemble, InputColumns};
use rand_chacha::ChaCha8Rng;

pub struct QNetwork {
    pub net: Ensemble,
    /// The observation values the network takes (all by default).
    pub input: InputColumns,
}

impl QNetwork {
    /// `input` selects `obs_dim` values of each observation; one output per action.
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        nr_actions: usize,
        hidden: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<QNetwork> {
        let sizes = [obs_dim, hidden, hidden, nr_actions];
        Ok(QNetwork { net: Ensemble::pytorch_default(1, &sizes, rng)?, input })
    }

    /// Q(s, a) for every action, (batch, actions), in the graph.
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.net.forward(&self.input.select(obs)?)?.squeeze(0)?)
    }

    /// Q values with the weights cut from the graph (targets, acting).
    pub fn forward_frozen(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.net.forward_frozen(&self.input.select(obs)?)?.squeeze(0)?.detach())
    }

    /// The greedy action argmax_a Q(s, a) of each row of the flat `observations`.
    pub fn greedy_actions(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<u32>> {
        let q = self.forward_frozen(&batch(observations, obs_dim)?)?;
        Ok(q.argmax_keepdim(1)?.flatten_all()?.to_vec1()?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.net.vars()
    }

    /// A copy whose weights are a separate variable (the target network).
    pub fn duplicate(&self) -> Result<QNetwork> {
        Ok(QNetwork { net: self.net.duplicate()?, input: self.input.clone() })
    }
}
