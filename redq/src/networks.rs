//! REDQ's networks: the tanh-squashed Gaussian policy (the SAC family's, [`envs::nn::SquashedGaussianPolicy`])
//! and an ensemble of Q critics, each an MLP on concat(s, a), all members computed by one op
//! ([`envs::nn::Ensemble`]), PyTorch's default init.

use anyhow::Result;
use candle_core::{Tensor, Var, D};
use envs::nn::{Ensemble, InputColumns};
use rand_chacha::ChaCha8Rng;

pub use envs::nn::SquashedGaussianPolicy as Policy;

/// Q(s, a) of `members` critics with two ReLU hidden layers each.
pub struct CriticEnsemble {
    pub ensemble: Ensemble,
    /// The observation values the critics take (all by default).
    pub input: InputColumns,
}

impl CriticEnsemble {
    /// Each member initialised as its own PyTorch-default MLP, member after member.
    pub fn new(
        members: usize,
        (obs_dim, input, action_dim, hidden): (usize, InputColumns, usize, usize),
        rng: &mut ChaCha8Rng,
    ) -> Result<CriticEnsemble> {
        let sizes = [obs_dim + action_dim, hidden, hidden, 1];
        Ok(CriticEnsemble { ensemble: Ensemble::pytorch_default(members, &sizes, rng)?, input })
    }

    pub fn members(&self) -> usize {
        self.ensemble.members()
    }

    /// Every member's Q values, (members, batch); `frozen`: gradients reach the action only.
    pub fn q(&self, obs: &Tensor, action: &Tensor, frozen: bool) -> Result<Tensor> {
        let input = (&self.input.select(obs)?, action);
        let q = match frozen {
            true => self.ensemble.forward_pair(input, true)?,
            false => self.ensemble.forward_pair(input, false)?,
        };
        Ok(q.squeeze(D::Minus1)?)
    }

    /// The Q values of the `chosen` members only, (chosen, batch), without weight gradients (targets).
    pub fn q_of(&self, obs: &Tensor, action: &Tensor, chosen: &[u32]) -> Result<Tensor> {
        let input = (&self.input.select(obs)?, action);
        Ok(self.ensemble.forward_members_pair(input, chosen)?.squeeze(D::Minus1)?)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.ensemble.vars()
    }

    /// A copy whose weights are separate variables (the target critics).
    pub fn duplicate(&self) -> Result<CriticEnsemble> {
        Ok(CriticEnsemble { ensemble: self.ensemble.duplicate()?, input: self.input.clone() })
    }
}
