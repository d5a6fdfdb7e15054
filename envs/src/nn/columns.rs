//! [`InputColumns`]: the observation values one network takes ([`crate::ObservationIndices`]).

use crate::ObservationIndices;
use candle_core::{Device, Result, Tensor};

/// The columns of a (batch, obs_dim) observation batch a network takes, selected before its first layer
/// (RL-X's `x[..., policy_observation_indices]`); `None`: all of them, passed through untouched.
#[derive(Clone, Debug, Default)]
pub struct InputColumns(Option<Tensor>);

impl InputColumns {
    pub fn new(indices: Option<&[usize]>) -> Result<InputColumns> {
        Ok(InputColumns(match indices {
            Some(list) => {
                let list: Vec<u32> = list.iter().map(|&i| i as u32).collect();
                Some(Tensor::from_vec(list.clone(), list.len(), &Device::Cpu)?)
            }
            None => None,
        }))
    }

    /// A policy's input for `obs_dim`-value observations: its width and columns (`indices.policy`).
    pub fn policy(obs_dim: usize, indices: &ObservationIndices) -> Result<(usize, InputColumns)> {
        Ok((indices.policy_dim(obs_dim), InputColumns::new(indices.policy.as_deref())?))
    }

    /// A critic's input for `obs_dim`-value observations: its width and columns (`indices.critic`).
    pub fn critic(obs_dim: usize, indices: &ObservationIndices) -> Result<(usize, InputColumns)> {
        Ok((indices.critic_dim(obs_dim), InputColumns::new(indices.critic.as_deref())?))
    }

    /// The selected columns of `obs` (rows x obs_dim).
    pub fn select(&self, obs: &Tensor) -> Result<Tensor> {
        match &self.0 {
            Some(indices) => obs.index_select(indices, 1),
            None => Ok(obs.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_are_selected_in_the_given_order() {
        let obs = Tensor::new(&[[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &Device::Cpu).unwrap();
        let picked = InputColumns::new(Some(&[2, 0, 2])).unwrap().select(&obs).unwrap();
        assert_eq!(picked.to_vec2::<f32>().unwrap(), [[3.0, 1.0, 3.0], [6.0, 4.0, 6.0]]);
        let all = InputColumns::new(None).unwrap().select(&obs).unwrap();
        assert_eq!(all.to_vec2::<f32>().unwrap(), obs.to_vec2::<f32>().unwrap());
    }
}
