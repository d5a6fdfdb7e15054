//! One iteration's rollout: `nr_steps` vector steps of `nr_envs` copies, and the advantages and returns
//! computed from it by GAE.

/// Transitions stored step-major: row `t * nr_envs + i` is copy `i` at step `t`.
pub struct RolloutBuffer {
    pub nr_steps: usize,
    pub nr_envs: usize,
    pub obs_dim: usize,
    /// Width of a stored action: the action's dimensions, or 1 (the index) for discrete actions.
    pub action_width: usize,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub values: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// V(true final observation) where a copy's episode was truncated at that step, else 0.
    pub truncation_values: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
    /// Steps stored so far in this iteration.
    pub len: usize,
}

impl RolloutBuffer {
    pub fn new(nr_steps: usize, nr_envs: usize, obs_dim: usize, action_width: usize) -> Self {
        let n = nr_steps * nr_envs;
        RolloutBuffer {
            nr_steps,
            nr_envs,
            obs_dim,
            action_width,
            observations: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * action_width],
            log_probs: vec![0.0; n],
            rewards: vec![0.0; n],
            values: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            truncation_values: vec![0.0; n],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
            len: 0,
        }
    }

    pub fn is_full(&self) -> bool {
        self.len == self.nr_steps
    }

    /// Stores the inputs of one vector step (what the policy saw and did) at the next step index.
    pub fn push_inputs(
        &mut self,
        observations: &[f32],
        actions: &[f32],
        log_probs: &[f32],
        values: &[f32],
    ) {
        let (t, n) = (self.len, self.nr_envs);
        self.observations[t * n * self.obs_dim..(t + 1) * n * self.obs_dim]
            .copy_from_slice(observations);
        self.actions[t * n * self.action_width..(t + 1) * n * self.action_width]
            .copy_from_slice(actions);
        self.log_probs[t * n..(t + 1) * n].copy_from_slice(log_probs);
        self.values[t * n..(t + 1) * n].copy_from_slice(values);
    }

    /// Stores the outcome of that step and advances to the next one.
    pub fn push_outcome(&mut self, rewards: &[f32], terminated: &[bool], truncated: &[bool]) {
        let (t, n) = (self.len, self.nr_envs);
        self.rewards[t * n..(t + 1) * n].copy_from_slice(rewards);
        self.terminated[t * n..(t + 1) * n].copy_from_slice(terminated);
        self.truncated[t * n..(t + 1) * n].copy_from_slice(truncated);
        self.truncation_values[t * n..(t + 1) * n].fill(0.0);
        self.len += 1;
    }

    /// Generalised advantage estimation (Schulman et al. 2016) with `last_values` = V(observation after
    /// the last step). The TD error bootstraps from the next state's value unless the episode terminated,
    /// from the true final observation's value where it was truncated, and the recursion stops at every
    /// episode end (so no advantage leaks from one episode into the next one).
    pub fn compute_advantages(&mut self, last_values: &[f32], gamma: f32, gae_lambda: f32) {
        let n = self.nr_envs;
        let mut next_advantage = vec![0.0f32; n];
        for t in (0..self.len).rev() {
            for i in 0..n {
                let k = t * n + i;
                let next_value = if self.terminated[k] {
                    0.0
                } else if self.truncated[k] {
                    self.truncation_values[k]
                } else if t + 1 == self.len {
                    last_values[i]
                } else {
                    self.values[k + n]
                };
                let delta = self.rewards[k] + gamma * next_value - self.values[k];
                let continues = !(self.terminated[k] || self.truncated[k]);
                let advantage =
                    delta + if continues { gamma * gae_lambda * next_advantage[i] } else { 0.0 };
                self.advantages[k] = advantage;
                self.returns[k] = advantage + self.values[k];
                next_advantage[i] = advantage;
            }
        }
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One copy, three steps with hand-computed advantages: a truncation bootstraps from the final
    /// observation's value and cuts the recursion; a termination bootstraps from nothing.
    #[test]
    fn gae_by_hand() {
        let (gamma, lambda) = (0.5f32, 0.5f32);
        let mut buffer = RolloutBuffer::new(3, 1, 1, 1);
        for (value, reward, terminated, truncated) in
            [(1.0, 1.0, false, false), (2.0, 1.0, false, true), (3.0, 2.0, true, false)]
        {
            buffer.push_inputs(&[0.0], &[0.0], &[0.0], &[value]);
            buffer.push_outcome(&[reward], &[terminated], &[truncated]);
        }
        buffer.truncation_values[1] = 4.0;
        buffer.compute_advantages(&[100.0], gamma, lambda);
        // t=2: terminated: delta = 2 - 3 = -1.
        // t=1: truncated: delta = 1 + 0.5 * 4 - 2 = 1, no recursion.
        // t=0: delta = 1 + 0.5 * 2 - 1 = 1, plus 0.25 * 1.
        assert_eq!(buffer.advantages, [1.25, 1.0, -1.0]);
        assert_eq!(buffer.returns, [2.25, 3.0, 2.0]);
        // Without any episode end, the last step bootstraps from `last_values`.
        let mut open = RolloutBuffer::new(1, 1, 1, 1);
        open.push_inputs(&[0.0], &[0.0], &[0.0], &[1.0]);
        open.push_outcome(&[0.0], &[false], &[false]);
        open.compute_advantages(&[2.0], gamma, lambda);
        assert_eq!(open.advantages, [0.0]);
    }
}
