//! AQE's networks: the tanh-squashed Gaussian policy (the SAC family's, [`envs::nn::SquashedGaussianPolicy`])
//! and an ensemble of multi-head critics, each an MLP on concat(s, a) with several Q-value outputs on one
//! shared trunk, all members computed by one op ([`envs::nn::Ensemble`]), PyTorch's default init.

use anyhow::Result;
use candle_core::{Tensor, Var};
use envs::nn::{Ensemble, InputColumns};
use rand_chacha::ChaCha8Rng;

pub use envs::nn::SquashedGaussianPolicy as Policy;

/// Q(s, a): `members` critics of two ReLU hidden layers, each with `heads` Q-value outputs.
pub struct CriticEnsemble {
    pub ensemble: Ensemble,
    /// The observation values the critics take (all by default).
    pub input: InputColumns,
}

impl CriticEnsemble {
    /// Each member initialised as its own PyTorch-default MLP, member after member.
    pub fn new(
        (members, heads): (usize, usize),
        (obs_dim, input, action_dim, hidden): (usize, InputColumns, usize, usize),
        rng: &mut ChaCha8Rng,
    ) -> Result<CriticEnsemble> {
        let sizes = [obs_dim + action_dim, hidden, hidden, heads];
        Ok(CriticEnsemble { ensemble: Ensemble::pytorch_default(members, &sizes, rng)?, input })
    }

    /// Every member's Q values, (members, batch, heads); `frozen`: gradients reach the action only.
    pub fn q(&self, obs: &Tensor, action: &Tensor, frozen: bool) -> Result<Tensor> {
        let input = (&self.input.select(obs)?, action);
        Ok(match frozen {
            true => self.ensemble.forward_pair(input, true)?,
            false => self.ensemble.forward_pair(input, false)?,
        })
    }

    pub fn vars(&self) -> Vec<Var> {
        self.ensemble.vars()
    }

    /// A copy whose weights are separate variables (the target critics).
    pub fn duplicate(&self) -> Result<CriticEnsemble> {
        Ok(CriticEnsemble { ensemble: self.ensemble.duplicate()?, input: self.input.clone() })
    }
}
