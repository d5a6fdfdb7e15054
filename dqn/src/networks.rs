//! DQN's network: Q(s, .) for every discrete action at once. On vector observations an MLP of two ReLU
//! hidden layers with PyTorch's default init, drawn from the seeded generator, computed as one op
//! ([`envs::nn::Ensemble`] of one member: one forward and one hand-written backward for all layers); on
//! image observations (Atari) the Nature CNN of Mnih et al. 2015 ([`envs::nn::NatureCnn`], shared with ppo).

use anyhow::Result;
use candle_core::{Tensor, Var};
use envs::nn::{batch, Ensemble, InputColumns, NatureCnn};
use rand_chacha::ChaCha8Rng;

pub enum QNetwork {
    Mlp {
        net: Ensemble,
        /// The observation values the network takes (all by default).
        input: InputColumns,
    },
    Cnn(NatureCnn),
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
        Ok(QNetwork::Mlp { net: Ensemble::pytorch_default(1, &sizes, rng)?, input })
    }

    /// The Nature CNN for frames of (channels, height, width): orthogonal weights (gain sqrt 2, output
    /// layer gain 1) and zero biases, as ppo's torsos.
    pub fn cnn(image: [usize; 3], nr_actions: usize, rng: &mut ChaCha8Rng) -> Result<QNetwork> {
        Ok(QNetwork::Cnn(NatureCnn::new(image, nr_actions, 1.0, rng)?))
    }

    /// Q(s, a) for every action, (batch, actions), in the graph.
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(match self {
            QNetwork::Mlp { net, input } => net.forward(&input.select(obs)?)?.squeeze(0)?,
            QNetwork::Cnn(cnn) => cnn.apply(obs, false)?,
        })
    }

    /// Q values with the weights cut from the graph (targets, acting).
    pub fn forward_frozen(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(match self {
            QNetwork::Mlp { net, input } => net.forward_frozen(&input.select(obs)?)?.squeeze(0)?,
            QNetwork::Cnn(cnn) => cnn.apply(obs, true)?,
        }
        .detach())
    }

    /// The greedy action argmax_a Q(s, a) of each row of the flat `observations`.
    pub fn greedy_actions(&self, observations: &[f32], obs_dim: usize) -> Result<Vec<u32>> {
        let q = self.forward_frozen(&batch(observations, obs_dim)?)?;
        Ok(q.argmax_keepdim(1)?.flatten_all()?.to_vec1()?)
    }

    pub fn vars(&self) -> Vec<Var> {
        match self {
            QNetwork::Mlp { net, .. } => net.vars(),
            QNetwork::Cnn(cnn) => cnn.vars(),
        }
    }

    /// A copy whose weights are separate variables (the target network).
    pub fn duplicate(&self) -> Result<QNetwork> {
        Ok(match self {
            QNetwork::Mlp { net, input } => {
                QNetwork::Mlp { net: net.duplicate()?, input: input.clone() }
            }
            QNetwork::Cnn(cnn) => QNetwork::Cnn(cnn.duplicate()?),
        })
    }
}
