//! CrossQ's networks: the tanh-squashed Gaussian policy and the critics, each an MLP with a Batch
//! Renormalization layer before every dense layer (RL-X's and the CrossQ authors' layout). Dense layers
//! start as PyTorch's default, drawn from the seeded generator. Built from candle's ops and
//! `envs::nn::Linear`: the normalisation's batch statistics sit between the layers, so the fused whole-network
//! op of the other crates does not apply.

use anyhow::Result;
use candle_core::{Tensor, Var, D};
use envs::nn::{BatchRenorm, InputColumns, Linear};
use rand_chacha::ChaCha8Rng;

/// Batch Renormalization, then dense, for each layer; ReLU between them.
pub struct RenormMlp {
    pub norms: Vec<BatchRenorm>,
    pub layers: Vec<Linear>,
}

impl RenormMlp {
    /// Layers of widths `sizes` (inputs first), each dense layer drawn after the one before.
    fn new(sizes: &[usize], (momentum, warmup): (f64, u64), rng: &mut ChaCha8Rng) -> Result<Self> {
        let mut mlp = RenormMlp { norms: Vec::new(), layers: Vec::new() };
        for pair in sizes.windows(2) {
            mlp.norms.push(BatchRenorm::new(pair[0], momentum, warmup)?);
            mlp.layers.push(Linear::pytorch_default(pair[0], pair[1], rng)?);
        }
        Ok(mlp)
    }

    /// `train`: normalise with (and update) batch statistics; `frozen`: no weight gradients.
    fn forward(&self, x: &Tensor, train: bool, frozen: bool) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, (norm, layer)) in self.norms.iter().zip(&self.layers).enumerate() {
            h = layer.apply(&norm.forward(&h, train)?, frozen)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// What the optimiser trains: dense weights and biases, normalisation scales and shifts.
    fn params(&self) -> Vec<Var> {
        let mut vars = Vec::new();
        for (norm, layer) in self.norms.iter().zip(&self.layers) {
            vars.extend(norm.params());
            vars.extend(layer.vars());
        }
        vars
    }

    /// Everything a checkpoint holds: the parameters, then the running statistics.
    fn checkpointed(&self) -> Vec<Var> {
        let mut vars = self.params();
        self.norms.iter().for_each(|n| vars.extend(n.state()));
        vars
    }
}

/// The policy: mean and log-std heads side by side in the last layer (one layer of twice the width).
pub struct Policy {
    pub net: RenormMlp,
    pub input: InputColumns,
    log_std_range: (f64, f64),
    action_dim: usize,
}

impl Policy {
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        action_dim: usize,
        hidden: usize,
        log_std_range: (f64, f64),
        renorm: (f64, u64),
        rng: &mut ChaCha8Rng,
    ) -> Result<Policy> {
        let (low, high) = log_std_range;
        anyhow::ensure!(low < high, "--log-std-min ({low}) must be below --log-std-max ({high})");
        let net = RenormMlp::new(&[obs_dim, hidden, hidden, 2 * action_dim], renorm, rng)?;
        Ok(Policy { net, input, log_std_range, action_dim })
    }

    /// Mean and clipped log standard deviation, each (batch, action_dim).
    pub fn gaussian(&self, obs: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let out = self.net.forward(&self.input.select(obs)?, train, false)?;
        let mean = out.narrow(D::Minus1, 0, self.action_dim)?;
        let log_std = out.narrow(D::Minus1, self.action_dim, self.action_dim)?;
        Ok((mean, log_std.clamp(self.log_std_range.0, self.log_std_range.1)?))
    }

    pub fn params(&self) -> Vec<Var> {
        self.net.params()
    }

    pub fn checkpointed(&self) -> Vec<Var> {
        self.net.checkpointed()
    }
}

/// The critics Q_j(s, a), each its own network (own weights and normalisation statistics).
pub struct Critics {
    pub members: Vec<RenormMlp>,
    pub input: InputColumns,
}

impl Critics {
    pub fn new(
        (obs_dim, input): (usize, InputColumns),
        action_dim: usize,
        (members, hidden): (usize, usize),
        renorm: (f64, u64),
        rng: &mut ChaCha8Rng,
    ) -> Result<Critics> {
        let sizes = [obs_dim + action_dim, hidden, hidden, 1];
        let members =
            (0..members).map(|_| RenormMlp::new(&sizes, renorm, rng)).collect::<Result<_>>()?;
        Ok(Critics { members, input })
    }

    /// Every critic's Q values, (critics, batch).
    pub fn q(&self, obs: &Tensor, action: &Tensor, train: bool, frozen: bool) -> Result<Tensor> {
        let x = Tensor::cat(&[&self.input.select(obs)?, action], 1)?;
        let q = self
            .members
            .iter()
            .map(|m| m.forward(&x, train, frozen)?.squeeze(D::Minus1).map_err(Into::into))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&q, 0)?)
    }

    pub fn params(&self) -> Vec<Var> {
        self.members.iter().flat_map(RenormMlp::params).collect()
    }

    pub fn checkpointed(&self) -> Vec<Var> {
        self.members.iter().flat_map(RenormMlp::checkpointed).collect()
    }
}
