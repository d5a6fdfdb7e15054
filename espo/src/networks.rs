//! ESPO's networks, RL-X's (PPO's): a policy and a critic with nothing shared, each two tanh hidden layers
//! with orthogonal weights (gain sqrt 2; output gains 0.01 for the policy, 1 for the critic) and zero
//! biases; a Gaussian policy's log standard deviation is a learned state-independent vector, a categorical
//! policy's outputs are logits. They are PPO's too, so they live
//! in `envs::nn` ([`envs::nn::StochasticPolicy`], [`envs::nn::ValueCritic`]).

pub use envs::nn::{StochasticPolicy as Policy, ValueCritic as Critic};
