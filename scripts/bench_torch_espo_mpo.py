#!/usr/bin/env python3
"""A straightforward PyTorch implementation of one ESPO gradient step or one MPO update, timed.

ESPO: one minibatch step of policy and critic (tanh MLPs, state-independent log-std, the unclipped surrogate
-A ratio, the ratio delta for the stopping rule, 0.5 critic MSE, each network's gradient clipped to global
norm 0.5, Adam). MPO: one update as rlx-rs's `mpo` does it (RL-X's Acme-style version): the categorical
critic's cross-entropy to the projected target averaged over 20 target-policy actions, the E-step with the
out-of-bound penalty on s and s', the decoupled M-step with KL multipliers, three Adams with global-norm
clipping at 40. Random data of the env's shapes: the speed of an update does not depend on the data.
Prints one JSON object. Usage: python bench_torch_espo_mpo.py espo|mpo OBS_DIM ACTION_DIM HIDDEN BATCH THREADS STEPS
"""

import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

ALGO = sys.argv[1]
OBS, ACT, HIDDEN, BATCH, THREADS, STEPS = (int(v) for v in sys.argv[2:8])
torch.set_num_threads(THREADS)
torch.manual_seed(1)


def espo_setup():
    def mlp(out):
        return nn.Sequential(nn.Linear(OBS, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, HIDDEN), nn.Tanh(),
                             nn.Linear(HIDDEN, out))
    policy, critic = mlp(ACT), mlp(1)
    log_std = nn.Parameter(torch.full((ACT,), math.log(0.3)))
    policy_params = list(policy.parameters()) + [log_std]
    policy_opt = torch.optim.Adam(policy_params, lr=3e-4, eps=1e-8)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=3e-4, eps=1e-8)
    obs, actions = torch.randn(BATCH, OBS), torch.randn(BATCH, ACT)
    old_log_prob, advantages, returns = torch.randn(BATCH) - 5, torch.randn(BATCH), torch.randn(BATCH)

    def step():
        adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        mean = policy(obs)
        log_prob = torch.distributions.Normal(mean, log_std.exp()).log_prob(actions).sum(-1)
        ratio = (log_prob - old_log_prob).exp()
        loss = -(ratio * adv).mean()
        policy_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(policy_params, 0.5)
        policy_opt.step()
        critic_loss = 0.5 * 0.5 * (critic(obs).squeeze(-1) - returns).pow(2).mean()
        critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(critic.parameters(), 0.5)
        critic_opt.step()
        return (ratio.detach() - 1).abs().mean().item()  # the stopping statistic, read every step

    return step


class Torso(nn.Module):
    def __init__(self, inputs):
        super().__init__()
        self.input, self.norm = nn.Linear(inputs, HIDDEN), nn.LayerNorm(HIDDEN)
        self.hidden = nn.Sequential(nn.Linear(HIDDEN, HIDDEN), nn.ELU(), nn.Linear(HIDDEN, HIDDEN), nn.ELU())

    def forward(self, x):
        return self.hidden(torch.tanh(self.norm(self.input(x))))


class Policy(nn.Module):
    def __init__(self):
        super().__init__()
        self.torso, self.mean, self.scale = Torso(OBS), nn.Linear(HIDDEN, ACT), nn.Linear(HIDDEN, ACT)

    def forward(self, obs):
        h = self.torso(obs)
        return self.mean(h), 1e-6 + F.softplus(self.scale(h)) * 0.5 / math.log(2.0)


class Critic(nn.Module):
    def __init__(self):
        super().__init__()
        self.torso, self.head = Torso(OBS + ACT), nn.Linear(HIDDEN, 51)

    def forward(self, obs, action):
        return self.head(self.torso(torch.cat([obs, action], -1)))


def mpo_setup():
    samples, atoms, v_min, v_max = 20, 51, -1600.0, 1600.0
    support = torch.linspace(v_min, v_max, atoms)
    policy, critic = Policy(), Critic()
    target_policy, target_critic = Policy(), Critic()
    target_policy.load_state_dict(policy.state_dict())
    target_critic.load_state_dict(critic.state_dict())
    duals = nn.ParameterDict({"eta": nn.Parameter(torch.tensor([10.0])), "penalty": nn.Parameter(torch.tensor([10.0])),
                              "alpha_mean": nn.Parameter(torch.full((ACT,), 10.0)),
                              "alpha_std": nn.Parameter(torch.full((ACT,), 1000.0))})
    policy_opt = torch.optim.Adam(policy.parameters(), lr=3e-4)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=3e-4)
    dual_opt = torch.optim.Adam(duals.parameters(), lr=1e-2)
    obs, next_obs = torch.randn(BATCH, OBS), torch.randn(BATCH, OBS)
    actions, rewards, discounts = torch.rand(BATCH, ACT) * 2 - 1, torch.randn(BATCH), torch.full((BATCH,), 0.99 ** 4)

    def target_probs(states, sampled):  # (N, S, A) -> (N, S, atoms)
        n, s, _ = sampled.shape
        rep = states.unsqueeze(0).expand(n, s, OBS).reshape(n * s, OBS)
        logits = target_critic(rep, sampled.reshape(n * s, ACT).clamp(-1, 1))
        return logits.softmax(-1).reshape(n, s, atoms)

    def project(probs):  # C51 projection of r + d z
        target = (rewards[:, None] + discounts[:, None] * support[None, :]).clamp(v_min, v_max)
        position = (target - v_min) / ((v_max - v_min) / (atoms - 1))
        lower, upper = position.floor().long(), position.ceil().long()
        out = torch.zeros(BATCH, atoms)
        same = (lower == upper).float()
        out.scatter_add_(1, lower, probs * (upper.float() - position + same))
        out.scatter_add_(1, upper, probs * (position - lower.float()))
        return out

    def temperature(values, log_t, epsilon):
        t = F.softplus(log_t) + 1e-8
        weights = (values / t.detach()).softmax(0).detach()
        loss = t * (epsilon + (torch.logsumexp(values / t, 0)).mean() - math.log(samples))
        return weights, loss.sum()

    def gaussian_log_prob(x, mean, std):
        return (-0.5 * ((x - mean) / std).pow(2) - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)

    def step():
        with torch.no_grad():
            m, s = target_policy(next_obs)
            sampled = m + s * torch.randn(samples, BATCH, ACT)
            target = project(target_probs(next_obs, sampled).mean(0))
        log_probs = critic(obs, actions.clamp(-1, 1)).log_softmax(-1)
        critic_loss = -(target * log_probs).sum(-1).mean()
        critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(critic.parameters(), 40.0)
        critic_opt.step()

        states = torch.cat([obs, next_obs], 0)
        mean, std = policy(states)
        with torch.no_grad():
            t_mean, t_std = target_policy(states)
            sampled = t_mean + t_std * torch.randn(samples, 2 * BATCH, ACT)
            q = (target_probs(states, sampled) * support).sum(-1)
            cost = -(sampled - sampled.clamp(-1, 1)).norm(dim=-1)
        weights, loss_eta = temperature(q, duals["eta"], 0.1)
        penalty_weights, loss_penalty = temperature(cost, duals["penalty"], 0.001)
        weights = weights + penalty_weights
        loss_mean = -(weights * gaussian_log_prob(sampled, mean, t_std)).sum(0).mean()
        loss_std = -(weights * gaussian_log_prob(sampled, t_mean, std)).sum(0).mean()
        kl_mean = ((mean - t_mean).pow(2) / (2 * t_std.pow(2))).mean(0)
        kl_std = (std.log() - t_std.log() + t_std.pow(2) / (2 * std.pow(2)) - 0.5).mean(0)
        alpha_mean, alpha_std = F.softplus(duals["alpha_mean"]) + 1e-8, F.softplus(duals["alpha_std"]) + 1e-8
        loss_kl = (alpha_mean.detach() * kl_mean).sum() + (alpha_std.detach() * kl_std).sum()
        loss_alpha = (alpha_mean * (0.01 - kl_mean.detach())).sum() + (alpha_std * (1e-6 - kl_std.detach())).sum()
        actor_loss = loss_mean + loss_std + loss_kl
        dual_loss = loss_eta + loss_penalty + loss_alpha
        policy_opt.zero_grad()
        dual_opt.zero_grad()
        (actor_loss + dual_loss).backward()
        nn.utils.clip_grad_norm_(policy.parameters(), 40.0)
        nn.utils.clip_grad_norm_(duals.parameters(), 40.0)
        policy_opt.step()
        dual_opt.step()
        with torch.no_grad():
            duals["eta"].clamp_(min=-18)
            duals["penalty"].clamp_(min=-18)
            duals["alpha_mean"].clamp_(min=-18)
            duals["alpha_std"].clamp_(min=-18)
        return critic_loss.item()

    return step


step = espo_setup() if ALGO == "espo" else mpo_setup()
for _ in range(max(3, STEPS // 10)):  # warm-up: allocator and kernels
    step()
start = time.perf_counter()
for _ in range(STEPS):
    step()
seconds = time.perf_counter() - start
print(json.dumps({"algo": ALGO, "hidden": HIDDEN, "batch": BATCH, "threads": THREADS, "steps": STEPS,
                  "seconds": seconds, "updates_per_second": STEPS / seconds, "torch": torch.__version__}))
