//! ESPO's networks, RL-X's: a policy and a critic with nothing shared, each two tanh hidden layers with
//! orthogonal weights (gain sqrt 2; output gains 0.01 for the policy, 1 for the critic) and zero biases;
//! a Gaussian policy's log standard deviation is a learned state-independent vector, a categorical policy's
//! outputs are logits. Each network has its own Adam behind global-norm clipping. They are PPO's too, so
//! the agent that holds them lives in `envs::nn` ([`envs::nn::ActorCritic`]).

pub use envs::nn::ActorCritic as Agent;
