#!/usr/bin/env python3
"""A straightforward PyTorch implementation of one update round of REDQ, DroQ, AQE or TQC, timed.

The same update as the rlx-rs crate (RL-X's defaults): a round is `q_update_steps` critic steps, each on a
fresh batch with a Polyak target update after it, then one policy and one temperature step. Critics are a
Python list of nn.Sequential nets (as the algorithms' reference code writes them), one Adam over all of
them, targets under no_grad, Polyak by torch._foreach_lerp_. Random replay data of the env's shapes: the
speed of an update does not depend on the data. Prints one JSON object.
Usage: python bench_torch_ensemble.py redq|droq|aqe|tqc OBS_DIM ACTION_DIM HIDDEN THREADS ROUNDS
"""

import json
import sys
import time

import torch
import torch.nn as nn

ALGO = sys.argv[1]
OBS, ACT, HIDDEN, THREADS, ROUNDS = (int(v) for v in sys.argv[2:7])
BATCH, GAMMA, TAU, LR = 256, 0.99, 0.005, 3e-4
# (critic nets, outputs per net, critic steps per round, target rule) as in RL-X.
SETTINGS = {"redq": (10, 1, 20), "droq": (2, 1, 20), "aqe": (10, 2, 5), "tqc": (2, 25, 1)}
NETS, OUTPUTS, Q_UPDATE_STEPS = SETTINGS[ALGO]
torch.set_num_threads(THREADS)
torch.manual_seed(1)


def critic_net():
    if ALGO == "droq":
        def block(i):
            return [nn.Linear(i, HIDDEN), nn.Dropout(0.01), nn.LayerNorm(HIDDEN), nn.ReLU()]
        return nn.Sequential(*block(OBS + ACT), *block(HIDDEN), nn.Linear(HIDDEN, 1))
    return nn.Sequential(nn.Linear(OBS + ACT, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
                         nn.Linear(HIDDEN, OUTPUTS))


class Policy(nn.Module):
    def __init__(self):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(OBS, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU())
        self.mean, self.log_std = nn.Linear(HIDDEN, ACT), nn.Linear(HIDDEN, ACT)

    def sample(self, obs):
        h = self.trunk(obs)
        mean, log_std = self.mean(h), self.log_std(h).clamp(-20, 2)
        noise = torch.randn_like(mean)
        u = mean + log_std.exp() * noise
        action = torch.tanh(u)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.9189385332).sum(-1)
        log_prob = log_prob - torch.log(1 - action.pow(2) + 1e-6).sum(-1)
        return action, log_prob


critics = [critic_net() for _ in range(NETS)]
targets = [critic_net() for _ in range(NETS)]
for target, critic in zip(targets, critics):
    target.load_state_dict(critic.state_dict())
critic_params = [p for c in critics for p in c.parameters()]
target_params = [p for t in targets for p in t.parameters()]
policy = Policy()
log_alpha = torch.zeros(1, requires_grad=True)
critic_opt = torch.optim.Adam(critic_params, lr=LR)
policy_opt = torch.optim.Adam(policy.parameters(), lr=LR)
alpha_opt = torch.optim.Adam([log_alpha], lr=LR)
for net in critics + targets:
    net.train()  # DroQ's dropout is on everywhere, targets included


def q_all(nets, obs, action):
    x = torch.cat([obs, action], -1)
    return torch.stack([net(x) for net in nets])  # (nets, batch, outputs)


def target_values(next_q):
    """(nets, batch, outputs) target critics' values -> (batch, 1 or atoms) target before the reward."""
    if ALGO == "redq":
        chosen = torch.randperm(NETS)[:2]
        return next_q[chosen].min(0).values
    if ALGO == "droq":
        return next_q.min(0).values
    if ALGO == "aqe":
        pooled = next_q.permute(1, 0, 2).reshape(BATCH, -1).sort(-1).values
        return pooled[:, : NETS * OUTPUTS - 4].mean(-1, keepdim=True)
    pooled = next_q.permute(1, 0, 2).reshape(BATCH, -1).sort(-1).values
    return pooled[:, : NETS * (OUTPUTS - 2)]


def critic_loss(q, target):
    if ALGO != "tqc":
        return (q - target.unsqueeze(0)).pow(2).mean()
    # quantile Huber (kappa 1) over 50 predicted x 46 target atoms
    taus = (torch.arange(OUTPUTS, dtype=torch.float32) + 0.5) / OUTPUTS
    q = q.permute(1, 0, 2).reshape(BATCH, NETS, OUTPUTS)
    diff = target[:, None, None, :] - q[:, :, :, None]
    huber = torch.where(diff.abs() <= 1, 0.5 * diff.pow(2), diff.abs() - 0.5)
    return ((taus[None, None, :, None] - (diff < 0).float()).abs() * huber).mean()


def batch():
    return (torch.randn(BATCH, OBS), torch.rand(BATCH, ACT) * 2 - 1, torch.randn(BATCH, 1),
            torch.randn(BATCH, OBS), (torch.rand(BATCH, 1) < 0.01).float())


def update_round():
    alpha = log_alpha.exp().detach()
    for _ in range(Q_UPDATE_STEPS):
        obs, action, reward, next_obs, terminated = batch()
        with torch.no_grad():
            next_action, next_log_prob = policy.sample(next_obs)
            next_value = target_values(q_all(targets, next_obs, next_action))
            target = reward + GAMMA * (1 - terminated) * (next_value - alpha * next_log_prob[:, None])
        loss = critic_loss(q_all(critics, obs, action), target)
        critic_opt.zero_grad()
        loss.backward()
        critic_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(target_params, critic_params, TAU)
    obs = batch()[0]
    action, log_prob = policy.sample(obs)
    for p in critic_params:
        p.requires_grad_(False)
    q_pi = q_all(critics, obs, action).mean((0, 2))
    for p in critic_params:
        p.requires_grad_(True)
    policy_loss = (alpha * log_prob - q_pi).mean()
    policy_opt.zero_grad()
    policy_loss.backward()
    policy_opt.step()
    entropy_loss = (log_alpha.exp() * (-log_prob.detach() + ACT)).mean()
    alpha_opt.zero_grad()
    entropy_loss.backward()
    alpha_opt.step()


for _ in range(max(3, ROUNDS // 10)):  # warm-up: allocator and kernels
    update_round()
start = time.perf_counter()
for _ in range(ROUNDS):
    update_round()
seconds = time.perf_counter() - start
print(json.dumps({"algo": ALGO, "hidden": HIDDEN, "threads": THREADS, "rounds": ROUNDS, "seconds": seconds,
                  "rounds_per_second": ROUNDS / seconds, "torch": torch.__version__}))
